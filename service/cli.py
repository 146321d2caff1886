"""`larpose serve`: run the HTTP service under uvicorn, or as Ray Serve replicas (torch-free).

Flags override the ``LARPOSE_*`` environment, which overrides the defaults of
``service.settings.Settings``. The flags are handed to the workers as ``LARPOSE_*`` variables:
uvicorn runs in factory mode (``service.app:create_app_from_env``), so each worker process builds
its own app, and its own onnxruntime sessions, after it starts. The benchmark token is read from
``LARPOSE_BENCHMARK_TOKEN`` only (a flag would show in the process list).

``--engine ray`` (the ``ray`` extra) deploys the same app as Ray Serve replicas instead
(service.ray_engine); the flags of uvicorn's own connection handling have no Ray counterpart there.
"""

from __future__ import annotations

import argparse
import copy
import functools
import importlib.util
import logging
import os
import shutil
import signal
import sys
import tempfile
from pathlib import Path

from larpose.errors import MissingExtraError, UsageError

_FLAGS = (
    # (flag, Settings field, type, help); the help gets the field's default when it is shown
    ("--bundle", "bundle_dir", Path, "model bundle folder"),
    ("--host", "host", str, "interface to listen on (0.0.0.0 for all)"),
    ("--port", "port", int, "TCP port"),
    ("--workers", "workers", int, "uvicorn worker processes"),
    ("--threads", "threads", int,
     "onnxruntime intra-op threads per session (default: physical cores // workers - 1, at least 1)"),
    ("--max-body-bytes", "max_body_bytes", int, "largest request body in bytes"),
    ("--http", "http", str, "HTTP parser, httptools or h11"),
    ("--header-timeout", "header_timeout_s", float, "seconds for a request's line and headers"),
    ("--body-timeout", "body_timeout_s", float, "seconds for a request's whole body"),
    ("--keep-alive-timeout", "keep_alive_timeout_s", int, "seconds an idle keep-alive connection stays"),
    ("--max-connections", "max_connections", int, "open connections per worker before 503"),
    ("--shutdown-timeout", "shutdown_timeout_s", int, "seconds to drain on SIGTERM"),
    ("--max-image-pixels", "max_image_pixels", int, "largest image, width * height"),
    ("--max-aspect-ratio", "max_aspect_ratio", float, "largest longer / shorter image side"),
    ("--max-iterations", "max_iterations", int, "cap on refinement steps per request (default: the bundle's)"),
    ("--inference-concurrency", "inference_concurrency", int, "requests inferring at once per worker"),
    ("--max-queued", "max_queued", int, "requests waiting for a slot before 503"),
    ("--warmup-runs", "warmup_runs", int, "pipeline runs before reporting ready"),
    ("--benchmark-max-repeats", "benchmark_max_repeats", int, "largest repeats per benchmark call"),
    ("--max-batch", "max_batch", int, "most images in one OIP v2 inference request"),
    ("--converged-max-step-m", "converged_max_step_m", float,
     "converged when the last refinement step moved the camera by at most this many metres"),
    ("--converged-max-step-deg", "converged_max_step_deg", float,
     "... and turned it by at most this many degrees"),
)

_UVICORN_ONLY = ("workers", "http", "header_timeout_s", "max_connections")
"""Settings fields only the uvicorn engine applies (Ray's proxy has no per-replica counterpart)."""
_RAY_FLAGS = (
    # (flag, dest, type, default, help)
    ("--replicas", "replicas", int, 1, "replicas started, each loading the bundle once"),
    ("--min-replicas", "min_replicas", int, None, "autoscaling lower bound (default: --replicas)"),
    ("--max-replicas", "max_replicas", int, None, "autoscaling upper bound (default: --replicas, no autoscaling)"),
    ("--target-ongoing-requests", "target_ongoing_requests", float, 2.0,
     "autoscaling target: requests in flight per replica (default 2, Ray's)"),
    ("--address", "address", str, None, "existing Ray cluster to deploy on, e.g. auto or ray://head:10001 "
                                        "(default: start a local Ray instance)"),
)


class _SettingsDefaultsFormatter(argparse.HelpFormatter):
    """Adds each flag's ``Settings`` default to its help, read only when the help is shown (the
    settings import onnxruntime; without the serve extra the help goes without them)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = super()._get_help_string(action) or ""
        default = _settings_defaults().get(action.dest)
        return text if default is None else f"{text} (default {default})"


@functools.cache
def _settings_defaults() -> dict[str, object]:
    try:
        from service.settings import Settings
    except ImportError:
        return {}
    return {name: field.default for name, field in Settings.model_fields.items()}


def register(subparsers: argparse._SubParsersAction) -> None:
    serve = subparsers.add_parser(
        "serve",
        help="serve the re-localization HTTP API (FastAPI + onnxruntime, no torch)",
        description="Serve POST /v1/localize and friends. Every flag can also be set as LARPOSE_<FIELD>, "
        "e.g. LARPOSE_PORT=9000; flags win.",
        formatter_class=_SettingsDefaultsFormatter,
    )
    for flag, field, kind, text in _FLAGS:
        serve.add_argument(flag, dest=field, type=kind, default=None, help=f"{text}; env LARPOSE_{field.upper()}")
    serve.add_argument("--engine", choices=("uvicorn", "ray"), default="uvicorn",
                       help="uvicorn processes on this machine (default), or Ray Serve replicas (the ray extra)")
    ray_flags = serve.add_argument_group("Ray engine (--engine ray)")
    for flag, dest, kind, default, text in _RAY_FLAGS:
        ray_flags.add_argument(flag, dest=dest, type=kind, default=None, help=text)
    serve.add_argument("--log-level", default="info", choices=("critical", "error", "warning", "info", "debug"),
                       help="uvicorn log level")
    serve.set_defaults(handler=_serve)


def _serve(args: argparse.Namespace) -> int:
    if args.engine == "ray":
        return _serve_ray(args)
    given = [flag for flag, dest, *_ in _RAY_FLAGS if getattr(args, dest) is not None]
    if given:
        raise UsageError(f"{', '.join(given)}: only with --engine ray")
    for module in ("fastapi", "uvicorn", "httptools", "onnxruntime", "pydantic_settings", "multipart",
                   "prometheus_client", "psutil", "fastapi_offline"):
        if importlib.util.find_spec(module) is None:
            raise MissingExtraError("serve", module)
    import uvicorn
    from uvicorn.config import LOGGING_CONFIG

    from larpose.bundle import load_manifest
    from service.protocol import PROTOCOLS
    from service.settings import Settings
    from service.telemetry import MULTIPROC_ENV

    overrides = _overrides(args)
    settings = Settings(**overrides)
    # Fail here with one clear line (naming the file) rather than in every worker's lifespan;
    # each worker verifies the checksums again when it loads the sessions.
    load_manifest(settings.bundle_dir, verify=True)
    for field, value in overrides.items():
        os.environ[f"LARPOSE_{field.upper()}"] = str(value)
    # uvicorn configures logging in every worker; route the service's own loggers through it too.
    log_config = copy.deepcopy(LOGGING_CONFIG)
    log_config["loggers"]["service"] = {"handlers": ["default"], "level": args.log_level.upper(), "propagate": False}
    # uvicorn drains, then re-raises the SIGTERM it caught: exit 0 after that clean drain, not 143.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    # Several workers share their metrics through prometheus-client's multiprocess files: a fresh,
    # empty folder per run (so no count of an earlier run survives), set before any worker starts.
    metrics_dir = tempfile.mkdtemp(prefix="larpose-metrics-") if settings.workers > 1 else None
    if metrics_dir is not None:
        os.environ[MULTIPROC_ENV] = metrics_dir
    try:
        uvicorn.run(
            "service.app:create_app_from_env",
            factory=True,
            host=settings.host,
            port=settings.port,
            workers=settings.workers,
            log_level=args.log_level,
            log_config=log_config,
            http=functools.partial(PROTOCOLS[settings.http], header_timeout_s=settings.header_timeout_s),
            timeout_keep_alive=settings.keep_alive_timeout_s,
            limit_concurrency=settings.max_connections,
            timeout_graceful_shutdown=settings.shutdown_timeout_s,
        )
    finally:
        if metrics_dir is not None:
            shutil.rmtree(metrics_dir, ignore_errors=True)
    return 0


def _overrides(args: argparse.Namespace) -> dict:
    """The Settings fields given as flags."""
    return {field: getattr(args, field) for _, field, _, _ in _FLAGS if getattr(args, field) is not None}


def _serve_ray(args: argparse.Namespace) -> int:
    for module in ("ray", "ray.serve", "onnxruntime", "fastapi", "pydantic_settings", "multipart",
                   "prometheus_client", "psutil", "fastapi_offline"):
        if importlib.util.find_spec(module.split(".")[0]) is None:
            raise MissingExtraError("ray", module)
    from larpose.bundle import load_manifest
    from service.ray_engine import ReplicaPlan, serve_ray
    from service.settings import Settings

    overrides = _overrides(args)
    uvicorn_only = [flag for flag, field, _, _ in _FLAGS if field in _UVICORN_ONLY and field in overrides]
    if uvicorn_only:
        raise UsageError(f"{', '.join(uvicorn_only)}: only with --engine uvicorn (use --replicas with ray)")
    settings = Settings(**overrides)
    load_manifest(settings.bundle_dir, verify=True)  # one clear line now, not one per replica
    plan_fields = {dest: getattr(args, dest) for _, dest, *_ in _RAY_FLAGS if getattr(args, dest) is not None}
    try:
        plan = ReplicaPlan(**plan_fields)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    logging.getLogger("service").setLevel(args.log_level.upper())
    return serve_ray(settings, plan)
