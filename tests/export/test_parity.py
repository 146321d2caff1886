"""The exported bundle under onnxruntime reproduces the torch reference pipeline.

ONNX side: the service's ``Localizer`` (preprocess in numpy/Pillow, apr.onnx once, the image
encoded once, then refine_unrolled.onnx once, or refine_step.onnx three times). Torch side: ``training.evaluate.localize_batch``
(training's test transform) and the paper's test loop, where the query image goes through the
encoder again on every iteration (``recompute_reference``). Held-out images only: the bundle's
samples (the export's tracing and check inputs) are left out. Tolerances: the whole pipeline
within PARITY_POSITION_M and PARITY_ORIENTATION_DEG after ITERATIONS steps; every graph output
within assert_close(rtol=GRAPH_RTOL, atol=GRAPH_ATOL).
"""

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnxruntime")

import onnxruntime as ort  # noqa: E402

from export.graphs import build_graphs  # noqa: E402
from larpose.bundle import REFINE_UNROLLED, graph_io, load_manifest  # noqa: E402
from larpose.data.index import load_split  # noqa: E402
from larpose.metrics import pose_errors  # noqa: E402
from models import pose_torch  # noqa: E402
from service.pipeline import Localizer  # noqa: E402
from training.checkpoint import load_checkpoint, load_model  # noqa: E402
from training.datasets import FrameImages  # noqa: E402
from training.evaluate import localize_batch  # noqa: E402
from training.transforms import ImageConfig, load_rgb  # noqa: E402

ITERATIONS = 3
PARITY_POSITION_M = 1e-3
PARITY_ORIENTATION_DEG = 1e-2
GRAPH_RTOL, GRAPH_ATOL = 1e-3, 1e-5

HELD_OUT_EVERY = 3  # 11 of the 33 held-out frames, spread over every scene

MODES = {"shared": ("pipeline_run", "pipeline_bundle"), "paper": ("pipeline_paper_run", "pipeline_paper_bundle"),
         "tokens": ("pipeline_tokens_run", "pipeline_tokens_bundle")}


def held_out_rows(bundle_dir: Path, data_dir: Path, every: int = 1) -> np.ndarray:
    """Every `every`-th test-split row whose ground truth is not one of the bundle's samples."""
    test = load_split(data_dir, "test")
    sample_t = np.array([s.t for s in load_manifest(bundle_dir).samples])
    is_sample = (test.t[:, None, :] == sample_t[None]).all(-1).any(-1)
    assert is_sample.sum() == len(sample_t)
    return np.flatnonzero(~is_sample)[::every]


@pytest.fixture(params=sorted(MODES))
def exported(request, pipeline_dataset):
    run_name, bundle_name = MODES[request.param]
    run_dir, bundle_dir = request.getfixturevalue(run_name), request.getfixturevalue(bundle_name)
    apr, rpr = load_model(run_dir / "apr.pt", "apr"), load_model(run_dir / "rpr.pt", "pae_rpr")
    assert rpr.config.visual_encoder == request.param
    image = ImageConfig(**load_checkpoint(run_dir / "apr.pt")["train_config"]["image"])
    rows = held_out_rows(bundle_dir, pipeline_dataset, every=HELD_OUT_EVERY)
    test = load_split(pipeline_dataset, "test")
    images = FrameImages(pipeline_dataset, test, image).test_batch(rows)
    return apr, rpr, bundle_dir, test, rows, images


@torch.no_grad()
def recompute_reference(apr, rpr, images, iterations: int) -> list:
    """The paper's test loop: [APR pose, after 1, ..., after `iterations` steps], the query's image
    latents recomputed for every step (the APR's, or the RPR's own encoder in "paper" mode)."""
    out = apr(images)
    scene = out.scene
    pose = pose_torch.join_pose(out.pose[:, :3], pose_torch.normalize_quat(out.pose[:, 3:]))
    poses = [pose]
    for _ in range(iterations):
        memory = None
        if rpr.visual_encoder is None:
            encoded = apr.encode(images)
            again = apr.decode(encoded, scene)
            latents = again.latent_x, again.latent_q
            memory = encoded.memory if rpr.config.uses_memory else None
        else:
            latents = rpr.encode_image(images, scene)
        pose = rpr.refine_step(*latents, pose, scene, memory)
        poses.append(pose)
    return poses


@pytest.mark.parametrize("use_unrolled", [True, False], ids=["refine_unrolled", "refine_step"])
def test_pipeline_matches_torch_reference_after_three_iterations(exported, pipeline_dataset, use_unrolled):
    apr, rpr, bundle_dir, test, rows, images = exported
    torch_poses, torch_scene = localize_batch(apr, rpr, images, ITERATIONS)
    for a, b in zip(torch_poses, recompute_reference(apr, rpr, images, ITERATIONS)):
        torch.testing.assert_close(a, b)  # float32 defaults: encoding once changes nothing but rounding
    localizer = Localizer(bundle_dir, load_manifest(bundle_dir), threads=1, use_unrolled=use_unrolled)
    assert localizer.manifest.unrolled_iterations == ITERATIONS  # the fixtures' export default
    results = [localizer.localize(load_rgb(pipeline_dataset / test.img_path[r]), ITERATIONS, trace=True) for r in rows]

    assert [r.scene_id for r in results] == torch_scene.tolist()
    onnx_steps = [np.array([r.apr_pose.position_m + r.apr_pose.quaternion_wxyz for r in results])]
    for k in range(ITERATIONS):
        onnx_steps.append(np.array([r.trace[k].pose.position_m + r.trace[k].pose.quaternion_wxyz for r in results]))
    for k, (want, got) in enumerate(zip(torch_poses, onnx_steps)):
        want = want.double().numpy()
        pos_m, rot_deg = pose_errors(got[:, :3], got[:, 3:], want[:, :3], want[:, 3:])
        assert pos_m.max() <= PARITY_POSITION_M, f"iteration {k}: position differs by {pos_m.max() * 1e3:.4f} mm"
        assert rot_deg.max() <= PARITY_ORIENTATION_DEG, f"iteration {k}: orientation differs by {rot_deg.max():.5f} deg"
    final = np.array([r.pose.position_m + r.pose.quaternion_wxyz for r in results])
    np.testing.assert_array_equal(final, onnx_steps[-1])
    # The refinement moved the estimate: the comparison after three steps is not the APR's again.
    assert np.abs(onnx_steps[-1][:, :3] - onnx_steps[0][:, :3]).max() > 10 * PARITY_POSITION_M


def _session(bundle_dir: Path, name: str) -> ort.InferenceSession:
    file = load_manifest(bundle_dir).graphs[name].file
    return ort.InferenceSession(str(bundle_dir / file), providers=["CPUExecutionProvider"])


def _assert_graph_matches(session: ort.InferenceSession, name: str, module, inputs: tuple, mode: str) -> None:
    input_names, output_names = graph_io(mode)[name]
    got = session.run(list(output_names), {k: v.numpy() for k, v in zip(input_names, inputs)})
    with torch.no_grad():
        want = module(*inputs)
    assert len(want) == len(output_names)
    for output, w, g in zip(output_names, want, got):
        torch.testing.assert_close(torch.from_numpy(g), w, rtol=GRAPH_RTOL, atol=GRAPH_ATOL, msg=lambda m: f"{name}.{output}: {m}")


def test_every_graph_matches_its_torch_module(exported):
    apr, rpr, bundle_dir, test, rows, images = exported
    manifest = load_manifest(bundle_dir)
    graphs = build_graphs(apr, rpr)
    assert set(graphs) | {REFINE_UNROLLED} == set(manifest.graphs)  # refine_unrolled: refine_step's own steps
    mode = rpr.config.visual_encoder
    _assert_graph_matches(_session(bundle_dir, "apr"), "apr", graphs["apr"], (images,), mode)
    if "image_encoder" in graphs:
        _assert_graph_matches(_session(bundle_dir, "image_encoder"), "image_encoder", graphs["image_encoder"],
                              (images,), mode)
    with torch.no_grad():
        encoded = apr.encode(images)
        out = apr.decode(encoded)
        latents = (out.latent_x, out.latent_q) if rpr.visual_encoder is None else rpr.encode_image(images, out.scene)
    # Raw (unnormalised) APR poses, and a batch of one: the graph must handle both.
    refine_inputs = (*latents, out.pose, out.scene) + ((encoded.memory,) if rpr.config.uses_memory else ())
    _assert_graph_matches(_session(bundle_dir, "refine_step"), "refine_step", graphs["refine_step"], refine_inputs,
                          mode)
    _assert_graph_matches(_session(bundle_dir, "refine_step"), "refine_step", graphs["refine_step"],
                          tuple(t[:1] for t in refine_inputs), mode)


def test_unrolled_graph_equals_its_steps_run_one_by_one(exported):
    """refine_unrolled (N steps in one call) against refine_step run N times under onnxruntime, from
    raw APR poses: every step's pose and relative pose within the per-graph tolerance."""
    apr, rpr, bundle_dir, test, rows, images = exported
    mode = rpr.config.visual_encoder
    steps = load_manifest(bundle_dir).unrolled_iterations
    with torch.no_grad():
        encoded = apr.encode(images)
        out = apr.decode(encoded)
        latents = (out.latent_x, out.latent_q) if rpr.visual_encoder is None else rpr.encode_image(images, out.scene)
    inputs = [t.numpy() for t in (*latents, out.pose, out.scene)] + (
        [encoded.memory.numpy()] if rpr.config.uses_memory else [])
    names = graph_io(mode)["refine_step"][0]
    feeds = dict(zip(names, inputs))
    poses_bn7, rels_bn7 = _session(bundle_dir, REFINE_UNROLLED).run(None, feeds)
    assert poses_bn7.shape == rels_bn7.shape == (len(images), steps, 7)
    single = _session(bundle_dir, "refine_step")
    pose_b7 = feeds["pose"]
    for k in range(steps):
        pose_b7, rel_b7 = single.run(None, {**feeds, "pose": pose_b7})
        np.testing.assert_allclose(poses_bn7[:, k], pose_b7, rtol=GRAPH_RTOL, atol=GRAPH_ATOL, err_msg=f"step {k}")
        np.testing.assert_allclose(rels_bn7[:, k], rel_b7, rtol=GRAPH_RTOL, atol=GRAPH_ATOL, err_msg=f"step {k}")
    assert np.abs(poses_bn7[:, -1, :3] - poses_bn7[:, 0, :3]).max() > 10 * GRAPH_ATOL  # the steps differ
