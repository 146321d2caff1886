"""Liveness and readiness: Open Inference Protocol v2 routes (empty bodies) and /healthz, /readyz."""

from __future__ import annotations

from fastapi import APIRouter, Response

from service.deps import ServiceDep
from service.problems import ProblemError, problem_responses

router = APIRouter(tags=["health"])


@router.get("/v2/health/live", status_code=200, response_class=Response)
async def live() -> Response:
    """200 with an empty body while the process serves (OIP v2)."""
    return Response(status_code=200)


@router.get("/v2/health/ready", response_class=Response, responses={503: {"description": "not ready"}})
async def ready(service: ServiceDep) -> Response:
    """200 (empty body) once the bundle is loaded, verified and warmed up (on every replica, under
    the Ray engine); 503 otherwise (OIP v2)."""
    return Response(status_code=503 if await service.not_ready() else 200)


@router.get("/healthz")
async def healthz() -> dict[str, str]:
    """Liveness: {"status": "ok"} while the process serves."""
    return {"status": "ok"}


@router.get("/readyz", responses=problem_responses("not_ready"))
async def readyz(service: ServiceDep) -> dict[str, str]:
    """Readiness: {"status": "ready", "bundle_id": ...}, or 503 not_ready (bundle not loaded and
    warmed up; under the Ray engine, also while any replica is not)."""
    reason = await service.not_ready()
    if reason is not None:
        raise ProblemError("not_ready", reason)
    return {"status": "ready", "bundle_id": service.localizer.manifest.bundle_id}
