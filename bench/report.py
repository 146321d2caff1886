"""Writing one benchmark's results: bench.json (everything), bench.md (tables) and PNG plots.

Every number in the markdown is read from the results dict, which ``bench.measure`` filled in
this run; ``write_report`` can also re-render a saved bench.json. Plots need matplotlib (the synth
extra); without it the markdown says so and links none.
"""

from __future__ import annotations

import importlib.util
import io
import json
import sys
from pathlib import Path
from typing import Any

from larpose.fsio import atomic_write_bytes, atomic_write_json, atomic_write_text
from larpose.report.markdown import megabytes, table


def write_or_print_json(out: Path | None, result: Any) -> None:
    """A benchmark's JSON result: written atomically to `out`, or printed when no file is named."""
    if out is not None:
        atomic_write_json(out, result)
    else:
        json.dump(result, sys.stdout, indent=1)
        print()


Results = dict[str, Any]
PLOTS = ("stage_latency.png", "batch_throughput.png", "http_load.png", "service_rss.png")


def _f(value: float | None, digits: int = 2) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def _mb(n_bytes: float | None) -> str:
    return "–" if n_bytes is None else f"{megabytes(n_bytes):.1f}"


def _p(case: dict[str, Any], stage: str, q: str = "p50_ms") -> float | None:
    stats = case["stages"].get(stage)
    return None if stats is None else stats[q]


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return [*table(header, rows), ""]


def _machine(results: Results) -> list[str]:
    m, c = results["machine"], results["config"]
    v = m["versions"]
    start, end = m["load_average"], m.get("load_average_end", {})
    return ["## Machine", "", *_table(["", ""], [
        ["CPU", f"{m['cpu_model']}, {m['physical_cores']} physical / {m['logical_cores']} logical cores"],
        ["Memory", f"{m['memory_bytes'] / 2**30:.1f} GiB"],
        ["OS / Python", f"{m['platform']} / {m['python']}"],
        ["Versions", ", ".join(f"{k} {val}" for k, val in v.items() if val)],
        ["Threads", f"onnxruntime intra-op {c['threads']} per session, inter-op 1, sequential, spinning off "
                    "(the service's options); both engines also at 1 thread against eager torch"],
        ["Load average", f"{_f(start['1m'])} at the start, {_f(end.get('1m'))} at the end (1 min): other work "
                         "sharing these cores shows up in the percentiles"],
        ["Counts", f"{c['repeats']} timed runs per case after {c['warmup']} warm-up runs; HTTP levels of "
                   f"{c['duration_s']:g} s or {c['max_requests']} requests"],
    ])]


def _targets(results: Results) -> list[str]:
    rows = []
    for t in results["targets"]:
        verdict = "not measured" if t["met"] is None else ("**met**" if t["met"] else "**missed**")
        sign = "≤" if t["better"] == "lower" else "≥"
        rows.append([t["statement"], f"{_f(t['measured'], 3)} {t['unit']}", f"{sign} {t['limit']:g} {t['unit']}",
                     verdict])
    lines = ["## Targets", "", *_table(["Target", "Measured", "Limit", "Result"], rows)]
    for t in results["targets"]:
        label = "What limits it" if t["met"] is False else "How measured"
        lines.append(f"- **{t['id']}** — {label}: {t['explanation']}")
    return [*lines, ""]


def _in_process(results: Results) -> list[str]:
    ip, d = results["in_process"], results["derived"]
    rows = []
    for name, label in (("encode_once", "encode once (service)"), ("single_steps", "encode once, refine_step only"),
                        ("naive", "naive (re-encode)")):
        for case in ip[name]:
            encode = _p(case, "reencode_sum") if name == "naive" else _p(case, "image_encode")
            rows.append([label, str(case["iterations"]), _f(_p(case, "preprocess")), _f(_p(case, "apr")),
                         _f(encode), _f(_p(case, "refine_step_sum")), _f(_p(case, "total")),
                         _f(_p(case, "total", "p90_ms")), _f(_p(case, "total", "p99_ms")),
                         _f(case["throughput_per_s"], 1)])
    lines = ["## In-process pipeline (onnxruntime, batch 1)", "",
             f"Image `{results['config']['image']}`; ms, p50 per stage unless stated. 'encode' is the image "
             "encoder of a 'paper' bundle (once) or, in the naive pipeline, the re-encoding before every "
             "iteration (sum); 'refine' is the time of all refinement steps"
             + (f" (the service runs {ip['unrolled_iterations']} steps per call of refine_unrolled while that many "
                "remain; 'refine_step only' is the same Localizer with one refine_step call per step)"
                if ip["unrolled_iterations"] else "") + ".", "",
             *_table(["pipeline", "iterations", "preprocess", "APR", "encode", "refine", "total p50", "total p90",
                      "total p99", "runs/s"], rows)]
    stage_rows = []
    for case in ip["encode_once"]:
        for stage in ("preprocess", "apr", "image_encode", "refine_step", "total"):
            if stage in case["stages"]:
                s = case["stages"][stage]
                stage_rows.append([str(case["iterations"]), stage, _f(s["p50_ms"]), _f(s["p90_ms"]), _f(s["p99_ms"]),
                                   _f(s["mean_ms"]), _f(s["std_ms"]), str(s["count"])])
    lines += ["Per stage, encode-once pipeline (refine_step pools every iteration's run):", "",
              *_table(["iterations", "stage", "p50", "p90", "p99", "mean", "std", "n"], stage_rows)]
    n = d["iteration_cases"]
    it_rows = [[str(k + 1), _f(once_ms), _f(ratio, 3), _f(naive_ms), _f(naive_ratio, 2)]
               for k, (once_ms, ratio, naive_ms, naive_ratio) in enumerate(zip(
                   d["encode_once_iteration_p50_ms"], d["encode_once_iteration_vs_apr"],
                   d["naive_iteration_p50_ms"], d["naive_iteration_vs_apr"]))]
    lines += [f"Cost of each iteration with {n} iterations, as a ratio of the APR stage's p50 "
              f"({_f(d['encode_once_apr_p50_ms'])} ms encode-once run, {_f(d['naive_apr_p50_ms'])} ms naive run):", "",
              *_table(["iteration", "encode once ms", "÷ APR", "naive ms", "÷ APR"], it_rows),
              "End to end, p50 total ÷ p50 total of APR alone: encode once "
              + ", ".join(f"{k} it {_f(v)}x" for k, v in d["encode_once_total_vs_apr_only"].items())
              + "; naive " + ", ".join(f"{k} it {_f(v)}x" for k, v in d["naive_total_vs_apr_only"].items()) + ".", "",
              f"Both pipelines give the same pose: max |Δ| over the 7 pose values after {ip['parity_iterations']} "
              f"iterations {ip['naive_vs_encode_once_max_abs']:.2e}"
              + ("" if ip["single_steps_vs_encode_once_max_abs"] is None else
                 f"; fused against one call per step {ip['single_steps_vs_encode_once_max_abs']:.2e}") + ".", ""]
    return lines


def _paper(results: Results) -> list[str]:
    d, p, b = results["derived"], results["paper"], results["bundle"]
    graphs = " + ".join(f"{name} {_mb(size)}" for name, size in b["graph_bytes"].items())
    naive_it = d["naive_iteration_p50_ms"]
    once_it = d["encode_once_iteration_p50_ms"]
    header = ["", f"paper ({p['hardware']})", f"this run (CPU, {b['visual_encoder']} bundle)"]
    return ["## Against the paper", "", *_table(header, [
        ["one refinement iteration", f"≈ {p['refine_iteration_ms']:g} ms (image encoded again)",
         f"{_f(max(once_it) if once_it else None)} ms encode once (worst iteration p50); "
         f"{_f(max(naive_it) if naive_it else None)} ms naive"],
        ["model size", f"{p['model_size_mb']:g} MB", f"{_f(d['models_mb'], 1)} MB of graphs ({graphs} MB), "
                                                    f"{_f(d['models_vs_paper_size'], 2)}x the paper's"],
    ]), f"Source: {p['source']}. Different hardware: compare the shape (per-iteration cost against the APR), "
        "not the milliseconds.", ""]


def _batch(results: Results) -> list[str]:
    rows = [[str(c["batch"]), str(c["repeats"]), _f(_p(c, "total")), _f(_p(c, "total") / c["batch"]),
             _f(_p(c, "refine_step")), _f(c["throughput_per_s"], 1)] for c in results["batch"]]
    n = results["batch"][0]["iterations"] if results["batch"] else 0
    return ["## Batch throughput (onnxruntime, graphs only)", "",
            f"Preprocessed sample images, APR + {n} iterations, one batch per run (dynamic batch dimension).", "",
            *_table(["batch", "runs", "batch p50 ms", "per image ms", "refine_step p50 ms", "images/s"], rows)]


def _threads(results: Results) -> list[str]:
    sweep = results.get("threads")
    if sweep is None:  # a run from before the sweep existed
        return []
    by = {(c["threads"], c["pipeline"], c["iterations"]): c for c in sweep["cases"]}
    counts = sorted({c["threads"] for c in sweep["cases"]})
    n = max(c["iterations"] for c in sweep["cases"])
    batch = sweep["batch"]
    rows = [[f"{t}{' (service)' if t == sweep['service_threads'] else ''}", _f(_p(by[(t, "served", 0)], "total")),
             _f(_p(by[(t, "served", n)], "total")), _f(_p(by[(t, "batched", n)], "total") / batch),
             _f(by[(t, "batched", n)]["throughput_per_s"], 1)] for t in counts]
    return ["## The served bundle by intra-op threads", "",
            f"The benchmarked bundle with each thread count per session, all timed in the same shuffled rounds "
            f"({sweep['cases'][0]['repeats']}): batch 1 end to end (preprocess through the last iteration) with "
            f"the APR alone and with {n} iterations, and batches of {batch} preprocessed images (graphs only, "
            f"APR + {n} iterations). The service's count is physical cores // workers - 1 (at least 1), or "
            "LARPOSE_THREADS.", "",
            *_table(["threads", "APR only p50 ms", f"APR + {n} p50 ms", f"batch {batch}: per image ms",
                     "images/s"], rows)]


def _http(results: Results) -> list[str]:
    h, d = results["http"], results["derived"]
    s = h["server"]
    rows = []
    for lv in h["levels"]:
        lat = lv["latency"] or {}
        errors = ", ".join(f"{k}: {v}" for k, v in lv["other_errors"].items()) or "0"
        rows.append([str(lv["concurrency"]), str(lv["requests"]), str(lv["ok"]), str(lv["overloaded_503"]), errors,
                     _f(lv["throughput_per_s"], 1), _f(lat.get("p50_ms")), _f(lat.get("p90_ms")), _f(lat.get("p99_ms")),
                     _f((lv["server_total"] or {}).get("p50_ms")), _f((lv["outside_pipeline"] or {}).get("p50_ms"))])
    return ["## Over HTTP (`larpose serve` on 127.0.0.1)", "",
            f"1 worker, {s['threads']} onnxruntime threads, inference concurrency {s['inference_concurrency']}, "
            f"{s['max_queued']} queued at most (more answer 503 at once); "
            f"POST /v1/localize?iterations={h['iterations']} "
            f"with `{h['image']['file']}` ({h['image']['bytes']} bytes, {h['image']['media_type']}) as the body. "
            "Closed loop: each client sends its next request when the answer arrives (after a 503 it pauses 10 ms). "
            f"The server took {_f(h['startup_s'], 1)} s from spawn to ready.", "",
            *_table(["concurrency", "requests", "200", "503", "other errors", "answers/s", "p50 ms", "p90 ms", "p99 ms",
                     "server p50 ms", "outside pipeline p50 ms"], rows),
            "'server' is the answer's own timing (decode through the last iteration); 'outside pipeline' is client "
            "latency minus it, which above one client includes the wait for the inference slot.", "",
            f"HTTP overhead, measured apart: {h['paired'][next(iter(h['paired']))]['repeats']} pairs of one request "
            "(synchronous client, concurrency 1) and one run of the benchmark process's own Localizer on the same "
            "image decoded, alternating, so drifting background load falls on both; per upload: "
            + ", ".join(f"{name} {u['bytes']} bytes {u['size'][0]}x{u['size'][1]}" for name, u in h["uploads"].items())
            + f" (the JPEG is the PNG sample re-encoded at quality {h['uploads']['jpeg']['quality']}).", "",
            *_table(["", *(f"{name} p50 ms" for name in h["paired"]), *(f"{name} p90 ms" for name in h["paired"])], [
                [label, *(_f(p[key]["p50_ms"]) for p in h["paired"].values()),
                 *(_f(p[key]["p90_ms"]) for p in h["paired"].values())]
                for key, label in (("http", "HTTP, client side"), ("in_process", "in process (Localizer total)"),
                                   ("server_total", "server's own timing (with decode)"), ("decode", "decode"),
                                   ("outside_pipeline", "outside the pipeline (client − server)"),
                                   ("healthz", "GET /healthz round trip (HTTP floor)"))]),
            "HTTP overhead (HTTP p50 − in-process p50): "
            + ", ".join(f"{name} **{_f(v)} ms** (of which decoding {_f(d['decode_p50_ms'][name])} ms)"
                        for name, v in d["http_overhead_p50_ms"].items()) + ".", "",
            f"Soak: concurrency {h['soak']['concurrency']} for {_f(h['soak']['elapsed_s'], 0)} s, {h['soak']['ok']} "
            f"answers ({_f(h['soak']['throughput_per_s'], 1)}/s), {h['soak']['overloaded_503']} 503s, p50 "
            f"{_f((h['soak']['latency'] or {}).get('p50_ms'))} ms; RSS growth over it "
            f"{_f(d['soak_rss_growth_bytes'] / 1e6)} MB.", ""]


def _memory(results: Results) -> list[str]:
    h, load, b = results["http"], results["load"], results["bundle"]
    return ["## Memory and size", "", *_table(["", "MB"], [
        ["service RSS once ready (before load)", _mb(h["ready_rss_bytes"])],
        ["service RSS peak, sampled every "
         f"{results['config']['rss_interval_s'] * 1e3:.0f} ms through the load test", _mb(h["sampled_peak_rss_bytes"])],
        ["service RSS high-water mark it reports itself (getrusage, start-up included)",
         _mb(h["reported_peak_rss_bytes"])],
        ["RSS added by loading the bundle's sessions (in the benchmark process)",
         _mb(load["rss_after_bytes"] - load["rss_before_bytes"])],
        ["bundle graphs on disk", _mb(b["models_bytes"])],
        ["bundle on disk, with samples and manifest", _mb(b["total_bytes"])],
        ["the paper's model", f"{results['paper']['model_size_mb']:g}"],
    ])]


def _int8(results: Results) -> list[str]:
    q = results["int8"]
    lines = ["## int8 against float32", ""]
    if q["status"] != "measured":
        return [*lines, f"Skipped: {q['note']}.", ""]
    once = {c["iterations"]: c for c in q["fp32_cases"]}
    rows = []
    for case in q["cases"]:
        fp = once[case["iterations"]]
        for stage in ("apr", "image_encode", "refine_step", "total"):
            if stage in case["stages"]:
                rows.append([str(case["iterations"]), stage, _f(_p(fp, stage)), _f(_p(case, stage)),
                             _f(_p(case, stage) / _p(fp, stage))])
    dev = q["deviation_from_fp32"]
    err = q["sample_median_error"]
    served = "int8" if results["bundle"]["quantized"] else "float32"
    return [*lines, f"float32 bundle `{q['fp32_bundle']['bundle_id']}` ({_mb(q['fp32_bundle']['models_bytes'])} MB of "
                    f"graphs), int8 bundle `{q['int8_bundle']['bundle_id']}` "
                    f"({_mb(q['int8_bundle']['models_bytes'])} MB); "
                    f"the benchmarked bundle is the {served} one, the other was {q['source']}.", "",
            "Timed interleaved (float32 and int8 runs alternate).", "",
            *_table(["iterations", "stage", "float32 p50 ms", "int8 p50 ms", "int8 ÷ float32"], rows),
            f"Pose of the int8 bundle against float32 after {q['iterations']} iterations, over the "
            f"{len(dev)} bundle samples: at most {max(x['position_m'] for x in dev):.4f} m and "
            f"{max(x['orientation_deg'] for x in dev):.3f}°. Median error to the samples' ground truth: float32 "
            f"{err['fp32']['position_m']:.3f} m / {err['fp32']['orientation_deg']:.2f}°, int8 "
            f"{err['int8']['position_m']:.3f} m / {err['int8']['orientation_deg']:.2f}° "
            f"({err['fp32']['count']} images: "
            "a sanity check, not an evaluation).", ""]


def _eager(results: Results) -> list[str]:
    e = results["eager"]
    lines = ["## Eager PyTorch against onnxruntime", ""]
    if e["status"] != "measured":
        return [*lines, f"Skipped: {e['note']}.", ""]
    n = e["iterations"]
    sweep = {(r["pipeline"], r["threads"]): r for r in e["thread_sweep"]}
    sweep_rows = [[str(t), _f(_p(sweep[("eager", t)], "total")), _f(_p(sweep[("onnxruntime", t)], "total")),
                   _f(_p(sweep[("eager", t)], "total") / _p(sweep[("onnxruntime", t)], "total"))]
                  for t in sorted({t for _, t in sweep})]
    once = {c["iterations"]: c for c in e["ort_cases"]}
    rows = []
    for case in e["cases"]:
        ort_case = once[case["iterations"]]
        for stage in ("preprocess", "apr", "image_encode", "refine_step", "total"):
            if stage in case["stages"] and stage in ort_case["stages"]:
                rows.append(["encode once", str(case["iterations"]), stage, _f(_p(case, stage)),
                             _f(_p(ort_case, stage)), _f(_p(case, stage) / _p(ort_case, stage))])
    for stage in ("reencode_sum", "total"):
        rows.append(["naive (re-encode)", str(n), stage, _f(_p(e["naive"], stage)), _f(_p(e["ort_naive"], stage)),
                     _f(_p(e["naive"], stage) / _p(e["ort_naive"], stage))])
    if e["served"] is not None:
        torch_n = next(c for c in e["cases"] if c["iterations"] == n)
        rows.append(["encode once, served int8 bundle", str(n), "total", _f(_p(torch_n, "total")),
                     _f(_p(e["served"], "total")), _f(results["derived"]["eager_vs_served_total"])])
    parity = e["parity_max_abs"]
    return [*lines, f"Checkpoints of `{e['run_dir']}`, run by torch in eager mode (the wrappers that were exported, in "
                    f"the service's encode-once flow and in the naive flow), against the float32 bundle "
                    f"`{e['onnxruntime_bundle']}` under onnxruntime; same preprocessing, "
                    f"{e['thread_sweep'][0]['repeats']} interleaved rounds per table. p50 end to end with {n} "
                    "iterations by intra-op threads:", "",
            *_table(["threads", "eager torch ms", "onnxruntime ms", "torch ÷ onnxruntime"], sweep_rows),
            f"Each engine at its faster count below: torch {e['threads']}, onnxruntime {e['onnxruntime_threads']} "
            "thread(s) (the served int8 row: the service's own count).", "",
            *_table(["pipeline", "iterations", "stage", "eager torch p50 ms", "onnxruntime p50 ms",
                     "torch ÷ onnxruntime"], rows),
            f"Same models: max |Δ pose| torch against onnxruntime after {n} iterations {parity['encode_once']:.2e} "
            f"(encode once), {parity['naive']:.2e} (naive)"
            + ("" if max(parity.values()) < 1e-3 else " — large: the run is probably not the one this bundle was "
               "exported from") + ".", ""]


def _matching(results: Results) -> list[str]:
    m = results.get("matching", {"status": "skipped", "note": "not measured (a report of an earlier run)"})
    lines = ["## Matching against the reference views", ""]
    if "cases" not in m:
        return [*lines, f"Skipped: {m['note']}.", ""]
    graphs, matched = (next(c for c in m["cases"] if c["pipeline"] == name) for name in ("graphs", "matched"))
    samples = m["samples"]
    taken = [s for s in samples if s["accepted"]]
    rows = [[s["image"], "yes" if s["accepted"] else "no", str(s["inliers"]), _f(s["position_error_m"], 3),
             _f(s["orientation_error_deg"])] for s in samples]
    return [*lines, f"`{m['reference_views']}` ({_mb(m['reference_views_bytes'])} MB). The Localizer with and "
                    f"without matching, {m['iterations']} iterations, cycling over the {len(samples)} sample images, "
                    f"{graphs['repeats']} interleaved rounds: p50 end to end {_f(_p(graphs, 'total'))} ms without, "
                    f"{_f(_p(matched, 'total'))} ms with (the match stage {_f(_p(matched, 'match'))} ms p50, "
                    f"{_f(_p(matched, 'match', 'p90_ms'))} ms p90). PnP taken for {len(taken)} of {len(samples)} "
                    "samples:", "",
            *_table(["sample", "taken", "inliers", "position error m", "orientation error deg"], rows)]


def _plots_section(written: list[str]) -> list[str]:
    if not written:
        return ["## Plots", "", "matplotlib is not installed (the synth extra): no plots.", ""]
    return ["## Plots", "", *(f"![{name[:-4]}]({name})" for name in written), ""]


def render_markdown(results: Results, plots: list[str]) -> str:
    b = results["bundle"]
    head = [
        "# larpose benchmark", "",
        f"Written by `larpose bench` at {results['created_utc']} in {results['elapsed_s']:.0f} s. Bundle "
        f"`{b['bundle_id']}` ({b['visual_encoder']} visual encoder, {b['scenes']} scenes, crop {b['crop_size']}, "
        f"{'int8' if b['quantized'] else 'float32'}, default {b['default_iterations']} iterations). "
        "All figures are from this one run; latencies are wall-clock milliseconds.", "",
    ]
    sections = [_targets(results), _machine(results), _in_process(results), _paper(results), _batch(results),
                _threads(results), _http(results), _memory(results), _int8(results), _eager(results), _matching(results),
                _plots_section(plots)]
    return "\n".join(head + [line for section in sections for line in section])


def _save(fig, path: Path) -> None:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110, bbox_inches="tight", metadata={"Software": None})
    atomic_write_bytes(path, buffer.getvalue())


def _plot_stages(results: Results, path: Path) -> None:
    from matplotlib.figure import Figure

    ip = results["in_process"]
    parts = (("preprocess", "preprocess"), ("apr", "APR"), ("image_encode", "image encoder"),
             ("reencode_sum", "re-encode (naive)"), ("refine_step_sum", "refine steps"))
    fig = Figure(figsize=(8, 4.2))
    ax = fig.add_subplot()
    labels, x, legend = [], 0.0, set()
    for once, naive in zip(ip["encode_once"], ip["naive"]):
        for case, name in ((once, "once"), (naive, "naive")):
            bottom = 0.0
            for k, (stage, label) in enumerate(parts):
                value = _p(case, stage) or 0.0
                shown = value > 0 and label not in legend
                legend |= {label} if shown else set()
                ax.bar(x, value, bottom=bottom, color=f"C{k}", label=label if shown else None, width=0.8)
                bottom += value
            labels.append((x, f"{case['iterations']} it\n{name}"))
            x += 1.0
        x += 0.6
    ax.set_xticks([p for p, _ in labels], [t for _, t in labels], fontsize=8)
    ax.set_ylabel("p50 per stage, ms (stacked)")
    ax.set_title("Pipeline latency by refinement iterations: encode once vs re-encode every iteration")
    ax.legend(fontsize=8)
    _save(fig, path)


def _plot_batch(results: Results, path: Path) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5, 3.5))
    ax = fig.add_subplot()
    positions = list(range(len(results["batch"])))
    ax.bar(positions, [c["throughput_per_s"] for c in results["batch"]], color="C0")
    ax.set_xticks(positions, [str(c["batch"]) for c in results["batch"]])
    ax.set_xlabel("batch size")
    ax.set_ylabel("images / s")
    ax.set_title(f"Graph throughput, APR + {results['batch'][0]['iterations']} iterations")
    _save(fig, path)


def _plot_http(results: Results, path: Path) -> None:
    from matplotlib.figure import Figure

    levels = results["http"]["levels"]
    conc = [lv["concurrency"] for lv in levels]
    fig = Figure(figsize=(9, 3.6))
    ax1, ax2 = fig.subplots(1, 2)
    positions = list(range(len(levels)))
    ax1.bar(positions, [lv["throughput_per_s"] for lv in levels], color="C0", label="200 answers/s")
    ax1.bar(positions, [lv["overloaded_503"] / lv["elapsed_s"] for lv in levels],
            bottom=[lv["throughput_per_s"] for lv in levels], color="C3", label="503 answers/s")
    ax1.set_xticks(positions, [str(c) for c in conc])
    ax1.set_xlabel("concurrent clients")
    ax1.set_ylabel("answers / s")
    ax1.legend(fontsize=8)
    for q, style in (("p50_ms", "o-"), ("p90_ms", "s--"), ("p99_ms", "^:")):
        ax2.plot(conc, [(lv["latency"] or {}).get(q, float("nan")) for lv in levels], style, label=q[:3])
    ax2.set_xscale("log", base=2)
    ax2.set_xticks(conc, [str(c) for c in conc])
    ax2.set_xlabel("concurrent clients")
    ax2.set_ylabel("latency of 200 answers, ms")
    ax2.legend(fontsize=8)
    fig.suptitle("larpose serve on loopback, closed-loop load")
    _save(fig, path)


def _plot_rss(results: Results, path: Path) -> None:
    from matplotlib.figure import Figure

    h = results["http"]
    fig = Figure(figsize=(8, 3.4))
    ax = fig.add_subplot()
    t = [s[0] for s in h["rss_samples"]]
    ax.plot(t, [megabytes(s[1]) for s in h["rss_samples"]], color="C0", label="RSS")
    for k, (label, start, end) in enumerate(h["phases"]):
        ax.axvspan(start, end, color=f"C{k % 10}", alpha=0.12)
        ax.text((start + end) / 2, 0.02, label, transform=ax.get_xaxis_transform(), ha="center", fontsize=8)
    if h["reported_peak_rss_bytes"] is not None:
        ax.axhline(megabytes(h["reported_peak_rss_bytes"]), color="C1", linestyle=":", label="reported high-water mark")
    limit = next((t["limit"] for t in results["targets"] if t["id"] == "service_rss"), None)
    if limit is not None:
        ax.axhline(limit, color="C3", linestyle="--", label=f"target {limit:g} MB")
    ax.set_ylim(bottom=0)
    ax.set_xlabel("seconds")
    ax.set_ylabel("MB")
    ax.set_title("larpose serve resident memory during the load test")
    ax.legend(fontsize=8, loc="center right")
    _save(fig, path)


def write_report(results: Results, out_dir: str | Path) -> Path:
    """bench.json, the PNGs (with matplotlib) and bench.md into `out_dir`; returns `out_dir`."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out_dir / "bench.json", results)
    written = []
    if importlib.util.find_spec("matplotlib") is not None:
        for name, plot in zip(PLOTS, (_plot_stages, _plot_batch, _plot_http, _plot_rss)):
            plot(results, out_dir / name)
            written.append(name)
    atomic_write_text(out_dir / "bench.md", render_markdown(results, written))
    return out_dir
