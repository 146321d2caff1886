"""Open Inference Protocol v2 inference: the real tritonclient against a real `larpose serve`, and the
protocol's edge cases in process."""

import base64
import json
import struct

import httpx
import numpy as np
import pytest

from tests.service.conftest import encode_image, larpose_serve

tritonclient_http = pytest.importorskip("tritonclient.http")
from tritonclient.utils import InferenceServerException  # noqa: E402

MAX_BATCH = 3
PRIOR = np.array([[0.5, -1.0, 2.0, 2.0, 0.0, 0.0, 2.0], [1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0]], dtype=np.float32)


@pytest.fixture(scope="module")
def images(rng_module) -> list[bytes]:
    return [encode_image(rng_module.integers(0, 256, size=(70 + 6 * i, 90, 3), dtype=np.uint8)) for i in range(3)]


@pytest.fixture(scope="module")
def rng_module() -> np.random.Generator:
    return np.random.default_rng(11)


@pytest.fixture(scope="module")
def server(tiny_bundle):
    with larpose_serve(tiny_bundle, "--threads", "1", "--max-batch", str(MAX_BATCH)) as served:
        yield served.base


@pytest.fixture(scope="module")
def client(server):
    client = tritonclient_http.InferenceServerClient(server.removeprefix("http://"))
    yield client
    client.close()


def _image_input(images: list[bytes], binary: bool = True):
    tensor = tritonclient_http.InferInput("image", [len(images)], "BYTES")
    tensor.set_data_from_numpy(np.array(images, dtype=np.object_), binary_data=binary)
    return tensor


def _prior_input(prior: np.ndarray):
    tensor = tritonclient_http.InferInput("prior_pose", list(prior.shape), "FP32")
    tensor.set_data_from_numpy(prior)
    return tensor


def _v1(server: str, image: bytes, **params) -> dict:
    r = httpx.post(f"{server}/v1/localize", params=params, content=image, headers={"content-type": "image/png"},
                   timeout=30)
    assert r.status_code == 200, r.text
    return r.json()


def _pose(body: dict, key: str = "pose") -> list[float]:
    return [*body[key]["position_m"], *body[key]["quaternion_wxyz"]]


def test_metadata_lists_exactly_the_inference_tensors(client):
    metadata = client.get_model_metadata("larpose")
    assert metadata["versions"] == ["1"]
    assert metadata["inputs"] == [{"name": "image", "datatype": "BYTES", "shape": [-1]},
                                  {"name": "prior_pose", "datatype": "FP32", "shape": [-1, 7]}]
    assert metadata["outputs"] == [{"name": "pose", "datatype": "FP32", "shape": [-1, 7]},
                                   {"name": "apr_pose", "datatype": "FP32", "shape": [-1, 7]},
                                   {"name": "scene_id", "datatype": "INT64", "shape": [-1]},
                                   {"name": "scene_confidence", "datatype": "FP32", "shape": [-1]}]
    assert client.is_model_ready("larpose") and client.is_model_ready("larpose", "1")


def test_a_batch_equals_v1_localize_image_by_image(client, server, images):
    result = client.infer("larpose", [_image_input(images)], parameters={"iterations": 2})
    pose, apr_pose = result.as_numpy("pose"), result.as_numpy("apr_pose")
    assert pose.shape == (3, 7) and pose.dtype == np.float32
    assert result.as_numpy("scene_id").dtype == np.int64
    for i, image in enumerate(images):
        single = _v1(server, image, iterations=2)
        np.testing.assert_allclose(pose[i], _pose(single), atol=1e-5)
        np.testing.assert_allclose(apr_pose[i], _pose(single, "apr_pose"), atol=1e-5)
        assert result.as_numpy("scene_id")[i] == single["scene"]["id"]
        assert result.as_numpy("scene_confidence")[i] == pytest.approx(single["scene"]["confidence"], abs=1e-6)


def test_prior_pose_input_equals_v1_prior_pose(client, server, images):
    result = client.infer("larpose", [_image_input(images[:2]), _prior_input(PRIOR)], parameters={"iterations": 1},
                          model_version="1")
    for i in range(2):
        single = _v1(server, images[i], iterations=1, prior_pose=",".join(map(str, PRIOR[i].tolist())))
        np.testing.assert_allclose(result.as_numpy("pose")[i], _pose(single), atol=1e-5)
        np.testing.assert_allclose(result.as_numpy("apr_pose")[i], _pose(single, "apr_pose"), atol=1e-5)


def test_json_outputs_and_inputs_equal_binary_ones(client, images):
    binary = client.infer("larpose", [_image_input(images[:2])], parameters={"iterations": 1})
    outputs = [tritonclient_http.InferRequestedOutput(name, binary_data=False) for name in ("scene_id", "pose")]
    as_json = client.infer("larpose", [_image_input(images[:2])], outputs=outputs, parameters={"iterations": 1})
    assert as_json.get_response()["outputs"][0]["data"] == binary.as_numpy("scene_id").tolist()
    np.testing.assert_array_equal(as_json.as_numpy("pose"), binary.as_numpy("pose"))
    assert as_json.as_numpy("apr_pose") is None  # not requested


@pytest.mark.parametrize("case", ["wrong datatype", "wrong prior shape", "missing image", "batch over the maximum",
                                  "zero prior quaternion", "iterations out of range", "unknown model",
                                  "unknown version"])
def test_bad_requests_are_4xx_with_a_clear_message(client, images, case):
    fp32_image = tritonclient_http.InferInput("image", [1], "FP32")
    fp32_image.set_data_from_numpy(np.zeros(1, np.float32))
    zero_prior = np.zeros((1, 7), np.float32)
    calls = {
        "wrong datatype": (dict(inputs=[fp32_image]), "400", "input 'image' must have datatype BYTES, got 'FP32'"),
        "wrong prior shape": (dict(inputs=[_image_input(images[:2]), _prior_input(PRIOR[:1])]), "400",
                              "input 'prior_pose' must have shape [2, 7]"),
        "missing image": (dict(inputs=[_prior_input(PRIOR)]), "400", "the request has no input 'image'"),
        "batch over the maximum": (dict(inputs=[_image_input(images + images[:1])]), "400",
                                   f"holds 4 images; this server takes at most {MAX_BATCH}"),
        "zero prior quaternion": (dict(inputs=[_image_input(images[:1]), _prior_input(zero_prior)]), "422",
                                  "prior_pose[0]: the quaternion (qw, qx, qy, qz) must not be zero"),
        "iterations out of range": (dict(inputs=[_image_input(images[:1])], parameters={"iterations": 99}), "422",
                                    "iterations must be between 0 and 5, got 99"),
        "unknown model": (dict(model_name="other", inputs=[_image_input(images[:1])]), "404", "no model named 'other'"),
        "unknown version": (dict(inputs=[_image_input(images[:1])], model_version="2"), "404", "has no version '2'"),
    }
    kwargs, status, message = calls[case]
    kwargs = {"model_name": "larpose", **kwargs}
    with pytest.raises(InferenceServerException) as info:
        client.infer(**kwargs)
    assert info.value.status() == status
    assert message in info.value.message()


def _binary_request(header: dict, binary: bytes) -> tuple[bytes, dict[str, str]]:
    head = json.dumps(header).encode()
    return head + binary, {"inference-header-content-length": str(len(head)), "content-type": "application/octet-stream"}


def _bytes_tensor(elements: list[bytes]) -> bytes:
    return b"".join(struct.pack("<I", len(e)) + e for e in elements)


@pytest.mark.anyio
async def test_json_base64_images_equal_binary_images(shared_app, sample_png):
    c = shared_app.client
    body, headers = _binary_request(
        {"inputs": [{"name": "image", "datatype": "BYTES", "shape": [1],
                     "parameters": {"binary_data_size": len(sample_png) + 4}}], "parameters": {"iterations": 1}},
        _bytes_tensor([sample_png]),
    )
    binary = await c.post("/v2/models/larpose/infer", content=body, headers=headers)
    as_json = await c.post("/v2/models/larpose/infer", json={
        "id": "r7", "inputs": [{"name": "image", "datatype": "BYTES", "shape": [1],
                                "data": [base64.b64encode(sample_png).decode()]}],
        "parameters": {"iterations": 1}})
    assert binary.status_code == as_json.status_code == 200, (binary.text, as_json.text)
    assert binary.headers["content-type"] == as_json.headers["content-type"] == "application/json"
    out = as_json.json()
    assert (out["model_name"], out["model_version"], out["id"]) == ("larpose", "1", "r7")
    assert out["outputs"] == binary.json()["outputs"]


EDGE_CASES = {
    "not JSON": (dict(content=b"{nope", headers={"content-type": "application/json"}), "not JSON"),
    "no inputs": (dict(json={"outputs": []}), "needs 'inputs'"),
    "unknown input": (dict(json={"inputs": [{"name": "depth", "datatype": "FP32", "shape": [1], "data": [1]}]}),
                      "unknown input 'depth'"),
    "image not base64": (dict(json={"inputs": [{"name": "image", "datatype": "BYTES", "shape": [1],
                                                "data": ["not base64!"]}]}), "base64"),
    "shape disagrees with the elements": (
        dict(json={"inputs": [{"name": "image", "datatype": "BYTES", "shape": [2], "data": ["AAAA"]}]}),
        "has shape [2] but holds 1 elements"),
    "two-dimensional image": (
        dict(json={"inputs": [{"name": "image", "datatype": "BYTES", "shape": [1, 1], "data": ["AAAA"]}]}),
        "must have shape [B]"),
    "binary size past the body": (
        dict(content=_binary_request({"inputs": [{"name": "image", "datatype": "BYTES", "shape": [1],
                                                  "parameters": {"binary_data_size": 99}}]}, b"\0" * 8)[0],
             headers=_binary_request({"inputs": [{"name": "image", "datatype": "BYTES", "shape": [1],
                                                  "parameters": {"binary_data_size": 99}}]}, b"\0" * 8)[1]),
        "binary_data_size 99 does not fit"),
    "iterations not an integer": (
        dict(json={"inputs": [{"name": "image", "datatype": "BYTES", "shape": [1], "data": ["AAAA"]}],
                   "parameters": {"iterations": "3"}}), "parameter 'iterations' must be a int"),
    "compressed body": (dict(content=b"\x1f\x8b", headers={"content-encoding": "gzip"}),
                        "Content-Encoding 'gzip' is not accepted"),
    "unknown output": (dict(json={"inputs": [{"name": "image", "datatype": "BYTES", "shape": [1], "data": ["AAAA"]}],
                                  "outputs": [{"name": "depth"}]}), "unknown output 'depth'"),
}


@pytest.mark.anyio
@pytest.mark.parametrize("case", list(EDGE_CASES))
async def test_malformed_requests_are_400_problems_with_an_error_member(shared_app, case):
    kwargs, message = EDGE_CASES[case]
    r = await shared_app.client.post("/v2/models/larpose/infer", **kwargs)
    assert r.status_code == 400, r.text
    assert r.json()["code"] == "invalid_inference_request"
    assert message in r.json()["error"]


@pytest.mark.anyio
async def test_openapi_documents_the_inference_tensors_with_units(shared_app):
    schema = (await shared_app.client.get("/openapi.json")).json()
    for path in ("/v2/models/{name}/infer", "/v2/models/{name}/versions/{version}/infer"):
        body = schema["paths"][path]["post"]["requestBody"]["description"]
        assert "image" in body and "prior_pose" in body and "metres" in body and "camera-to-world" in body
        assert "400" in schema["paths"][path]["post"]["responses"]


@pytest.mark.anyio
async def test_an_undecodable_image_names_its_element(shared_app, sample_png):
    r = await shared_app.client.post("/v2/models/larpose/infer", json={
        "inputs": [{"name": "image", "datatype": "BYTES", "shape": [2],
                    "data": [base64.b64encode(sample_png).decode(), base64.b64encode(b"not an image").decode()]}]})
    assert (r.status_code, r.json()["code"]) == (422, "invalid_image")
    assert r.json()["error"].startswith("image[1]: ")
