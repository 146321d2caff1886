"""Dependencies as typed aliases: a route names what it needs in its signature.

Each is ``async def``: none blocks, and FastAPI runs a plain ``def`` dependency in its thread pool,
a thread hand-off per dependency per request (five on ``/v1/localize``, about 0.4 ms in all here).
"""

from __future__ import annotations

import hmac
import ipaddress
from typing import Annotated
from urllib.parse import urlsplit

import numpy as np
from fastapi import Depends, Query, Request

from larpose.pose import normalize_pose

from service.problems import ProblemError
from service.settings import Settings
from service.state import ServiceState


async def get_service(request: Request) -> ServiceState:
    """The lifespan's ServiceState (``state["service"]``)."""
    return request.state.service


ServiceDep = Annotated[ServiceState, Depends(get_service)]


async def get_settings(service: ServiceDep) -> Settings:
    return service.settings


async def get_request_id(request: Request) -> str:
    return request.state.request_id


SettingsDep = Annotated[Settings, Depends(get_settings)]
RequestIdDep = Annotated[str, Depends(get_request_id)]


def _check_same_origin(request: Request) -> None:
    """403 cross_origin for a browser request made by another site's page (Sec-Fetch-Site, Origin)."""
    fetch_site = request.headers.get("sec-fetch-site")
    if fetch_site is not None and fetch_site not in ("same-origin", "none"):
        raise ProblemError("cross_origin", f"refused: a browser sent this request from a {fetch_site} page")
    origin = request.headers.get("origin")
    if origin is not None and urlsplit(origin).netloc.lower() != request.headers.get("host", "").lower():
        raise ProblemError("cross_origin", f"refused: a browser sent this request from the page of {origin[:100]}")


def _is_loopback_host(host: str) -> bool:
    """Whether a Host header names loopback (localhost, 127.0.0.0/8 or ::1, any port)."""
    try:
        name = urlsplit(f"//{host}").hostname
    except ValueError:
        return False
    if name is None:
        return False
    if name == "localhost":
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False


def has_token(request: Request, settings: Settings) -> bool:
    """Whether the request carries ``Authorization: Bearer <LARPOSE_BENCHMARK_TOKEN>`` (False without a token)."""
    token = settings.benchmark_token
    if token is None:
        return False
    scheme, _, sent = request.headers.get("authorization", "").partition(" ")
    return scheme.lower() == "bearer" and hmac.compare_digest(sent.strip().encode(), token.get_secret_value().encode())


async def require_benchmark_access(request: Request, settings: SettingsDep) -> None:
    """Refuse cross-origin browser requests. With LARPOSE_BENCHMARK_TOKEN set, require
    ``Authorization: Bearer <token>``; without it, allow the benchmark only when the server listens
    on loopback and the Host header names loopback (so a DNS-rebound page cannot reach it)."""
    _check_same_origin(request)
    token = settings.benchmark_token
    if token is None:
        if not settings.is_loopback():
            raise ProblemError(
                "benchmark_disabled",
                f"the server listens on {settings.host}, beyond loopback: set LARPOSE_BENCHMARK_TOKEN to enable it",
            )
        host = request.headers.get("host", "")
        if not _is_loopback_host(host):
            raise ProblemError("foreign_host", f"Host {host[:100]!r} is not this loopback server's")
        return
    if not has_token(request, settings):
        raise ProblemError("unauthorized", "send Authorization: Bearer <LARPOSE_BENCHMARK_TOKEN>",
                           headers={"WWW-Authenticate": "Bearer"})


BenchmarkAccess = Depends(require_benchmark_access)


async def resolve_iterations(
    service: ServiceDep,
    iterations: Annotated[
        int | None,
        Query(ge=0, description="refinement steps: 0 = APR only; default and maximum from the bundle (GET /v1/model)"),
    ] = None,
) -> int:
    """The requested iteration count, or the bundle's default; 422 iterations_out_of_range above the cap."""
    if iterations is None:
        return service.default_iterations
    check_iterations(service, iterations)
    return iterations


def check_iterations(service: ServiceState, iterations: int) -> None:
    if not 0 <= iterations <= service.max_iterations:
        raise ProblemError(
            "iterations_out_of_range", f"iterations must be between 0 and {service.max_iterations}, got {iterations}"
        )


async def resolve_scene(
    service: ServiceDep,
    scene: Annotated[
        str | None,
        Query(min_length=1, max_length=128, description="scene name to use instead of the APR's classification"),
    ] = None,
) -> str | None:
    """The requested scene name, checked against the bundle; 422 unknown_scene otherwise."""
    check_scene(service, scene)
    return scene


def check_scene(service: ServiceState, scene: str | None) -> None:
    if scene is not None and scene not in service.localizer.scenes:
        raise ProblemError(
            "unknown_scene", f"unknown scene {scene!r}; known scenes: {', '.join(service.localizer.scenes)}"
        )


def parse_prior_pose(text: str) -> np.ndarray:
    """The 7-vector of ``x,y,z,qw,qx,qy,qz`` with its quaternion normalised; 422 invalid_prior_pose
    when it is not 7 comma-separated finite numbers or the quaternion is zero."""
    fields = text.split(",")
    try:
        if len(fields) != 7:
            raise ValueError(f"expected 7 comma-separated numbers x,y,z,qw,qx,qy,qz, got {len(fields)}")
        return normalize_pose(np.array([float(f) for f in fields]))
    except ValueError as exc:
        raise ProblemError("invalid_prior_pose", f"prior_pose {text[:200]!r}: {exc}") from None


async def resolve_prior_pose(
    prior_pose: Annotated[
        str | None,
        Query(
            description="camera-to-world pose to refine from instead of the APR estimate: x,y,z (camera centre, "
            "world frame, metres), qw,qx,qy,qz (camera-to-world rotation, w first; normalised, must not be zero)",
            examples=["2.19,2.22,1.63,0.4175,-0.5153,0.5549,-0.5022"],
        ),
    ] = None,
) -> np.ndarray | None:
    return None if prior_pose is None else parse_prior_pose(prior_pose)


async def resolve_match(
    service: ServiceDep,
    match: Annotated[
        bool | None,
        Query(description="refine by matching against the bundle's reference views (SIFT + PnP); default: "
              "whenever the bundle has them (GET /v1/model: reference_views)"),
    ] = None,
) -> bool | None:
    """The requested matching switch; 422 no_reference_views when it is true and the bundle has none."""
    if match and service.localizer.matcher is None:
        raise ProblemError("no_reference_views", "match=true, but the bundle has no reference views; "
                           "add them with `larpose data references`")
    return match


IterationsParam = Annotated[int, Depends(resolve_iterations)]
MatchParam = Annotated[bool | None, Depends(resolve_match)]
PriorPoseParam = Annotated[np.ndarray | None, Depends(resolve_prior_pose)]
SceneParam = Annotated[str | None, Depends(resolve_scene)]
