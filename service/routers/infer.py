"""Open Inference Protocol v2 inference: ``POST /v2/models/larpose[/versions/1]/infer``, B images at once."""

from __future__ import annotations

import time

import numpy as np
from fastapi import APIRouter, Request, Response

from larpose.pose import normalize_pose
from service import oip
from service.deps import ServiceDep, check_iterations, check_scene
from service.imaging import ImageDecodeError, decode_image
from service.pipeline import LocalizationResult
from service.problems import ProblemError, problem_responses
from service.routers.model import MODEL_NAME, MODEL_VERSION, check_model
from service.state import ServiceState

router = APIRouter(tags=["inference"])

_OPENAPI = {
    "requestBody": {
        "required": True,
        "description": "an OIP v2 inference request: JSON, or JSON followed by binary tensor data (header "
        "Inference-Header-Content-Length = the JSON's length). Inputs: `image` BYTES [B], one encoded JPEG/PNG/"
        "WEBP per element (base64 strings in JSON); optional `prior_pose` FP32 [B, 7]: x, y, z (camera centre, "
        "world frame, metres), qw, qx, qy, qz (camera-to-world, w first). Parameters: `iterations` (refinement "
        "steps), `scene` (a scene name instead of the classification), `binary_data_output`.",
        "content": {"application/json": {"schema": {"type": "object"}},
                    "application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
    }
}
_PROBLEMS = problem_responses(
    "invalid_inference_request", "batch_too_large", "not_found", "payload_too_large", "image_too_large",
    "empty_image", "invalid_image", "truncated_image", "iterations_out_of_range", "unknown_scene",
    "invalid_prior_pose", "overloaded",
)


def _parameter(parameters: dict, name: str, kind: type, default):
    value = parameters.get(name, default)
    if value is not default and (not isinstance(value, kind) or isinstance(value, bool)):
        raise ProblemError("invalid_inference_request", f"parameter {name!r} must be a {kind.__name__}, got {value!r}")
    return value


def _vector(pose) -> list[float]:
    return [*pose.position_m, *pose.quaternion_wxyz]


@router.post("/v2/models/{name}/infer", openapi_extra=_OPENAPI, response_class=Response, responses=_PROBLEMS)
async def infer(name: str, request: Request, service: ServiceDep) -> Response:
    """OIP v2 inference of B images in one batched pass. Outputs, each with B rows: `pose` and
    `apr_pose` FP32 [B, 7] (x, y, z in metres, world frame; qw, qx, qy, qz camera-to-world), `scene_id`
    INT64 [B], `scene_confidence` FP32 [B] (the APR's probability of that scene)."""
    return await _infer(name, None, request, service)


@router.post("/v2/models/{name}/versions/{version}/infer", openapi_extra=_OPENAPI, response_class=Response,
             responses=_PROBLEMS)
async def infer_version(name: str, version: str, request: Request, service: ServiceDep) -> Response:
    """The same as ``/v2/models/{name}/infer`` for the one advertised version, "1"."""
    return await _infer(name, version, request, service)


async def _infer(name: str, version: str | None, request: Request, service: ServiceState) -> Response:
    check_model(name, version)
    encoding = request.headers.get("content-encoding", "identity").strip().lower()
    if encoding != "identity":
        raise ProblemError("invalid_inference_request", f"Content-Encoding {encoding[:40]!r} is not accepted: send "
                                                        "the request uncompressed")
    settings, localizer = service.settings, service.localizer
    req = oip.parse_request(await request.body(), request.headers.get(oip.HEADER_LENGTH), settings.max_batch)
    iterations = _parameter(req.parameters, "iterations", int, service.default_iterations)
    check_iterations(service, iterations)
    scene = _parameter(req.parameters, "scene", str, None)
    check_scene(service, scene)
    if req.prior_poses is not None:
        for i, row in enumerate(req.prior_poses):
            try:
                normalize_pose(row)
            except ValueError as exc:
                raise ProblemError("invalid_prior_pose", f"prior_pose[{i}]: {exc}") from None

    def work() -> tuple[list[LocalizationResult], float]:
        start = time.perf_counter()
        images = []
        for i, data in enumerate(req.images):
            try:
                images.append(decode_image(data, settings.max_image_pixels, settings.max_aspect_ratio))
            except ImageDecodeError as exc:
                raise ImageDecodeError(exc.code, f"image[{i}]: {exc}") from None
        decode_ms = (time.perf_counter() - start) * 1e3
        return localizer.localize_batch(images, iterations, scene=scene, prior_poses=req.prior_poses), decode_ms

    results, decode_ms = await service.run_inference(work)
    service.metrics.observe_stages(results[0].timings, decode_ms)
    for result in results:
        service.metrics.observe_match(result.match)
    values = {
        "pose": np.array([_vector(r.pose) for r in results]),
        "apr_pose": np.array([_vector(r.apr_pose) for r in results]),
        "scene_id": np.array([r.scene_id for r in results]),
        "scene_confidence": np.array([min(1.0, r.scene_confidence) for r in results]),
    }
    body, headers, media_type = oip.encode_response(req, values, MODEL_NAME, MODEL_VERSION)
    return Response(body, headers=headers, media_type=media_type)
