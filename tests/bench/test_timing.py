"""bench.timing: per-stage statistics of timed runs, and the interleaved round order."""

import pytest

from bench.timing import Bench, summarize, time_interleaved


def test_summarize_scalar_and_per_iteration_stages():
    runs = [
        {"apr": 10.0, "refine_step": [1.0, 2.0], "total": 13.0},
        {"apr": 20.0, "refine_step": [3.0, 4.0], "total": 27.0},
        {"apr": 30.0, "refine_step": [5.0, 6.0], "total": 41.0},
    ]
    case = summarize("encode_once", 2, 1, 4, runs)
    assert (case.pipeline, case.iterations, case.batch, case.repeats, case.warmup) == ("encode_once", 2, 1, 3, 4)
    assert case.stages["apr"].p50_ms == 20.0
    assert case.stages["apr"].mean_ms == 20.0
    # every iteration pooled, the sum per run, and each iteration apart
    assert case.stages["refine_step"].count == 6
    assert case.stages["refine_step"].p50_ms == 3.5
    assert [case.stages["refine_step_sum"].min_ms, case.stages["refine_step_sum"].max_ms] == [3.0, 11.0]
    assert [s.p50_ms for s in case.per_iteration["refine_step"]] == [3.0, 4.0]
    assert case.throughput_per_s == pytest.approx(3 / 0.081)
    assert case.p50("total") == 27.0


def test_summarize_batch_throughput_counts_images():
    case = summarize("batched", 0, 8, 0, [{"total": 4.0}, {"total": 4.0}])
    assert case.throughput_per_s == pytest.approx(2 * 8 / 0.008)
    assert case.per_iteration == {}


def test_summarize_skips_empty_iteration_lists():
    case = summarize("encode_once", 0, 1, 0, [{"refine_step": [], "total": 1.0}])
    assert "refine_step" not in case.stages and case.per_iteration == {}


def test_rejects_runs_without_total():
    with pytest.raises(ValueError, match="total"):
        summarize("x", 0, 1, 0, [{"apr": 1.0}])
    with pytest.raises(ValueError, match="no timed runs"):
        summarize("x", 0, 1, 0, [])


def _recording(names):
    calls = []

    def bench(name):
        def run():
            calls.append(name)
            return {"total": 1.0}
        return Bench(name, 0, run)

    return calls, [bench(name) for name in names]


def test_interleaved_rounds_run_every_bench_once_in_shuffled_orders():
    names = ["a", "b", "c", "d"]
    calls, benches = _recording(names)
    cases = time_interleaved(benches, repeats=12, warmup=1, progress=False, seed=3)
    assert calls[:4] == names  # the warm-up round, in order
    rounds = [calls[4 + 4 * r: 8 + 4 * r] for r in range(12)]
    assert all(sorted(r) == names for r in rounds)
    assert len({tuple(r) for r in rounds}) > 1  # the order changes between rounds
    assert {r[0] for r in rounds} != {"a"}  # and no bench always goes first
    assert [(c.pipeline, c.repeats, c.warmup) for c in cases] == [(n, 12, 1) for n in names]
    again, benches = _recording(names)
    time_interleaved(benches, repeats=12, warmup=1, progress=False, seed=3)
    assert again == calls  # seeded: the same orders every time


def test_rejects_bad_counts():
    with pytest.raises(ValueError):
        time_interleaved([Bench("a", 0, lambda: {"total": 1.0})], repeats=0, warmup=0, progress=False)
    with pytest.raises(ValueError):
        time_interleaved([], repeats=1, warmup=0, progress=False)
