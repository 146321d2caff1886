"""Every bad-input class answers an RFC 9457 problem with a stable code, and the service keeps serving."""

import io

import anyio
import numpy as np
import pytest
from PIL import Image

from tests.service.conftest import encode_image, make_settings, running_app

pytestmark = pytest.mark.anyio

PNG = {"content-type": "image/png"}


def _bomb_png() -> bytes:
    """2000 x 1000 pixels (above the test cap of 1 MP) in a few hundred bytes."""
    buffer = io.BytesIO()
    Image.new("1", (2000, 1000)).save(buffer, format="PNG")
    return buffer.getvalue()


def _png(image: Image.Image) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    return buffer.getvalue()


def _truncated_png() -> bytes:
    data = encode_image(np.random.default_rng(0).integers(0, 256, size=(64, 64, 3), dtype=np.uint8))
    return data[: len(data) // 2]


async def _chunks(total: int, chunk: int = 65536):
    for start in range(0, total, chunk):
        yield b"\0" * min(chunk, total - start)


CASES = {
    "not an image": (dict(content=b"this is not an image", headers=PNG), 422, "invalid_image"),
    "truncated": (dict(content=_truncated_png(), headers=PNG), 422, "truncated_image"),
    "zero bytes": (dict(content=b"", headers=PNG), 422, "empty_image"),
    "zero-byte file part": (dict(files={"image": ("a.png", b"", "image/png")}), 422, "empty_image"),
    "decompression bomb": (dict(content=_bomb_png(), headers=PNG), 413, "image_too_large"),
    "40000x1 pixels": (dict(content=_png(Image.new("RGB", (40000, 1))), headers=PNG), 422, "aspect_ratio_too_large"),
    "body over the limit (Content-Length)": (dict(content=b"\0" * 300_001, headers=PNG), 413, "payload_too_large"),
    "body over the limit (chunked)": (dict(content=_chunks(400_000), headers=PNG), 413, "payload_too_large"),
    "multipart over the limit": (dict(files={"image": ("a.png", b"\0" * 300_001, "image/png")}), 413,
                                 "payload_too_large"),
    "unsupported media type": (dict(content=b"x", headers={"content-type": "text/plain"}), 415,
                               "unsupported_media_type"),
    "no content type": (dict(content=b"x"), 415, "unsupported_media_type"),
    "unsupported part type": (dict(files={"image": ("a.txt", b"x", "text/plain")}), 415, "unsupported_media_type"),
    "missing field": (dict(files={"file": ("a.png", b"x", "image/png")}), 422, "missing_image"),
    "field is not a file": (dict(data={"image": "abc"}, files={"other": ("a", b"x", "image/png")}), 422,
                            "missing_image"),
    "iterations not an integer": (dict(params={"iterations": "many"}, content=b"x", headers=PNG), 422,
                                  "validation_error"),
    "iterations negative": (dict(params={"iterations": -1}, content=b"x", headers=PNG), 422, "validation_error"),
    "iterations above the maximum": (dict(params={"iterations": 6}, content=b"x", headers=PNG), 422,
                                     "iterations_out_of_range"),
    "unknown scene": (dict(params={"scene": "garden"}, content=b"x", headers=PNG), 422, "unknown_scene"),
    "empty scene": (dict(params={"scene": ""}, content=b"x", headers=PNG), 422, "validation_error"),
    **{f"prior pose {name}": (dict(params={"prior_pose": value}, content=b"x", headers=PNG), 422, "invalid_prior_pose")
       for name, value in (("with 6 numbers", "1,2,3,1,0,0"), ("with 8 numbers", "1,2,3,1,0,0,0,0"),
                           ("not numbers", "a,b,c,1,0,0,0"), ("empty", ""), ("NaN", "nan,0,0,1,0,0,0"),
                           ("infinite", "0,0,0,inf,0,0,0"), ("zero quaternion", "1,2,3,0,0,0,0"))},
}


@pytest.mark.parametrize("case", list(CASES))
async def test_rejects_bad_input(shared_app, sample_png, case):
    kwargs, status, code = CASES[case]
    if "content" in kwargs and not isinstance(kwargs["content"], bytes):
        kwargs = {**kwargs, "content": _chunks(400_000)}  # a fresh generator per run
    r = await shared_app.client.post("/v1/localize", **kwargs)
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == "application/problem+json"
    problem = r.json()
    assert problem["code"] == code
    assert problem["status"] == status
    assert problem["type"] == f"urn:larpose:problem:{code}"
    assert problem["instance"] == "/v1/localize"
    assert problem["error"] == problem["detail"] and problem["detail"]
    assert problem["request_id"] == r.headers["x-request-id"]
    assert "Traceback" not in r.text
    ok = await shared_app.client.post("/v1/localize", params={"iterations": 0}, content=sample_png, headers=PNG)
    assert ok.status_code == 200  # still serving


async def test_problem_details_are_specific(shared_app):
    r = await shared_app.client.post("/v1/localize", params={"iterations": 6}, content=b"x", headers=PNG)
    assert r.json()["detail"] == "iterations must be between 0 and 5, got 6"
    r = await shared_app.client.post("/v1/localize", params={"scene": "garden"}, content=b"x", headers=PNG)
    assert r.json()["detail"] == "unknown scene 'garden'; known scenes: aisle, checkout"
    r = await shared_app.client.post("/v1/localize", content=_bomb_png(), headers=PNG)
    assert r.json()["detail"] == "image is 2000x1000 = 2000000 pixels, above the limit of 1000000"
    r = await shared_app.client.post("/v1/localize", params={"iterations": "many"}, content=b"x", headers=PNG)
    assert r.json()["errors"] == [{"loc": ["query", "iterations"],
                                   "msg": "Input should be a valid integer, unable to parse string as an integer"}]


async def test_unknown_route_and_method(shared_app):
    r = await shared_app.client.get("/v1/nothing")
    assert (r.status_code, r.json()["code"]) == (404, "not_found")
    assert r.headers["content-type"] == "application/problem+json"
    r = await shared_app.client.get("/v1/localize")
    assert (r.status_code, r.json()["code"]) == (405, "method_not_allowed")


async def test_gate_full_answers_503_at_once(shared_app, sample_png):
    gate = shared_app.service.gate
    taken = 0
    while gate.try_acquire():
        taken += 1
    assert taken == gate.capacity == 2  # inference_concurrency 1 + max_queued 1
    try:
        r = await shared_app.client.post("/v1/localize", content=sample_png, headers=PNG)
        assert r.status_code == 503
        assert r.headers["retry-after"] == "1"
        assert r.json()["code"] == "overloaded"
    finally:
        for _ in range(taken):
            gate.release()
    r = await shared_app.client.post("/v1/localize", content=sample_png, headers=PNG)
    assert r.status_code == 200
    assert gate.in_use == 0


async def test_body_not_complete_in_time_answers_408(tiny_bundle, sample_png):
    finish = anyio.Event()

    async def stalled():
        yield sample_png[:50]
        await finish.wait()

    async with running_app(make_settings(tiny_bundle, warmup_runs=0, body_timeout_s=0.5)) as app:
        try:
            with anyio.fail_after(30):
                r = await app.client.post("/v1/localize", headers=PNG, content=stalled())
        finally:
            finish.set()
        assert (r.status_code, r.json()["code"], r.headers["connection"]) == (408, "request_timeout", "close")
        assert r.headers["content-type"] == "application/problem+json"
        ok = await app.client.post("/v1/localize", params={"iterations": 0}, content=sample_png, headers=PNG)
        assert ok.status_code == 200


def _mutated(data: bytes, seed: int) -> bytes:
    """`data` with 1-8 random bytes overwritten (seeded)."""
    rng = np.random.default_rng(seed)
    out = bytearray(data)
    for at in rng.integers(0, len(out), size=int(rng.integers(1, 9))):
        out[at] = int(rng.integers(0, 256))
    return bytes(out)


@pytest.mark.parametrize("seed", range(12))
async def test_mutated_images_answer_200_or_a_problem(shared_app, sample_png, seed):
    r = await shared_app.client.post("/v1/localize", params={"iterations": 0}, content=_mutated(sample_png, seed),
                                     headers=PNG)
    assert r.status_code == 200 or (r.status_code in (413, 422)
                                    and r.headers["content-type"] == "application/problem+json"), r.text
    ok = await shared_app.client.post("/v1/localize", params={"iterations": 0}, content=sample_png, headers=PNG)
    assert ok.status_code == 200


async def test_large_sixteen_bit_png_is_served(shared_app, sample_png):
    r = await shared_app.client.post("/v1/localize", params={"iterations": 0}, headers=PNG,
                                     content=_png(Image.fromarray(np.full((900, 1100), 40000, dtype=np.uint16))))
    assert r.status_code == 200, r.text
