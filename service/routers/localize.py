"""``POST /v1/localize``: one image in, its camera pose out."""

from __future__ import annotations

import time
from typing import Annotated

from fastapi import APIRouter, Query, Request

from service.deps import IterationsParam, MatchParam, PriorPoseParam, RequestIdDep, SceneParam, ServiceDep
from service.imaging import decode_image
from service.pipeline import LocalizationResult
from service.problems import problem_responses
from service.schemas import LocalizeResponse
from service.telemetry import memory_usage
from service.uploads import IMAGE_BODY_OPENAPI, read_image_upload

router = APIRouter(prefix="/v1", tags=["localize"])


@router.post(
    "/localize",
    response_model=LocalizeResponse,
    openapi_extra=IMAGE_BODY_OPENAPI,
    responses=problem_responses(
        "bad_request", "payload_too_large", "image_too_large", "unsupported_media_type", "validation_error",
        "missing_image", "empty_image", "invalid_image", "truncated_image", "iterations_out_of_range",
        "unknown_scene", "invalid_prior_pose", "no_reference_views", "overloaded",
    ),
)
async def localize(
    request: Request,
    service: ServiceDep,
    request_id: RequestIdDep,
    iterations: IterationsParam,
    scene: SceneParam,
    prior_pose: PriorPoseParam,
    match: MatchParam,
    trace: Annotated[bool, Query(description="include every refinement iteration in the answer")] = False,
) -> LocalizeResponse:
    """Camera pose of one image: APR estimate, then `iterations` PAE-RPR refinement steps, started
    from the APR estimate or, with `prior_pose`, from the caller's pose (a tracked pose to correct),
    then, when the bundle has reference views, matching against the keyframes nearest to that pose
    and PnP (`match` reports whether its pose was taken).

    Poses are camera-to-world: position_m is the camera centre in the scene's world frame
    (metres), quaternion_wxyz the camera-to-world rotation, w first. `convergence` reports how far
    the last iteration still moved the pose.
    """
    service.check_capacity()
    data = await read_image_upload(request)
    settings, localizer = service.settings, service.localizer

    def work() -> tuple[LocalizationResult, float]:
        start = time.perf_counter()
        image = decode_image(data, settings.max_image_pixels, settings.max_aspect_ratio)
        decode_ms = (time.perf_counter() - start) * 1e3
        return localizer.localize(image, iterations, scene=scene, prior_pose=prior_pose, trace=trace,
                                  match=match), decode_ms

    result, decode_ms = await service.run_inference(work)
    service.metrics.observe_stages(result.timings, decode_ms)
    service.metrics.observe_match(result.match)
    return LocalizeResponse.of(
        result, request_id, localizer.manifest.bundle_id, decode_ms, memory_usage(localizer.bundle_bytes), trace,
        localizer.convergence,
    )
