"""Refinement by matching (larpose.matching) on the rendered pipeline dataset: keyframes, the npz,
and PnP against the training views' depth."""

from dataclasses import asdict

import numpy as np
import pytest
from PIL import Image

from larpose.bundle import load_manifest
from larpose.data.index import load_split
from larpose.data.subsets import sample_subset
from larpose.errors import BundleError
from larpose.matching import (
    DescriptorCode,
    KeyframeConfig,
    Matcher,
    MatchConfig,
    ReferenceViews,
    add_reference_views,
    build_reference_views,
    detect,
    lift_to_world,
    load_reference_views,
    select_keyframes,
    sift,
)
from larpose.pose import orientation_error_deg, perturb_pose, position_error_m

EVERY_FRAME = KeyframeConfig(spacing_m=0.0, spacing_deg=0.0, features=300)
RAW_SIFT = KeyframeConfig(spacing_m=0.0, spacing_deg=0.0, features=300, descriptor_dims=128)


@pytest.fixture(scope="module")
def scenes(pipeline_dataset):
    return sorted(np.unique(load_split(pipeline_dataset, "train").scene).tolist())


@pytest.fixture(scope="module")
def references(pipeline_dataset, scenes):
    return build_reference_views(pipeline_dataset, scenes, EVERY_FRAME)


@pytest.fixture(scope="module")
def raw_references(pipeline_dataset, scenes):
    return build_reference_views(pipeline_dataset, scenes, RAW_SIFT)


def _refine_from_perturbed(matcher, data_dir, scenes, split, rng):
    """(errors (m, deg) of accepted PnP poses, number of frames) from 0.3 m / 10 deg off the truth."""
    labels = load_split(data_dir, split)
    errors = []
    for i in range(len(labels)):
        start = perturb_pose(np.concatenate([labels.t[i], labels.q[i]])[None], 0.3, 10.0, rng)[0]
        with Image.open(data_dir / labels.img_path[i]) as image:
            result = matcher.refine(image.convert("RGB"), scenes.index(labels.scene[i]), start)
        if result.pose is not None:
            assert result.inliers >= matcher.config.min_inliers and result.reason is None
            errors.append((float(position_error_m(result.pose[:3], labels.t[i])),
                           float(orientation_error_deg(result.pose[3:], labels.q[i]))))
    return np.array(errors).reshape(-1, 2), len(labels)


def test_keyframes_cover_every_frame_and_are_spread(rng):
    t = rng.uniform(0, 3, (200, 3))
    q = perturb_pose(np.tile([0, 0, 0, 1.0, 0, 0, 0], (200, 1)), 0.0, 30.0, rng)[:, 3:]
    config = KeyframeConfig(spacing_m=0.5, spacing_deg=25.0)
    kept = select_keyframes(t, q, config)
    assert 1 < len(kept) < len(t) and kept[0] == 0

    def near(i, j):
        return (np.linalg.norm(t[i] - t[j]) <= config.spacing_m
                and orientation_error_deg(q[i], q[j]) <= config.spacing_deg)

    assert all(any(near(i, k) for k in kept) for i in range(len(t)))
    assert not any(near(a, b) for n, a in enumerate(kept) for b in kept[:n])


def test_training_views_are_recovered_from_a_perturbed_pose(pipeline_dataset, scenes, references, rng):
    errors, frames = _refine_from_perturbed(Matcher(references, MatchConfig(views=3)), pipeline_dataset, scenes,
                                            "train", rng)
    # Every frame is a keyframe: the query finds itself; depth and PnP put it back within centimetres,
    # where a wrong lift (camera axes, pose direction) or a wrong intrinsics scale cannot.
    assert len(errors) >= 0.6 * frames
    assert np.median(errors[:, 0]) < 0.03 and np.median(errors[:, 1]) < 1.0


def test_unseen_views_are_refined_where_pnp_is_taken(pipeline_dataset, scenes, references, rng):
    errors, frames = _refine_from_perturbed(Matcher(references, MatchConfig(views=3)), pipeline_dataset, scenes,
                                            "test", rng)
    # At 96x72 most test frames of a scene without texture find too few matches (the estimate stands);
    # those taken land far closer than the 0.3 m / 10 deg start.
    assert len(errors) >= 6
    assert np.median(errors[:, 0]) < 0.1 and np.median(errors[:, 1]) < 3.0


def test_a_pnp_pose_far_from_the_estimate_is_refused(pipeline_dataset, scenes, references):
    labels = load_split(pipeline_dataset, "train")
    truth = np.concatenate([labels.t[0], labels.q[0]])
    start = truth + np.array([0.3, 0, 0, 0, 0, 0, 0])
    with Image.open(pipeline_dataset / labels.img_path[0]) as image:
        image = image.convert("RGB")
    scene_id = scenes.index(labels.scene[0])
    taken = Matcher(references, MatchConfig(views=3)).refine(image, scene_id, start)
    assert taken.accepted and position_error_m(taken.pose[:3], truth[:3]) < 0.05
    # The same PnP pose lies 0.3 m from the estimate: a 0.2 m gate refuses it, keeping the estimate.
    refused = Matcher(references, MatchConfig(views=3, max_shift_m=0.2)).refine(image, scene_id, start)
    assert not refused.accepted and refused.inliers == taken.inliers
    assert refused.reason == "far_from_estimate"


def test_too_few_matches_retry_with_more_views(pipeline_dataset, scenes, raw_references, rng):
    references = raw_references  # the rule under test, with the most matches this tiny map allows
    labels = load_split(pipeline_dataset, "test")
    once, twice = Matcher(references, MatchConfig(views=2, fallback_views=0)), Matcher(references, MatchConfig(views=2))
    gained = 0
    for i in range(len(labels)):
        start = perturb_pose(np.concatenate([labels.t[i], labels.q[i]])[None], 0.3, 10.0, rng)[0]
        with Image.open(pipeline_dataset / labels.img_path[i]) as image:
            image = image.convert("RGB")
        scene_id = scenes.index(labels.scene[i])
        first, second = once.refine(image, scene_id, start), twice.refine(image, scene_id, start)
        assert second.views[:2] == first.views
        if first.reason in ("too_few_correspondences", "too_few_inliers"):
            # The second try keeps the first's matches and adds the next keyframes'.
            in_scene = int(np.sum(references.view_scene == scene_id))
            assert len(second.views) == min(10, in_scene) and second.correspondences >= first.correspondences
            gained += second.accepted
        else:
            assert second.views == first.views and second.inliers == first.inliers
    assert gained >= 1


def test_a_subset_draws_its_keyframes_from_the_training_runs_frames(pipeline_dataset, scenes, references, tmp_path):
    config = KeyframeConfig(spacing_m=0.0, spacing_deg=0.0, features=300, subset=0.5, seed=3)
    half = build_reference_views(pipeline_dataset, scenes, config)
    drawn = sample_subset(load_split(pipeline_dataset, "train"), 0.5, 3)
    # Every frame is a keyframe, so the views are exactly the subset's frames (larpose train's draw).
    np.testing.assert_array_equal(half.view_t, drawn.t)
    assert len(half.view_t) < len(references.view_t)
    path = tmp_path / "half.npz"
    path.write_bytes(half.to_bytes())
    assert ReferenceViews.read(path).keyframes == config


def test_other_aspect_ratio_keeps_the_estimate(references):
    result = Matcher(references).refine(Image.new("RGB", (64, 64)), 0, np.array([0, 0, 0, 1.0, 0, 0, 0]))
    assert result.pose is None and result.reason == "other_aspect_ratio"


def test_reference_views_round_trip_and_reject_a_damaged_file(references, tmp_path):
    path = tmp_path / "views.npz"
    path.write_bytes(references.to_bytes())
    again = ReferenceViews.read(path)
    assert again.scenes == references.scenes and again.keyframes == EVERY_FRAME
    assert again.intrinsics == references.intrinsics
    for name in ("view_scene", "view_t", "view_q", "view_start", "descriptors", "points_world"):
        np.testing.assert_array_equal(getattr(again, name), getattr(references, name))
    for name in ("mean", "basis", "offset", "step"):
        np.testing.assert_array_equal(getattr(again.code, name), getattr(references.code, name))
    assert again.descriptors.shape[1] == EVERY_FRAME.descriptor_dims
    path.write_bytes(references.to_bytes()[:1000])
    with pytest.raises(BundleError, match="invalid reference views"):
        ReferenceViews.read(path)


def test_added_to_a_bundle_they_are_listed_and_checksummed(pipeline_bundle, pipeline_dataset, tmp_path):
    import shutil

    bundle = shutil.copytree(pipeline_bundle, tmp_path / "bundle")
    path = add_reference_views(bundle, pipeline_dataset, EVERY_FRAME)
    manifest = load_manifest(bundle, verify=True)
    assert manifest.reference_views.file == path.name and path.name in manifest.files()
    assert load_reference_views(bundle, manifest.reference_views, manifest.scenes).scenes == tuple(manifest.scenes)
    with pytest.raises(BundleError, match="the bundle's are"):
        load_reference_views(bundle, manifest.reference_views, manifest.scenes[::-1])
    with pytest.raises(BundleError, match="pass overwrite"):
        add_reference_views(bundle, pipeline_dataset, EVERY_FRAME)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(BundleError, match="sha256"):
        load_manifest(bundle, verify=True)


def test_the_contrast_threshold_holds_for_keyframes_and_queries(pipeline_dataset, scenes, references):
    from dataclasses import replace

    high = replace(EVERY_FRAME, contrast_threshold=0.08)
    assert build_reference_views(pipeline_dataset, scenes, high).view_start[-1] < references.view_start[-1]
    # the query is detected with the map's threshold: fewer keypoints, fewer matches
    labels = load_split(pipeline_dataset, "train")
    with Image.open(pipeline_dataset / labels.img_path[0]) as image:
        image = image.convert("RGB")
    pose = np.concatenate([labels.t[0], labels.q[0]])
    scene_id = scenes.index(labels.scene[0])
    low_query = Matcher(references).refine(image, scene_id, pose)
    high_query = Matcher(replace(references, keyframes=high)).refine(image, scene_id, pose)
    assert high_query.correspondences < low_query.correspondences


def test_the_cli_builds_the_views_it_is_asked_for(pipeline_bundle, pipeline_dataset, tmp_path):
    import shutil

    from larpose.cli import main

    bundle = shutil.copytree(pipeline_bundle, tmp_path / "bundle")
    assert main(["data", "references", str(pipeline_dataset), "--bundle", str(bundle), "--spacing-m", "0",
                 "--spacing-deg", "0", "--features", "200", "--descriptor-dims", "16",
                 "--contrast-threshold", "0.03"]) == 0
    manifest = load_manifest(bundle, verify=True)
    views = load_reference_views(bundle, manifest.reference_views, manifest.scenes)
    assert views.keyframes == KeyframeConfig(0.0, 0.0, 200, descriptor_dims=16, contrast_threshold=0.03)
    assert views.code.basis.shape == (128, 16) and views.descriptors.shape[1] == 16
    with pytest.raises(SystemExit):
        main(["data", "references", str(pipeline_dataset), "--bundle", str(bundle), "--descriptor-dims", "129"])


def test_stored_points_are_the_lifted_keypoints_to_half_a_millimetre(pipeline_dataset, scenes, references):
    from larpose.data.intrinsics import Intrinsics

    labels = load_split(pipeline_dataset, "train")
    intrinsics = Intrinsics.for_dataset(pipeline_dataset)
    color = pipeline_dataset / labels.img_path[0]
    with Image.open(color) as image:
        uv, _ = detect(sift(EVERY_FRAME.features, EVERY_FRAME.contrast_threshold), np.asarray(image.convert("L")))
    with Image.open(color.with_name(color.name.replace(".color.png", ".depth.png"))) as depth:
        depth_m = np.asarray(depth, dtype=np.float64) * intrinsics.depth_unit_m
    xyz, valid = lift_to_world(uv, depth_m, intrinsics, labels.t[0], labels.q[0])
    view = int(np.flatnonzero(np.all(references.view_t == labels.t[0], axis=1))[0])
    stored = references.points_world[references.view_start[view]:references.view_start[view + 1]]
    assert len(stored) == valid.sum() > 20
    np.testing.assert_allclose(stored, xyz[valid], atol=5.01e-4, rtol=0)


def test_descriptor_code_keeps_the_leading_components_and_their_neighbours(raw_references, rng):
    sift_f = raw_references.descriptors.astype(np.float32)
    code = DescriptorCode.fit(sift_f, 32)
    np.testing.assert_allclose(code.basis.T @ code.basis, np.eye(32), atol=1e-5)
    projected = code.project(sift_f)
    variance = projected.var(axis=0)
    assert np.all(np.diff(variance) <= 1e-3 * variance[0])  # leading components first
    decoded = code.decode(code.encode(sift_f))
    inside = (projected >= code.offset) & (projected <= code.offset + 255 * code.step)
    assert inside.mean() > 0.99
    assert np.all((np.abs(decoded - projected) <= code.step / 2 + 1e-4)[inside])
    # Nearest neighbours under the code are mostly SIFT's own: what the ratio test relies on.
    queries, pool = rng.choice(len(sift_f), 200, replace=False), np.arange(len(sift_f))
    def nearest(x):
        d = ((x[queries, None, :] - x[None, pool, :]) ** 2).sum(-1)
        d[np.arange(len(queries)), queries] = np.inf
        return d.argmin(axis=1)
    assert np.mean(nearest(sift_f) == nearest(decoded)) > 0.7


def test_files_written_before_the_code_read_as_raw_sift(raw_references, tmp_path):
    refs = raw_references
    path = tmp_path / "old.npz"
    np.savez_compressed(
        path, scenes=np.array(refs.scenes), view_scene=refs.view_scene, view_t=refs.view_t, view_q=refs.view_q,
        view_start=refs.view_start, descriptors=refs.descriptors, points_world=refs.points_world,
        intrinsics=np.array(list(asdict(refs.intrinsics).values())),
        keyframes=np.array([1.0, 45.0, 500.0]))
    old = ReferenceViews.read(path)
    assert old.code is None and old.keyframes == KeyframeConfig(1.0, 45.0, 500, 1.0, 0, 128, 0.04)
    np.testing.assert_array_equal(old.points_world, refs.points_world)
    np.testing.assert_array_equal(old.view_descriptors(3), refs.descriptors[refs.view_start[3]:refs.view_start[4]])


@pytest.mark.parametrize("which", ["references", "raw_references"])
def test_matching_finds_what_opencvs_brute_force_ratio_test_finds(pipeline_dataset, scenes, which, request):
    import cv2

    refs = request.getfixturevalue(which)
    matcher = Matcher(refs)
    labels = load_split(pipeline_dataset, "test")
    found = 0
    for i in range(0, len(labels), max(1, len(labels) // 6)):
        with Image.open(pipeline_dataset / labels.img_path[i]) as image:
            query = matcher.features(image.convert("RGB"))
        views = matcher.nearest_views(scenes.index(labels.scene[i]), np.concatenate([labels.t[i], labels.q[i]]), 3)
        image_n2, world_n3 = matcher._match(query, views)
        expected = []
        for view in views:
            start = refs.view_start[view]
            for pair in cv2.BFMatcher(cv2.NORM_L2).knnMatch(query.descriptors_kd, refs.view_descriptors(view), k=2):
                if len(pair) == 2 and pair[0].distance < matcher.config.ratio * pair[1].distance:
                    expected.append((*query.uv_k2[pair[0].queryIdx], *refs.points_world[start + pair[0].trainIdx]))
        assert sorted(map(tuple, np.hstack([image_n2, world_n3]).tolist())) == sorted(
            tuple(float(v) for v in row) for row in expected)
        found += len(expected)
    assert found > 0
