"""``larpose reproduce``: the paper's experiments on the rendered benchmark, then the report.

The experiments are data (``experiments(profile, seeds)``): a name, profile overrides applied with
``dataclasses.replace`` (dotted field paths such as ``rpr.model.num_layers``), a training subset
fraction and a seed, the stages trained, and the run whose checkpoints it starts from. Each
experiment is one run folder OUT/runs/<name>/ holding its checkpoints, ``eval/`` (``larpose eval``)
and ``results.json``; an experiment whose results.json exists is skipped (unless ``overwrite``, or
the checkpoints it reused have changed since), and an interrupted stage resumes from its last
epoch. The report (``larpose.report``) is written from those files alone, so it can be
regenerated without training (``--report-only``).

- Table 1: image-based vs PAE-based RPR (Lite0), retrieval of the nearest training pose (baselines).
- Table 2: the APR and the refinement, trained on 100/70/50/30 % of each scene's training frames.
- Table 3: 1..N iterations and the nearest-training-pose start (from the 100 % run's evaluation).
- Table 4: RPR encoder layers 2/4/6/8 (RPR stage only, on the 100 % run's APR and PAE).
- Figure: per-scene error CDFs of the APR and the refinement (the 100 % run's per-frame errors).
- Ablations (ours): "paper" vs "shared" visual encoder, CamNet vs perturbed pairs, PAE readings.
- Runtime: parameter counts, checkpoint/ONNX sizes, latencies (training.runtime).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import platform
import shlex
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

from larpose.fsio import atomic_write_json, read_json
from larpose.data.index import load_split
from larpose.data.scene_list import SceneList
from larpose.report.reproduction import write_report
from larpose.report.results import INVOCATIONS_NAME, RESULTS_NAME, RUNS_DIR, RUNTIME_NAME
from training import evaluate_run, runtime, train_apr, train_baselines, train_pae, train_rpr
from training.checkpoint import dataset_info, versions
from training.evaluate import headline
from larpose.provenance import cpu_model, file_sha256, utc_now
from training.names import SELECTIONS
from training.profiles import Profile, get_profile, replace_path

log = logging.getLogger(__name__)

BASE = "frac100-s0"
"""The 100 % run, seed 0: Tables 3, the figure and the runtime use it; other runs start from it."""
FRACTIONS = (1.0, 0.7, 0.5, 0.3)
LAYERS = (2, 4, 6, 8)
SECTIONS = ("table1", "table2", "table3", "table4", "figure", "encoder", "pairs", "pae_input", "runtime")
"""Report sections; `--only` also takes "ablations" = encoder, pairs and pae_input."""
STAGES = {"apr": train_apr, "pae": train_pae, "rpr": train_rpr, "baselines": train_baselines}
STAGE_METRICS = {"apr": ("apr",), "pae": ("pae",), "rpr": ("rpr",), "baselines": ("image_rpr", "concat_pae_rpr")}
"""Stage -> the <name>_metrics.json files it writes."""
IMAGE_FINETUNE_BUDGET = {"batch_size": 16, "epochs": 3, "max_steps_per_epoch": 150}
"""Upper bounds of the RPR's optimisation when it fine-tunes an MS-Transformer on images ("paper"
visual encoder): the cpu profile's 6 x 600 steps of 64 would take hours on two cores."""


@dataclass(frozen=True)
class Experiment:
    """One training run of the reproduction.

    rows: (report section, row label) pairs this run fills. overrides: (dotted Profile field,
    value) pairs. subset: fraction of each scene's training frames (None = all). reuse / reused:
    the experiment whose finished checkpoints of these stages are linked in before training.
    train: the stages trained here, in order. evaluate: run ``larpose eval`` afterwards.
    """

    name: str
    description: str
    rows: tuple[tuple[str, str], ...]
    overrides: tuple[tuple[str, Any], ...] = ()
    subset: float | None = None
    seed: int = 0
    reuse: str | None = None
    reused: tuple[str, ...] = ()
    train: tuple[str, ...] = ("apr", "pae", "rpr")
    evaluate: bool = True

    @property
    def sections(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(section for section, _ in self.rows))

    def record(self) -> dict[str, Any]:
        return dict(dataclasses.asdict(self), rows=[list(r) for r in self.rows],
                    overrides={path: value for path, value in self.overrides})


def profile_for(experiment: Experiment, base: Profile) -> Profile:
    profile = dataclasses.replace(base, seed=experiment.seed)
    for path, value in experiment.overrides:
        profile = replace_path(profile, path, value)
    return profile


def fraction_name(fraction: float, seed: int) -> str:
    return f"frac{round(fraction * 100)}-s{seed}"


def experiments(profile: Profile, seeds: int = 1) -> tuple[Experiment, ...]:
    """The reproduction's runs for `profile`. A variant whose overrides leave the base profile
    unchanged (e.g. 2 encoder layers when the profile has 2) is the 100 % run itself."""
    if seeds < 1:
        raise ValueError(f"seeds must be >= 1, got {seeds}")
    base_rows = [("table2", "1.0"), ("table3", "main"), ("figure", "main"), ("runtime", "main")]
    variants: list[Experiment] = []

    def variant(section: str, label: str, name: str, description: str, overrides: tuple, **kwargs) -> None:
        candidate = Experiment(name, description, ((section, label),), overrides, reuse=BASE, **kwargs)
        if profile_for(candidate, profile) == profile:
            base_rows.append((section, label))
        else:
            variants.append(candidate)

    rpr_only = {"reused": ("apr", "pae"), "train": ("rpr",)}
    variants.append(Experiment("baselines", "image-based and PAE-based RPR baselines (Lite0) on the 100 % run's "
                               "APR and PAE", (("table1", "main"),), reuse=BASE, reused=("apr", "pae"),
                               train=("baselines",), evaluate=False))
    for layers in LAYERS:
        variant("table4", str(layers), f"rpr-layers{layers}", f"RPR with {layers} encoder layers",
                (("rpr.model.num_layers", layers),), **rpr_only)
    optim = profile.rpr.optim
    budget = (
        ("rpr.optim.batch_size", min(optim.batch_size, IMAGE_FINETUNE_BUDGET["batch_size"])),
        ("rpr.optim.epochs", min(optim.epochs, IMAGE_FINETUNE_BUDGET["epochs"])),
        ("rpr.optim.max_steps_per_epoch",
         min(optim.max_steps_per_epoch or IMAGE_FINETUNE_BUDGET["max_steps_per_epoch"],
             IMAGE_FINETUNE_BUDGET["max_steps_per_epoch"])),
    )
    for encoder in ("shared", "paper"):
        variant("encoder", encoder, f"encoder-{encoder}", f"RPR with the {encoder!r} visual encoder, at the "
                "image fine-tuning budget", (("rpr.model.visual_encoder", encoder),) + budget, **rpr_only)
    for pairs in ("camnet", "perturbed", "both"):
        variant("pairs", pairs, f"pairs-{pairs}", f"RPR trained on {pairs} pairs", (("rpr.pairs", pairs),),
                **rpr_only)
    for reading in ("ground_truth", "apr_estimate"):
        variant("pae_input", reading, f"pae-{reading.replace('_', '-')}", f"PAE distilled from the {reading} "
                "reading, then the RPR", (("pae.pae_input", reading),), reused=("apr",), train=("pae", "rpr"))
    plan = []
    for seed in range(seeds):
        for fraction in FRACTIONS:
            name = fraction_name(fraction, seed)
            rows = tuple(base_rows) if name == BASE else (("table2", str(fraction)),)
            plan.append(Experiment(name, f"APR, PAE and RPR on {fraction:.0%} of the training frames, seed {seed}",
                                   rows, subset=None if fraction == 1.0 else fraction, seed=seed))
    return tuple(plan[:1] + variants + plan[1:])


def select(plan: Sequence[Experiment], only: Sequence[str] | None,
           names: Sequence[str] | None = None) -> tuple[list[Experiment], set[str]]:
    """(experiments to run in order, with the runs they start from; the names selected themselves).
    `only`: report sections (SELECTIONS); `names`: experiment names, narrowing the selection further."""
    sections = set(SECTIONS) if not only else {s for sel in only for s in _expand(sel)}
    chosen = {e.name for e in plan if sections & set(e.sections)}
    if names:
        unknown = sorted(set(names) - {e.name for e in plan})
        if unknown:
            raise ValueError(f"unknown experiment(s) {unknown}; this plan has {[e.name for e in plan]}")
        chosen &= set(names)
    needed = set(chosen)
    by_name = {e.name: e for e in plan}
    for name in list(chosen):
        parent = by_name[name].reuse
        while parent is not None:
            needed.add(parent)
            parent = by_name[parent].reuse
    return [e for e in plan if e.name in needed], chosen


def _expand(selection: str) -> tuple[str, ...]:
    if selection == "ablations":
        return ("encoder", "pairs", "pae_input")
    if selection not in SELECTIONS:
        raise ValueError(f"unknown selection {selection!r}; choose from {SELECTIONS}")
    return (selection,)



def _link_or_copy(src: Path, dst: Path) -> None:
    """Hard link (checkpoints are only ever replaced by rename, never edited), else copy."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def reused_record(experiment: Experiment, runs_dir: Path) -> dict[str, str]:
    """{stage: sha256} of the parent's checkpoints this experiment reuses (as they are now)."""
    parent = runs_dir / str(experiment.reuse)
    return {stage: file_sha256(parent / f"{stage}.pt") for stage in experiment.reused}


def prepare_run_dir(experiment: Experiment, run_dir: Path, runs_dir: Path) -> dict[str, str]:
    """Link the reused checkpoints (and the APR caches and CamNet pairs built from them) into
    run_dir; a run_dir left by an interrupted run on other parent checkpoints is started afresh."""
    record = reused_record(experiment, runs_dir)
    parent = runs_dir / str(experiment.reuse)
    if any((run_dir / f"{s}.pt").is_file() and file_sha256(run_dir / f"{s}.pt") != sha for s, sha in record.items()):
        log.info("%s: its parent checkpoints changed, starting afresh", experiment.name)
        shutil.rmtree(run_dir)
    for stage in experiment.reused:
        if not (run_dir / f"{stage}.pt").is_file():
            _link_or_copy(parent / f"{stage}.pt", run_dir / f"{stage}.pt")
    if "apr" in experiment.reused:
        for folder in ("cache", "pairs"):
            for src in sorted((parent / folder).glob("*")) if (parent / folder).is_dir() else []:
                if src.is_file() and not src.name.startswith(".") and not (run_dir / folder / src.name).exists():
                    _link_or_copy(src, run_dir / folder / src.name)
    return record


def _stage_summary(run_dir: Path, name: str) -> dict[str, Any]:
    """The figures of one stage's <name>_metrics.json that the report uses."""
    metrics = read_json(run_dir / f"{name}_metrics.json")
    history = metrics.get("train_history", [])
    summary = {
        "seconds": metrics.get("stage_seconds"),
        "epochs": len(history),
        "steps": sum(h["steps"] for h in history),
        "final_train_loss": history[-1]["loss"] if history else None,
        "test_headline": {k: list(v) for k, v in headline(metrics["test"]).items()},
    }
    if name == "pae":
        summary["latent_mse"] = {k: v["latent_mse"] for k, v in metrics["test"].items()}
    if name == "rpr":
        summary["pairs"] = metrics.get("pairs")
    return summary


def is_done(experiment: Experiment, runs_dir: Path, profile: Profile | None = None,
            data_dir: Path | None = None) -> bool:
    """results.json exists, came from the dataset `data_dir` (when given: the same labels hash) and the
    checkpoints it reused are still those of its parent (with `profile`, a warning if the results came
    from another recipe)."""
    path = runs_dir / experiment.name / RESULTS_NAME
    if not path.is_file():
        return False
    results = read_json(path)
    if data_dir is not None and results["dataset"]["hash"] != dataset_info(data_dir)["hash"]:
        log.info("%s: %s is of another dataset than %s: redoing it", experiment.name, path, data_dir)
        return False
    if profile is not None and results["profile_config"] != json.loads(json.dumps(dataclasses.asdict(profile))):
        log.warning("%s: %s was produced with another %r recipe than the current one; pass --overwrite to redo it",
                    experiment.name, path, profile.name)
    if experiment.reuse is None:
        return True
    recorded = results.get("reused", {})
    parent = runs_dir / experiment.reuse
    current = {s: file_sha256(parent / f"{s}.pt") for s in experiment.reused if (parent / f"{s}.pt").is_file()}
    if any(recorded.get(s) != sha for s, sha in current.items()):
        log.info("%s: the %s run's checkpoints changed since it ran: redoing it", experiment.name, experiment.reuse)
        return False
    return True


def run_experiment(experiment: Experiment, base: Profile, data_dir: Path, runs_dir: Path, *, overwrite: bool,
                   iterations: int, command: str) -> Path:
    """Train and evaluate one experiment (or keep it); returns its results.json."""
    run_dir = runs_dir / experiment.name
    results_path = run_dir / RESULTS_NAME
    profile = profile_for(experiment, base)
    if overwrite and run_dir.exists():
        shutil.rmtree(run_dir)
    elif is_done(experiment, runs_dir, profile, data_dir):
        log.info("%s: %s exists, skipping (pass --overwrite to redo)", experiment.name, results_path)
        return results_path
    results_path.unlink(missing_ok=True)
    started, start = utc_now(), time.perf_counter()
    reused = prepare_run_dir(experiment, run_dir, runs_dir) if experiment.reuse else {}
    run_dir.mkdir(parents=True, exist_ok=True)
    for stage in experiment.train:
        STAGES[stage].main(profile, data_dir, run_dir, subset=experiment.subset)
    stages = {name: _stage_summary(run_dir, name) for stage in experiment.train for name in STAGE_METRICS[stage]}
    results: dict[str, Any] = {
        "experiment": experiment.record(),
        "profile": profile.name,
        "profile_config": dataclasses.asdict(profile),
        "dataset": dataset_info(data_dir),
        "command": command,
        "started_utc": started,
        "reused": reused,
        "stages": stages,
    }
    if "baselines" in experiment.train:
        results["baselines"] = read_json(run_dir / train_baselines.METRICS_FILE)["test"]
    if experiment.evaluate:
        summary_path = evaluate_run.main(run_dir, data_dir, iterations=iterations, threads=profile.num_threads)
        summary = read_json(summary_path)
        results["eval"] = {"summary": str(summary_path.relative_to(run_dir)),
                           "frames_csv": str((summary_path.parent / summary["frames_csv"]).relative_to(run_dir)),
                           "seconds": summary["seconds"],
                           "iterations": iterations, "methods": summary["methods"],
                           "scene_accuracy": summary["scene_accuracy"]}
    results["finished_utc"] = utc_now()
    results["wall_seconds"] = time.perf_counter() - start
    return atomic_write_json(results_path, results)


def dataset_overview(data_dir: Path) -> dict[str, Any]:
    scene_list = SceneList.for_dataset(data_dir)
    train, test = load_split(data_dir, "train"), load_split(data_dir, "test")
    return dict(dataset_info(data_dir), scenes=list(scene_list.names), train_frames=len(train), test_frames=len(test))


def command_line(data_dir: Path, out_dir: Path, profile: str, only: Sequence[str] | None, seeds: int,
                 iterations: int, overwrite: bool, bundle: Path | None, runs: Sequence[str] | None = None) -> str:
    """The ``larpose reproduce`` command equivalent to these arguments (recorded in the results)."""
    parts = ["larpose", "reproduce", "--data", str(data_dir), "--out", str(out_dir), "--profile", profile]
    parts += [a for s in only or () for a in ("--only", s)]
    parts += [a for name in runs or () for a in ("--run", name)]
    parts += ["--seeds", str(seeds), "--iterations", str(iterations)]
    parts += ["--bundle", str(bundle)] if bundle is not None else []
    parts += ["--overwrite"] if overwrite else []
    return shlex.join(parts)


def record_invocation(path: Path, invocation: dict[str, Any]) -> Path:
    """Add `invocation` to the history in `path`, or update the entry with its command and start time.
    The file is read afresh each time: several ``larpose reproduce`` may share one runs folder."""
    history = read_json(path) if path.is_file() else []
    key = (invocation["command"], invocation["started_utc"])
    keys = [(entry.get("command"), entry.get("started_utc")) for entry in history]
    if key in keys:
        history[keys.index(key)] = invocation
    else:
        history.append(invocation)
    return atomic_write_json(path, history)


def main(data_dir: str | Path, out_dir: str | Path, *, profile: str = "cpu", only: Sequence[str] | None = None,
         seeds: int = 1, iterations: int = 3, overwrite: bool = False, bundle: str | Path | None = None,
         runs: Sequence[str] | None = None) -> Path:
    """Run (or keep) the selected experiments (`only` sections, narrowed to the experiments named in
    `runs`), measure the runtime, write the report; returns OUT/paper-reproduction.md."""
    data_dir, out_dir = Path(data_dir), Path(out_dir)
    bundle = Path(bundle) if bundle is not None else None
    runs_dir = out_dir / RUNS_DIR
    command = command_line(data_dir, out_dir, profile, only, seeds, iterations, overwrite, bundle, runs)
    base_profile = get_profile(profile)
    plan, chosen = select(experiments(base_profile, seeds), only, runs)
    invocation = {"command": command, "profile": profile, "seeds": seeds, "iterations": iterations,
                  "only": list(only) if only else None, "runs": list(runs) if runs else None, "experiments": [e.name for e in plan],
                  "dataset": dataset_overview(data_dir), "versions": versions(),
                  "machine": {"platform": platform.platform(), "cpu_model": cpu_model(), "cpus": os.cpu_count(),
                              "torch_threads": base_profile.num_threads},
                  "started_utc": utc_now()}
    start = time.perf_counter()
    history_path = runs_dir / INVOCATIONS_NAME
    record_invocation(history_path, invocation)
    for experiment in tqdm(plan, desc="reproduce", unit="experiment"):
        run_experiment(experiment, base_profile, data_dir, runs_dir, overwrite=overwrite and experiment.name in chosen,
                       iterations=iterations, command=command)
    if (not only and not runs) or (only and "runtime" in only):
        base = next(e for e in plan if e.name == BASE)
        runtime.main(runs_dir / BASE, data_dir, out_dir / RUNTIME_NAME, profile=profile_for(base, base_profile),
                     bundle=bundle, bundle_out=out_dir / "bundle",
                     overwrite=overwrite)
    invocation.update(finished_utc=utc_now(), wall_seconds=time.perf_counter() - start)
    record_invocation(history_path, invocation)
    return write_report(out_dir)
