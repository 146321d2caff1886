"""Model metadata: ``GET /v1/model`` (the bundle manifest) and the OIP v2 server/model routes."""

from __future__ import annotations

from pathlib import PurePosixPath, PureWindowsPath
from typing import Any

from fastapi import APIRouter, Request, Response

import larpose
from service.deps import ServiceDep, has_token
from service.problems import ProblemError, problem_responses
from service.schemas import ModelOut

router = APIRouter(tags=["model"])
MODEL_NAME = "larpose"
"""The model's name on the OIP v2 routes (/v2/models/larpose)."""


def _is_machine_path(value: Any) -> bool:
    return isinstance(value, str) and (PurePosixPath(value).is_absolute() or bool(PureWindowsPath(value).drive))


def _without_machine_paths(value: Any) -> Any:
    """`value` (JSON data) with every dict entry whose value is an absolute path left out."""
    if isinstance(value, dict):
        return {k: _without_machine_paths(v) for k, v in value.items() if not _is_machine_path(v)}
    if isinstance(value, list):
        return [_without_machine_paths(v) for v in value if not _is_machine_path(v)]
    return value


@router.get("/v1/model", response_model=ModelOut)
async def model_manifest(request: Request, service: ServiceDep) -> ModelOut:
    """The served bundle's manifest: scenes, preprocessing, graphs and checksums, iteration limits,
    training configs, dataset hash and measured metrics, without the build machine's paths.
    Package versions and the samples' ground truth only with LARPOSE_MODEL_DETAILS or the
    benchmark token (``Authorization: Bearer``)."""
    settings = service.settings
    data = _without_machine_paths(service.localizer.manifest.model_dump(mode="json"))
    if not (settings.model_details or has_token(request, settings)):
        data["versions"] = {}
        data["samples"] = [{"file": s["file"], "scene": s["scene"]} for s in data["samples"]]
    return ModelOut.model_validate(data)


@router.get("/v2")
async def server_metadata() -> dict[str, Any]:
    """OIP v2 server metadata."""
    return {"name": "larpose", "version": larpose.__version__, "extensions": []}


def _check_name(name: str) -> None:
    if name != MODEL_NAME:
        raise ProblemError("not_found", f"no model named {name!r}; this server serves {MODEL_NAME!r}")


@router.get("/v2/models/{name}", responses=problem_responses("not_found"))
async def model_metadata(name: str, service: ServiceDep) -> dict[str, Any]:
    """OIP v2 model metadata: one encoded image in; position (m, world frame) and camera-to-world
    quaternion (w first) out. ``bundle_id`` identifies the graphs."""
    _check_name(name)
    return {
        "name": MODEL_NAME,
        "platform": "onnxruntime_onnx",
        "inputs": [{"name": "image", "datatype": "BYTES", "shape": [1]}],
        "outputs": [
            {"name": "position_m", "datatype": "FP32", "shape": [3]},
            {"name": "quaternion_wxyz", "datatype": "FP32", "shape": [4]},
            {"name": "scene", "datatype": "BYTES", "shape": [1]},
        ],
        "bundle_id": service.localizer.manifest.bundle_id,
    }


@router.get("/v2/models/{name}/ready", response_class=Response, responses=problem_responses("not_found"))
async def model_ready(name: str, service: ServiceDep) -> Response:
    """200 (empty body) when the model is ready, 503 otherwise; 404 for another name (OIP v2)."""
    _check_name(name)
    return Response(status_code=200 if service.ready else 503)
