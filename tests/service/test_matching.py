"""Refinement by matching in the service: the Localizer's match stage and POST /v1/localize's `match`,
on the smoke-trained pipeline bundle with reference views of its rendered training walks."""

import base64
import shutil

import numpy as np
import pytest
from PIL import Image

from larpose.data.index import load_split
from larpose.matching import KeyframeConfig, MatchConfig, add_reference_views
from larpose.pose import perturb_pose, position_error_m
from service.pipeline import Localizer
from tests.service.conftest import encode_image, make_settings, metric_samples, running_app

pytestmark = pytest.mark.anyio


@pytest.fixture(scope="module")
def matched_bundle(pipeline_bundle, pipeline_dataset, tmp_path_factory):
    bundle = shutil.copytree(pipeline_bundle, tmp_path_factory.mktemp("matched") / "bundle")
    add_reference_views(bundle, pipeline_dataset, KeyframeConfig(spacing_m=0.0, spacing_deg=0.0, features=300))
    return bundle


@pytest.fixture(scope="module")
def training_frame(pipeline_dataset):
    """(RGB image, true pose (7,), a start 0.3 m / 10 deg from it) of a training frame PnP recovers."""
    labels = load_split(pipeline_dataset, "train")
    i = int(np.flatnonzero(labels.scene == labels.scene[0])[0])
    truth = np.concatenate([labels.t[i], labels.q[i]])
    start = perturb_pose(truth[None], 0.3, 10.0, np.random.default_rng(5))[0]
    with Image.open(pipeline_dataset / labels.img_path[i]) as image:
        return image.convert("RGB"), truth, start


def test_localizer_answers_the_pnp_pose_and_times_it(matched_bundle, training_frame):
    image, truth, start = training_frame
    localizer = Localizer.from_bundle(matched_bundle, threads=1)
    result = localizer.localize(image, 0, prior_pose=start)
    assert result.match is not None and result.match.pose is not None
    np.testing.assert_allclose([*result.pose.position_m, *result.pose.quaternion_wxyz], result.match.pose)
    assert position_error_m(np.array(result.pose.position_m), truth[:3]) < 0.05
    assert result.timings.match_ms > 0 and result.timings.total_ms >= result.timings.match_ms
    assert result.timings.detect_ms > 0
    unmatched = localizer.localize(image, 0, prior_pose=start, match=False)
    assert unmatched.match is None and unmatched.timings.match_ms is None and unmatched.timings.detect_ms is None
    np.testing.assert_allclose(unmatched.pose.position_m, start[:3], atol=1e-6)


def test_detection_beside_the_graphs_answers_what_matching_after_them_does(matched_bundle, pipeline_dataset):
    localizer = Localizer.from_bundle(matched_bundle, threads=1)
    labels = load_split(pipeline_dataset, "test")
    images = []
    for path in labels.img_path[:4]:
        with Image.open(pipeline_dataset / path) as image:
            images.append(image.convert("RGB"))
    results = localizer.localize_batch(images, 1)
    for image, result in zip(images, results):
        refined = localizer.localize(image, 1, match=False).pose
        after = localizer.matcher.refine(image, result.scene_id, np.array([*refined.position_m, *refined.quaternion_wxyz]))
        assert (result.match.reason, result.match.inliers, result.match.views) == (after.reason, after.inliers, after.views)
        if after.accepted:
            np.testing.assert_allclose([*result.pose.position_m, *result.pose.quaternion_wxyz], after.pose, atol=1e-9)


def test_localizer_without_reference_views_refuses_match(pipeline_bundle, training_frame):
    localizer = Localizer.from_bundle(pipeline_bundle, threads=1)
    assert localizer.matcher is None and localizer.localize(training_frame[0], 0).match is None
    with pytest.raises(ValueError, match="no reference views"):
        localizer.localize(training_frame[0], 0, match=True)


async def test_localize_route_reports_the_match(matched_bundle, training_frame):
    image, truth, start = training_frame
    png = encode_image(np.asarray(image))
    prior = ",".join(f"{v:.9f}" for v in start)
    async with running_app(make_settings(matched_bundle)) as app:
        r = await app.client.post("/v1/localize", params={"iterations": 0, "prior_pose": prior},
                                  files={"image": ("q.png", png, "image/png")})
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["match"]["accepted"] and body["match"]["reason"] is None
        assert body["match"]["inliers"] >= MatchConfig().min_inliers and len(body["match"]["views"]) >= 1
        assert position_error_m(np.array(body["pose"]["position_m"]), truth[:3]) < 0.05
        assert body["timing_ms"]["match_ms"] > 0
        off = await app.client.post("/v1/localize", params={"iterations": 0, "prior_pose": prior, "match": "false"},
                                    files={"image": ("q.png", png, "image/png")})
        assert off.status_code == 200 and off.json()["match"] is None and off.json()["timing_ms"]["match_ms"] is None
        np.testing.assert_allclose(off.json()["pose"]["position_m"], start[:3], atol=1e-6)
        square = await app.client.post("/v1/localize", params={"iterations": 0},
                                       files={"image": ("q.png", encode_image(np.asarray(image)[:, :72]), "image/png")})
        assert square.status_code == 200 and square.json()["match"]["reason"] == "other_aspect_ratio"
        outcomes = {labels[0][1]: value for (name, labels), value in
                    metric_samples((await app.client.get("/metrics")).text).items()
                    if name == "larpose_match_outcomes_total"}
        # One taken, one refused; match=false is not counted; every outcome is listed from the start.
        assert outcomes == {"taken": 1, "other_aspect_ratio": 1, "too_few_correspondences": 0, "too_few_inliers": 0,
                            "far_from_estimate": 0}


async def test_inference_protocol_batches_count_each_images_match(matched_bundle, training_frame):
    image = np.asarray(training_frame[0])
    pngs = [base64.b64encode(encode_image(a)).decode() for a in (image, image[:, :72])]
    async with running_app(make_settings(matched_bundle)) as app:
        r = await app.client.post("/v2/models/larpose/infer", json={
            "inputs": [{"name": "image", "datatype": "BYTES", "shape": [2], "data": pngs}]})
        assert r.status_code == 200, r.text
        samples = metric_samples((await app.client.get("/metrics")).text)
    assert samples[("larpose_match_outcomes_total", (("outcome", "other_aspect_ratio"),))] == 1
    assert sum(v for (name, _), v in samples.items() if name == "larpose_match_outcomes_total") == 2


async def test_match_true_without_reference_views_is_a_problem(shared_app, sample_png):
    r = await shared_app.client.post("/v1/localize", params={"match": "true"},
                                     files={"image": ("q.png", sample_png, "image/png")})
    assert r.status_code == 422 and r.headers["content-type"].startswith("application/problem+json")
    assert r.json()["code"] == "no_reference_views"
    again = await shared_app.client.post("/v1/localize", files={"image": ("q.png", sample_png, "image/png")})
    assert again.status_code == 200 and again.json()["match"] is None



async def test_the_match_setting_off_serves_the_graphs_alone(matched_bundle, training_frame):
    image, _, start = training_frame
    prior = ",".join(f"{v:.9f}" for v in start)
    async with running_app(make_settings(matched_bundle, match=False)) as app:
        assert app.service.localizer.matcher is None
        r = await app.client.post("/v1/localize", params={"iterations": 0, "prior_pose": prior},
                                  files={"image": ("q.png", encode_image(np.asarray(image)), "image/png")})
        assert r.status_code == 200 and r.json()["match"] is None
        refused = await app.client.post("/v1/localize", params={"match": "true"},
                                        files={"image": ("q.png", encode_image(np.asarray(image)), "image/png")})
        assert refused.status_code == 422 and refused.json()["code"] == "no_reference_views"
