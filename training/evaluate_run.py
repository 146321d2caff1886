"""``larpose eval RUN_DIR --data DIR``: score a trained run on one split, frame by frame.

Loads RUN_DIR/apr.pt and rpr.pt (one run: trained on this dataset's scenes and labels, rpr.pt
built on these very apr.pt and pae.pt) and runs ``training.evaluate.localize_frames`` over the
split (test transform, ground-truth scene hidden): the APR alone, 1..N refinements from the APR
estimate, and the paper's Table 3 variant, refinements from the training pose nearest the APR
estimate (the database is the training labels the run was trained on, its subset included).
Without rpr.pt only ``iterations=0`` (the APR alone) is possible. Beside them come the baselines
of training.retrieval (chance, retrieval top-1 and top-k, the oracle nearest view), and every
headline also as a ratio to chance. Where RUN_DIR/cache/ holds the
frozen APR's outputs over the split (training.apr_cache, still valid for apr.pt) and the RPR reads
the APR ("shared", or "tokens" with the image tokens cached), they stand in for running the APR on every image. Writes into
RUN_DIR/eval/ (or `out`), atomically:

- ``<split>_frames.csv``: one row per frame: image, scene, estimated scene, ground truth, and per
  method its pose and errors (a localization failure is an infinite error, never dropped);
- ``<split>_summary.json``: per method the per-scene and all-frame summaries and the mean over
  scenes of the per-scene medians (``larpose.metrics`` via ``training.evaluate.score``), the scene
  accuracy, what was evaluated (checkpoint sha256s, dataset hash, iterations) and the duration.
"""

from __future__ import annotations

import contextlib
import csv
import io
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from larpose.data.index import load_split
from larpose.data.labels_csv import SPLITS
from larpose.data.scene_list import SceneList
from larpose.errors import CheckpointError, DatasetFormatError
from larpose.fsio import atomic_write_json, atomic_write_text
from larpose.metrics import pose_errors
from models.ms_transformer import MSTransformer
from models.pae_rpr import PAERPR, with_translation_gain
from larpose.provenance import dataset_labels_hash, file_sha256
from training.checkpoint import check_same_dataset, dataset_info, load_checkpoint, load_model, versions
from training.datasets import FrameImages, Split, load_dataset
from training.apr_cache import cached_apr_latents
from training.evaluate import NEAREST_ROW, NON_POSE_KEYS, headline, localize_frames, score, uses_cached_apr
from training.loop import parent_record, torch_threads
from training.retrieval import baseline_poses
from training.transforms import ColorJitterConfig, ImageConfig

log = logging.getLogger(__name__)

SplitName = Literal["train", "val", "test"]
POSE_COLUMNS = ("t1", "t2", "t3", "q1", "q2", "q3", "q4")
"""Pose columns as in the label CSVs: camera centre in world (m), camera-to-world q, w first."""
POSITION_SUFFIX, ORIENTATION_SUFFIX = "position_error_m", "orientation_error_deg"


def ratio_to_chance(lines: dict[str, tuple[float, float]]) -> dict[str, dict[str, float]]:
    """{method: {"position", "orientation"}}: each headline divided by the chance baseline's."""
    chance_pos, chance_rot = lines["chance"]
    return {k: {"position": p / chance_pos, "orientation": r / chance_rot} for k, (p, r) in lines.items()}


def format_headline(lines: dict[str, tuple[float, float]], title: str) -> str:
    """A text table: method, position m, orientation deg, and both as ratios to chance."""
    ratios = ratio_to_chance(lines)
    rows = [title, f"{'method':<22}{'position m':>12}{'orient. deg':>13}{'x chance':>10}{'x chance':>10}"]
    for name, (pos, rot) in lines.items():
        rows.append(f"{name:<22}{pos:>12.3f}{rot:>13.2f}{ratios[name]['position']:>10.2f}"
                    f"{ratios[name]['orientation']:>10.2f}")
    return "\n".join(rows)


def frames_csv_name(split: str) -> str:
    return f"{split}_frames.csv"


def summary_json_name(split: str) -> str:
    return f"{split}_summary.json"


@dataclass(frozen=True)
class LoadedRun:
    """The models of a run and what they were trained with. rpr is None when rpr.pt is absent."""

    apr: MSTransformer
    rpr: PAERPR | None
    image: ImageConfig
    subset: float | None
    seed: int
    batch_size: int
    checkpoints: dict[str, str]  # file name -> sha256


def load_run(run_dir: Path, data_dir: Path, scene_list: SceneList, with_rpr: bool) -> LoadedRun:
    """The APR (and RPR) of RUN_DIR; CheckpointError unless they belong to this dataset and each other."""
    apr_path = run_dir / "apr.pt"
    apr_ckpt = load_checkpoint(apr_path, "apr")
    check_same_dataset(apr_ckpt, apr_path, list(scene_list.names), dataset_labels_hash(data_dir))
    checkpoints = {"apr.pt": file_sha256(apr_path)}
    rpr = None
    if with_rpr:
        rpr_path = run_dir / "rpr.pt"
        if not rpr_path.is_file():
            raise CheckpointError(rpr_path, "missing: train the rpr stage first (larpose train rpr), "
                                            "or evaluate the APR alone with --iterations 0")
        recorded = load_checkpoint(rpr_path, "pae_rpr").get("parents")
        if recorded != parent_record(run_dir, "apr", "pae"):
            raise CheckpointError(rpr_path, "was trained from other apr.pt/pae.pt files than those in its run folder")
        rpr = load_model(rpr_path, "pae_rpr")
        checkpoints["pae.pt"] = recorded["pae"]["sha256"]
        checkpoints["rpr.pt"] = file_sha256(rpr_path)
    config = apr_ckpt["train_config"]
    image = dict(config["image"])
    image["jitter"] = ColorJitterConfig(**image["jitter"])
    return LoadedRun(load_model(apr_path, "apr"), rpr, ImageConfig(**image), config["subset"], int(config["seed"]),
                     int(config["eval_batch_size"]), checkpoints)


def pose_methods(estimates: dict[str, np.ndarray]) -> list[str]:
    """The pose estimates' names in output order (apr, refined_*, nearest, nearest_refined_*)."""
    return [k for k in estimates if k not in NON_POSE_KEYS]


def frames_table(estimates: dict[str, np.ndarray], split: Split, scene_list: SceneList,
                 database: Split | None = None) -> tuple[list[str], list[list[str]]]:
    """(header, rows) of the per-frame CSV. Floats are written with repr (exact round trip);
    failures (non-finite or zero-q estimates) get the error inf."""
    methods = pose_methods(estimates)
    header = ["image", "scene", "scene_estimated"] + [f"gt_{c}" for c in POSE_COLUMNS]
    columns: list[np.ndarray] = [split.labels.img_path, split.labels.scene,
                                 np.asarray(scene_list.names)[estimates["scene"].astype(np.int64)]]
    columns += [split.labels.t[:, i] for i in range(3)] + [split.labels.q[:, i] for i in range(4)]
    for name in methods:
        pose = estimates[name]
        pos, rot = pose_errors(pose[:, :3], pose[:, 3:], split.labels.t, split.labels.q)
        header += [f"{name}_{c}" for c in POSE_COLUMNS] + [f"{name}_{POSITION_SUFFIX}", f"{name}_{ORIENTATION_SUFFIX}"]
        columns += [pose[:, i] for i in range(7)] + [pos, rot]
    if NEAREST_ROW in estimates and database is not None:
        header.append("nearest_image")
        columns.append(database.labels.img_path[estimates[NEAREST_ROW]])
    rows = [[_cell(column[i]) for column in columns] for i in range(len(split))]
    return header, rows


def _cell(value) -> str:
    if isinstance(value, (float, np.floating)):
        return repr(float(value))
    return str(value)


def write_frames_csv(path: Path, header: Sequence[str], rows: Sequence[Sequence[str]]) -> Path:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    return atomic_write_text(path, buffer.getvalue())


def main(run_dir: str | Path, data_dir: str | Path, *, iterations: int = 3, split: SplitName = "test",
         out: str | Path | None = None, threads: int | None = None, batch_size: int | None = None,
         frames_from: str | Path | None = None, translation_gain: float = 1.0) -> Path:
    """Evaluate RUN_DIR on `split` of DIR (or of `frames_from`, a folder of the same scenes, e.g.
    held-out test walks; DIR stays the training data) into `out` (default RUN_DIR/eval, or
    RUN_DIR/eval-<frames_from's name>, so held-out figures never replace the split's own); returns
    the summary JSON's path. `translation_gain`: the refinement steps' (``PAERPR.translation_gain``)."""
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    run_dir, data_dir = Path(run_dir), Path(data_dir)
    if out is not None:
        out_dir = Path(out)
    else:
        out_dir = run_dir / ("eval" if frames_from is None else f"eval-{Path(frames_from).resolve().name}")
    start = time.perf_counter()
    scene_list = SceneList.for_dataset(data_dir)
    run = load_run(run_dir, data_dir, scene_list, with_rpr=iterations > 0)
    if run.rpr is not None:
        with_translation_gain(run.rpr, translation_gain)
    splits = dict(zip(SPLITS, load_dataset(data_dir, run.subset, run.seed, with_val=True)[1:]))
    frames_dir = Path(frames_from) if frames_from is not None else data_dir
    if frames_from is not None:
        scene_list.check_dataset(frames_dir, data_dir)
        splits[split] = Split.of(load_split(frames_dir, split), scene_list)
    train, frames = splits["train"], splits[split]
    if len(frames) == 0:
        raise DatasetFormatError(frames_dir / "labels" / f"{split}.csv", "holds no frames")
    apr_outputs = cached_apr_latents(run_dir, split, frames, run.image,
                                     with_memory=run.rpr is not None and run.rpr.config.uses_memory)
    with torch_threads(threads) if threads is not None else contextlib.nullcontext():
        estimates = localize_frames(run.apr, run.rpr, FrameImages(frames_dir, frames.labels, run.image),
                                    np.arange(len(frames)), iterations, batch_size or run.batch_size,
                                    desc=f"eval {split}", nearest_db=train, apr_outputs=apr_outputs)
        estimates.update(baseline_poses(run_dir, data_dir, split, frames, train, estimates["scene"],
                                        frames_dir=frames_dir))
    metrics = score(estimates, frames, scene_list)
    lines = headline(metrics)
    header, rows = frames_table(estimates, frames, scene_list, database=train)
    csv_path = write_frames_csv(out_dir / frames_csv_name(split), header, rows)
    print(format_headline(lines, f"{split} split of {frames_dir}: mean over scenes of per-scene medians"))
    summary = {
        "run_dir": str(run_dir.resolve()),
        "split": split,
        "frames_dir": str(frames_dir),
        "frames": len(frames),
        "iterations": iterations,
        "translation_gain": run.rpr.translation_gain if run.rpr is not None else None,
        "methods": metrics,
        "headline": {k: {"position_m": p, "orientation_deg": r} for k, (p, r) in lines.items()},
        "ratio_to_chance": ratio_to_chance(lines),
        "scene_accuracy": float(np.mean(estimates["scene"] == frames.scene_ids)),
        "nearest_database": {"split": "train", "frames": len(train), "subset": run.subset, "seed": run.seed},
        "frames_csv": csv_path.name,
        "checkpoints": run.checkpoints,
        "dataset": dataset_info(data_dir),
        "image": {"resize": run.image.resize, "crop": run.image.crop},
        "apr_outputs": "cache" if uses_cached_apr(run.rpr, apr_outputs) else "computed",
        "versions": versions(),
        "seconds": time.perf_counter() - start,
    }
    return atomic_write_json(out_dir / summary_json_name(split), summary)
