"""The FastAPI application factory. Nothing is built at import time: no app, no session.

``create_app(settings)`` returns an app whose lifespan loads the bundle (checksums verified;
a missing or corrupt bundle stops start-up with an error naming the file), creates the
onnxruntime sessions, warms the pipeline up, and only then reports ready. Each uvicorn worker
calls the factory after its fork, so sessions are never shared across processes.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from typing import Any

import anyio
from fastapi import FastAPI
from fastapi_offline import FastAPIOffline

import larpose
from larpose.bundle import load_manifest
from larpose.errors import LarposeError
from larpose.scene_map import load_scene_map
from service.middleware import BodySizeLimitMiddleware, MetricsMiddleware, RequestIdMiddleware
from service.pipeline import Localizer
from service.problems import install_problem_handlers
from service.routers import benchmark, health, infer, localize, metrics, model, page
from service.settings import Settings
from service.state import InferenceGate, ServiceState, max_iterations
from service.telemetry import ServiceMetrics

log = logging.getLogger(__name__)


def _lifespan(settings: Settings, fleet_readiness: Callable[[], Awaitable[str | None]] | None):
    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[dict[str, Any]]:
        threads = settings.intra_op_threads()
        log.info("loading bundle %s (%d onnxruntime threads per session)", settings.bundle_dir, threads)
        try:
            localizer = await anyio.to_thread.run_sync(
                Localizer.from_bundle, settings.bundle_dir, threads, True, settings.convergence(), settings.match
            )
        except LarposeError as exc:
            log.error("refusing to start: %s", exc)
            raise
        service = ServiceState(
            settings=settings,
            localizer=localizer,
            metrics=ServiceMetrics(),
            gate=InferenceGate(settings.inference_concurrency + settings.max_queued),
            limiter=anyio.CapacityLimiter(settings.inference_concurrency),
            scene_map=load_scene_map(settings.bundle_dir, localizer.manifest.scene_map),
            fleet_readiness=fleet_readiness,
        )
        manifest = localizer.manifest
        service.metrics.bundle.labels(manifest.bundle_id, manifest.visual_encoder, str(len(manifest.scenes))).set(1)
        await anyio.to_thread.run_sync(localizer.warm_up, settings.warmup_runs, service.default_iterations)
        if not settings.is_loopback() and settings.benchmark_token is None:
            log.warning("listening on %s without LARPOSE_BENCHMARK_TOKEN: /v1/benchmark is disabled", settings.host)
        service.ready = True
        service.metrics.workers_ready.inc()
        log.info("ready: bundle %s, scenes %s", manifest.bundle_id, ", ".join(manifest.scenes))
        try:
            yield {"service": service}
        finally:
            service.ready = False
            service.metrics.workers_ready.dec()
            service.metrics.worker_exited()

    return lifespan


def create_app(settings: Settings | None = None,
               fleet_readiness: Callable[[], Awaitable[str | None]] | None = None) -> FastAPI:
    """The service app for `settings` (default: ``Settings()`` from the environment).

    `fleet_readiness` (the Ray engine's): an extra readiness condition beyond this process, called
    by the readiness routes; it returns why the fleet is not ready, or None.

    ``/`` is the page (service/web), ``/docs`` and ``/redoc`` load Swagger UI and ReDoc from the
    fastapi-offline package: nothing is fetched from outside, the service may run air-gapped.
    """
    settings = settings if settings is not None else Settings()
    app = FastAPIOffline(
        title="larpose",
        version=larpose.__version__,
        summary="Camera re-localization: absolute pose regression refined by a PAE-based relative pose regressor.",
        description=(
            "Poses are camera-to-world: `position_m` is the camera centre in the scene's world frame in metres, "
            "`quaternion_wxyz` the camera-to-world rotation (w first, w >= 0). Errors are RFC 9457 "
            "`application/problem+json` documents with a stable `code`."
        ),
        lifespan=_lifespan(settings, fleet_readiness),
    )
    install_problem_handlers(app)
    app.add_middleware(BodySizeLimitMiddleware, max_body_bytes=settings.max_body_bytes,
                       body_timeout_s=settings.body_timeout_s)
    app.add_middleware(MetricsMiddleware)
    app.add_middleware(RequestIdMiddleware)
    for router in (localize.router, infer.router, benchmark.router, health.router, model.router, metrics.router,
                   page.router):
        app.include_router(router)
    page.mount_assets(app)
    _bounds_in_openapi(app, settings)
    return app


def _integers(schema: dict[str, Any]) -> list[dict[str, Any]]:
    """The integer (sub)schemas of a parameter schema (itself, anyOf members, array items)."""
    if schema.get("type") == "integer":
        return [schema]
    parts = [*schema.get("anyOf", ()), *([schema["items"]] if "items" in schema else [])]
    return [found for part in parts for found in _integers(part)]


def _bounds_in_openapi(app: FastAPI, settings: Settings) -> None:
    """Put the served bundle's limits into the OpenAPI schema, so a schema-valid request is accepted:
    ``scene`` lists the scene names, ``iterations`` and ``repeats`` get their maxima, the benchmark's
    ``iterations`` list at most MAX_CASES items, and ``match`` can only be false without reference views.

    The schema is served after the lifespan validated the bundle; reading the manifest then costs
    one small JSON file per /openapi.json request.
    """
    generate = app.openapi

    def openapi() -> dict[str, Any]:
        schema = generate()  # FastAPI's, cached until the routes change
        manifest = load_manifest(settings.bundle_dir, verify=False)
        maxima = {"iterations": max_iterations(settings, manifest), "repeats": settings.benchmark_max_repeats}
        for operation in (op for path in schema["paths"].values() for op in path.values()):
            for parameter in operation.get("parameters", []):
                name, value = parameter["name"], parameter["schema"]
                if parameter["in"] != "query":
                    continue
                if name == "scene":
                    parameter["schema"] = {"type": "string", "enum": manifest.scenes, "title": "Scene"}
                if name == "match" and (manifest.reference_views is None or not settings.match):
                    parameter["schema"] = {"type": "boolean", "enum": [False], "title": "Match"}
                for integer in _integers(value) if name in maxima else ():
                    integer["maximum"] = maxima[name]
                for array in (part for part in value.get("anyOf", ()) if part.get("type") == "array"):
                    array["maxItems"] = benchmark.MAX_CASES
        return schema

    app.openapi = openapi


def create_app_from_env() -> FastAPI:
    """uvicorn factory (``--factory service.app:create_app_from_env``): Settings from LARPOSE_* env."""
    return create_app(Settings())
