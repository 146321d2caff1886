"""Graph signatures read from ONNX files, as the manifest's TensorSpecs, and the tolerance graphs are
checked with (torch-free)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import onnx

from larpose.bundle import TensorSpec
from larpose.errors import BundleError

CHECK_RTOL, CHECK_ATOL = 1e-3, 5e-5
"""How far a graph's outputs may differ from what they are checked against (torch, or refine_step's
steps for refine_unrolled) at export: |got - want| <= CHECK_ATOL + CHECK_RTOL * |want|. The absolute
part, 0.05 mm or 5e-5 of a quaternion, is for outputs near zero: the 48-walk default model's APR
differs from torch by up to 2.0e-5 there (float32 sums in another order). The parity tests hold
their smaller test models to 1e-5."""

_ONNX_DTYPES = {onnx.TensorProto.FLOAT: "float32", onnx.TensorProto.INT64: "int64"}


def _tensor_specs(values: Sequence[onnx.ValueInfoProto], path: Path) -> list[TensorSpec]:
    specs = []
    for value in values:
        tensor = value.type.tensor_type
        if tensor.elem_type not in _ONNX_DTYPES:
            raise BundleError(path, f"tensor {value.name!r} has ONNX element type {tensor.elem_type}")
        shape = [d.dim_param if d.dim_param else d.dim_value for d in tensor.shape.dim]
        specs.append(TensorSpec(name=value.name, dtype=_ONNX_DTYPES[tensor.elem_type], shape=shape))
    return specs


def graph_signature(path: str | Path) -> tuple[list[TensorSpec], list[TensorSpec]]:
    """(inputs, outputs) of the ONNX file `path`; a named dimension (e.g. "batch") stays a string."""
    path = Path(path)
    model = onnx.load(str(path), load_external_data=False)
    return _tensor_specs(model.graph.input, path), _tensor_specs(model.graph.output, path)


def opset_of(path: str | Path) -> int:
    """The default-domain ONNX opset the file `path` imports."""
    model = onnx.load(str(path), load_external_data=False)
    return {entry.domain: entry.version for entry in model.opset_import}.get("", 0)
