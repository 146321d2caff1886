"""Open Inference Protocol v2 (KServe / Triton) inference requests and responses for the larpose model.

A request body is JSON, optionally followed by binary tensor data (the binary tensor data
extension, what ``tritonclient.http`` sends by default): the header ``Inference-Header-Content-Length``
gives the JSON's length, and each input with ``parameters.binary_data_size`` takes that many bytes
of what follows, in input order. A binary BYTES tensor is a sequence of elements, each a 4-byte
little-endian length and the bytes; FP32 data is little-endian, row-major. In JSON, FP32 data is a
flat or nested list of numbers, and each BYTES element of ``image`` a base64 string.

Outputs come back as JSON data, or as binary data (``parameters.binary_data`` on a requested
output, or ``parameters.binary_data_output`` on the request for all of them), with the JSON part's
length in ``Inference-Header-Content-Length``. Every malformed request is a ``ProblemError``
(``invalid_inference_request`` or ``batch_too_large``), answered as a problem document that
carries the protocol's ``error`` member.
"""

from __future__ import annotations

import base64
import binascii
import json
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.problems import ProblemError

HEADER_LENGTH = "inference-header-content-length"
INPUTS: dict[str, str] = {"image": "BYTES", "prior_pose": "FP32"}
"""Input name -> datatype. `image` is required: shape [B], one encoded JPEG/PNG/WEBP per element;
`prior_pose` optional: shape [B, 7], x, y, z (m, world frame), qw, qx, qy, qz (camera-to-world)."""
OUTPUTS: dict[str, tuple[str, tuple[int, ...]]] = {
    "pose": ("FP32", (7,)),
    "apr_pose": ("FP32", (7,)),
    "scene_id": ("INT64", ()),
    "scene_confidence": ("FP32", ()),
}
"""Output name -> (datatype, shape after the batch dimension)."""
_NUMPY = {"FP32": np.dtype("<f4"), "INT64": np.dtype("<i8")}


@dataclass(frozen=True)
class InferRequest:
    """A parsed request: `images` (B encoded images), `prior_poses` (B, 7) or None, `parameters`,
    and the outputs to return as (name, binary) pairs."""

    id: str | None
    images: list[bytes]
    prior_poses: np.ndarray | None
    parameters: dict[str, Any]
    outputs: list[tuple[str, bool]]


def _invalid(message: str) -> ProblemError:
    return ProblemError("invalid_inference_request", message)


def _split_body(body: bytes, header_length: str | None) -> tuple[dict[str, Any], bytes]:
    if header_length is None:
        json_part, binary = body, b""
    else:
        try:
            length = int(header_length)
        except ValueError:
            raise _invalid(f"Inference-Header-Content-Length {header_length[:40]!r} is not an integer") from None
        if not 0 < length <= len(body):
            raise _invalid(f"Inference-Header-Content-Length {length} is outside the body of {len(body)} bytes")
        json_part, binary = body[:length], body[length:]
    try:
        header = json.loads(json_part)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _invalid(f"the request header is not JSON: {exc}") from None
    if not isinstance(header, dict):
        raise _invalid("the request header must be a JSON object")
    return header, binary


def _shape(tensor: dict[str, Any], name: str) -> list[int]:
    shape = tensor.get("shape")
    if not isinstance(shape, list) or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape):
        raise _invalid(f"input {name!r}: shape must be a list of non-negative integers, got {shape!r}")
    return shape


def _bytes_elements(raw: bytes, name: str) -> list[bytes]:
    elements, offset = [], 0
    while offset < len(raw):
        if offset + 4 > len(raw):
            raise _invalid(f"input {name!r}: binary BYTES data ends inside an element's 4-byte length")
        (size,) = struct.unpack_from("<I", raw, offset)
        offset += 4
        if offset + size > len(raw):
            raise _invalid(f"input {name!r}: an element of {size} bytes runs past the tensor's binary data")
        elements.append(raw[offset:offset + size])
        offset += size
    return elements


def _json_image_elements(data: Any, name: str) -> list[bytes]:
    if not isinstance(data, list) or not all(isinstance(e, str) for e in data):
        raise _invalid(f"input {name!r}: JSON data must be a list of base64 strings")
    try:
        return [base64.b64decode(e, validate=True) for e in data]
    except binascii.Error:
        raise _invalid(f"input {name!r}: JSON data must be base64 strings (one encoded image each)") from None


def _json_fp32(data: Any, name: str, count: int) -> np.ndarray:
    try:
        values = np.asarray(data, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise _invalid(f"input {name!r}: JSON data must be a list of numbers") from None
    if values.size != count:
        raise _invalid(f"input {name!r}: {values.size} values for a shape holding {count}")
    return values


def parse_request(body: bytes, header_length: str | None, max_batch: int) -> InferRequest:
    """The request of `body` (see the module docstring); ProblemError for anything malformed."""
    header, binary = _split_body(body, header_length)
    inputs = header.get("inputs")
    if not isinstance(inputs, list) or not all(isinstance(t, dict) for t in inputs):
        raise _invalid("the request needs 'inputs': a list of tensors")
    tensors: dict[str, tuple[dict[str, Any], bytes | None]] = {}
    offset = 0
    for tensor in inputs:
        name = tensor.get("name")
        if name not in INPUTS:
            raise _invalid(f"unknown input {name!r}; the model's inputs are {', '.join(INPUTS)}")
        if name in tensors:
            raise _invalid(f"input {name!r} is given twice")
        if tensor.get("datatype") != INPUTS[name]:
            raise _invalid(f"input {name!r} must have datatype {INPUTS[name]}, got {tensor.get('datatype')!r}")
        size = (tensor.get("parameters") or {}).get("binary_data_size")
        raw = None
        if size is not None:
            if not isinstance(size, int) or isinstance(size, bool) or size < 0 or offset + size > len(binary):
                raise _invalid(f"input {name!r}: binary_data_size {size!r} does not fit the {len(binary)} bytes "
                               "of binary data")
            raw, offset = binary[offset:offset + size], offset + size
        elif "data" not in tensor:
            raise _invalid(f"input {name!r} has neither 'data' nor binary data")
        tensors[name] = (tensor, raw)
    if offset != len(binary):
        raise _invalid(f"{len(binary) - offset} bytes of binary data belong to no input")
    if "image" not in tensors:
        raise _invalid("the request has no input 'image' (BYTES, shape [B]: one encoded image per element)")

    tensor, raw = tensors["image"]
    shape = _shape(tensor, "image")
    if len(shape) != 1 or shape[0] < 1:
        raise _invalid(f"input 'image' must have shape [B] with B >= 1, got {shape}")
    batch = shape[0]
    if batch > max_batch:
        raise ProblemError("batch_too_large", f"input 'image' holds {batch} images; this server takes at most "
                                              f"{max_batch} per request")
    images = _bytes_elements(raw, "image") if raw is not None else _json_image_elements(tensor["data"], "image")
    if len(images) != batch:
        raise _invalid(f"input 'image' has shape [{batch}] but holds {len(images)} elements")

    prior_poses = None
    if "prior_pose" in tensors:
        tensor, raw = tensors["prior_pose"]
        shape = _shape(tensor, "prior_pose")
        if shape != [batch, 7]:
            raise _invalid(f"input 'prior_pose' must have shape [{batch}, 7] (one x,y,z,qw,qx,qy,qz per image), "
                           f"got {shape}")
        if raw is not None:
            if len(raw) != batch * 7 * 4:
                raise _invalid(f"input 'prior_pose': {len(raw)} bytes of binary data for {batch * 7} FP32 values")
            prior_poses = np.frombuffer(raw, dtype="<f4").astype(np.float64).reshape(batch, 7)
        else:
            prior_poses = _json_fp32(tensor["data"], "prior_pose", batch * 7).reshape(batch, 7)

    parameters = header.get("parameters") or {}
    if not isinstance(parameters, dict):
        raise _invalid("'parameters' must be a JSON object")
    all_binary = parameters.get("binary_data_output") is True
    requested = header.get("outputs")
    if requested is None:
        outputs = [(name, all_binary) for name in OUTPUTS]
    else:
        if not isinstance(requested, list) or not all(isinstance(o, dict) for o in requested):
            raise _invalid("'outputs' must be a list of objects with a 'name'")
        outputs = []
        for output in requested:
            if output.get("name") not in OUTPUTS:
                raise _invalid(f"unknown output {output.get('name')!r}; the model's outputs are {', '.join(OUTPUTS)}")
            binary_flag = (output.get("parameters") or {}).get("binary_data", all_binary)
            outputs.append((output["name"], binary_flag is True))
    request_id = header.get("id")
    return InferRequest(id=str(request_id) if request_id is not None else None, images=images,
                        prior_poses=prior_poses, parameters=parameters, outputs=outputs)


def encode_response(request: InferRequest, values: dict[str, np.ndarray], model_name: str,
                    model_version: str) -> tuple[bytes, dict[str, str], str]:
    """(body, headers, media type) of the answer with `values` (output name -> (B, ...) array)."""
    outputs, chunks = [], []
    for name, binary in request.outputs:
        datatype, _ = OUTPUTS[name]
        array = np.ascontiguousarray(values[name], dtype=_NUMPY[datatype])
        entry: dict[str, Any] = {"name": name, "datatype": datatype, "shape": list(array.shape)}
        if binary:
            chunk = array.tobytes()
            entry["parameters"] = {"binary_data_size": len(chunk)}
            chunks.append(chunk)
        else:
            entry["data"] = array.reshape(-1).tolist()
        outputs.append(entry)
    header: dict[str, Any] = {"model_name": model_name, "model_version": model_version, "outputs": outputs}
    if request.id is not None:
        header["id"] = request.id
    json_part = json.dumps(header).encode()
    if not chunks:
        return json_part, {}, "application/json"
    return json_part + b"".join(chunks), {"Inference-Header-Content-Length": str(len(json_part))}, \
        "application/octet-stream"
