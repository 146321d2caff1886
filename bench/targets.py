"""The benchmark's targets, judged on one run's figures (``bench.measure.derive``), with what limits
each one that is missed, in measured numbers.

Every target compares one figure with a limit: ``measured <= limit`` (lower is better) or
``measured >= limit`` (higher is better). A figure that was not measured (eager PyTorch without a
run, HTTP without answers) gives ``met = None`` and says why.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

from larpose.report.markdown import megabytes

Results = dict[str, Any]


@dataclass(frozen=True)
class Target:
    id: str
    statement: str
    limit: float
    unit: str
    better: Literal["lower", "higher"]
    measure: Callable[[Results], float | None]
    """The figure judged, from the results; None when it was not measured."""
    explain: Callable[[Results], str]
    """How the figure was obtained and, from measured numbers, what limits it."""

    def met(self, measured: float) -> bool:
        return measured <= self.limit if self.better == "lower" else measured >= self.limit


def _case(results: Results, pipeline: str, iterations: int) -> dict[str, Any] | None:
    cases = results["in_process"][pipeline]
    return next((c for c in cases if c["iterations"] == iterations), None)


def _batch_refine(results: Results, batch: int) -> float | None:
    case = next((c for c in results["batch"] if c["batch"] == batch), None)
    if case is None or "refine_step" not in case["stages"]:
        return None
    return case["stages"]["refine_step"]["p50_ms"]


def _iteration_ratio(results: Results) -> float | None:
    ratios = results["derived"]["encode_once_iteration_vs_apr"]
    return max(ratios) if ratios else None


def _explain_iteration(results: Results) -> str:
    d, bundle = results["derived"], results["bundle"]
    n = d["iteration_cases"]
    case = _case(results, "encode_once", n)
    apr = case["stages"]["apr"]["p50_ms"]
    text = [f"With {n} iterations (p50 per iteration / p50 of the APR stage, {apr:.2f} ms): "
            + ", ".join(f"#{k + 1} {r:.3f}" for k, r in enumerate(d["encode_once_iteration_vs_apr"])) + "."]
    per_step = [stats["p50_ms"] for stats in case["per_iteration"].get("refine_step", [])]
    if len(per_step) > 2 and per_step[0] > 1.5 * sorted(per_step[1:])[len(per_step[1:]) // 2]:
        text.append(f"The first refine_step costs more than the later ones ({per_step[0]:.2f} ms against "
                    f"{sorted(per_step[1:])[len(per_step[1:]) // 2]:.2f} ms, median of the others): it runs right "
                    "after the APR, with the refine session's threads asleep (spinning is off) and its weights "
                    "out of the caches.")
    if "refine_step" in case["stages"]:
        sizes = bundle["graph_bytes"]
        text.append(f"One refine_step run is {case['stages']['refine_step']['p50_ms']:.2f} ms; refine_step.onnx holds "
                    f"{megabytes(sizes['refine_step']):.1f} MB of weights against apr.onnx {megabytes(sizes['apr']):.1f} MB.")
    if "image_encode" in case["stages"]:
        text.append(f"'paper' bundle: the first iteration also pays the separate image encoder, "
                    f"{case['stages']['image_encode']['p50_ms']:.2f} ms, a network as large as the APR's.")
    b1, b8 = _batch_refine(results, 1), _batch_refine(results, 8)
    if b1 is not None and b8 is not None:
        text.append(f"At batch 8 a refine_step costs {b8 / 8:.2f} ms per image against {b1:.2f} ms at batch 1: "
                    f"{max(0.0, 1 - b8 / 8 / b1):.0%} of a batch-1 step is per-call cost (a fixed price per run and "
                    f"per kernel on a 6-token sequence), not arithmetic that grows with the input.")
    naive = d["naive_iteration_vs_apr"]
    if naive:
        text.append(f"The naive pipeline (image re-encoded each iteration) pays {max(naive):.2f}x the APR "
                    "per iteration.")
    return " ".join(text)


def _e2e_ratio(results: Results) -> float | None:
    return results["derived"]["encode_once_total_vs_apr_only"].get("3")


def _explain_e2e(results: Results) -> str:
    c0, c3 = _case(results, "encode_once", 0), _case(results, "encode_once", 3)
    if c3 is None:
        return "no 3-iteration case was measured"
    t0, t3 = c0["stages"]["total"]["p50_ms"], c3["stages"]["total"]["p50_ms"]
    parts = [f"p50 end to end (preprocess through the last iteration): APR only {t0:.2f} ms, APR + 3 iterations "
             f"{t3:.2f} ms; the 3 refine_step runs add {c3['stages']['refine_step_sum']['p50_ms']:.2f} ms "
             "(p50 of their sum)"]
    if "image_encode" in c3["stages"]:
        parts.append(f"and the image encoder {c3['stages']['image_encode']['p50_ms']:.2f} ms")
    naive = results["derived"]["naive_total_vs_apr_only"].get("3")
    if naive is not None:
        parts.append(f"(naive pipeline: {naive:.2f}x)")
    return " ".join(parts) + "."


def _eager_ratio(results: Results) -> float | None:
    return results["derived"].get("eager_vs_ort_total")


def _explain_eager(results: Results) -> str:
    eager = results["eager"]
    if eager["status"] != "measured":
        return eager["note"]
    d = results["derived"]
    n = eager["iterations"]
    stages = ", ".join(f"{stage} {ratio:.2f}x" for stage, ratio in d["eager_vs_ort_stage"].items())
    torch_total = next(c for c in eager["cases"] if c["iterations"] == n)["stages"]["total"]["p50_ms"]
    ort_total = next(c for c in eager["ort_cases"] if c["iterations"] == n)["stages"]["total"]["p50_ms"]
    sweep = "; ".join(f"{r['pipeline'].replace('eager', 'torch')} {r['threads']} thread(s) "
                      f"{r['stages']['total']['p50_ms']:.2f} ms" for r in eager["thread_sweep"])
    same = ", ".join(f"{t} thread(s) {ratio:.2f}x" for t, ratio in d["eager_vs_ort_same_threads"].items())
    text = (f"p50 end to end with {n} iterations, same encode-once pipeline, float32, each engine at its faster "
            f"thread count ({sweep}): eager PyTorch ({eager['threads']} thread(s)) {torch_total:.2f} ms, onnxruntime "
            f"({eager['onnxruntime_threads']} thread(s)) {ort_total:.2f} ms, timed interleaved. At equal thread "
            f"counts: {same}. Per stage (eager / onnxruntime): {stages}. In the naive flow (the image encoded "
            f"again every iteration) eager PyTorch is {d['eager_naive_vs_ort_naive_total']:.2f}x onnxruntime's "
            f"naive flow and {d['eager_naive_vs_ort_encode_once_total']:.2f}x the service pipeline")
    if "eager_vs_served_total" in d:
        text += f"; the served int8 bundle is {d['eager_vs_served_total']:.2f}x faster than eager float32 torch"
    torch_case = next(c for c in eager["cases"] if c["iterations"] == n)
    if "apr" in d["eager_vs_ort_stage"] and "refine_step" in d["eager_vs_ort_stage"]:
        share = torch_case["stages"]["apr"]["p50_ms"] / torch_case["stages"]["total"]["p50_ms"]
        text += (f". The APR stage, {share:.0%} of the eager total, gains only {d['eager_vs_ort_stage']['apr']:.2f}x: "
                 "its time goes into convolutions and matrix products that both engines run with optimised CPU "
                 "kernels; what onnxruntime removes (Python dispatch per op, unfused small ops) weighs more in "
                 f"the small refine_step graph ({d['eager_vs_ort_stage']['refine_step']:.2f}x)")
    return text + "."


def _http_overhead(results: Results) -> float | None:
    return results["derived"].get("http_overhead_p50_ms")


def _explain_http(results: Results) -> str:
    paired, h = results["http"]["paired"], results["http"]
    p50 = {key: paired[key]["p50_ms"] for key in ("http", "in_process", "server_total", "decode", "outside_pipeline",
                                                  "healthz")}
    return (f"{paired['repeats']} pairs, alternating one request (concurrency 1) and one in-process run: client p50 "
            f"{p50['http']:.2f} ms against the in-process pipeline's {p50['in_process']:.2f} ms "
            f"({h['iterations']} iterations). In p50s the difference is about: decoding the "
            f"{h['image']['bytes'] / 1e3:.0f} kB {h['image']['media_type']} upload, {p50['decode']:.2f} ms (the "
            f"in-process run starts from a decoded image); the server's pipeline against the benchmark process's, "
            f"{p50['server_total'] - p50['decode'] - p50['in_process']:+.2f} ms; and {p50['outside_pipeline']:.2f} ms "
            f"outside the pipeline: loopback TCP, uvicorn and FastAPI routing, reading the body, the worker-thread "
            f"hand-off and the JSON answer, with the client on the same cores. A bare GET /healthz round trip (no "
            f"body, no worker thread) takes {p50['healthz']:.2f} ms p50 here: the floor of this HTTP stack and "
            f"client on this machine.")


def _rss_mb(results: Results) -> float | None:
    peak = results["derived"].get("service_peak_rss_bytes")
    return None if peak is None else megabytes(peak)


def _explain_rss(results: Results) -> str:
    d = results["derived"]
    if "service_peak_rss_bytes" not in d:
        return "the service was not measured"
    h = results["http"]
    ready, sampled = megabytes(h["ready_rss_bytes"]), megabytes(h["sampled_peak_rss_bytes"])
    reported = h["reported_peak_rss_bytes"]
    return (f"Process RSS of `larpose serve` (1 worker): {ready:.0f} MB once ready (Python, onnxruntime, FastAPI "
            f"and the sessions of {d['models_mb']:.1f} MB of graphs), {sampled:.0f} MB at most while sampled under "
            f"load (+{sampled - ready:.0f} MB)"
            + ("" if reported is None else f"; its own high-water mark, start-up included, {megabytes(reported):.0f} MB")
            + ". The larger is judged.")


TARGETS = (
    Target("iteration_vs_apr", "every refinement iteration costs at most 5 % of the APR stage's median", 0.05,
           "x APR p50", "lower", _iteration_ratio, _explain_iteration),
    Target("apr3_vs_apr", "APR + 3 iterations at most 1.3x APR alone, end to end (p50)", 1.3, "x", "lower",
           _e2e_ratio, _explain_e2e),
    Target("ort_vs_eager", "onnxruntime at least 2x faster than eager PyTorch on the same pipeline (p50)", 2.0,
           "x", "higher", _eager_ratio, _explain_eager),
    Target("http_overhead", "HTTP overhead at most 2 ms at p50 (HTTP p50 minus in-process p50, concurrency 1)", 2.0,
           "ms", "lower", _http_overhead, _explain_http),
    Target("service_rss", "service RSS at most 400 MB (peak under load)", 400.0, "MB", "lower", _rss_mb,
           _explain_rss),
)


def evaluate_targets(results: Results) -> list[dict[str, Any]]:
    """Each target as {id, statement, limit, unit, better, measured, met, explanation}."""
    out = []
    for target in TARGETS:
        measured = target.measure(results)
        out.append({
            "id": target.id, "statement": target.statement, "limit": target.limit, "unit": target.unit,
            "better": target.better, "measured": measured,
            "met": None if measured is None else target.met(measured),
            "explanation": target.explain(results),
        })
    return out
