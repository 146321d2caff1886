"""What the lifespan builds once per app (per worker) and every request reads."""

from __future__ import annotations

import threading
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import TypeVar

import anyio

from larpose.bundle import BundleManifest
from larpose.scene_map import SceneMap
from service.pipeline import Localizer
from service.problems import ProblemError
from service.settings import Settings
from service.telemetry import ServiceMetrics

T = TypeVar("T")


def max_iterations(settings: Settings, manifest: BundleManifest) -> int:
    """The bundle's maximum refinement steps, lowered by ``Settings.max_iterations`` when set."""
    cap = settings.max_iterations
    return manifest.max_iterations if cap is None else min(cap, manifest.max_iterations)


class InferenceGate:
    """Admits at most `capacity` requests (inferring or waiting for a thread); refuses the rest at once.

    Callers pair a successful ``try_acquire`` with ``release``. Thread-safe.
    """

    def __init__(self, capacity: int):
        if capacity < 1:
            raise ValueError(f"gate capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self._in_use = 0
        self._lock = threading.Lock()

    @property
    def in_use(self) -> int:
        return self._in_use

    def try_acquire(self) -> bool:
        with self._lock:
            if self._in_use >= self.capacity:
                return False
            self._in_use += 1
            return True

    def release(self) -> None:
        with self._lock:
            if self._in_use == 0:
                raise RuntimeError("InferenceGate.release without a matching try_acquire")
            self._in_use -= 1


@dataclass
class ServiceState:
    """Yielded by the lifespan as ``state["service"]``; routes get it through ``deps.ServiceDep``.

    `limiter` bounds the worker threads running inference (``inference_concurrency``); `gate`
    bounds admitted requests (that plus ``max_queued``); `benchmark_slot` allows one benchmark;
    `scene_map` is the bundle's top-down map, if it has one; `fleet_readiness`, where this process
    is one replica of several (the Ray engine), says why the others are not all ready (None: they are).
    """

    settings: Settings
    localizer: Localizer
    metrics: ServiceMetrics
    gate: InferenceGate
    limiter: anyio.CapacityLimiter
    scene_map: SceneMap | None = None
    fleet_readiness: Callable[[], Awaitable[str | None]] | None = None
    benchmark_slot: anyio.Semaphore = field(default_factory=lambda: anyio.Semaphore(1))
    ready: bool = False

    async def not_ready(self) -> str | None:
        """Why this service is not ready to answer (bundle not loaded, a replica not ready), or None."""
        if not self.ready:
            return "the model bundle is not loaded and warmed up"
        return None if self.fleet_readiness is None else await self.fleet_readiness()

    @property
    def max_iterations(self) -> int:
        return max_iterations(self.settings, self.localizer.manifest)

    @property
    def default_iterations(self) -> int:
        return min(self.localizer.manifest.default_iterations, self.max_iterations)

    def _overloaded(self) -> ProblemError:
        return ProblemError(
            "overloaded",
            f"all {self.gate.capacity} inference slots are taken; retry later",
            headers={"Retry-After": str(self.settings.retry_after_s)},
        )

    def check_capacity(self) -> None:
        """503 ``overloaded`` now if the gate is full: called before a route reads its body."""
        if self.gate.in_use >= self.gate.capacity:
            raise self._overloaded()

    async def run_inference(self, work: Callable[[], T]) -> T:
        """Run CPU-bound `work` in a worker thread behind the gate and the thread limiter.

        A full gate answers 503 ``overloaded`` with Retry-After at once instead of queueing.
        """
        if not self.gate.try_acquire():
            raise self._overloaded()
        self.metrics.inference_in_use.set(self.gate.in_use)
        try:
            return await anyio.to_thread.run_sync(work, limiter=self.limiter)
        finally:
            self.gate.release()
            self.metrics.inference_in_use.set(self.gate.in_use)
