"""The report's sections: each renders markdown lines (and its findings) from the results."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import PurePath

import numpy as np

from larpose.report.figures import CDF_LIMITS, cdf_figure, data_efficiency_figure, read_frame_errors, scale_limits
from larpose.report.findings import (
    Finding,
    both_directions,
    change_pair,
    change_pct,
    changes,
    ours,
    paper,
    pct,
    same_direction,
)
from larpose.report.markdown import megabytes, seconds, table
from larpose.report.paper import PAPER, README_SOURCE
from larpose.report.results import APR_METHOD, RUNS_DIR, Results, baseline_headline, mean_of_medians, refined_method

ABLATIONS = {
    "encoder": ("Visual encoder of the RPR", ("shared", "paper")),
    "pairs": ("Training pairs of the RPR", ("camnet", "perturbed", "both")),
    "pae_input": ("What the PAE reads in distillation", ("ground_truth", "apr_estimate")),
}
BASELINE_ROWS = (("chance", "baseline: chance (training centroid)"),
                 ("retrieval_top1", "baseline: retrieval, top-1"),
                 ("retrieval_topk", "baseline: retrieval, top-5 average"),
                 ("oracle", "baseline: oracle nearest training view"))
"""The rows of larpose.metrics.BASELINES in the report."""


def missing(section: str) -> list[str]:
    return [f"_Not run yet: `larpose reproduce --data DIR --out OUT --only {section}`._", ""]


def opening(results: Results, section: str, title: str, intro: str = "") -> tuple[list[str], dict | None]:
    """A section's heading (and intro paragraph) and its main result; without one, the lines say so."""
    lines = [f"## {title}", ""] + ([intro, ""] if intro else [])
    result = results.row(section, "main")
    return (lines + missing(section) if result is None else lines), result


def machine(invocation: dict) -> str:
    m = invocation["machine"]
    return ", ".join(filter(None, (m["platform"], m.get("cpu_model"), f"{m['cpus']} CPUs",
                                   f"{m['torch_threads']} torch threads")))


def by_invocation(invocations: list[dict], describe: Callable[[dict], str]) -> str:
    """`describe` of the invocations; where they differ, each value with the invocations (1-based) it holds for."""
    numbers: dict[str, list[int]] = {}
    for i, invocation in enumerate(invocations, 1):
        numbers.setdefault(describe(invocation), []).append(i)
    if len(numbers) == 1:
        return next(iter(numbers))
    return "; ".join(f"{value} ({'invocations' if len(ids) > 1 else 'invocation'} {spans(ids)})"
                     for value, ids in numbers.items())


def spans(numbers: list[int]) -> str:
    """Ascending integers as runs: [1, 2, 3, 5] -> "1-3, 5"."""
    runs: list[list[int]] = []
    for n in numbers:
        if runs and n == runs[-1][-1] + 1:
            runs[-1].append(n)
        else:
            runs.append([n])
    return ", ".join(str(r[0]) if len(r) == 1 else f"{r[0]}-{r[-1]}" for r in runs)


def setup_section(results: Results) -> list[str]:
    lines = ["## Setup", ""]
    if results.invocations:
        last = results.invocations[-1]
        data = last["dataset"]
        lines += [
            f"- Dataset: `{PurePath(data['dir']).name}`: {len(data['scenes'])} scenes ({', '.join(data['scenes'])}), "
            f"{data['train_frames']} training and {data['test_frames']} test frames; labels hash "
            + by_invocation(results.invocations, lambda inv: f"`{inv['dataset']['hash']}`") + ".",
            f"- Profile `{last['profile']}`, {last['iterations']} refinement iterations, "
            + (f"seeds 0..{last['seeds'] - 1}" if last["seeds"] > 1 else "seed 0") + " for Table 2.",
            "- Machine: " + by_invocation(results.invocations, machine) + "; versions "
            + ", ".join(f"{k} {v}" for k, v in last["versions"].items()) + ".",
            "",
            "Commands that produced these results (OUT/runs/invocations.json):",
            "",
        ]
        lines += table(["command", "started (UTC)", "finished (UTC)", "wall"],
                       [[f"`{inv['command']}`", inv["started_utc"], inv.get("finished_utc", "-"),
                         seconds(inv.get("wall_seconds"))] for inv in results.invocations])
        lines.append("")
    base = results.row("table3", "main") or next(iter(results.runs.values()), None)
    if base is not None:
        p = base["profile_config"]
        rpr_steps = p["rpr"]["optim"]["max_steps_per_epoch"]
        lines += [
            f"Base recipe (`{base['profile']}`): input {p['image']['crop']} px crop of {p['image']['resize']} px; "
            f"APR {p['apr']['layers']} encoder/decoder layers, {p['apr']['optim']['epochs']} epochs of batch "
            f"{p['apr']['optim']['batch_size']}; PAE {p['pae']['optim']['epochs']} epochs, reading "
            f"`{p['pae']['pae_input']}`; RPR {p['rpr']['model']['num_layers']} layers, "
            f"`{p['rpr']['model']['visual_encoder']}` visual encoder, `{p['rpr']['pairs']}` pairs, "
            f"{p['rpr']['optim']['epochs']} epochs of " + (f"at most {rpr_steps} steps of " if rpr_steps else "batch ")
            + f"{p['rpr']['optim']['batch_size']}"
            + (f", {unrolled} unrolled steps a pair." if (unrolled := p["rpr"].get("unrolled_steps", 1)) > 1 else "."),
            "",
        ]
    rows = []
    for name, r in results.runs.items():
        e = r["experiment"]
        stage_s = ", ".join(f"{k} {seconds(v['seconds'])}" for k, v in r["stages"].items())
        rows.append([f"`{name}`", e["description"], "all" if e["subset"] is None else f"{e['subset']:.0%}",
                     e["seed"], ", ".join(f"{k}={v}" for k, v in e["overrides"].items()) or "-",
                     f"{', '.join(e['reused'])} from `{e['reuse']}`" if e["reuse"] else "-",
                     stage_s or "-", seconds(r.get("eval", {}).get("seconds")), seconds(r["wall_seconds"]),
                     r["finished_utc"]])
    if rows:
        lines += ["Experiments (OUT/runs/<name>/results.json; durations are this machine's):", ""]
        lines += table(["run", "what", "training frames", "seed", "overrides", "reused", "training",
                        "eval", "wall", "finished (UTC)"], rows)
        lines.append("")
    return lines


def table1_section(results: Results) -> tuple[list[str], list[Finding]]:
    lines, result = opening(
        results, "table1", "Table 1: image-based vs PAE-based relative pose regression",
        "Both regress the relative pose from the query to the training frame whose pose is nearest the APR "
        "estimate, once (the paper's protocol). Ours use an EfficientNet-Lite0 backbone; mean over scenes "
        "of the per-scene median errors (the paper's Table 1 reports medians on 7Scenes).")
    if result is None:
        return lines, []
    image, pae, apr = (baseline_headline(result, m) for m in ("image_rpr", "concat_pae_rpr", "apr"))
    rows = [["Lite0 (ours)", ours(image), ours(pae), ours(apr)]]
    rows += [[f"{k} (paper)", paper(v[0]), paper(v[1]), "0.18 m / 7.28° (MS-Transformer)"]
             for k, v in PAPER["table1"].items()]
    lines += table(["visual encoder", "image-based", "PAE-based", "APR alone"], rows) + [""]
    ours_change = change_pair(pae, image)
    paper_image, paper_pae = PAPER["table1"]["EfficientNet-B0"]
    paper_change = change_pair(paper_pae, paper_image)
    findings = [
        Finding("Table 1", f"PAE-based vs image-based RPR, position: {pct(ours_change[0])} "
                f"(paper, EfficientNet-B0: {pct(paper_change[0])}, PAE-based slightly less accurate)",
                same_direction(ours_change[0], paper_change[0])),
        Finding("Table 1", f"PAE-based vs image-based RPR, orientation: {pct(ours_change[1])} "
                f"(paper: {pct(paper_change[1])}, PAE-based more accurate)",
                same_direction(ours_change[1], paper_change[1])),
    ]
    return lines, findings


def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    v = np.asarray(values, dtype=np.float64)
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0


def table2_data(results: Results) -> dict[float, dict[str, list[tuple[float, float]]]]:
    """{fraction: {"apr": [(pos, rot) per seed], "refined": [...]}} of the finished Table 2 runs."""
    out: dict[float, dict[str, list[tuple[float, float]]]] = {}
    for label, r in results.rows("table2"):
        entry = out.setdefault(float(label), {"apr": [], "refined": []})
        entry["apr"].append(mean_of_medians(r, APR_METHOD))
        entry["refined"].append(mean_of_medians(r, refined_method(r)))
    return dict(sorted(out.items(), reverse=True))


def _spread(pairs: list[tuple[float, float]]) -> str:
    (pm, ps), (rm, rs) = _mean_std([p for p, _ in pairs]), _mean_std([r for _, r in pairs])
    if len(pairs) == 1:
        return ours((pm, rm))
    return f"{pm:.3f} ± {ps:.3f} m / {rm:.2f} ± {rs:.2f}° (n={len(pairs)})"


def _means(pairs: list[tuple[float, float]]) -> tuple[float, float]:
    return _mean_std([p for p, _ in pairs])[0], _mean_std([r for _, r in pairs])[0]


def table2_section(results: Results) -> tuple[list[str], list[Finding]]:
    lines = ["## Table 2: data efficiency", "",
             "The APR (MS-Transformer) alone and refined by the PAE-based RPR, all three trained on a per-scene "
             "random subset of the training frames (without replacement); mean over scenes of the per-scene "
             "median errors, mean ± sample std over seeds where several ran.", ""]
    data = table2_data(results)
    if not data:
        return lines + missing("table2"), []
    not_run = sorted(set(PAPER["table2"]) - set(data), reverse=True)
    rows = []
    for fraction in sorted(set(data) | set(not_run), reverse=True):
        ref = PAPER["table2"].get(fraction)
        entry = data.get(fraction)
        ours_cells = ([_spread(entry["apr"]), _spread(entry["refined"]),
                       changes(change_pair(_means(entry["refined"]), _means(entry["apr"])))]
                      if entry else ["not run yet", "-", "-"])
        rows.append([f"{fraction:.0%}", *ours_cells, paper(ref[0]) if ref else "-", paper(ref[1]) if ref else "-"])
    lines += table(["training frames", "APR (ours)", "refined (ours)", "change (ours)",
                    "MS-Transformer (paper)", "with PAE-based RPR (paper)"], rows)
    if not_run:
        lines += ["", "_Not run yet: " + ", ".join(f"{f:.0%}" for f in not_run)
                  + " (`larpose reproduce --data DIR --out OUT --only table2 --seeds N --run fracXX-sY`)._"]
    lines += ["", f"Paper numbers from its Table 2; the PAE README ({README_SOURCE}) lists slightly different "
              "subset rows: " + "; ".join(f"{f:.0%} {paper(a)} → {paper(b)}" for f, (a, b) in
                                           PAPER["table2_readme"].items() if f != 1.0) + ".", ""]
    figure = data_efficiency_figure(data, results.out_dir)
    lines += [f"![data efficiency]({figure})", ""]
    findings = []
    if 1.0 in data:
        full = change_pair(_means(data[1.0]["refined"]), _means(data[1.0]["apr"]))
        paper_full = change_pair(PAPER["table2"][1.0][1], PAPER["table2"][1.0][0])
        for i, what in enumerate(("position", "orientation")):
            findings.append(Finding("Table 2", f"with all training frames, refinement changes the mean median "
                                    f"{what} error by {pct(full[i])} (paper: {pct(paper_full[i])})",
                                    same_direction(full[i], paper_full[i])))
    better = {f: [change_pct(_means(e["refined"])[i], _means(e["apr"])[i]) < 0 for i in (0, 1)]
              for f, e in data.items()}
    for i, what in enumerate(("position", "orientation")):
        count = sum(b[i] for b in better.values())
        paper_count = sum(PAPER["table2"][f][1][i] < PAPER["table2"][f][0][i] for f in data if f in PAPER["table2"])
        ties = "; the others tie at its 2-decimal precision" if paper_count < len(data) else ""
        findings.append(Finding("Table 2", f"refinement lowers the {what} error at {count} of {len(data)} training "
                                f"fractions (paper: {paper_count} of {len(data)}{ties})", count >= paper_count))
    if 1.0 in data and 0.3 in data:
        apr_drop = change_pair(_means(data[0.3]["apr"]), _means(data[1.0]["apr"]))
        ref_drop = change_pair(_means(data[0.3]["refined"]), _means(data[1.0]["refined"]))
        p = PAPER["table2"]
        findings.append(Finding("Table 2", "from 100 % to 30 % of the frames the APR's errors change by "
                                f"{changes(apr_drop)} and the refined errors by {changes(ref_drop)} (paper: "
                                f"{changes(change_pair(p[0.3][0], p[1.0][0]))} and "
                                f"{changes(change_pair(p[0.3][1], p[1.0][1]))})"))
        vs_full = change_pair(_means(data[0.3]["refined"]), _means(data[1.0]["apr"]))
        findings.append(Finding("Table 2", "refined with 30 % of the frames vs the APR with all of them: "
                                f"{changes(vs_full)} (paper: {changes(change_pair(p[0.3][1], p[1.0][0]))}, "
                                "\"comparable performance with only 30 % of the data\")"))
    return lines, findings


def figure_section(results: Results) -> tuple[list[str], list[Finding]]:
    lines, result = opening(results, "figure", "Figure: per-scene cumulative error distributions")
    if result is None:
        return lines, []
    method = refined_method(result)
    run_dir = results.out_dir / RUNS_DIR / result["experiment"]["name"]
    frames_csv = run_dir / result["eval"]["frames_csv"]
    errors = read_frame_errors(frames_csv, (APR_METHOD, method))
    scenes = list(result["eval"]["methods"][APR_METHOD]["scenes"])
    figure = cdf_figure(errors, scenes, method, results.out_dir, CDF_LIMITS, "cdf.png")
    scale = scale_limits(errors)
    scaled = cdf_figure(errors, scenes, method, results.out_dir, scale, "cdf_scale.png")
    lines += [f"APR (red) and refined with {result['eval']['iterations']} iterations (dashed black), truncated at "
              f"{CDF_LIMITS[0]} m and {CDF_LIMITS[1]:g}° as the paper's figure.", "", f"![cdf]({figure})", "",
              f"The same at this benchmark's scale (up to {scale[0]:g} m and {scale[1]:g}°, about the APR's 90th "
              "percentile):", "", f"![cdf at scale]({scaled})", ""]
    rows, wins = [], [0, 0]
    for scene in scenes:
        a = result["eval"]["methods"][APR_METHOD]["scenes"][scene]
        b = result["eval"]["methods"][method]["scenes"][scene]
        pair_a = (a["median_position_m"], a["median_orientation_deg"])
        pair_b = (b["median_position_m"], b["median_orientation_deg"])
        wins[0] += pair_b[0] < pair_a[0]
        wins[1] += pair_b[1] < pair_a[1]
        rows.append([scene, a["frames"], ours(pair_a), ours(pair_b), changes(change_pair(pair_b, pair_a)),
                     f"{a['recall']['10cm_10deg']:.1%} → {b['recall']['10cm_10deg']:.1%}"])
    lines += table(["scene", "test frames", "APR median", "refined median", "change", "within 10 cm, 10°"], rows)
    lines.append("")
    findings = [Finding("Figure", f"refinement lowers the median position error in {wins[0]} of {len(scenes)} "
                        f"scenes and the median orientation error in {wins[1]} of {len(scenes)} (paper: "
                        "\"consistently improves\" in all 7 scenes)", wins[0] == wins[1] == len(scenes))]
    return lines, findings


def table3_section(results: Results) -> tuple[list[str], list[Finding]]:
    lines, result = opening(
        results, "table3", "Table 3: iterations and the nearest-training-pose start",
        "From the APR estimate (no database) or from the training pose nearest the APR estimate (normalised "
        "position distance + normalised quaternion distance within the estimated scene, as the reference's "
        "get_closest_sample; needs the training poses as a database).")
    if result is None:
        return lines, []
    n = result["eval"]["iterations"]
    methods = result["eval"]["methods"]
    rows = [["APR estimate alone", "N", ours(mean_of_medians(result, APR_METHOD)), "0.18 m / 7.28°"],
            ["nearest training pose alone", "Y", ours(mean_of_medians(result, "nearest")), "-"]]
    for i in range(1, n + 1):
        if f"nearest_refined_{i}" in methods and i in (1, n):
            rows.append([f"nearest pose, i={i}", "Y", ours(mean_of_medians(result, f"nearest_refined_{i}")),
                         paper(PAPER["table3"]["nearest"]) if i == 1 else "-"])
    for i in range(1, n + 1):
        ref = PAPER["table3"].get(i)
        rows.append([f"i={i}", "N", ours(mean_of_medians(result, f"refined_{i}")), paper(ref) if ref else "-"])
    for name, label in BASELINE_ROWS:  # evaluations made before the baselines existed have none
        if name in methods:
            rows.append([label, "Y", ours(mean_of_medians(result, name)), "-"])
    lines += table(["reference pose", "database", "pose error (ours)", "paper"], rows)
    lines += ["", "The paper does not say how many iterations its nearest-pose row uses; we compare it with i=1.", ""]
    apr = mean_of_medians(result, APR_METHOD)
    one = mean_of_medians(result, "refined_1")
    last = mean_of_medians(result, f"refined_{n}")
    near = mean_of_medians(result, "nearest_refined_1")
    p = PAPER["table3"]
    paper_apr = PAPER["table2"][1.0][0]
    findings = []
    step = change_pair(one, apr)
    paper_step = change_pair(p[1], paper_apr)
    findings.append(Finding("Table 3", f"one iteration changes the APR's errors by {changes(step)} "
                            f"(paper: {changes(paper_step)})", both_directions(step, paper_step)))
    if n > 1:
        more = change_pair(last, one)
        paper_n = min(n, 3)
        paper_more = change_pair(p[paper_n], p[1])
        findings.append(Finding("Table 3", f"{n} iterations vs 1: {changes(more)} (paper, {paper_n} vs 1: "
                                f"{changes(paper_more)}, \"minor\" further gains)", both_directions(more, paper_more)))
    start = change_pair(near, one)
    paper_start = change_pair(p["nearest"], p[1])
    findings.append(Finding("Table 3", f"starting from the nearest training pose instead of the APR estimate "
                            f"(1 iteration): {changes(start)} (paper: {changes(paper_start)}, worse)",
                            both_directions(start, paper_start)))
    vs_apr = change_pair(near, apr)
    paper_vs_apr = change_pair(p["nearest"], paper_apr)
    findings.append(Finding("Table 3", f"the nearest-pose start vs the APR alone: {changes(vs_apr)} (paper: "
                            f"{changes(paper_vs_apr)}, \"still yielding improved localization accuracy\")",
                            vs_apr[1] < 0 and vs_apr[0] <= 1.0))
    return lines, findings


def table4_section(results: Results) -> tuple[list[str], list[Finding]]:
    lines = ["## Table 4: RPR encoder layers", "",
             "RPR stage only, on the 100 % run's APR and PAE; mean of medians after the run's refinement "
             "iterations.", ""]
    rows_in = sorted(((int(label), r) for label, r in results.rows("table4")), key=lambda t: t[0])
    if not rows_in:
        return lines + missing("table4"), []
    values = {layers: mean_of_medians(r, refined_method(r)) for layers, r in rows_in}
    rows = [[layers, ours(values[layers]), paper(PAPER["table4"][layers]) if layers in PAPER["table4"] else "-",
             seconds(r["stages"].get("rpr", {}).get("seconds"))] for layers, r in rows_in]
    lines += table(["layers", "pose error (ours)", "paper", "RPR training"], rows) + [""]
    if len(values) < 2:  # a comparison over layer counts needs at least two of them
        return lines + missing("table4"), []
    best_rot = min(values, key=lambda k: values[k][1])
    best_pos = min(values, key=lambda k: values[k][0])
    spread = [max(v[i] for v in values.values()) - min(v[i] for v in values.values()) for i in (0, 1)]
    findings = [
        Finding("Table 4", f"the lowest orientation error is with {best_rot} layers, the lowest position error with "
                f"{best_pos} (paper: 2 layers best in both)", best_rot == 2 and best_pos == 2)
        if 2 in values else Finding("Table 4", f"lowest errors with {best_rot} (orientation) / {best_pos} (position) "
                                   "layers; the 2-layer run is missing"),
        Finding("Table 4", f"the spread over layer counts is {spread[0]:.3f} m / {spread[1]:.2f}° (paper: 0.01 m / "
                "0.39°, \"competitive across all four variants\")"),
    ]
    return lines, findings


def ablations_section(results: Results) -> list[str]:
    lines = ["## Our additions: ablations not in the paper", ""]
    for section, (title, labels) in ABLATIONS.items():
        lines += [f"### {title}", ""]
        found = [(label, results.row(section, label)) for label in labels]
        found = [(label, r) for label, r in found if r is not None]
        if not found:
            lines += missing("ablations")
            continue
        rows = []
        for label, r in found:
            refined = mean_of_medians(r, refined_method(r))
            apr = mean_of_medians(r, APR_METHOD)
            row = [f"`{label}`", f"`{r['experiment']['name']}`", ours(apr), ours(refined),
                   changes(change_pair(refined, apr)), seconds(r["stages"].get("rpr", {}).get("seconds"))]
            if section == "pae_input":
                pae = r["stages"].get("pae")
                row.insert(2, "; ".join(f"{k.replace('pae_from_', '')}: {ours(tuple(v))}, latent MSE "
                                        f"{pae['latent_mse'][k]:.4g}" for k, v in pae["test_headline"].items())
                           if pae else "-")
            rows.append(row)
        header = ["variant", "run", "APR", "refined", "change", "RPR training"]
        if section == "pae_input":
            header.insert(2, "PAE decoded by the APR heads (test), from the APR estimate / ground truth")
        lines += table(header, rows) + [""]
        if section == "encoder":
            lines += ["Both encoder runs share the image fine-tuning budget (batch, epochs and steps capped by "
                      "`IMAGE_FINETUNE_BUDGET`), so they differ only in the visual encoder.", ""]
    return lines


def _mb(n_bytes: float) -> str:
    return f"{megabytes(n_bytes):.1f} MB"


def runtime_section(results: Results) -> tuple[list[str], list[Finding]]:
    lines = ["## Runtime and model size", ""]
    rt = results.runtime
    if rt is None:
        return lines + missing("runtime"), []
    sizes = rt["sizes"]
    parts = sizes["rpr.pt"]["parts"]
    refine_params = parts["pae"] + parts["refiner"] + parts["visual_encoder"]
    rows = [["APR (MS-Transformer, Lite0)", f"{sizes['apr.pt']['parameters']:,}",
             _mb(sizes["apr.pt"]["weights_bytes"]), _mb(sizes["apr.pt"]["file_bytes"])],
            ["PAE", f"{sizes['pae.pt']['parameters']:,}", _mb(sizes["pae.pt"]["weights_bytes"]),
             _mb(sizes["pae.pt"]["file_bytes"])],
            ["PAE-based RPR (PAE + refiner" + (" + visual encoder" if parts["visual_encoder"] else "") + ")",
             f"{refine_params:,} (refiner {parts['refiner']:,})", _mb(4 * refine_params),
             _mb(sizes["rpr.pt"]["file_bytes"])]]
    lines += table(["model", "parameters", "float32 weights", "checkpoint file (with optimizer state)"], rows) + [""]
    t = rt["torch"]
    timing_rows = [[f"torch, {t['threads']} thread(s)", stage, f"{v['median_ms']:.2f}", f"{v['p90_ms']:.2f}"]
                   for stage, v in t["stages"].items()]
    if "onnx" in rt:
        o = rt["onnx"]
        timing_rows += [[f"onnxruntime, {o['threads']} thread(s)", stage, f"{v['median_ms']:.2f}", f"{v['p90_ms']:.2f}"]
                        for stage, v in o["stages"].items()]
    lines += [f"Batch-1 latency on this machine ({rt['cpus']} CPUs), input {t['input']}:", ""]
    lines += table(["runtime", "stage", "median ms", "p90 ms"], timing_rows) + [""]
    if "onnx" in rt:
        lines += ["ONNX graphs (bundle `" + rt["onnx"]["bundle_id"] + "`): "
                  + ", ".join(f"{k}.onnx {_mb(v)}" for k, v in rt["onnx"]["graph_bytes"].items()) + ".", ""]
    else:
        lines += [f"No ONNX figures: {rt['onnx_unavailable']}.", ""]
    ratio = t["stages"]["refine_step"]["median_ms"] / t["stages"]["apr"]["median_ms"]
    findings = [Finding("Runtime", f"one refinement iteration takes {ratio:.2f}x the APR's time in torch on this "
                        f"CPU (paper: about {PAPER['runtime']['iteration_ms']:g} ms per iteration on a GTX 1080, "
                        "\"comparable to the runtime of an APR\")"),
                Finding("Runtime", f"the refinement model holds {_mb(4 * refine_params)} of float32 weights "
                        f"(paper: {PAPER['runtime']['model_mb']:g} MB with EfficientNet-B0 and its own "
                        "fine-tuned MS-Transformer)")]
    return lines, findings


def findings_section(findings: Sequence[Finding]) -> list[str]:
    lines = ["## Where the trends agree or differ", "",
             "Computed from the numbers above; \"agrees\" means the change has the paper's direction (a paper "
             "tie at its 2-decimal precision counts as within 1 %), or for a claim in the paper's text, that "
             "ours meets it.", ""]
    verdict = {True: "agrees", False: "differs", None: "for comparison"}
    lines += [f"- **{f.topic}** ({verdict[f.agrees]}): {f.text}." for f in findings]
    counted = [f for f in findings if f.agrees is not None]
    if counted:
        lines += ["", f"{sum(f.agrees for f in counted)} of {len(counted)} checked trends agree with the paper."]
    return lines + [""]
