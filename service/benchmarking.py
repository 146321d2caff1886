"""In-process latency benchmark of the pipeline: warm-up runs, then timed runs, then statistics.

It times what ``Localizer.localize`` times (preprocess through the last refinement), without
HTTP, parsing or queueing; compare with an external load tool for the client's view.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from PIL import Image

from service.pipeline import Localizer

PERCENTILES = (50, 90, 95, 99)


@dataclass(frozen=True)
class StageStats:
    """Milliseconds over `count` runs; std is the population std; percentiles interpolate linearly."""

    count: int
    mean_ms: float
    std_ms: float
    min_ms: float
    p50_ms: float
    p90_ms: float
    p95_ms: float
    p99_ms: float
    max_ms: float

    @classmethod
    def of(cls, values_ms: list[float]) -> StageStats:
        if not values_ms:
            raise ValueError("no timings to summarise")
        v = np.asarray(values_ms, dtype=np.float64)
        p50, p90, p95, p99 = (float(x) for x in np.percentile(v, PERCENTILES))
        return cls(len(v), float(v.mean()), float(v.std()), float(v.min()), p50, p90, p95, p99, float(v.max()))


@dataclass(frozen=True)
class BenchmarkCase:
    iterations: int
    repeats: int
    warmup: int
    stages: dict[str, StageStats]
    throughput_per_s: float


def benchmark_case(
    localizer: Localizer, image: Image.Image, iterations: int, repeats: int, warmup: int, scene: str | None = None
) -> BenchmarkCase:
    """`warmup` untimed runs, then `repeats` timed ones, of `image` with `iterations` steps."""
    for _ in range(warmup):
        localizer.localize(image, iterations, scene=scene)
    series: dict[str, list[float]] = {"preprocess": [], "apr": [], "image_encode": [], "refine": [],
                                      "refine_step": [], "total": []}
    for _ in range(repeats):
        t = localizer.localize(image, iterations, scene=scene).timings
        series["preprocess"].append(t.preprocess_ms)
        series["apr"].append(t.apr_ms)
        if t.image_encode_ms is not None:
            series["image_encode"].append(t.image_encode_ms)
        if iterations:
            series["refine"].append(sum(t.refine_ms))
            series["refine_step"].extend(t.refine_ms)
        series["total"].append(t.total_ms)
    stages = {name: StageStats.of(values) for name, values in series.items() if values}
    total_s = sum(series["total"]) / 1e3
    return BenchmarkCase(iterations, repeats, warmup, stages, repeats / max(total_s, 1e-9))
