"""The committed default bundle loads, verifies and localizes its own samples as its manifest says."""

import numpy as np
from PIL import Image

from larpose.bundle import load_manifest
from larpose.metrics import pose_errors
from service.pipeline import Localizer
from service.settings import DEFAULT_BUNDLE_DIR, DEFAULT_BUNDLE_MAX_BYTES


def _localize_samples(iterations, trace=False, match=False):
    """(manifest, [(sample, result)]): the graphs alone unless `match` (then PnP where it is taken)."""
    manifest = load_manifest(DEFAULT_BUNDLE_DIR, verify=True)
    localizer = Localizer.from_bundle(DEFAULT_BUNDLE_DIR, threads=1)
    results = []
    for sample in manifest.samples:
        rgb = np.asarray(Image.open(DEFAULT_BUNDLE_DIR / sample.file).convert("RGB"))
        results.append((sample, localizer.localize(rgb, iterations=iterations, trace=trace, match=match)))
    return manifest, results


def _position_errors(results, get=lambda r: r.pose):
    t_est = np.array([get(r).position_m for _, r in results])
    q_est = np.array([get(r).quaternion_wxyz for _, r in results])
    return pose_errors(t_est, q_est, np.array([s.t for s, _ in results]), np.array([s.q for s, _ in results]))[0]


def test_default_bundle_keeps_to_its_size_budget():
    size = sum(p.stat().st_size for p in DEFAULT_BUNDLE_DIR.rglob("*") if p.is_file())
    assert 0 < size <= DEFAULT_BUNDLE_MAX_BYTES


def test_default_bundle_has_a_sample_per_scene_and_its_figures():
    manifest = load_manifest(DEFAULT_BUNDLE_DIR, verify=True)
    assert sorted(s.scene for s in manifest.samples) == sorted(manifest.scenes)
    methods = manifest.metrics["methods"]
    assert {"apr", f"refined_{manifest.default_iterations}", "matched"} <= set(methods)
    # The figures are this bundle's own (bench.bundle_accuracy --record), not its float32 parent's.
    precision = "int8" if manifest.quantized else "float32"
    assert f"onnxruntime ({precision}" in manifest.metrics["source"]
    assert manifest.metrics["iterations"] == manifest.default_iterations


def test_default_bundle_localizes_its_samples_consistently_with_its_manifest():
    manifest_iterations = load_manifest(DEFAULT_BUNDLE_DIR).default_iterations
    manifest, results = _localize_samples(manifest_iterations)
    t_gt = np.array([s.t for s, _ in results])
    q_gt = np.array([s.q for s, _ in results])
    recognised = [r.scene_name == s.scene for s, r in results]
    # The manifest's test-split scene accuracy is about 0.9: at most one sample of seven may be missed.
    assert sum(recognised) >= len(results) - 1, [(s.scene, r.scene_name) for s, r in results]
    for name, get in (("apr", lambda r: r.apr_pose), (f"refined_{manifest_iterations}", lambda r: r.pose)):
        t_est = np.array([get(r).position_m for _, r in results])
        q_est = np.array([get(r).quaternion_wxyz for _, r in results])
        pos_m, rot_deg = pose_errors(t_est, q_est, t_gt, q_gt)
        figures, chance = manifest.metrics["methods"][name]["all"], manifest.metrics["methods"]["chance"]["all"]
        # Seven samples (the middle frame of each scene's test frames, where its second walk starts)
        # against 3,500 test frames: their median may be a few times the split's, but a preprocessing or
        # scene-order bug puts it at the chance error (the training centroid) or beyond, at room scale.
        assert np.median(pos_m) < 0.75 * chance["median_position_m"], (name, pos_m)
        assert np.median(rot_deg) < 0.5 * chance["median_orientation_deg"], (name, rot_deg)
        assert np.median(pos_m) < 4 * figures["median_position_m"], (name, pos_m)


def test_default_bundle_apr_only_equals_the_start_of_refinement():
    _, apr_only = _localize_samples(0)
    _, refined = _localize_samples(3, trace=True)
    for (_, a), (_, r) in zip(apr_only, refined):
        assert a.pose == a.apr_pose
        np.testing.assert_allclose(r.apr_pose.position_m, a.apr_pose.position_m, atol=1e-6)
        assert len(r.trace) == 3 and r.trace[-1].pose == r.pose


def test_default_bundle_matching_puts_its_samples_closer_than_the_graphs():
    manifest = load_manifest(DEFAULT_BUNDLE_DIR)
    assert manifest.reference_views is not None
    _, graphs = _localize_samples(manifest.default_iterations)
    _, matched = _localize_samples(manifest.default_iterations, match=True)
    taken = np.array([r.match.accepted for _, r in matched])
    # Of the seven samples six are taken (pharmacy's has too few inliers). Five land within about a
    # centimetre of the truth, from the graphs' 0.2-0.9 m; stairs' is 5 cm off (its repeated steps: on the
    # test split 3 % of the poses taken are over 25 cm / 10 deg off).
    assert taken.sum() >= 4, [r.match.reason for _, r in matched]
    assert np.sum(_position_errors(matched)[taken] < 0.05) >= 4
    assert np.all(_position_errors(matched)[taken] < 0.5)
    assert np.all(_position_errors(graphs)[taken] > 0.1)
    for (_, g), (_, m), took in zip(graphs, matched, taken):
        assert m.apr_pose == g.apr_pose and (took or m.pose == g.pose)
