"""Model metadata: ``GET /v1/model`` (the bundle manifest), its scene map and sample images, and the
OIP v2 server/model routes."""

from __future__ import annotations

from pathlib import PurePosixPath, PureWindowsPath
from typing import Any

from fastapi import APIRouter, Request, Response
from fastapi.responses import FileResponse

import larpose
from larpose.bundle import BundleManifest
from larpose.scene_map import SceneMap
from service.deps import ServiceDep, has_token
from service.oip import OUTPUTS
from service.problems import ProblemError, problem_responses
from service.schemas import ModelOut
from service.state import ServiceState

router = APIRouter(tags=["model"])
MODEL_NAME = "larpose"
"""The model's name on the OIP v2 routes (/v2/models/larpose)."""
MODEL_VERSION = "1"
"""The one version advertised (/v2/models/larpose/versions/1/...)."""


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


@router.get("/v1/model/map", response_model=SceneMap, responses=problem_responses("not_found"))
async def scene_map(service: ServiceDep) -> SceneMap:
    """The bundle's top-down map of each scene: the plan axes (world axes drawn right and up, seen
    from above), the training cameras' extent and their positions thinned to a grid, metres.
    404 ``not_found`` for a bundle exported without one."""
    if service.scene_map is None:
        raise ProblemError("not_found", "this bundle has no scene map (larpose data map adds one)")
    return service.scene_map


_SAMPLE_TYPES = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".webp": "image/webp"}


@router.get(
    "/v1/model/samples/{name}", response_class=FileResponse,
    responses={200: {"content": {kind: {} for kind in sorted(set(_SAMPLE_TYPES.values()))},
                     "description": "the image"}, **problem_responses("not_found")},
)
async def sample_image(name: str, service: ServiceDep) -> FileResponse:
    """One of the bundle's sample images by file name, e.g. ``aisle-000.png`` (``GET /v1/model``
    lists them); 404 ``not_found`` for any other name."""
    localizer = service.localizer
    for sample in localizer.manifest.samples:
        file = PurePosixPath(sample.file)
        if file.name == name:
            return FileResponse(localizer.bundle_dir / file, media_type=_SAMPLE_TYPES.get(file.suffix.lower()))
    raise ProblemError("not_found", f"no sample image named {name!r}")


@router.get("/v2")
async def server_metadata() -> dict[str, Any]:
    """OIP v2 server metadata; inference accepts and returns binary tensor data."""
    return {"name": "larpose", "version": larpose.__version__, "extensions": ["binary_tensor_data"]}


def check_model(name: str, version: str | None = None) -> None:
    """404 not_found unless `name` is the served model and `version` (when given) its version."""
    if name != MODEL_NAME:
        raise ProblemError("not_found", f"no model named {name!r}; this server serves {MODEL_NAME!r}")
    if version is not None and version != MODEL_VERSION:
        raise ProblemError("not_found", f"model {MODEL_NAME!r} has no version {version!r}; it has {MODEL_VERSION!r}")


@router.get("/v2/models/{name}", responses=problem_responses("not_found"))
async def model_metadata(name: str, service: ServiceDep) -> dict[str, Any]:
    """OIP v2 model metadata: the inference inputs and outputs, -1 = the batch dimension B (at most
    ``max_batch``). Inputs: `image` BYTES [B] (encoded JPEG/PNG/WEBP), optional `prior_pose` FP32 [B, 7].
    Outputs: `pose`, `apr_pose` FP32 [B, 7] (x, y, z metres in the world frame; qw, qx, qy, qz
    camera-to-world), `scene_id` INT64 [B], `scene_confidence` FP32 [B]. ``bundle_id`` identifies the graphs."""
    return _metadata(name, None, service)


@router.get("/v2/models/{name}/versions/{version}", responses=problem_responses("not_found"))
async def model_version_metadata(name: str, version: str, service: ServiceDep) -> dict[str, Any]:
    """The same as ``/v2/models/{name}`` for the one advertised version, "1"."""
    return _metadata(name, version, service)


def _metadata(name: str, version: str | None, service: ServiceState) -> dict[str, Any]:
    check_model(name, version)
    return {
        "name": MODEL_NAME,
        "versions": [MODEL_VERSION],
        "platform": "onnxruntime_onnx",
        "inputs": [{"name": "image", "datatype": "BYTES", "shape": [-1]},
                   {"name": "prior_pose", "datatype": "FP32", "shape": [-1, 7]}],
        "outputs": [{"name": name, "datatype": datatype, "shape": [-1, *shape]}
                    for name, (datatype, shape) in OUTPUTS.items()],
        "bundle_id": service.localizer.manifest.bundle_id,
        "max_batch": service.settings.max_batch,
    }


@router.get("/v2/models/{name}/ready", response_class=Response, responses=problem_responses("not_found"))
async def model_ready(name: str, service: ServiceDep) -> Response:
    """200 (empty body) when the model is ready, 503 otherwise; 404 for another name (OIP v2)."""
    check_model(name)
    return Response(status_code=503 if await service.not_ready() else 200)


@router.get("/v2/models/{name}/versions/{version}/ready", response_class=Response,
            responses=problem_responses("not_found"))
async def model_version_ready(name: str, version: str, service: ServiceDep) -> Response:
    """The same as ``/v2/models/{name}/ready`` for the one advertised version, "1"."""
    check_model(name, version)
    return Response(status_code=503 if await service.not_ready() else 200)
