"""Prometheus metrics (one CollectorRegistry per app) and process memory figures.

Metric names follow Prometheus practice: base units (seconds, bytes), ``_total`` for counters.
With several uvicorn workers, ``larpose serve`` sets ``PROMETHEUS_MULTIPROC_DIR`` before any
worker imports prometheus-client (its multiprocess mode): every worker writes its values to files
there, and a scrape of any worker reports the sum over all of them (gauges: the sum over live
workers). That mode has no per-process collector, so ``process_*`` metrics appear only with one
worker.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass

import psutil
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest, multiprocess
from prometheus_client.process_collector import ProcessCollector

from larpose.matching import MATCH_REFUSALS, MatchResult
from service.pipeline import StageTimings

_LATENCY_BUCKETS_S = (0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


MULTIPROC_ENV = "PROMETHEUS_MULTIPROC_DIR"


class ServiceMetrics:
    """The service's collectors, registered on a private registry (two apps never clash)."""

    def __init__(self) -> None:
        self.multiprocess_dir = os.environ.get(MULTIPROC_ENV) or None
        self.registry = CollectorRegistry(auto_describe=True)
        if self.multiprocess_dir is None:
            ProcessCollector(registry=self.registry)
        self.requests = Counter(
            "larpose_http_requests", "HTTP requests answered, by route template, method and status",
            ("route", "method", "status"), registry=self.registry,
        )
        self.in_flight = Gauge(
            "larpose_http_requests_in_flight", "HTTP requests being handled now", registry=self.registry,
            multiprocess_mode="livesum",
        )
        self.inference_in_use = Gauge(
            "larpose_inference_slots_in_use", "requests admitted by the inference gate (running or waiting)",
            registry=self.registry, multiprocess_mode="livesum",
        )
        self.workers_ready = Gauge(
            "larpose_workers_ready", "worker processes that loaded the bundle and warmed up",
            registry=self.registry, multiprocess_mode="livesum",
        )
        self.stage_seconds = Histogram(
            "larpose_stage_duration_seconds",
            "per-request stage latency; 'refine' is observed once per iteration; 'detect' runs beside the graphs",
            ("stage",), buckets=_LATENCY_BUCKETS_S, registry=self.registry,
        )
        self.match_outcomes = Counter(
            "larpose_match_outcomes", "refinements by matching, by outcome: 'taken' or why the PnP pose was not",
            ("outcome",), registry=self.registry,
        )
        for outcome in ("taken", *MATCH_REFUSALS):
            self.match_outcomes.labels(outcome)
        self.rejections = Counter(
            "larpose_rejections", "requests answered with a problem document, by its code",
            ("reason",), registry=self.registry,
        )
        self.bundle = Gauge(
            "larpose_bundle_info", "the model bundle being served (value 1)", ("bundle_id", "visual_encoder", "scenes"),
            registry=self.registry, multiprocess_mode="max",
        )

    def exposition(self) -> bytes:
        """The text exposition of this worker's registry, or of all workers' files in multiprocess mode."""
        if self.multiprocess_dir is None:
            return generate_latest(self.registry)
        registry = CollectorRegistry()
        multiprocess.MultiProcessCollector(registry, path=self.multiprocess_dir)
        return generate_latest(registry)

    def worker_exited(self) -> None:
        """Drop this process's live gauges from the multiprocess files (a no-op with one worker)."""
        if self.multiprocess_dir is not None:
            multiprocess.mark_process_dead(os.getpid(), self.multiprocess_dir)

    def observe_stages(self, timings: StageTimings, decode_ms: float) -> None:
        """One request's stage latencies (decode measured by the route, the rest by the Localizer)."""
        stage = self.stage_seconds
        stage.labels("decode").observe(decode_ms / 1e3)
        stage.labels("preprocess").observe(timings.preprocess_ms / 1e3)
        stage.labels("apr").observe(timings.apr_ms / 1e3)
        if timings.image_encode_ms is not None:
            stage.labels("image_encode").observe(timings.image_encode_ms / 1e3)
        for step_ms in timings.refine_ms:
            stage.labels("refine").observe(step_ms / 1e3)
        if timings.detect_ms is not None:
            stage.labels("detect").observe(timings.detect_ms / 1e3)
        if timings.match_ms is not None:
            stage.labels("match").observe(timings.match_ms / 1e3)
        stage.labels("total").observe((decode_ms + timings.total_ms) / 1e3)

    def observe_match(self, match: MatchResult | None) -> None:
        """One image's matching outcome (nothing when it was not matched)."""
        if match is not None:
            self.match_outcomes.labels(match.reason or "taken").inc()


@dataclass(frozen=True)
class MemoryUsage:
    """Process figures, not "model memory": the onnxruntime arena is process-wide."""

    rss_bytes: int
    peak_rss_bytes: int | None
    bundle_bytes: int


def memory_usage(bundle_bytes: int) -> MemoryUsage:
    """Current RSS (psutil) and lifetime peak RSS (getrusage ru_maxrss; None where unavailable)."""
    rss = psutil.Process().memory_info().rss
    try:
        import resource
    except ImportError:  # not on Windows
        peak = None
    else:
        maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        peak = int(maxrss if sys.platform == "darwin" else maxrss * 1024)  # bytes on macOS, KiB on Linux
        peak = max(peak, rss)  # the kernel updates its high-water mark lazily
    return MemoryUsage(rss_bytes=rss, peak_rss_bytes=peak, bundle_bytes=bundle_bytes)
