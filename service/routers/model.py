"""Model metadata: ``GET /v1/model`` (the bundle manifest) and the OIP v2 server/model routes."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Response

import larpose
from larpose.bundle import BundleManifest
from service.deps import ServiceDep
from service.problems import ProblemError, problem_responses

router = APIRouter(tags=["model"])
MODEL_NAME = "larpose"
"""The model's name on the OIP v2 routes (/v2/models/larpose)."""


@router.get("/v1/model", response_model=BundleManifest)
async def model_manifest(service: ServiceDep) -> BundleManifest:
    """The served bundle's manifest: scenes, preprocessing, graphs and checksums, iteration limits,
    training configs, dataset hash, versions and measured metrics."""
    return service.localizer.manifest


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
