"""bench.measure.derive and bench.targets on hand-made results: exact ratios, met / missed / not measured."""

from dataclasses import asdict

import pytest

from bench.measure import PAPER, derive
from bench.targets import TARGETS, evaluate_targets
from bench.timing import summarize
from service.benchmarking import StageStats


def _case(pipeline, iterations, run, batch=1):
    return asdict(summarize(pipeline, iterations, batch, 0, [run]))


def _once(n, apr=20.0, step=(1.0, 0.8, 0.8, 0.8, 0.8)):
    steps = list(step[:n])
    return _case("encode_once", n, {"preprocess": 1.0, "apr": apr, "refine_step": steps, "iteration": steps,
                                    "total": 1.0 + apr + sum(steps)})


def _naive(n, apr=20.0):
    return _case("naive", n, {"preprocess": 1.0, "apr": apr, "reencode": [20.0] * n, "refine_step": [1.0] * n,
                              "iteration": [21.0] * n, "total": 1.0 + apr + 21.0 * n})


def _stats(value):
    return asdict(StageStats.of([value]))


def _results(eager=None):
    paired = {"repeats": 1, "http": _stats(7.0), "in_process": _stats(4.5), "server_total": _stats(4.8),
              "decode": _stats(0.3), "outside_pipeline": _stats(2.2), "healthz": _stats(1.1),
              "overhead_p50_ms": 2.5}
    results = {
        "config": {"threads": 2},
        "in_process": {"encode_once": [_once(n) for n in (0, 1, 3, 5)], "naive": [_naive(n) for n in (0, 1, 3, 5)]},
        "batch": [_case("batched", 3, {"apr": 20.0, "refine_step": [1.0] * 3, "total": 23.0}),
                  _case("batched", 3, {"apr": 90.0, "refine_step": [2.0] * 3, "total": 96.0}, batch=8)],
        "http": {"paired": paired, "iterations": 3, "image": {"bytes": 7000, "media_type": "image/png"},
                 "ready_rss_bytes": 250_000_000, "sampled_peak_rss_bytes": 300_000_000,
                 "reported_peak_rss_bytes": 280_000_000, "peak_rss_bytes": 300_000_000, "levels": []},
        "eager": eager or {"status": "skipped", "note": "no --run RUN_DIR given"},
        "int8": {"status": "skipped", "note": "not asked"},
        "bundle": {"models_bytes": 43_000_000, "graph_bytes": {"apr": 33_000_000, "refine_step": 10_000_000}},
        "paper": PAPER,
    }
    results["derived"] = derive(results)
    return results


def _by_id(results):
    return {t["id"]: t for t in evaluate_targets(results)}


def test_derived_ratios_are_exact():
    d = _results()["derived"]
    assert d["iteration_cases"] == 5
    assert d["encode_once_iteration_vs_apr"] == pytest.approx([0.05, 0.04, 0.04, 0.04, 0.04])
    assert d["naive_iteration_vs_apr"] == pytest.approx([1.05] * 5)
    assert d["encode_once_total_vs_apr_only"]["3"] == pytest.approx(23.6 / 21.0)
    assert d["naive_total_vs_apr_only"]["3"] == pytest.approx(84.0 / 21.0)
    assert d["naive_vs_encode_once_total"]["0"] == pytest.approx(1.0)
    assert d["http_overhead_p50_ms"] == 2.5
    assert d["models_vs_paper_size"] == pytest.approx(43.0 / 86.0)


def test_targets_met_missed_and_not_measured():
    targets = _by_id(_results())
    assert [t.id for t in TARGETS] == list(targets)
    assert targets["iteration_vs_apr"]["measured"] == pytest.approx(0.05)
    assert targets["iteration_vs_apr"]["met"] is True  # at the limit is within it
    assert targets["apr3_vs_apr"]["met"] is True
    assert targets["http_overhead"]["measured"] == 2.5 and targets["http_overhead"]["met"] is False
    assert targets["service_rss"]["measured"] == pytest.approx(300.0) and targets["service_rss"]["met"] is True
    assert targets["ort_vs_eager"]["measured"] is None and targets["ort_vs_eager"]["met"] is None
    assert targets["ort_vs_eager"]["explanation"] == "no --run RUN_DIR given"


def test_explanations_quote_the_measured_figures():
    targets = _by_id(_results())
    assert "#1 0.050" in targets["iteration_vs_apr"]["explanation"]
    # batch 8 refine_step 2 ms -> 0.25 ms per image against 1 ms at batch 1: 75 % per-call cost
    assert "0.25 ms per image against 1.00 ms" in targets["iteration_vs_apr"]["explanation"]
    assert "75%" in targets["iteration_vs_apr"]["explanation"]
    http = targets["http_overhead"]["explanation"]
    assert "client p50 7.00 ms" in http and "4.50 ms" in http and "1.10 ms p50" in http
    assert "upload, 0.30 ms" in http and "+0.00 ms" in http and "2.20 ms outside the pipeline" in http
    assert "250 MB once ready" in targets["service_rss"]["explanation"]


def test_eager_ratio_uses_the_interleaved_onnxruntime_runs():
    n = 3
    torch_case = _case("eager", n, {"preprocess": 1.0, "apr": 25.0, "refine_step": [1.5] * n, "total": 30.5})
    ort_case = _case("encode_once", n, {"preprocess": 1.0, "apr": 12.0, "refine_step": [1.0] * n, "total": 16.0})
    slow_torch = _case("eager", n, {"total": 200.0})
    eager = {"status": "measured", "iterations": n, "threads": 1, "onnxruntime_threads": 2,
             "thread_sweep": [torch_case | {"threads": 1}, slow_torch | {"threads": 2},
                              _case("onnxruntime", n, {"total": 20.0}) | {"threads": 1},
                              _case("onnxruntime", n, {"total": 16.0}) | {"threads": 2}],
             "cases": [torch_case], "ort_cases": [ort_case],
             "naive": _case("eager_naive", n, {"total": 100.0}),
             "ort_naive": _case("naive", n, {"total": 50.0}), "served": _case("served", n, {"total": 8.0})}
    results = _results(eager)
    d = results["derived"]
    assert d["eager_vs_ort_total"] == pytest.approx(30.5 / 16.0)
    assert d["eager_vs_ort_stage"] == pytest.approx({"preprocess": 1.0, "apr": 25.0 / 12.0, "refine_step": 1.5})
    assert d["eager_naive_vs_ort_naive_total"] == pytest.approx(2.0)
    assert d["eager_naive_vs_ort_encode_once_total"] == pytest.approx(100.0 / 16.0)
    assert d["eager_vs_ort_same_threads"] == pytest.approx({"1": 30.5 / 20.0, "2": 200.0 / 16.0})
    assert d["eager_vs_served_total"] == pytest.approx(30.5 / 8.0)
    target = _by_id(results)["ort_vs_eager"]
    assert target["met"] is False and "30.50 ms" in target["explanation"]
    assert "1 thread(s) 1.52x, 2 thread(s) 12.50x" in target["explanation"]
