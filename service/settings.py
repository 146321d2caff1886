"""Runtime settings of the service, from arguments or ``LARPOSE_*`` environment variables."""

from __future__ import annotations

import ipaddress
import os
from pathlib import Path
from typing import Literal

import psutil
from PIL import Image
from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict

from service.pipeline import ConvergenceRule

DEFAULT_BUNDLE_DIR = Path(__file__).resolve().parent / "default_bundle"
"""The bundle committed with the code; ``larpose serve`` uses it unless told otherwise."""
DEFAULT_BUNDLE_MAX_BYTES = 30_000_000
"""Size budget of the committed bundle, all its files (scripts/build-default-bundle refuses a larger one)."""


class Settings(BaseSettings):
    """Every knob of ``larpose serve``; each field is also the env var ``LARPOSE_<FIELD>``."""

    model_config = SettingsConfigDict(env_prefix="LARPOSE_", extra="forbid", frozen=True)

    bundle_dir: Path = Field(default=DEFAULT_BUNDLE_DIR, description="model bundle folder to serve")
    host: str = Field(default="127.0.0.1", description="interface to listen on")
    port: int = Field(default=8000, ge=0, le=65535, description="TCP port")
    workers: int = Field(default=1, ge=1, description="uvicorn worker processes, each with its own sessions")
    threads: int | None = Field(
        default=None, ge=1,
        description="onnxruntime intra-op threads per session; default physical cores // workers - 1, at least 1",
    )
    max_body_bytes: int = Field(default=10 * 1024 * 1024, ge=1, description="largest request body, bytes")
    http: Literal["httptools", "h11"] = Field(
        default="httptools", description="HTTP/1.1 parser: httptools (C, llhttp) or h11 (pure Python)"
    )
    header_timeout_s: float = Field(
        default=10.0, gt=0, description="seconds for a request's line and headers, from connecting or the last answer"
    )
    body_timeout_s: float = Field(default=30.0, gt=0, description="seconds for a request's whole body (408 after)")
    keep_alive_timeout_s: int = Field(default=5, ge=1, description="seconds an idle keep-alive connection stays open")
    max_connections: int = Field(
        default=64, ge=1, description="open connections (and tasks) per worker; beyond that uvicorn answers 503"
    )
    shutdown_timeout_s: int = Field(
        default=30, ge=0, description="seconds to drain requests in flight on SIGTERM before cancelling them"
    )
    max_image_pixels: int = Field(
        default=40_000_000, ge=1, le=Image.MAX_IMAGE_PIXELS,
        description="largest decoded image, width * height (checked on the header before decoding)",
    )
    max_aspect_ratio: float = Field(
        default=10.0, ge=1.0, le=1000.0,
        description="largest longer side / shorter side of an image (checked on the header before decoding)",
    )
    max_iterations: int | None = Field(
        default=None, ge=0, description="cap on refinement steps per request, below the bundle's maximum"
    )
    inference_concurrency: int = Field(default=1, ge=1, description="requests inferring at once per worker")
    max_queued: int = Field(
        default=2, ge=0, description="requests waiting for an inference slot; beyond that the answer is 503"
    )
    retry_after_s: int = Field(default=1, ge=0, description="Retry-After seconds sent with 503 answers")
    warmup_runs: int = Field(default=2, ge=0, description="pipeline runs (APR + default steps) before ready")
    benchmark_token: SecretStr | None = Field(
        default=None,
        description="bearer token for POST /v1/benchmark; required when listening beyond loopback",
    )
    model_details: bool = Field(
        default=False,
        description="show package versions and the samples' ground truth on GET /v1/model to every client "
        "(else only to requests with the benchmark token)",
    )
    benchmark_max_repeats: int = Field(default=200, ge=1, description="largest repeats per benchmark call")
    max_batch: int = Field(default=8, ge=1, description="most images in one Open Inference Protocol request")
    match: bool = Field(
        default=True,
        description="load the bundle's reference views and match requests against them (a request's match=false "
        "skips it); false serves the graphs alone",
    )
    converged_max_step_m: float = Field(
        default=ConvergenceRule.max_step_m, ge=0,
        description="converged when the last refinement step moved the camera centre by at most this, metres",
    )
    converged_max_step_deg: float = Field(
        default=ConvergenceRule.max_step_deg, ge=0,
        description="... and turned the camera by at most this, degrees",
    )

    def convergence(self) -> ConvergenceRule:
        return ConvergenceRule(max_step_m=self.converged_max_step_m, max_step_deg=self.converged_max_step_deg)

    def intra_op_threads(self) -> int:
        """`threads`, or max(1, physical cores // workers - 1) (onnxruntime ignores OMP_NUM_THREADS). One
        core is left to the event loop, decoding and the client: on the 2-core reference machine one
        intra-op thread answers 16-20 % faster than two at batch 1, interleaved (int8 bundle)."""
        if self.threads is not None:
            return self.threads
        cores = psutil.cpu_count(logical=False) or os.cpu_count() or 1
        return max(1, cores // self.workers - 1)

    def is_loopback(self) -> bool:
        """Whether `host` is a loopback interface only (no other machine can connect)."""
        if self.host == "localhost":
            return True
        try:
            return ipaddress.ip_address(self.host).is_loopback
        except ValueError:
            return False
