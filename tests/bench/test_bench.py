"""`larpose bench` once, with tiny counts, on the int8 copy of the smoke-trained pipeline bundle
(served as the default bundle is), its float32 original and the run: the benchmark code cannot rot.
Asserts the report's structure and that its figures are finite and positive, never
how fast anything is."""

import json
import math
import shutil
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from bench import graphs_ab  # noqa: E402
from bench.measure import BenchConfig, Loaded, _other_precision, main  # noqa: E402
from bench.targets import TARGETS  # noqa: E402
from export.quantize import quantize_bundle  # noqa: E402
from larpose.bundle import load_manifest  # noqa: E402
from larpose.errors import BundleError  # noqa: E402
from larpose.matching import KeyframeConfig, add_reference_views  # noqa: E402
from larpose.cli import main as cli_main  # noqa: E402
from service.settings import DEFAULT_BUNDLE_DIR  # noqa: E402

TINY = BenchConfig(iterations=(0, 1, 3), repeats=3, warmup=1, eager_repeats=2, batch_sizes=(1, 2),
                   concurrencies=(1, 2), duration_s=0.3, max_requests=12, soak_s=0.5, progress=False)


@pytest.fixture(scope="module")
def int8_bundle(pipeline_bundle, pipeline_dataset, tmp_path_factory):
    """The int8 copy of the pipeline bundle with reference views: served as the default bundle is."""
    bundle = quantize_bundle(pipeline_bundle, tmp_path_factory.mktemp("bench") / "int8", "int8")
    add_reference_views(bundle, pipeline_dataset, KeyframeConfig(spacing_m=0.0, spacing_deg=0.0, features=300))
    return bundle


@pytest.fixture(scope="module")
def report(int8_bundle, pipeline_bundle, pipeline_run, tmp_path_factory):
    out = main(TINY, int8_bundle, tmp_path_factory.mktemp("bench") / "report", run_dir=pipeline_run,
               fp32_bundle_dir=pipeline_bundle)
    return out, json.loads((out / "bench.json").read_text())


def _stats_ok(stats):
    assert stats["count"] >= 1
    for key in ("mean_ms", "min_ms", "p50_ms", "p90_ms", "p95_ms", "p99_ms", "max_ms"):
        assert math.isfinite(stats[key]) and stats[key] > 0, (key, stats)
    assert stats["min_ms"] <= stats["p50_ms"] <= stats["p99_ms"] <= stats["max_ms"]


def _case_ok(case):
    assert case["repeats"] >= 1
    assert math.isfinite(case["throughput_per_s"]) and case["throughput_per_s"] > 0
    for stats in case["stages"].values():
        _stats_ok(stats)
    for per_iteration in case["per_iteration"].values():
        assert len(per_iteration) == case["iterations"]
        for stats in per_iteration:
            _stats_ok(stats)


def test_in_process_cases(report):
    _, results = report
    ip = results["in_process"]
    assert [c["iterations"] for c in ip["encode_once"]] == [0, 1, 3]
    assert [c["iterations"] for c in ip["naive"]] == [0, 1, 3]
    # the bundle's refine_unrolled runs 3 steps a call; the same Localizer one refine_step call a step beside it
    assert ip["unrolled_iterations"] == 3 and [c["iterations"] for c in ip["single_steps"]] == [3]
    assert ip["single_steps_vs_encode_once_max_abs"] < 1e-4
    for case in ip["encode_once"] + ip["naive"] + ip["single_steps"] + results["batch"]:
        _case_ok(case)
    assert set(ip["encode_once"][2]["stages"]) == {"preprocess", "apr", "refine_step", "refine_step_sum",
                                                   "iteration", "iteration_sum", "total"}
    assert {"reencode", "reencode_sum"} <= set(ip["naive"][2]["stages"])
    # the graphs alone, in every pipeline, though the bundle has reference views
    assert set(ip["single_steps"][0]["stages"]) == set(ip["encode_once"][2]["stages"])
    assert ip["encode_once"][2]["stages"]["refine_step"]["count"] == 3 * TINY.repeats
    # encoding once or every iteration gives the same pose; the naive flow runs one refine_step call a
    # step and the Localizer the fused graph, so rounding differs as above (6.8e-5 seen on one CPU)
    assert ip["naive_vs_encode_once_max_abs"] < 1e-4
    assert [c["batch"] for c in results["batch"]] == [1, 2]


def test_matching_section_times_the_graphs_against_matching(report, int8_bundle):
    _, results = report
    matching = results["matching"]
    graphs, matched = matching["cases"]
    assert (graphs["pipeline"], matched["pipeline"]) == ("graphs", "matched")
    assert "match" in matched["stages"] and "match" not in graphs["stages"]
    _case_ok(graphs)
    _case_ok(matched)
    samples = load_manifest(int8_bundle).samples
    assert [s["image"] for s in matching["samples"]] == [s.file for s in samples]
    for sample in matching["samples"]:
        assert math.isfinite(sample["position_error_m"]) and sample["inliers"] >= 0


def test_served_bundle_thread_sweep(report):
    out, results = report
    sweep = results["threads"]
    counts = sorted({c["threads"] for c in sweep["cases"]})
    assert 1 in counts and sweep["service_threads"] in counts and sweep["batch"] == max(TINY.batch_sizes)
    assert len(sweep["cases"]) == 3 * len(counts)
    for case in sweep["cases"]:
        _case_ok(case)
    assert {(c["pipeline"], c["iterations"], c["batch"]) for c in sweep["cases"]} == {
        ("served", 0, 1), ("served", results["bundle"]["default_iterations"], 1),
        ("batched", results["bundle"]["default_iterations"], sweep["batch"])}
    assert "## The served bundle by intra-op threads" in (out / "bench.md").read_text()


def test_http_section(report):
    _, results = report
    http = results["http"]
    assert [lv["concurrency"] for lv in http["levels"]] == [1, 2]
    for level in http["levels"]:
        assert level["requests"] <= TINY.max_requests
        assert level["other_errors"] == {}
        assert level["ok"] + level["overloaded_503"] == level["requests"]
    first = http["levels"][0]
    assert first["ok"] >= 1 and first["overloaded_503"] == 0  # one client never fills the gate
    for key in ("latency", "server_total", "decode", "outside_pipeline"):
        _stats_ok(first[key])
    assert list(http["paired"]) == ["png", "jpeg"]
    assert http["uploads"]["jpeg"]["media_type"] == "image/jpeg" and http["uploads"]["png"]["bytes"] > 0
    for paired in http["paired"].values():
        assert paired["repeats"] == TINY.repeats
        for key in ("http", "in_process", "server_total", "decode", "outside_pipeline", "healthz"):
            _stats_ok(paired[key])
        assert paired["overhead_p50_ms"] == pytest.approx(paired["http"]["p50_ms"] - paired["in_process"]["p50_ms"])
    assert http["ready_rss_bytes"] > 0 and http["peak_rss_bytes"] >= http["sampled_peak_rss_bytes"]
    assert len(http["rss_samples"]) >= 2
    assert [p[0] for p in http["phases"]] == ["idle", "paired png", "paired jpeg", "c=1", "c=2", "soak"]
    assert http["soak"]["concurrency"] == 2 and http["soak"]["ok"] >= 1
    assert isinstance(results["derived"]["soak_rss_growth_bytes"], int)
    assert http["server"]["threads"] == results["config"]["threads"]


def test_precision_and_eager_sections(report, pipeline_bundle, pipeline_run):
    _, results = report
    int8 = results["int8"]
    assert int8["status"] == "measured" and int8["int8_bundle"]["quantized"] is True
    assert int8["int8_bundle"]["bundle_id"] == results["bundle"]["bundle_id"]
    assert int8["fp32_bundle"]["bundle_id"] == load_manifest(pipeline_bundle).bundle_id
    assert int8["source"] == "given (--fp32-bundle)"
    assert int8["int8_bundle"]["models_bytes"] < int8["fp32_bundle"]["models_bytes"]
    for case in int8["cases"] + int8["fp32_cases"]:
        _case_ok(case)
    assert [d["file"] for d in int8["deviation_from_fp32"]] == [s.file for s in load_manifest(pipeline_bundle).samples]
    assert int8["sample_median_error"]["int8"]["count"] == len(int8["deviation_from_fp32"])
    eager = results["eager"]
    assert eager["status"] == "measured" and eager["run_dir"] == str(pipeline_run)
    assert eager["onnxruntime_bundle"] == int8["fp32_bundle"]["bundle_id"]  # torch faces float32
    _case_ok(eager["served"])  # and the served int8 bundle is timed beside it
    threads = sorted({1, results["config"]["threads"]})
    assert [(r["pipeline"], r["threads"]) for r in eager["thread_sweep"]] == \
        [("eager", t) for t in threads] + [("onnxruntime", t) for t in threads]
    assert eager["threads"] in threads and eager["onnxruntime_threads"] in threads
    for case in eager["cases"] + eager["ort_cases"] + eager["thread_sweep"] + [eager["naive"], eager["ort_naive"]]:
        _case_ok(case)
    # the eager wrappers reproduce the exported graphs, in both flows
    assert eager["parity_max_abs"]["encode_once"] < 1e-3
    assert eager["parity_max_abs"]["naive"] < 1e-3


def test_targets_and_files(report):
    out, results = report
    targets = results["targets"]
    assert [t["id"] for t in targets] == [t.id for t in TARGETS]
    for target, spec in zip(targets, TARGETS):
        assert math.isfinite(target["measured"]) and target["explanation"]  # everything was measured here
        assert target["met"] == spec.met(target["measured"])
    markdown = (out / "bench.md").read_text()
    assert "## Targets" in markdown and results["bundle"]["bundle_id"] in markdown
    for target in targets:
        assert target["statement"] in markdown
    for name in ("stage_latency.png", "batch_throughput.png", "http_load.png", "service_rss.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"({name})" in markdown


def test_report_only_rejudges_the_saved_figures(report, tmp_path, capsys):
    out, results = report
    copy = tmp_path / "report"
    shutil.copytree(out, copy)
    saved = json.loads((copy / "bench.json").read_text())
    saved["targets"], saved["derived"] = [], {}  # what a change to the targets would leave stale
    (copy / "bench.json").write_text(json.dumps(saved))
    (copy / "bench.md").unlink()
    assert cli_main(["bench", "--report-only", "--out", str(copy)]) == 0
    rewritten = json.loads((copy / "bench.json").read_text())
    assert rewritten["targets"] == results["targets"] and rewritten["derived"] == results["derived"]
    assert rewritten["in_process"] == results["in_process"]  # nothing measured again
    assert (copy / "bench.md").read_text() == (out / "bench.md").read_text()
    assert cli_main(["bench", "--report-only", "--out", str(tmp_path / "nothing")]) == 1
    assert "no benchmark results to report" in capsys.readouterr().err


def test_float32_bundle_gets_an_int8_copy(pipeline_bundle, tmp_path):
    served = Loaded.of(pipeline_bundle, load_manifest(pipeline_bundle), threads=1)
    other, source = _other_precision(served, None, None, threads=1, work_dir=tmp_path)
    assert other.manifest.quantized and other.bundle_dir == tmp_path / "int8-bundle"
    assert source.startswith("written by export.quantize.quantize_bundle")


def test_int8_bundle_without_float32_skips_the_comparison(int8_bundle, tmp_path):
    served = Loaded.of(int8_bundle, load_manifest(int8_bundle), threads=1)
    assert _other_precision(served, None, None, threads=1, work_dir=tmp_path)[0] is None


def test_rejects_a_comparison_bundle_of_other_models(int8_bundle, pipeline_bundle, tmp_path):
    other = tmp_path / "other"
    shutil.copytree(pipeline_bundle, other)
    manifest = json.loads((other / "manifest.json").read_text())
    manifest["dataset"]["hash"] = "0" * 64
    (other / "manifest.json").write_text(json.dumps(manifest))
    served = Loaded.of(int8_bundle, load_manifest(int8_bundle), threads=1)
    with pytest.raises(BundleError, match="other models") as info:
        _other_precision(served, None, other, threads=1, work_dir=tmp_path)
    assert str(other / "manifest.json") in str(info.value)


def test_missing_bundle_is_one_clear_error(tmp_path, capsys):
    missing = tmp_path / "no-bundle"
    assert cli_main(["bench", "--bundle", str(missing), "--out", str(tmp_path / "out"), "--quick"]) == 1
    assert str(missing) in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_cli_import_is_torch_free():
    code = ("import sys, larpose.cli; p = larpose.cli.build_parser(); "
            "a = p.parse_args(['bench', '--quick', '--repeats', '7', '--duration', '0.5', '--soak', '3']); "
            "assert (a.repeats, a.duration, a.quick, a.soak) == (7, 0.5, True, 3.0), a; "
            "bad = [m for m in ('torch', 'onnxruntime', 'bench.measure') if m in sys.modules]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_eager_pipeline_of_a_tokens_bundle_matches_its_onnx_graphs(pipeline_tokens_run, pipeline_tokens_bundle):
    """Eager torch on a "tokens" run passes the APR's image tokens to every refine step, in both flows."""
    from PIL import Image

    from bench.eager import EagerPipeline
    from bench.sessions import GraphSessions

    manifest = load_manifest(pipeline_tokens_bundle)
    eager = EagerPipeline(pipeline_tokens_run, manifest)
    sessions = GraphSessions(pipeline_tokens_bundle, manifest, threads=1)
    with Image.open(pipeline_tokens_bundle / manifest.samples[0].file) as image:
        image = image.convert("RGB")
        once, _ = eager.localize(image, 2, threads=1)
        naive, _ = eager.naive(image, 2, threads=1)
        served, _ = sessions.naive(image, 2)
    np.testing.assert_allclose(once, naive, atol=1e-5)
    np.testing.assert_allclose(once, served, atol=1e-3)


def test_eager_pipeline_applies_the_bundles_translation_gain(pipeline_tokens_run, tmp_path):
    """The eager twin of a bundle exported with --translation-gain 0 keeps the APR's position, as its graphs do."""
    from PIL import Image

    from bench.eager import EagerPipeline
    from bench.sessions import GraphSessions
    from export.export_bundle import main as export

    bundle = export(pipeline_tokens_run, tmp_path / "kept", translation_gain=0.0)
    manifest = load_manifest(bundle)
    eager = EagerPipeline(pipeline_tokens_run, manifest)
    with Image.open(bundle / manifest.samples[0].file) as image:
        image = image.convert("RGB")
        kept, _ = eager.localize(image, 2, threads=1)
        apr, _ = eager.localize(image, 0, threads=1)
        served, _ = GraphSessions(bundle, manifest, threads=1).naive(image, 2)
    np.testing.assert_allclose(kept[:3], apr[:3], atol=1e-6)
    np.testing.assert_allclose(kept, served, atol=1e-3)


def test_graphs_ab_times_every_graph_of_every_bundle(tmp_path, capsys):
    copy = shutil.copytree(DEFAULT_BUNDLE_DIR, tmp_path / "copy")
    out = tmp_path / "ab.json"
    assert graphs_ab.main([str(DEFAULT_BUNDLE_DIR), str(copy), "--rounds", "3", "--out", str(out)]) == 0
    figures = json.loads(out.read_text())
    assert list(figures["bundles"]) == [str(DEFAULT_BUNDLE_DIR), str(copy)] and figures["rounds"] == 3
    for row in figures["bundles"].values():
        assert row["bundle_id"] == load_manifest(DEFAULT_BUNDLE_DIR).bundle_id
        assert set(row["graphs"]) == set(load_manifest(DEFAULT_BUNDLE_DIR).graphs)
        assert all(0 < g["p50_ms"] <= g["p90_ms"] for g in row["graphs"].values())
    assert "refine_unrolled" in capsys.readouterr().out
    with pytest.raises(ValueError, match="twice"):
        graphs_ab.time_graphs([copy, copy / ".." / "copy"], rounds=1)
