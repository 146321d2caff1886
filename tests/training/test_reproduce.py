"""`larpose reproduce`: the experiment plan, a smoke run of Table 3 and the figure on the tiny
dataset, resumability, derived runs, the report writer's computed comparisons."""

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

torch = pytest.importorskip("torch")

from larpose.cli import build_parser  # noqa: E402
from larpose.cli import main as cli_main  # noqa: E402
from larpose.report import figures, reproduction  # noqa: E402
from larpose.bundle import load_manifest  # noqa: E402
from training import experiments_cli, reproduce, runtime  # noqa: E402
from training.checkpoint import dataset_info, load_checkpoint  # noqa: E402
from training.profiles import CPU, SMOKE, replace_path  # noqa: E402

CHECKPOINTS = ("apr.pt", "pae.pt", "rpr.pt")


def _by_name(plan):
    return {e.name: e for e in plan}


# A recipe with the cpu profile's shape, fixed here so the expectations do not follow profile edits.
RECIPE = dataclasses.replace(SMOKE, rpr=dataclasses.replace(
    SMOKE.rpr, model=dataclasses.replace(SMOKE.rpr.model, num_layers=2, visual_encoder="shared"), pairs="both",
    optim=dataclasses.replace(SMOKE.rpr.optim, batch_size=64, epochs=6, max_steps_per_epoch=600)),
    pae=dataclasses.replace(SMOKE.pae, pae_input="ground_truth"))


def test_plan_covers_every_table_and_maps_no_op_variants_to_the_base_run():
    plan = reproduce.experiments(RECIPE, seeds=2)
    names = [e.name for e in plan]
    assert len(names) == len(set(names)) and names[0] == reproduce.BASE
    by_name = _by_name(plan)
    table2 = sorted((e.seed, label) for e in plan for s, label in e.rows if s == "table2")
    assert table2 == sorted((seed, str(f)) for seed in (0, 1) for f in reproduce.FRACTIONS)
    assert by_name["frac30-s1"].subset == 0.3 and by_name["frac100-s1"].subset is None
    assert by_name["frac100-s1"].seed == 1 and by_name["frac100-s1"].reuse is None
    # the base run is the 2-layer, "both" pairs and ground-truth PAE row; the shared encoder row needs the
    # image fine-tuning budget, so it is a run of its own
    base_rows = set(by_name[reproduce.BASE].rows)
    assert {("table4", "2"), ("pairs", "both"), ("pae_input", "ground_truth")} <= base_rows
    assert ("encoder", "shared") not in base_rows and "encoder-shared" in by_name
    assert "rpr-layers2" not in by_name and {"rpr-layers4", "rpr-layers6", "rpr-layers8"} <= set(by_name)
    for e in plan:  # every run starts from one listed before it
        assert e.reuse is None or names.index(e.reuse) < names.index(e.name)
    layers4 = reproduce.profile_for(by_name["rpr-layers4"], RECIPE)
    assert layers4.rpr.model.num_layers == 4
    assert dataclasses.replace(layers4, rpr=dataclasses.replace(layers4.rpr, model=RECIPE.rpr.model)) == RECIPE
    paper = reproduce.profile_for(by_name["encoder-paper"], RECIPE).rpr
    assert (paper.model.visual_encoder, paper.optim.batch_size, paper.optim.epochs,
            paper.optim.max_steps_per_epoch) == ("paper", 16, 3, 150)
    assert reproduce.profile_for(by_name["encoder-shared"], RECIPE).rpr.optim == paper.optim
    assert by_name["pae-apr-estimate"].reused == ("apr",) and by_name["pae-apr-estimate"].train == ("pae", "rpr")

    smoke = _by_name(reproduce.experiments(SMOKE))  # smoke: 1 RPR layer, budget = its own optim
    assert {f"rpr-layers{n}" for n in reproduce.LAYERS} <= set(smoke)
    assert ("encoder", "shared") in smoke[reproduce.BASE].rows and "encoder-shared" not in smoke


def test_replace_path_sets_nested_fields_and_rejects_unknown_ones():
    epochs = CPU.rpr.optim.epochs + 1
    profile = replace_path(CPU, "rpr.optim.epochs", epochs)
    assert profile.rpr.optim.epochs == epochs
    assert dataclasses.replace(profile, rpr=CPU.rpr) == CPU  # nothing else changed
    with pytest.raises(AttributeError, match="no field 'layer'"):
        replace_path(CPU, "rpr.model.layer", 3)


def test_selection_pulls_in_the_runs_it_starts_from():
    plan = reproduce.experiments(RECIPE)
    run, chosen = reproduce.select(plan, ["table4"])
    assert [e.name for e in run] == [reproduce.BASE, "rpr-layers4", "rpr-layers6", "rpr-layers8"]
    assert chosen == {e.name for e in run}
    run, chosen = reproduce.select(plan, ["ablations"])
    assert {"encoder-shared", "encoder-paper", "pairs-camnet", "pairs-perturbed", "pae-apr-estimate"} <= chosen
    assert reproduce.BASE in chosen  # it is the "both" pairs and "ground_truth" PAE row
    run, chosen = reproduce.select(plan, ["table1"])
    assert [e.name for e in run] == [reproduce.BASE, "baselines"] and chosen == {"baselines"}
    with pytest.raises(ValueError, match="unknown selection 'table9'"):
        reproduce.select(plan, ["table9"])
    # --run narrows a selection to named experiments, e.g. a second seed of two Table 2 fractions.
    plan = reproduce.experiments(RECIPE, seeds=2)
    run, chosen = reproduce.select(plan, ["table2"], ["frac30-s1", "frac50-s1"])
    assert [e.name for e in run] == ["frac50-s1", "frac30-s1"] and chosen == {"frac30-s1", "frac50-s1"}
    run, chosen = reproduce.select(plan, ["table4"], ["rpr-layers8"])
    assert [e.name for e in run] == [reproduce.BASE, "rpr-layers8"] and chosen == {"rpr-layers8"}
    with pytest.raises(ValueError, match="unknown experiment"):
        reproduce.select(plan, None, ["frac30-s9"])
    assert "--run frac30-s1" in reproduce.command_line(Path("d"), Path("o"), "cpu", ["table2"], 2, 3, False, None,
                                                        ["frac30-s1"])


def test_the_cli_offers_exactly_the_profiles():
    from training import cli, names
    from training.profiles import PROFILES

    assert names.PROFILE_NAMES == tuple(PROFILES)
    assert cli.PROFILE_NAMES is experiments_cli.PROFILE_NAMES is names.PROFILE_NAMES


@pytest.fixture(scope="module")
def reproduced(tiny_dataset, tmp_path_factory):
    """`reproduce --only table3 --only figure` with the smoke profile: trains the 100 % run."""
    out = tmp_path_factory.mktemp("reproduce") / "reports"
    report = reproduce.main(tiny_dataset, out, profile="smoke", only=["table3", "figure"], iterations=3)
    return out, report


def test_smoke_table3_writes_results_report_and_cdf(reproduced):
    out, report = reproduced
    run_dir = out / "runs" / reproduce.BASE
    assert sorted(p.name for p in (out / "runs").iterdir()) == [reproduce.BASE, "invocations.json"]
    results = json.loads((run_dir / "results.json").read_text())
    assert results["experiment"]["rows"][:3] == [["table2", "1.0"], ["table3", "main"], ["figure", "main"]]
    assert set(results["stages"]) == {"apr", "pae", "rpr"} and results["profile"] == "smoke"
    assert all(load_checkpoint(run_dir / name)["train_config"]["profile"] == "smoke" for name in CHECKPOINTS)
    methods = results["eval"]["methods"]
    assert list(methods)[:4] == ["apr", "refined_1", "refined_2", "refined_3"] and "nearest_refined_1" in methods

    text = report.read_text()
    for name in ("apr", "refined_1", "refined_3", "nearest_refined_1"):
        mm = methods[name]["mean_of_medians"]
        assert f"{mm['position_m']:.3f} m / {mm['orientation_deg']:.2f}°" in text
    assert "## Table 1" in text and "--only table1`._" in text  # not run: the report says how to fill it
    assert "larpose reproduce --data" in text and results["dataset"]["hash"] in text

    for name in ("cdf.png", "cdf_scale.png"):
        with Image.open(out / "figures" / name) as png:
            assert png.format == "PNG" and png.size == (800, 440)  # 2 scenes x 2 columns, 100 dpi
    assert "![cdf at scale](figures/cdf_scale.png)" in text
    errors = figures.read_frame_errors(run_dir / "eval" / "test_frames.csv", ["apr", "refined_3"])
    for scene, summary in methods["refined_3"]["scenes"].items():
        assert np.median(errors["refined_3_position_error_m"][errors["scene"] == scene]) == pytest.approx(
            summary["median_position_m"])


def test_second_call_retrains_nothing(reproduced, tiny_dataset):
    out, report = reproduced
    run_dir = out / "runs" / reproduce.BASE
    watched = [run_dir / n for n in CHECKPOINTS] + [run_dir / "results.json", run_dir / "eval" / "test_frames.csv"]
    before = {p: p.stat().st_mtime_ns for p in watched}
    assert reproduce.main(tiny_dataset, out, profile="smoke", only=["table3"]) == report
    assert {p: p.stat().st_mtime_ns for p in watched} == before
    invocations = json.loads((out / "runs" / "invocations.json").read_text())
    assert [inv["only"] for inv in invocations] == [["table3", "figure"], ["table3"]]


def test_derived_run_links_its_parent_and_redoes_itself_when_the_parent_changes(reproduced, tiny_dataset, tmp_path):
    source, _ = reproduced
    out = tmp_path / "reports"
    shutil.copytree(source / "runs" / reproduce.BASE, out / "runs" / reproduce.BASE)
    runs = out / "runs"
    layers = _by_name(reproduce.experiments(SMOKE))["rpr-layers2"]
    path = reproduce.run_experiment(layers, SMOKE, tiny_dataset, runs, overwrite=False, iterations=1, command="test")
    results = json.loads(path.read_text())
    assert set(results["stages"]) == {"rpr"} and list(results["eval"]["methods"])[:2] == ["apr", "refined_1"]
    for name in ("apr.pt", "pae.pt"):
        assert (runs / "rpr-layers2" / name).stat().st_ino == (runs / reproduce.BASE / name).stat().st_ino
    assert load_checkpoint(runs / "rpr-layers2" / "rpr.pt")["model_config"]["num_layers"] == 2
    assert reproduce.is_done(layers, runs) and reproduce.is_done(layers, runs, data_dir=tiny_dataset)
    other = tmp_path / "other-dataset"  # the same scenes with other test labels: another benchmark
    shutil.copytree(tiny_dataset, other)
    (other / "labels" / "test.csv").write_text((other / "labels" / "test.csv").read_text() + "\n")
    assert dataset_info(other)["hash"] != dataset_info(tiny_dataset)["hash"]
    assert not reproduce.is_done(layers, runs, data_dir=other)

    rpr_mtime = (runs / "rpr-layers2" / "rpr.pt").stat().st_mtime_ns
    reproduce.run_experiment(layers, SMOKE, tiny_dataset, runs, overwrite=True, iterations=1, command="test")
    assert (runs / "rpr-layers2" / "rpr.pt").stat().st_mtime_ns != rpr_mtime  # --overwrite retrains

    pae = load_checkpoint(runs / reproduce.BASE / "pae.pt")  # the parent's PAE is replaced (as by a retrain)
    pae["step"] += 1
    (runs / reproduce.BASE / "pae.pt").unlink()
    torch.save(pae, runs / reproduce.BASE / "pae.pt")
    assert not reproduce.is_done(layers, runs)


def test_runtime_counts_parameters_and_times_torch(reproduced, tiny_dataset, tmp_path):
    out, _ = reproduced
    run_dir = out / "runs" / reproduce.BASE
    path = runtime.main(run_dir, tiny_dataset, tmp_path / "runtime.json", profile=SMOKE, repeats=3, warmup=1)
    figures = json.loads(path.read_text())
    apr_state = load_checkpoint(run_dir / "apr.pt")["state_dict"]
    assert figures["sizes"]["apr.pt"]["parameters"] == sum(v.numel() for v in apr_state.values()
                                                           if v.is_floating_point())
    parts = figures["sizes"]["rpr.pt"]["parts"]
    assert parts["visual_encoder"] == 0 and parts["pae"] == figures["sizes"]["pae.pt"]["parameters"]
    assert set(figures["torch"]["stages"]) == {"apr", "refine_step"}
    assert figures["onnx_unavailable"] == "no bundle given"
    mtime = path.stat().st_mtime_ns
    runtime.main(run_dir, tiny_dataset, path, profile=SMOKE, repeats=3, warmup=1)
    assert path.stat().st_mtime_ns == mtime  # same checkpoints: kept


def test_runtime_measures_again_for_another_bundle(reproduced, tiny_dataset, pipeline_bundle, tmp_path):
    """Kept only while it describes the given bundle too: a rebuilt bundle (another bundle_id) of the
    same checkpoints is timed again."""
    run_dir = reproduced[0] / "runs" / reproduce.BASE
    path = runtime.main(run_dir, tiny_dataset, tmp_path / "runtime.json", profile=SMOKE, bundle=pipeline_bundle,
                        repeats=2, warmup=1)
    figures = json.loads(path.read_text())
    assert figures["onnx"]["bundle_id"] == load_manifest(pipeline_bundle).bundle_id
    path.write_text(json.dumps(figures | {"onnx": figures["onnx"] | {"bundle_id": "larpose-000000000000"}}))
    runtime.main(run_dir, tiny_dataset, path, profile=SMOKE, bundle=pipeline_bundle, repeats=2, warmup=1)
    assert json.loads(path.read_text())["onnx"]["bundle_id"] == load_manifest(pipeline_bundle).bundle_id
    mtime = path.stat().st_mtime_ns
    runtime.main(run_dir, tiny_dataset, path, profile=SMOKE, bundle=pipeline_bundle, repeats=2, warmup=1)
    assert path.stat().st_mtime_ns == mtime


def test_report_only_rewrites_the_report_without_training(reproduced, tmp_path):
    source, report = reproduced
    out = tmp_path / "reports"
    shutil.copytree(source, out, ignore=shutil.ignore_patterns("*.pt", "cache", "pairs", "figures"))
    (out / reproduction.REPORT_NAME).unlink()
    assert cli_main(["reproduce", "--data", "unused", "--out", str(out), "--report-only"]) == 0
    assert (out / reproduction.REPORT_NAME).read_text() == report.read_text()
    assert (out / "figures" / "cdf.png").is_file()


def _hand_built_run(name, rows, apr, refined, seed=0, subset=None):
    """A results.json as reproduce writes it, with the given mean-of-medians (m, deg)."""
    def method(pair):
        return {"mean_of_medians": {"position_m": pair[0], "orientation_deg": pair[1]}, "scenes": {}}

    return {"experiment": {"name": name, "description": name, "rows": rows, "overrides": {}, "subset": subset,
                           "seed": seed, "reuse": None, "reused": [], "train": ["apr", "pae", "rpr"]},
            "profile": "cpu", "profile_config": dataclasses.asdict(CPU), "stages": {}, "wall_seconds": 1.0,
            "finished_utc": "2026-01-01T00:00:00+00:00",
            "eval": {"iterations": 1, "seconds": 1.0, "methods": {"apr": method(apr), "refined_1": method(refined)}}}


def test_report_computes_table2_spread_and_comparisons(tmp_path):
    runs = {"frac100-s0": ([["table2", "1.0"]], (0.20, 8.0), (0.18, 7.0), 0),
            "frac100-s1": ([["table2", "1.0"]], (0.24, 10.0), (0.20, 7.4), 1),
            "frac30-s0": ([["table2", "0.3"]], (0.30, 12.0), (0.25, 12.5), 0)}
    for name, (rows, apr, refined, seed) in runs.items():
        (tmp_path / "runs" / name).mkdir(parents=True)
        (tmp_path / "runs" / name / "results.json").write_text(json.dumps(_hand_built_run(name, rows, apr, refined,
                                                                                           seed)))
    text = reproduction.write_report(tmp_path).read_text()
    # 100 %: APR mean 0.22 m (sample std 0.0283), 9.0° (std 1.414); refined 0.19 m (0.0141), 7.2° (0.283)
    assert ("| 100% | 0.220 ± 0.028 m / 9.00 ± 1.41° (n=2) | 0.190 ± 0.014 m / 7.20 ± 0.28° (n=2) "
            "| -13.6 % / -20.0 % |") in text
    # position -13.6 % = (0.19 - 0.22) / 0.22 against the paper's (0.17 - 0.18) / 0.18 = -5.6 %
    assert ("**Table 2** (agrees): with all training frames, refinement changes the mean median position error "
            "by -13.6 % (paper: -5.6 %)") in text
    # orientation is lowered at 100 % only (30 %: 12.5 > 12.0); the paper lowers it at both
    assert ("**Table 2** (differs): refinement lowers the orientation error at 1 of 2 training fractions "
            "(paper: 2 of 2)") in text
    # 100 % -> 30 %: APR (0.30 - 0.22) / 0.22 = +36.4 %, (12 - 9) / 9 = +33.3 %
    assert "the APR's errors change by +36.4 % / +33.3 %" in text
    # the paper's fractions without a finished run are rows that say so, in order, with the paper's figures
    assert "| 30% | 0.300 m / 12.00° |" in text.split("| 50% | not run yet | - | - | 0.18 m / 7.73° |")[1]
    assert "_Not run yet: 70%, 50% (" in text
    assert (tmp_path / "figures" / "data_efficiency.png").is_file()


def test_setup_names_each_dataset_hash_and_machine_with_the_invocations_that_recorded_it(tmp_path):
    (tmp_path / "runs" / "frac100-s0").mkdir(parents=True)
    (tmp_path / "runs" / "frac100-s0" / "results.json").write_text(json.dumps(
        _hand_built_run("frac100-s0", [["table2", "1.0"]], (0.2, 8.0), (0.18, 7.0))))
    dataset = {"dir": "/data/synth96", "hash": "old", "scenes": ["a"], "train_frames": 10, "test_frames": 5}
    machine = {"platform": "Linux", "cpus": 2, "torch_threads": 1}
    invocation = {"command": "larpose reproduce", "profile": "cpu", "seeds": 2, "iterations": 3, "dataset": dataset,
                  "experiments": ["frac100-s0"],
                  "versions": {"torch": "2.13.0"}, "machine": machine, "started_utc": "2026-12-01T00:00:00+00:00"}
    history = [invocation, invocation, dict(invocation, dataset=dict(dataset, hash="new"),
                                            machine=dict(machine, cpu_model="AMD EPYC"))]
    (tmp_path / "runs" / "invocations.json").write_text(json.dumps(history))
    text = reproduction.write_report(tmp_path).read_text()
    assert "labels hash `old` (invocations 1-2); `new` (invocation 3)." in text
    assert ("- Machine: Linux, 2 CPUs, 1 torch threads (invocations 1-2); Linux, AMD EPYC, 2 CPUs, 1 torch threads "
            "(invocation 3); versions torch 2.13.0.") in text


def test_cli_registers_eval_and_reproduce_without_importing_torch():
    parser = build_parser()
    args = parser.parse_args(["reproduce", "--data", "d", "--out", "o", "--only", "table2", "--only", "runtime"])
    assert args.only == ["table2", "runtime"] and args.profile == "cpu" and args.seeds == 1
    with pytest.raises(SystemExit):
        parser.parse_args(["reproduce", "--data", "d", "--out", "o", "--only", "table9"])
    args = parser.parse_args(["eval", "run", "--data", "d"])
    assert (args.iterations, args.split, args.out) == (3, "test", None)
    code = ("import sys, training.experiments_cli, larpose.report.reproduction; "
            "print('torch' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "False"


def test_invocations_of_concurrent_runs_all_survive(tmp_path):
    path = tmp_path / "invocations.json"
    first = {"command": "larpose reproduce --only table2", "started_utc": "2026-12-13T15:00:00+00:00"}
    second = {"command": "larpose reproduce --only table4", "started_utc": "2026-12-13T15:01:00+00:00"}
    reproduce.record_invocation(path, dict(first))
    reproduce.record_invocation(path, dict(second))
    reproduce.record_invocation(path, dict(first, wall_seconds=60.0))  # the first finishes after the second began
    history = json.loads(path.read_text())
    assert [h["command"] for h in history] == [first["command"], second["command"]]
    assert history[0]["wall_seconds"] == 60.0 and "wall_seconds" not in history[1]


def test_cdf_scale_is_the_apr_90th_percentile_rounded_up():
    assert [figures.nice_ceiling(v) for v in (0.23, 1.0, 1.7, 2.01, 38.0, 0.0004)] == pytest.approx(
        [0.3, 1.0, 2.0, 3.0, 40.0, 0.0004])
    pos = np.array([0.1] * 9 + [5.0, np.inf])
    errors = {"apr_position_error_m": pos, "apr_orientation_error_deg": np.array([12.0] * 11)}
    assert figures.scale_limits(errors) == (0.6, 20.0)  # the 90th percentile of the finite errors: 0.59
    errors["apr_orientation_error_deg"] = np.array([150.0] * 11)
    assert figures.scale_limits(errors)[1] == 180.0
