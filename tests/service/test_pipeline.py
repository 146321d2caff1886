"""The onnxruntime Localizer: session options, signature checks, argument checks."""

import json
import shutil

import numpy as np
import onnxruntime as ort
import pytest
from PIL import Image

from larpose.provenance import file_sha256
from larpose.errors import BundleError
from larpose.pose import orientation_error_deg, position_error_m
from larpose.sessions import session_options
from service.pipeline import ConvergenceRule, Localizer


@pytest.fixture(scope="module")
def localizer(tiny_bundle):
    return Localizer.from_bundle(tiny_bundle, threads=1)


def test_session_options():
    options = session_options(3)
    assert options.intra_op_num_threads == 3 and options.inter_op_num_threads == 1
    assert options.execution_mode == ort.ExecutionMode.ORT_SEQUENTIAL
    assert options.graph_optimization_level == ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    assert options.get_session_config_entry("session.intra_op.allow_spinning") == "0"


def test_array_and_image_inputs_agree(localizer, rng):
    rgb = rng.integers(0, 256, size=(90, 120, 3), dtype=np.uint8)
    from_array = localizer.localize(rgb, iterations=2, trace=True)
    from_image = localizer.localize(Image.fromarray(rgb), iterations=2, trace=True)
    assert from_array.pose == from_image.pose and from_array.trace == from_image.trace
    assert len(from_array.trace) == 2 and from_array.trace[-1].pose == from_array.pose
    assert len(from_array.timings.refine_ms) == 2 and from_array.timings.image_encode_ms is None


def test_rejects_bad_arguments(localizer, rng):
    rgb = rng.integers(0, 256, size=(64, 64, 3), dtype=np.uint8)
    with pytest.raises(ValueError, match=r"iterations must be in \[0, 5\], got 6"):
        localizer.localize(rgb, iterations=6)
    with pytest.raises(ValueError, match="unknown scene 'garden'"):
        localizer.localize(rgb, iterations=0, scene="garden")
    with pytest.raises(ValueError, match="uint8"):
        localizer.localize(rgb.astype(np.float32), iterations=0)


def _vector(pose) -> np.ndarray:
    return np.array([*pose.position_m, *pose.quaternion_wxyz])


def test_a_batch_gives_each_image_its_single_answer(localizer, rng):
    images = [rng.integers(0, 256, size=(70 + 5 * i, 90, 3), dtype=np.uint8) for i in range(3)]
    priors = np.array([[0.1, 0.2, 0.3, 1, 0, 0, 0], [1, 1, 1, 0.5, 0.5, 0.5, 0.5], [-1, 0, 2, 0, 1, 0, 0]])
    for prior_poses in (None, priors):
        batch = localizer.localize_batch(images, iterations=2, prior_poses=prior_poses, trace=True)
        assert len(batch) == 3 and len(batch[0].timings.refine_ms) == 2  # one refine pass per iteration
        for i, image in enumerate(images):
            single = localizer.localize(image, iterations=2, prior_pose=None if prior_poses is None else priors[i])
            np.testing.assert_allclose(_vector(batch[i].pose), _vector(single.pose), atol=1e-5)
            np.testing.assert_allclose(_vector(batch[i].apr_pose), _vector(single.apr_pose), atol=1e-5)
            assert batch[i].scene_id == single.scene_id and batch[i].start == single.start


def test_refinement_starts_from_a_normalised_prior_and_keeps_the_apr_pose(localizer, rng):
    rgb = rng.integers(0, 256, size=(64, 80, 3), dtype=np.uint8)
    from_apr = localizer.localize(rgb, iterations=1)
    prior = np.array([0.5, -1.0, 2.0, 2.0, 0.0, 0.0, 2.0])  # norm 2*sqrt(2): normalised to (0.707, 0, 0, 0.707)
    at_prior = localizer.localize(rgb, iterations=0, prior_pose=prior)
    assert at_prior.start == "prior" and from_apr.start == "apr"
    np.testing.assert_allclose(_vector(at_prior.pose), [0.5, -1, 2, 0.5**0.5, 0, 0, 0.5**0.5], atol=1e-6)
    assert at_prior.apr_pose == from_apr.apr_pose and at_prior.last_step_m is None and at_prior.converged is None
    refined = localizer.localize(rgb, iterations=1, prior_pose=prior)
    unit = localizer.localize(rgb, iterations=1, prior_pose=np.array([0.5, -1.0, 2.0, 1, 0, 0, 1]) / [1, 1, 1, 2**0.5, 1, 1, 2**0.5])
    np.testing.assert_allclose(_vector(refined.pose), _vector(unit.pose), atol=1e-6)
    assert position_error_m(_vector(refined.pose)[:3], _vector(from_apr.pose)[:3]) > 0.1
    for bad in ([np.nan, 0, 0, 1, 0, 0, 0], [0, 0, 0, 0, 0, 0, 0], [0, 0, 0, 1, 0, 0]):
        with pytest.raises(ValueError, match="finite|zero|shape"):
            localizer.localize(rgb, iterations=1, prior_pose=np.array(bad, dtype=np.float64))


def test_last_step_is_the_last_iterations_move_and_sets_converged(tiny_bundle, rng):
    rgb = rng.integers(0, 256, size=(64, 64, 3), dtype=np.uint8)
    result = Localizer.from_bundle(tiny_bundle, threads=1).localize(rgb, iterations=3, trace=True)
    before, after = _vector(result.trace[-2].pose), _vector(result.trace[-1].pose)
    assert result.last_step_m == pytest.approx(float(position_error_m(after[:3], before[:3])), abs=1e-6)
    assert result.last_step_deg == pytest.approx(float(orientation_error_deg(after[3:], before[3:])), abs=1e-3)
    loose = ConvergenceRule(max_step_m=result.last_step_m + 1e-3, max_step_deg=result.last_step_deg + 1e-3)
    strict = ConvergenceRule(max_step_m=result.last_step_m / 2, max_step_deg=result.last_step_deg + 1)
    assert Localizer.from_bundle(tiny_bundle, threads=1, convergence=loose).localize(rgb, iterations=3).converged
    assert not Localizer.from_bundle(tiny_bundle, threads=1, convergence=strict).localize(rgb, iterations=3).converged


def test_the_unrolled_graph_gives_the_single_steps_answers(tiny_bundle, rng, tmp_path):
    """Every iteration count, run through refine_unrolled (2 steps a call) where it fits and refine_step
    for the rest, against refine_step alone and against a bundle that lacks refine_unrolled."""
    from larpose.bundle import REFINE_UNROLLED, load_manifest, write_manifest

    manifest = load_manifest(tiny_bundle)
    assert manifest.unrolled_iterations == 2
    without = tmp_path / "without"
    shutil.copytree(tiny_bundle, without)
    (without / manifest.graphs[REFINE_UNROLLED].file).unlink()
    write_manifest(without, manifest.model_copy(update={"graphs": {k: v for k, v in manifest.graphs.items()
                                                                   if k != REFINE_UNROLLED}}))
    fused = Localizer.from_bundle(tiny_bundle, threads=1)
    singles = [Localizer(tiny_bundle, manifest, threads=1, use_unrolled=False), Localizer.from_bundle(without, threads=1)]
    assert REFINE_UNROLLED in fused._sessions and all(REFINE_UNROLLED not in s._sessions for s in singles)
    images = [rng.integers(0, 256, size=(64, 80, 3), dtype=np.uint8) for _ in range(2)]
    for iterations in range(1, manifest.max_iterations + 1):
        got = fused.localize_batch(images, iterations, trace=True)
        for single in singles:
            for a, b in zip(got, single.localize_batch(images, iterations, trace=True)):
                assert len(a.trace) == len(b.trace) == len(a.timings.refine_ms) == iterations
                for step_a, step_b in zip(a.trace, b.trace):
                    np.testing.assert_allclose(_vector(step_a.pose), _vector(step_b.pose), rtol=1e-3, atol=1e-5)
                    np.testing.assert_allclose(_vector(step_a.rel_pose), _vector(step_b.rel_pose), rtol=1e-3,
                                               atol=1e-5)
                assert a.pose == a.trace[-1].pose
                assert a.last_step_m == pytest.approx(b.last_step_m, abs=1e-4)
                assert a.last_step_deg == pytest.approx(b.last_step_deg, abs=1e-2)
    # Two iterations are one refine_unrolled call: its two steps share the call's time.
    timings = fused.localize(images[0], 2).timings.refine_ms
    assert timings[0] == timings[1] > 0


def test_rejects_manifest_that_disagrees_with_the_graph(tiny_bundle, tmp_path):
    bundle = tmp_path / "bundle"
    shutil.copytree(tiny_bundle, bundle)
    raw = json.loads((bundle / "manifest.json").read_text())
    raw["graphs"]["apr"]["inputs"][0]["shape"] = ["batch", 3, 32, 32]  # as the contract says for a 32 px crop
    raw["preprocess"]["crop_size"] = 32
    (bundle / "manifest.json").write_text(json.dumps(raw))
    with pytest.raises(BundleError, match=r"tensor 'image' is tensor\(float\)") as info:
        Localizer.from_bundle(bundle, threads=1)
    assert info.value.path == bundle / "apr.onnx"


def test_rejects_graph_onnxruntime_cannot_load(tiny_bundle, tmp_path):
    bundle = tmp_path / "bundle"
    shutil.copytree(tiny_bundle, bundle)
    (bundle / "refine_step.onnx").write_bytes(b"not onnx")
    raw = json.loads((bundle / "manifest.json").read_text())
    raw["graphs"]["refine_step"]["sha256"] = file_sha256(bundle / "refine_step.onnx")
    (bundle / "manifest.json").write_text(json.dumps(raw))
    with pytest.raises(BundleError, match="onnxruntime cannot load the graph") as info:
        Localizer.from_bundle(bundle, threads=1)
    assert info.value.path == bundle / "refine_step.onnx"
