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
    unrolled = results["in_process"].get("unrolled_iterations")
    single = next((c for c in results["in_process"].get("single_steps", []) if c["iterations"] == n), None)
    one = _case(results, "encode_once", 1)
    if unrolled is not None and n >= unrolled and single is not None:
        fused_ms = case["stages"]["refine_step_sum"]["p50_ms"]
        text.append(f"The bundle's refine_unrolled graph runs {unrolled} steps per call (each step is "
                    f"counted as 1/{unrolled} of the call): the {n} steps take {fused_ms:.2f} ms, against "
                    f"{single['stages']['refine_step_sum']['p50_ms']:.2f} ms through refine_step one call per step.")
        if one is not None and "refine_step" in one["stages"] and unrolled == n:
            one_ms = one["stages"]["refine_step"]["p50_ms"]
            marginal = (fused_ms - one_ms) / (n - 1)
            text.append(f"A step inside the fused call adds about {marginal:.2f} ms ((fused - one refine_step "
                        f"{one_ms:.2f} ms) / {n - 1}): that arithmetic and per-kernel dispatch (one small kernel "
                        f"per operator of a step, most on 6-token tensors) alone is {marginal / apr:.3f}x the APR, so fusing cannot bring "
                        f"an iteration to the target; only fewer or cheaper kernels per step can.")
    elif "refine_step" in case["stages"]:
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
             f"{t3:.2f} ms; the 3 refinement steps add {c3['stages']['refine_step_sum']['p50_ms']:.2f} ms "
             "(p50 of their sum)"]
    if "image_encode" in c3["stages"]:
        parts.append(f"and the image encoder {c3['stages']['image_encode']['p50_ms']:.2f} ms")
    single = results["derived"]["single_steps_total_vs_apr_only"].get("3")
    if single is not None:
        parts.append(f"(one refine_step call per step instead of the fused graph: {single:.2f}x)")
    naive = results["derived"]["naive_total_vs_apr_only"].get("3")
    if naive is not None:
        parts.append(f"(naive pipeline: {naive:.2f}x)")
    return " ".join(parts) + "."


def _int8_shift(results: Results) -> str | None:
    """How far int8 moves the pose from float32 on the samples, in words; None when not measured."""
    int8 = results["int8"]
    if int8["status"] != "measured":
        return None
    deviation = int8["deviation_from_fp32"]
    position_m = sorted(x["position_m"] for x in deviation)[len(deviation) // 2]
    orientation_deg = sorted(x["orientation_deg"] for x in deviation)[len(deviation) // 2]
    return f"a median {position_m * 100:.1f} cm / {orientation_deg:.2f} deg over the {len(deviation)} samples"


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
    text += (f". Accuracy cost: float32 onnxruntime is eager torch's pipeline (largest pose difference "
             f"{eager['parity_max_abs']['encode_once']:.1e})")
    int8 = _int8_shift(results)
    if int8 is not None:
        text += f"; int8 moves the pose from the float32 one by {int8} (test-split figures of both: the bundle " \
                "manifests' metrics)"
    torch_case = next(c for c in eager["cases"] if c["iterations"] == n)
    if "apr" in d["eager_vs_ort_stage"] and "refine_step" in d["eager_vs_ort_stage"]:
        share = torch_case["stages"]["apr"]["p50_ms"] / torch_case["stages"]["total"]["p50_ms"]
        text += (f". The APR stage, {share:.0%} of the eager total, gains only {d['eager_vs_ort_stage']['apr']:.2f}x: "
                 "its time goes into convolutions and matrix products that both engines run with optimised CPU "
                 "kernels; what onnxruntime removes (Python dispatch per op, unfused small ops) weighs more in "
                 f"the small refine_step graph ({d['eager_vs_ort_stage']['refine_step']:.2f}x)")
    return text + "."


def _served_ratio(results: Results) -> float | None:
    return results["derived"].get("eager_vs_served_total")


def _explain_served(results: Results) -> str:
    eager = results["eager"]
    if eager["status"] != "measured":
        return eager["note"]
    n, d = eager["iterations"], results["derived"]
    torch_total = next(c for c in eager["cases"] if c["iterations"] == n)["stages"]["total"]["p50_ms"]
    if eager["served"] is None:
        return (f"The served bundle is the float32 one: its figure is the float32 line's "
                f"({torch_total:.2f} ms eager against {torch_total / d['eager_vs_served_total']:.2f} ms).")
    text = (f"p50 end to end with {n} iterations, timed interleaved with the float32 line's runs: eager float32 "
            f"torch {torch_total:.2f} ms, the served int8 bundle at the service's thread count "
            f"{eager['served']['stages']['total']['p50_ms']:.2f} ms")
    int8 = _int8_shift(results)
    if int8 is not None:
        text += f". Accuracy cost of int8 over float32: the pose moves by {int8} (each bundle's test-split " \
                "figures: its manifest's metrics)"
    return text + "."


def _http_overhead(upload: str) -> Callable[[Results], float | None]:
    return lambda results: results["derived"]["http_overhead_p50_ms"].get(upload)


def _explain_http(upload: str) -> Callable[[Results], str]:
    def explain(results: Results) -> str:
        h = results["http"]
        if upload not in h["paired"]:
            return f"no {upload} upload was measured"
        paired, info = h["paired"][upload], h["uploads"][upload]
        p50 = {key: paired[key]["p50_ms"] for key in ("http", "in_process", "server_total", "decode",
                                                      "outside_pipeline", "healthz")}
        return (f"{paired['repeats']} pairs, alternating one request (concurrency 1) and one in-process run from the "
                f"same image decoded: client p50 {p50['http']:.2f} ms against the in-process pipeline's "
                f"{p50['in_process']:.2f} ms ({h['iterations']} iterations). In p50s the difference is about: "
                f"decoding the {info['bytes'] / 1e3:.0f} kB {info['size'][0]}x{info['size'][1]} {info['media_type']} "
                f"upload, {p50['decode']:.2f} ms; the server's pipeline against the benchmark process's, "
                f"{p50['server_total'] - p50['decode'] - p50['in_process']:+.2f} ms; and {p50['outside_pipeline']:.2f} "
                f"ms outside the pipeline: loopback TCP, uvicorn and FastAPI routing, reading the body, the "
                f"worker-thread hand-off and the JSON answer, with the client on the same cores. A bare GET /healthz "
                f"round trip (no body, no worker thread) takes {p50['healthz']:.2f} ms p50 here: the floor of this "
                f"HTTP stack and client on this machine.")

    return explain


def _rss_growth_mb(results: Results) -> float | None:
    growth = results["derived"].get("soak_rss_growth_bytes")
    return None if growth is None else megabytes(growth)


def _explain_rss_growth(results: Results) -> str:
    soak = results["http"]["soak"]
    start, end = next((p[1], p[2]) for p in results["http"]["phases"] if p[0] == "soak")
    inside = [rss for t, rss in results["http"]["rss_samples"] if start <= t <= end]
    return (f"{soak['elapsed_s']:.0f} s at concurrency {soak['concurrency']} after the other levels: {soak['ok']} "
            f"answers ({soak['throughput_per_s']:.1f}/s), {soak['overloaded_503']} 503s; RSS sampled "
            f"{len(inside)} times, {megabytes(min(inside)):.0f}-{megabytes(max(inside)):.0f} MB. Growth = median of "
            f"the last fifth of the samples minus median of the first fifth.")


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
    Target("iteration_vs_apr", "every refinement iteration costs at most 3 % of the APR stage's median "
           "(with 3 iterations)", 0.03, "x APR p50", "lower", _iteration_ratio, _explain_iteration),
    Target("apr3_vs_apr", "APR + 3 iterations at most 1.15x APR alone, end to end (p50)", 1.15, "x", "lower",
           _e2e_ratio, _explain_e2e),
    Target("served_vs_eager", "the served pipeline (the benchmarked bundle, int8 or float32) at least 2x faster "
           "than eager PyTorch on the float32 pipeline (p50)", 2.0, "x", "higher", _served_ratio, _explain_served),
    Target("ort_vs_eager", "float32 onnxruntime at least 2x faster than eager PyTorch on the same float32 pipeline "
           "(p50), reported beside the served line", 2.0, "x", "higher", _eager_ratio, _explain_eager),
    Target("http_overhead_png", "HTTP overhead at most 2 ms at p50 for a PNG (HTTP p50 minus in-process p50 from "
           "the same decoded image, concurrency 1)", 2.0, "ms", "lower", _http_overhead("png"), _explain_http("png")),
    Target("http_overhead_jpeg", "HTTP overhead at most 2 ms at p50 for a 320x240 JPEG (same measure)", 2.0, "ms",
           "lower", _http_overhead("jpeg"), _explain_http("jpeg")),
    Target("service_rss", "service RSS at most 400 MB (peak under load)", 400.0, "MB", "lower", _rss_mb,
           _explain_rss),
    Target("service_rss_growth", "no RSS growth over the soak at concurrency 8 (at most 5 MB, allocator noise)", 5.0,
           "MB", "lower", _rss_growth_mb, _explain_rss_growth),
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
