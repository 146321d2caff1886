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


def _paired(http, in_process, decode):
    return {"repeats": 1, "http": _stats(http), "in_process": _stats(in_process),
            "server_total": _stats(in_process + decode), "decode": _stats(decode),
            "outside_pipeline": _stats(http - in_process - decode), "healthz": _stats(1.1),
            "overhead_p50_ms": http - in_process}


def _results(eager=None, in_process=None):
    soak = {"concurrency": 8, "elapsed_s": 120.0, "ok": 3600, "throughput_per_s": 30.0, "overloaded_503": 12}
    samples = [(t, 200_000_000 + (3_000_000 if t >= 100 else 0)) for t in range(0, 131)]  # 3 MB step in the soak
    results = {
        "config": {"threads": 2},
        "in_process": in_process or {"unrolled_iterations": None, "single_steps": [],
                                     "encode_once": [_once(n) for n in (0, 1, 3, 5)],
                                     "naive": [_naive(n) for n in (0, 1, 3, 5)]},
        "batch": [_case("batched", 3, {"apr": 20.0, "refine_step": [1.0] * 3, "total": 23.0}),
                  _case("batched", 3, {"apr": 90.0, "refine_step": [2.0] * 3, "total": 96.0}, batch=8)],
        "http": {"paired": {"png": _paired(7.0, 4.5, 0.3), "jpeg": _paired(5.5, 4.2, 0.2)}, "iterations": 3,
                 "image": {"bytes": 7000, "media_type": "image/png"},
                 "uploads": {"png": {"bytes": 7000, "media_type": "image/png", "size": [320, 240]},
                             "jpeg": {"bytes": 5000, "media_type": "image/jpeg", "size": [320, 240], "quality": 90}},
                 "ready_rss_bytes": 250_000_000, "sampled_peak_rss_bytes": 300_000_000,
                 "reported_peak_rss_bytes": 280_000_000, "peak_rss_bytes": 300_000_000, "levels": [], "soak": soak,
                 "rss_samples": samples, "phases": [("idle", 0.0, 10.0), ("soak", 10.0, 130.0)]},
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
    assert d["iteration_cases"] == 3  # the count the targets name, not the deepest (5)
    assert d["encode_once_iteration_vs_apr"] == pytest.approx([0.05, 0.04, 0.04])
    assert d["naive_iteration_vs_apr"] == pytest.approx([1.05] * 3)
    assert d["encode_once_total_vs_apr_only"]["3"] == pytest.approx(23.6 / 21.0)
    assert d["naive_total_vs_apr_only"]["3"] == pytest.approx(84.0 / 21.0)
    assert d["naive_vs_encode_once_total"]["0"] == pytest.approx(1.0)
    assert d["http_overhead_p50_ms"] == pytest.approx({"png": 2.5, "jpeg": 1.3})
    assert d["decode_p50_ms"] == pytest.approx({"png": 0.3, "jpeg": 0.2})
    assert d["soak_rss_growth_bytes"] == 3_000_000  # medians of the soak's first and last fifth
    assert d["single_steps_total_vs_apr_only"] == {}
    assert d["models_vs_paper_size"] == pytest.approx(43.0 / 86.0)


def test_targets_met_missed_and_not_measured():
    targets = _by_id(_results())
    assert [t.id for t in TARGETS] == list(targets)
    assert targets["iteration_vs_apr"]["measured"] == pytest.approx(0.05)
    assert targets["iteration_vs_apr"]["met"] is False and targets["iteration_vs_apr"]["limit"] == 0.03
    assert targets["apr3_vs_apr"]["measured"] == pytest.approx(23.6 / 21.0) and targets["apr3_vs_apr"]["met"] is True
    assert targets["http_overhead_png"]["measured"] == 2.5 and targets["http_overhead_png"]["met"] is False
    assert targets["http_overhead_jpeg"]["measured"] == pytest.approx(1.3) and targets["http_overhead_jpeg"]["met"]
    assert targets["service_rss"]["measured"] == pytest.approx(300.0) and targets["service_rss"]["met"] is True
    assert targets["service_rss_growth"]["measured"] == pytest.approx(3.0) and targets["service_rss_growth"]["met"]
    assert targets["ort_vs_eager"]["measured"] is None and targets["ort_vs_eager"]["met"] is None
    assert targets["ort_vs_eager"]["explanation"] == "no --run RUN_DIR given"
    assert targets["served_vs_eager"]["measured"] is None and targets["served_vs_eager"]["met"] is None


def test_explanations_quote_the_measured_figures():
    targets = _by_id(_results())
    assert "#1 0.050" in targets["iteration_vs_apr"]["explanation"]
    # batch 8 refine_step 2 ms -> 0.25 ms per image against 1 ms at batch 1: 75 % per-call cost
    assert "0.25 ms per image against 1.00 ms" in targets["iteration_vs_apr"]["explanation"]
    assert "75%" in targets["iteration_vs_apr"]["explanation"]
    http = targets["http_overhead_png"]["explanation"]
    assert "client p50 7.00 ms" in http and "4.50 ms" in http and "1.10 ms p50" in http
    assert "7 kB 320x240 image/png upload, 0.30 ms" in http and "+0.00 ms" in http
    assert "2.20 ms outside the pipeline" in http
    assert "image/jpeg upload, 0.20 ms" in targets["http_overhead_jpeg"]["explanation"]
    assert "250 MB once ready" in targets["service_rss"]["explanation"]
    growth = targets["service_rss_growth"]["explanation"]
    assert "120 s at concurrency 8" in growth and "3600 answers (30.0/s), 12 503s" in growth and "200-203 MB" in growth


def test_the_fused_refine_graph_is_judged_and_compared_with_single_steps():
    """3 iterations in one refine_unrolled call (0.5 ms a step) against one refine_step call a step."""
    fused = [0.5, 0.5, 0.5]
    once = [_once(0), _once(1),
            _case("encode_once", 3, {"preprocess": 1.0, "apr": 20.0, "refine_step": fused, "iteration": fused,
                                     "total": 22.5})]
    single = [_case("single_steps", 3, {"preprocess": 1.0, "apr": 20.0, "refine_step": [1.0] * 3,
                                        "iteration": [1.0] * 3, "total": 24.0})]
    results = _results(in_process={"unrolled_iterations": 3, "single_steps": single, "encode_once": once,
                                   "naive": [_naive(n) for n in (0, 1, 3)]})
    d = results["derived"]
    assert d["encode_once_iteration_vs_apr"] == pytest.approx([0.025] * 3)
    assert d["single_steps_vs_encode_once_refine"] == pytest.approx({"3": 2.0})
    assert d["single_steps_total_vs_apr_only"] == pytest.approx({"3": 24.0 / 21.0})
    targets = _by_id(results)
    assert targets["iteration_vs_apr"]["met"] is True and targets["apr3_vs_apr"]["met"] is True
    text = targets["iteration_vs_apr"]["explanation"]
    assert "runs 3 steps per call" in text and "take 1.50 ms, against 3.00 ms" in text
    assert "adds about 0.25 ms ((fused - one refine_step 1.00 ms) / 2)" in text  # (1.5 - 1.0) / 2
    assert "(one refine_step call per step instead of the fused graph: 1.14x)" in targets["apr3_vs_apr"]["explanation"]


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
             "ort_naive": _case("naive", n, {"total": 50.0}), "served": _case("served", n, {"total": 8.0}),
             "parity_max_abs": {"encode_once": 2e-6, "naive": 2e-6}}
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
    # The served (int8) bundle is judged on its own line: 30.5 / 8.0 ms.
    served = _by_id(results)["served_vs_eager"]
    assert served["measured"] == pytest.approx(30.5 / 8.0) and served["met"] is True
    assert "the served int8 bundle at the service's thread count 8.00 ms" in served["explanation"]


def test_a_served_float32_bundle_is_judged_by_the_float32_figure():
    n = 3
    eager = {"status": "measured", "iterations": n, "threads": 1, "onnxruntime_threads": 1,
             "thread_sweep": [_case("eager", n, {"total": 30.0}) | {"threads": 1},
                              _case("onnxruntime", n, {"total": 20.0}) | {"threads": 1}],
             "cases": [_case("eager", n, {"apr": 25.0, "total": 30.0})],
             "ort_cases": [_case("encode_once", n, {"apr": 15.0, "total": 20.0})],
             "naive": _case("eager_naive", n, {"total": 100.0}), "ort_naive": _case("naive", n, {"total": 50.0}),
             "served": None, "parity_max_abs": {"encode_once": 2e-6, "naive": 2e-6}}
    targets = _by_id(_results(eager))
    assert targets["served_vs_eager"]["measured"] == pytest.approx(1.5) == targets["ort_vs_eager"]["measured"]
    assert targets["served_vs_eager"]["met"] is False
    assert "The served bundle is the float32 one" in targets["served_vs_eager"]["explanation"]
