"""Repeated, interleaved timing of pipeline runs and their statistics per stage
(``service.benchmarking.StageStats``).

A run reports its stages as milliseconds: a float per stage run once (``apr``, ``total``) or a list
per stage run once per refinement iteration (``refine_step``, ``reencode``). Over the timed runs a
list stage gives three views: every iteration pooled (``refine_step``), the sum per run (``refine_step_sum``)
and each iteration on its own (``per_iteration["refine_step"][k]`` for iteration k + 1).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from service.benchmarking import StageStats

RunTimings = dict[str, float | list[float]]
"""Stage name -> milliseconds of one run (a list: one entry per iteration). Must contain "total"."""


@dataclass(frozen=True)
class Case:
    """Statistics of `repeats` timed runs of one pipeline setting (after `warmup` untimed ones)."""

    pipeline: str
    iterations: int
    batch: int
    repeats: int
    warmup: int
    stages: dict[str, StageStats]
    per_iteration: dict[str, list[StageStats]]
    throughput_per_s: float
    """Images per second, runs one after another: repeats * batch / sum of the runs' totals."""

    def p50(self, stage: str) -> float:
        return self.stages[stage].p50_ms


def summarize(pipeline: str, iterations: int, batch: int, warmup: int, runs: list[RunTimings]) -> Case:
    """A Case from the timings of the timed runs (see the module docstring for list stages)."""
    if not runs:
        raise ValueError("no timed runs to summarise")
    scalars: dict[str, list[float]] = {}
    lists: dict[str, list[list[float]]] = {}
    for run in runs:
        for stage, value in run.items():
            if isinstance(value, list):
                lists.setdefault(stage, []).append(value)
            else:
                scalars.setdefault(stage, []).append(float(value))
    if "total" not in scalars or len(scalars["total"]) != len(runs):
        raise ValueError("every run must report its 'total' milliseconds")
    stages = {stage: StageStats.of(values) for stage, values in scalars.items()}
    per_iteration: dict[str, list[StageStats]] = {}
    for stage, per_run in lists.items():
        if not any(per_run):
            continue
        stages[stage] = StageStats.of([v for values in per_run for v in values])
        stages[f"{stage}_sum"] = StageStats.of([sum(values) for values in per_run])
        depth = max(len(values) for values in per_run)
        per_iteration[stage] = [StageStats.of([values[k] for values in per_run if len(values) > k])
                                for k in range(depth)]
    total_s = sum(scalars["total"]) / 1e3
    return Case(pipeline, iterations, batch, len(runs), warmup, stages, per_iteration,
                len(runs) * batch / max(total_s, 1e-12))


@dataclass(frozen=True)
class Bench:
    """One pipeline setting to time: `run_once` runs it once and returns its per-stage milliseconds."""

    pipeline: str
    iterations: int
    run_once: Callable[[], RunTimings]
    batch: int = 1


def time_interleaved(benches: list[Bench], *, repeats: int, warmup: int, desc: str = "bench",
                     progress: bool = True, seed: int = 0) -> list[Case]:
    """Time several settings in rounds: each round runs every bench once, in an order drawn afresh
    (seeded) each round. Load from other processes then falls on every setting alike, and no
    setting always follows the same one (a run right after a long one can pay for the CPU time
    other processes were denied meanwhile), so ratios between settings hold even on shared cores.
    `warmup` untimed rounds first. One Case per bench, in the order given."""
    if repeats < 1 or warmup < 0 or not benches:
        raise ValueError(f"need benches, repeats >= 1 and warmup >= 0, got {len(benches)}, {repeats}, {warmup}")
    for _ in range(warmup):
        for bench in benches:
            bench.run_once()
    order_rng = np.random.default_rng(seed)
    runs: list[list[RunTimings]] = [[] for _ in benches]
    for _ in tqdm(range(repeats), desc=desc, unit="round", leave=False, disable=not progress):
        for i in order_rng.permutation(len(benches)):
            runs[i].append(benches[i].run_once())
    return [summarize(b.pipeline, b.iterations, b.batch, warmup, r) for b, r in zip(benches, runs)]
