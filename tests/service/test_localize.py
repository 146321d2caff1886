"""POST /v1/localize in process: schema, values against the pipeline, iterations, scene, request ids."""

import math

import numpy as np
import pytest

from service.imaging import decode_image
from service.pipeline import Localizer
from tests.service.conftest import SCENES, encode_image

pytestmark = pytest.mark.anyio


@pytest.fixture(scope="module")
def localizer(tiny_bundle):
    return Localizer.from_bundle(tiny_bundle, threads=1)


async def _post(app, data: bytes, **params):
    return await app.client.post("/v1/localize", params=params, files={"image": ("query.png", data, "image/png")})


async def test_response_schema_and_values(shared_app, localizer, sample_png):
    r = await _post(shared_app, sample_png, iterations=3)
    assert r.status_code == 200, r.text
    body = r.json()
    assert set(body) == {"request_id", "bundle_id", "iterations", "pose", "apr_pose", "start", "scene",
                         "convergence", "trace", "match", "timing_ms", "memory"}
    assert body["start"] == "apr"
    assert body["bundle_id"] == localizer.manifest.bundle_id
    assert body["iterations"] == 3 and body["trace"] is None
    assert body["request_id"] == r.headers["x-request-id"]
    expected = localizer.localize(decode_image(sample_png, 10**6, 10.0), iterations=3)
    np.testing.assert_allclose(body["pose"]["position_m"], expected.pose.position_m, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(body["pose"]["quaternion_wxyz"], expected.pose.quaternion_wxyz, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(body["apr_pose"]["position_m"], expected.apr_pose.position_m, rtol=1e-6, atol=1e-7)
    assert body["pose"]["frame"] == "camera_to_world"
    q = np.array(body["pose"]["quaternion_wxyz"])
    assert abs(np.linalg.norm(q) - 1) < 1e-5 and q[0] >= 0
    assert body["scene"] == {"name": expected.scene_name, "id": expected.scene_id,
                             "confidence": pytest.approx(expected.scene_confidence), "source": "classified"}
    assert body["scene"]["name"] == SCENES[body["scene"]["id"]]
    timing = body["timing_ms"]
    assert len(timing["refine_ms"]) == 3 and timing["image_encode_ms"] is None  # "shared" bundle
    parts = timing["decode_ms"] + timing["preprocess_ms"] + timing["apr_ms"] + sum(timing["refine_ms"])
    assert parts <= timing["total_ms"]
    memory = body["memory"]
    assert memory["bundle_bytes"] == sum((localizer.bundle_dir / f).stat().st_size for f in localizer.manifest.files())
    assert 0 < memory["rss_bytes"] <= memory["peak_rss_bytes"]


async def test_prior_pose_is_the_start_and_the_apr_pose_stays(shared_app, localizer, sample_png):
    prior = [0.5, -1.0, 2.0, 2.0, 0.0, 0.0, 2.0]  # quaternion of norm 2.83: normalised
    text = ",".join(map(str, prior))
    at_prior = (await _post(shared_app, sample_png, iterations=0, prior_pose=text)).json()
    from_apr = (await _post(shared_app, sample_png, iterations=2)).json()
    assert at_prior["start"] == "prior" and from_apr["start"] == "apr"
    np.testing.assert_allclose(at_prior["pose"]["position_m"], prior[:3])
    np.testing.assert_allclose(at_prior["pose"]["quaternion_wxyz"], [0.5**0.5, 0, 0, 0.5**0.5], rtol=1e-6)
    assert at_prior["apr_pose"] == from_apr["apr_pose"]
    assert at_prior["convergence"]["last_step_m"] is None and at_prior["convergence"]["converged"] is None
    refined = (await _post(shared_app, sample_png, iterations=2, prior_pose=text, scene="checkout")).json()
    expected = localizer.localize(decode_image(sample_png, 10**6, 10.0), 2, scene="checkout", prior_pose=np.array(prior))
    np.testing.assert_allclose(refined["pose"]["position_m"], expected.pose.position_m, rtol=1e-6, atol=1e-7)
    assert refined["scene"]["source"] == "requested" and refined["start"] == "prior"
    convergence = refined["convergence"]
    assert convergence["last_step_m"] == pytest.approx(expected.last_step_m)
    assert convergence["last_step_deg"] == pytest.approx(expected.last_step_deg)
    assert convergence["converged"] == expected.converged
    assert (convergence["max_step_m"], convergence["max_step_deg"]) == (0.05, 1.0)


async def test_iterations_zero_is_the_apr_pose(shared_app, sample_png):
    zero = (await _post(shared_app, sample_png, iterations=0, trace="true")).json()
    three = (await _post(shared_app, sample_png, iterations=3, trace="true")).json()
    assert zero["pose"] == zero["apr_pose"]
    assert zero["trace"] == [] and zero["timing_ms"]["refine_ms"] == []
    assert three["apr_pose"] == zero["apr_pose"]
    assert [step["iteration"] for step in three["trace"]] == [1, 2, 3]
    assert three["pose"] == three["trace"][-1]["pose"]
    assert three["pose"] != three["apr_pose"]
    for step in three["trace"]:
        assert set(step["rel_pose"]) == {"translation_m", "quaternion_wxyz"}


async def test_default_iterations_come_from_the_manifest(shared_app, localizer, sample_png):
    body = (await _post(shared_app, sample_png)).json()
    assert body["iterations"] == localizer.manifest.default_iterations == 2


async def test_raw_body_equals_multipart(shared_app, sample_png, rng):
    multipart = (await _post(shared_app, sample_png, iterations=1)).json()
    raw = await shared_app.client.post("/v1/localize", params={"iterations": 1}, content=sample_png,
                                       headers={"content-type": "image/png"})
    assert raw.status_code == 200
    assert raw.json()["pose"] == multipart["pose"]
    jpeg = encode_image(rng.integers(0, 256, size=(80, 96, 3), dtype=np.uint8), "JPEG")
    r = await shared_app.client.post("/v1/localize", content=jpeg, headers={"content-type": "image/jpeg"})
    assert r.status_code == 200


async def test_scene_override(shared_app, localizer, sample_png):
    scenes = []
    for scene_id, name in enumerate(SCENES):
        body = (await _post(shared_app, sample_png, iterations=1, scene=name)).json()
        assert body["scene"]["name"] == name and body["scene"]["id"] == scene_id
        assert body["scene"]["source"] == "requested"
        expected = localizer.localize(decode_image(sample_png, 10**6, 10.0), iterations=1, scene=name)
        np.testing.assert_allclose(body["apr_pose"]["position_m"], expected.apr_pose.position_m, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(body["pose"]["position_m"], expected.pose.position_m, rtol=1e-6, atol=1e-7)
        assert body["scene"]["confidence"] == pytest.approx(expected.scene_confidence, rel=1e-9)
        scenes.append(body["scene"])
    # Each answer reports the requested scene's own probability: over all scenes they sum to one.
    assert sum(s["confidence"] for s in scenes) == pytest.approx(1.0, abs=1e-6)


async def test_request_id_is_echoed(shared_app, sample_png):
    r = await shared_app.client.post("/v1/localize", params={"iterations": 0}, content=sample_png,
                                     headers={"content-type": "image/png", "x-request-id": "client-42.a:b"})
    assert r.headers["x-request-id"] == "client-42.a:b" == r.json()["request_id"]
    r = await shared_app.client.post("/v1/localize", params={"iterations": 0}, content=sample_png,
                                     headers={"content-type": "image/png", "x-request-id": "bad id with spaces"})
    generated = r.headers["x-request-id"]
    assert generated == r.json()["request_id"] and len(generated) == 32 and int(generated, 16) >= 0


async def test_paper_bundle_encodes_the_image_once(tiny_paper_bundle, sample_png):
    from tests.service.conftest import make_settings, running_app

    async with running_app(make_settings(tiny_paper_bundle, warmup_runs=0)) as app:
        refined = (await _post(app, sample_png, iterations=2)).json()
        apr_only = (await _post(app, sample_png, iterations=0)).json()
        metrics = (await app.client.get("/metrics")).text
    assert refined["timing_ms"]["image_encode_ms"] > 0 and len(refined["timing_ms"]["refine_ms"]) == 2
    assert apr_only["timing_ms"]["image_encode_ms"] is None
    assert apr_only["pose"] == apr_only["apr_pose"] == refined["apr_pose"]
    assert 'larpose_stage_duration_seconds_count{stage="image_encode"} 1.0' in metrics
    assert math.isfinite(sum(refined["pose"]["position_m"]))
