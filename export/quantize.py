"""Dynamic int8 quantization of bundle graphs with onnxruntime's own tool (quantize_dynamic).

Torch-free: ``quantize_bundle`` turns any float32 bundle into its quantized copy.

Only MatMul weights are quantized (uint8, per output channel; activations are quantized on the
fly per run, uint8). That covers the transformer layers, the pose heads, the PAE and the RPR.
Unsigned weights, because on x86 CPUs without VNNI (AVX2 only) onnxruntime multiplies u8
activations by s8 weights with an instruction whose 16-bit pair sums saturate; the README
(Export) has the measurements against s8 and 7-bit s8 (``reduce_range``) weights. The convolutions
of the EfficientNet backbone stay float32: dynamic quantization turns them into ConvInteger, which
ran about twice as slow as the float convolutions on the CPU execution provider (measured while
writing this module), and dynamic quantization leaves Gemm nodes alone. ``MatMulConstBOnly``
keeps attention's activation-by-activation products in float32, and products by a constant of fewer than
``MIN_QUANTIZED_WEIGHTS`` entries stay float32 too: the quaternion product's 16x4 sign table
(``larpose.pose.HAMILTON``) quantized with its unit-quaternion operand doubled int8's median orientation
deviation from float32 after one step on the test split (0.63 against 0.32 deg) and saves nothing.

A bundle's refine_unrolled graph is not quantized itself (the quantizer gives each of its N copies of
a weight its own int8 copy, and left most of them float32 when tried): it is chained anew from the
quantized refine_step (export.unroll), so it runs exactly the int8 steps.

``unsigned_weights_bundle`` rewrites a bundle quantized with int8 weights (before the uint8 rule) to
uint8 weights exactly: q + 128 with zero point + 128 is the same number, so the model is unchanged
and CPUs without VNNI stop saturating.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import onnx
from tqdm import tqdm

from export.signature import graph_signature
from export.unroll import write_unrolled
from larpose.bundle import (
    MANIFEST_NAME,
    REFINE_UNROLLED,
    BundleManifest,
    bundle_id_for,
    copy_bundle_files,
    graph_spec,
    load_manifest,
    write_bundle,
)
from larpose.errors import BundleError
from larpose.provenance import utc_now

log = logging.getLogger(__name__)

QuantizeMode = Literal["int8"]
QUANTIZE_MODES: tuple[str, ...] = ("int8",)
# Integer products whose weight (input 1) and weight zero point (input 3) are initializers.
_INTEGER_OPS = ("MatMulInteger", "ConvInteger")
MIN_QUANTIZED_WEIGHTS = 1024
"""MatMul nodes whose constant operand has fewer entries stay float32 (module docstring)."""


def small_matmuls(model: onnx.ModelProto) -> list[str]:
    """Names of the MatMul nodes of `model` whose constant second operand has fewer than
    MIN_QUANTIZED_WEIGHTS entries."""
    sizes = {init.name: math.prod(init.dims) for init in model.graph.initializer}
    return [node.name for node in model.graph.node
            if node.op_type == "MatMul" and sizes.get(node.input[1], MIN_QUANTIZED_WEIGHTS) < MIN_QUANTIZED_WEIGHTS]


def quantize_graph(src: str | Path, dst: str | Path, mode: QuantizeMode = "int8") -> Path:
    """Write the quantized version of the ONNX graph `src` (weights inside the file) to `dst`."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    if mode not in QUANTIZE_MODES:
        raise ValueError(f"unknown quantization {mode!r}; choose one of {QUANTIZE_MODES}")
    root = logging.getLogger()  # the quantizer logs each skipped node to the root logger at INFO
    level = root.level
    root.setLevel(max(level, logging.WARNING))
    try:
        quantize_dynamic(
            Path(src),
            Path(dst),
            op_types_to_quantize=["MatMul"],
            nodes_to_exclude=small_matmuls(onnx.load(str(src))),
            per_channel=True,
            weight_type=QuantType.QUInt8,
            use_external_data_format=False,
            extra_options={"MatMulConstBOnly": True},
        )
    finally:
        root.setLevel(level)
    return Path(dst)


def quantize_bundle(src_dir: str | Path, out_dir: str | Path, mode: QuantizeMode = "int8",
                    overwrite: bool = False) -> Path:
    """Write the quantized copy of the float32 bundle `src_dir` to `out_dir` (atomically).

    Same signatures, samples, scene map and metadata; new checksums, id and time; ``quantized`` set. The
    metrics stay those measured on the float32 models (their ``source`` says so).
    """
    if mode not in QUANTIZE_MODES:
        raise ValueError(f"unknown quantization {mode!r}; choose one of {QUANTIZE_MODES}")
    manifest = load_manifest(src_dir, verify=True)
    if manifest.quantized:
        raise BundleError(Path(src_dir) / MANIFEST_NAME, "is already quantized")

    def rewrite(name: str, src: Path, dst: Path) -> None:
        quantize_graph(src, dst, mode)
        log.info("%s: quantized (%s), %.1f MB -> %.1f MB", name, mode, src.stat().st_size / 1e6,
                 dst.stat().st_size / 1e6)

    return _rewrite_graphs(src_dir, out_dir, manifest, rewrite, f"quantize {mode}", overwrite, quantized=True)


def _rewrite_graphs(src_dir: str | Path, out_dir: str | Path, manifest: BundleManifest,
                    rewrite: Callable[[str, Path, Path], None], desc: str, overwrite: bool,
                    **update: object) -> Path:
    """Write the copy of the bundle `src_dir` (its `manifest`) to `out_dir`, atomically, with each graph
    but refine_unrolled written by `rewrite(name, src, dst)` (same inputs and outputs, checked) and
    refine_unrolled chained anew from the new refine_step; samples and scene map copied; new checksums,
    id and time, and the manifest fields in `update`."""
    src_dir, out_dir = Path(src_dir), Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise BundleError(out_dir, "already exists; pass --overwrite to replace it")

    def build(tmp: Path) -> BundleManifest:
        specs = {}
        graphs = {name: spec for name, spec in manifest.graphs.items() if name != REFINE_UNROLLED}
        for name, spec in tqdm(graphs.items(), desc=desc, unit="graph"):
            rewrite(name, src_dir / spec.file, tmp / spec.file)
            inputs, outputs = graph_signature(tmp / spec.file)
            if inputs != spec.inputs or outputs != spec.outputs:
                raise BundleError(tmp / spec.file, f"{desc} changed the graph's inputs or outputs")
            specs[name] = graph_spec(tmp, spec.file, inputs, outputs)
        if manifest.unrolled_iterations is not None:
            specs[REFINE_UNROLLED] = write_unrolled(tmp, specs["refine_step"], manifest.unrolled_iterations)
        copy_bundle_files(src_dir, tmp, manifest.asset_files())
        return manifest.model_copy(update={"bundle_id": bundle_id_for(specs), "created_utc": utc_now(),
                                           "graphs": specs, **update})

    return write_bundle(out_dir, build, overwrite=overwrite)


def unsigned_weights_graph(src: str | Path, dst: str | Path) -> int:
    """Write `src` with its int8 integer-product weights as uint8 (q + 128, zero point + 128: the same
    values) to `dst`; returns how many weight tensors changed."""
    import numpy as np
    from onnx import numpy_helper

    model = onnx.load(Path(src))
    initializers = {init.name: init for init in model.graph.initializer}
    converted = 0
    for node in model.graph.node:
        weight = initializers.get(node.input[1]) if node.op_type in _INTEGER_OPS else None
        if weight is None or weight.data_type != onnx.TensorProto.INT8:
            continue
        zero_point = initializers.get(node.input[3]) if len(node.input) > 3 and node.input[3] else None
        if zero_point is None:
            raise BundleError(Path(src), f"{node.name}: int8 weights without a zero-point initializer")
        for tensor in (weight, zero_point):
            if tensor.data_type == onnx.TensorProto.INT8:  # a tensor shared by two nodes converts once
                values = numpy_helper.to_array(tensor).astype(np.int16) + 128
                tensor.CopyFrom(numpy_helper.from_array(values.astype(np.uint8), tensor.name))
        converted += 1
    onnx.save(model, Path(dst))
    return converted


def unsigned_weights_bundle(src_dir: str | Path, out_dir: str | Path, overwrite: bool = False) -> Path:
    """Write the copy of the quantized bundle `src_dir` with uint8 weights (``unsigned_weights_graph``)
    to `out_dir`, atomically; refine_unrolled is chained anew. Every other file and manifest field
    stays, but the bundle id and the graphs' checksums: the model is the same."""
    manifest = load_manifest(src_dir, verify=True)
    if not manifest.quantized:
        raise BundleError(Path(src_dir) / MANIFEST_NAME, "is not quantized")

    def rewrite(name: str, src: Path, dst: Path) -> None:
        log.info("%s: %d int8 weight tensors now uint8", name, unsigned_weights_graph(src, dst))

    return _rewrite_graphs(src_dir, out_dir, manifest, rewrite, "uint8 weights", overwrite)
