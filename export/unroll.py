"""refine_unrolled.onnx: N copies of a bundle's refine_step graph chained into one graph (torch-free).

``unroll_refine_step(src, dst, steps)`` rewrites the ONNX graph itself rather than tracing an
unrolled torch module, so the fused graph runs exactly refine_step's operators, whatever they are
(float32, or int8 after ``export.quantize``): copy k of every node reads the shared inputs
(latents, scene, the image tokens) and the shared initializers (the weights, stored once), takes
copy k - 1's ``refined_pose`` as its ``pose`` and renames its own values ``step<k>/...``; every
copy's ``refined_pose`` and ``rel_pose`` are stacked on a new axis 1 into ``refined_poses`` and
``rel_poses`` [batch, N, 7]. onnxruntime's common-subexpression elimination then computes what
depends on the shared inputs only (e.g. the keys and values of the image tokens) once, not N times.

Why: on this CPU most of a batch-1 refine_step is the fixed cost of a graph call (onnxruntime's
run, per-kernel dispatch on 6-token tensors); one call for N steps pays it once.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np
import onnx
from onnx import helper, numpy_helper

from export.signature import CHECK_ATOL, CHECK_RTOL, graph_signature
from larpose.bundle import (
    GRAPH_IO,
    REFINE_UNROLLED,
    BundleManifest,
    GraphSpec,
    bundle_id_for,
    copy_bundle_files,
    graph_spec,
    load_manifest,
    write_bundle,
)
from larpose.errors import BundleError

log = logging.getLogger(__name__)

STEP_AXIS = 1
"""The axis of refined_poses / rel_poses that indexes the steps."""


def _renamed(node: onnx.NodeProto, rename: dict[str, str], prefix: str) -> onnx.NodeProto:
    copy = onnx.NodeProto()
    copy.CopyFrom(node)
    copy.name = f"{prefix}{node.name}" if node.name else ""
    copy.input[:] = [rename.get(name, name) for name in node.input]
    copy.output[:] = [rename[name] if name else name for name in node.output]
    return copy


def unroll_refine_step(src: str | Path, dst: str | Path, steps: int) -> Path:
    """Write refine_unrolled (module docstring) of the refine_step graph `src` to `dst`."""
    src, dst = Path(src), Path(dst)
    if steps < 2:
        raise ValueError(f"an unrolled refine graph needs at least 2 steps, got {steps}")
    model = onnx.load(str(src))
    graph = model.graph
    pose_in = "pose"
    refined, rel = GRAPH_IO["refine_step"][1]
    inputs = [value.name for value in graph.input]
    if [value.name for value in graph.output] != [refined, rel] or pose_in not in inputs:
        raise BundleError(src, f"is not a refine_step graph (inputs {inputs}, outputs "
                               f"{[value.name for value in graph.output]})")
    if any(attr.type in (onnx.AttributeProto.GRAPH, onnx.AttributeProto.GRAPHS)
           for node in graph.node for attr in node.attribute):
        raise BundleError(src, "has control-flow subgraphs; unrolling supports flat graphs only")
    shared = set(inputs) | {init.name for init in graph.initializer}
    produced = [name for node in graph.node for name in node.output if name]
    nodes: list[onnx.NodeProto] = []
    step_outputs: dict[str, list[str]] = {refined: [], rel: []}
    previous_pose = pose_in
    for k in range(steps):
        prefix = f"step{k}/"
        rename = {name: f"{prefix}{name}" for name in produced if name not in shared}
        rename[pose_in] = previous_pose
        nodes.extend(_renamed(node, rename, prefix) for node in graph.node)
        previous_pose = rename[refined]
        for name in (refined, rel):
            step_outputs[name].append(rename[name])
    axes = f"{REFINE_UNROLLED}/step_axis"
    outputs = dict(zip(GRAPH_IO["refine_step"][1], GRAPH_IO[REFINE_UNROLLED][1]))
    for name, stacked in outputs.items():
        unsqueezed = [f"{value}/unsqueezed" for value in step_outputs[name]]
        nodes.extend(helper.make_node("Unsqueeze", [value, axes], [out], name=f"{out}/node")
                     for value, out in zip(step_outputs[name], unsqueezed))
        nodes.append(helper.make_node("Concat", unsqueezed, [stacked], axis=STEP_AXIS, name=f"{stacked}/node"))
    out_values = []
    for value in graph.output:
        dims = [d.dim_param or d.dim_value for d in value.type.tensor_type.shape.dim]
        out_values.append(helper.make_tensor_value_info(outputs[value.name], value.type.tensor_type.elem_type,
                                                        [dims[0], steps, *dims[1:]]))
    unrolled = helper.make_graph(
        nodes, REFINE_UNROLLED, list(graph.input), out_values,
        initializer=[*graph.initializer, numpy_helper.from_array(np.array([STEP_AXIS], dtype=np.int64), axes)],
    )
    out = helper.make_model(unrolled, opset_imports=list(model.opset_import), ir_version=model.ir_version,
                            producer_name="larpose export.unroll", doc_string=f"{steps} refine steps of {src.name}")
    onnx.checker.check_model(out)
    onnx.save(out, str(dst))
    return dst


def check_inputs(refine_step: GraphSpec, batch: int = 2, seed: int = 0) -> dict[str, np.ndarray]:
    """Seeded inputs for refine_step's signature: normal latents (and image tokens), poses with unit
    quaternions, scene 0. Any inputs do: they check that the fused graph computes the steps' function."""
    rng = np.random.default_rng(seed)
    feeds = {}
    for tensor in refine_step.inputs:
        shape = [batch if isinstance(d, str) else d for d in tensor.shape]
        feeds[tensor.name] = (np.zeros(shape, dtype=np.int64) if tensor.dtype == "int64"
                              else rng.standard_normal(shape).astype(np.float32))
    feeds["pose"][:, 3:] /= np.linalg.norm(feeds["pose"][:, 3:], axis=1, keepdims=True)
    return feeds


def check_unrolled(unrolled: Path, refine_step: Path, feeds: dict[str, np.ndarray]) -> float:
    """Max |refine_unrolled - refine_step run N times| over every step's outputs under onnxruntime
    with basic graph optimisations (common subexpressions merged, no kernel fusions); BundleError
    beyond CHECK_RTOL / CHECK_ATOL.

    Basic, because that checks the rewrite: both graphs then run the same kernels on the same
    values and agree exactly. The service's full optimisations fuse kernels a little differently
    around the steps' seams (differences of 1e-7); float32 graphs stay within the tolerance, but in
    an int8 graph such a difference can move an activation across a rounding step of its dynamic
    quantization, which later steps amplify (measured: 1 cm after 3 steps of the default bundle on
    random inputs; 1e-7 on its sample image), as batching int8 images together does."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    fused = ort.InferenceSession(str(unrolled), options, providers=["CPUExecutionProvider"])
    single = ort.InferenceSession(str(refine_step), options, providers=["CPUExecutionProvider"])
    outputs = fused.run(list(GRAPH_IO[REFINE_UNROLLED][1]), feeds)
    pose_b7, worst = feeds["pose"], 0.0
    for k in range(outputs[0].shape[STEP_AXIS]):
        pose_b7, rel_b7 = single.run(list(GRAPH_IO["refine_step"][1]), {**feeds, "pose": pose_b7})
        for name, want, got in zip(GRAPH_IO[REFINE_UNROLLED][1], (pose_b7, rel_b7), outputs):
            diff = np.abs(got[:, k].astype(np.float64) - want)
            worst = max(worst, float(diff.max()))
            if (diff > CHECK_ATOL + CHECK_RTOL * np.abs(want)).any():
                raise BundleError(unrolled, f"step {k} of {name!r} differs from refine_step's by up to "
                                            f"{diff.max():.3g} (allowed {CHECK_ATOL:g} + {CHECK_RTOL:g} * |want|)")
    return worst


def write_unrolled(bundle_dir: Path, refine_step: GraphSpec, steps: int,
                   feeds: dict[str, np.ndarray] | None = None) -> GraphSpec:
    """Write BUNDLE/refine_unrolled.onnx of the bundle's refine_step graph, check it against the
    steps one by one (on `feeds`, default ``check_inputs``) and return its GraphSpec."""
    path = unroll_refine_step(bundle_dir / refine_step.file, bundle_dir / f"{REFINE_UNROLLED}.onnx", steps)
    diff = check_unrolled(path, bundle_dir / refine_step.file,
                          feeds if feeds is not None else check_inputs(refine_step))
    log.info("%s: %d steps, %.1f MB, max |fused - steps one by one| %.2g", REFINE_UNROLLED, steps,
             path.stat().st_size / 1e6, diff)
    return graph_spec(bundle_dir, path.name, *graph_signature(path))


def add_unrolled(src_dir: str | Path, out_dir: str | Path, steps: int, overwrite: bool = False) -> Path:
    """Write a copy of the bundle `src_dir` with a refine_unrolled graph of `steps` steps (replacing
    any it has) to `out_dir`, atomically: every other file and manifest field stays as it was, but
    the bundle id, which names the graphs. The measured figures stay valid: refine_step is unchanged
    and the fused graph computes its steps."""
    src_dir, out_dir = Path(src_dir), Path(out_dir)
    manifest = load_manifest(src_dir, verify=True)
    if out_dir.exists() and not overwrite:
        raise BundleError(out_dir, "already exists; pass --overwrite to replace it")
    if not 2 <= steps <= manifest.max_iterations:
        raise ValueError(f"need 2 <= steps ({steps}) <= max_iterations ({manifest.max_iterations})")

    def build(tmp: Path) -> BundleManifest:
        graphs = {name: spec for name, spec in manifest.graphs.items() if name != REFINE_UNROLLED}
        graph_files = [f for spec in graphs.values() for f in (spec.file, *(d.file for d in spec.data_files))]
        copy_bundle_files(src_dir, tmp, graph_files + manifest.asset_files())
        graphs[REFINE_UNROLLED] = write_unrolled(tmp, graphs["refine_step"], steps)
        return manifest.model_copy(update={"graphs": graphs, "bundle_id": bundle_id_for(graphs)})

    return write_bundle(out_dir, build, overwrite=overwrite)


def main(argv: list[str] | None = None) -> int:
    """``python -m export.unroll BUNDLE --out DIR [--steps N]``: add_unrolled."""
    parser = argparse.ArgumentParser(prog="python -m export.unroll", description=add_unrolled.__doc__)
    parser.add_argument("bundle", type=Path, help="bundle folder to copy")
    parser.add_argument("--out", type=Path, required=True, help="bundle folder to write")
    parser.add_argument("--steps", type=int, default=3, help="refine steps per call of the fused graph")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    print(add_unrolled(args.bundle, args.out, args.steps, overwrite=args.overwrite))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
