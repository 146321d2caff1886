"""``larpose data synth``: render the offline retail benchmark in 7Scenes layout.

    DIR/<scene>/seq-XX/frame-XXXXXX.color.png   8-bit RGB
    DIR/<scene>/seq-XX/frame-XXXXXX.depth.png   uint16 z-depth in millimetres (0 = invalid)
    DIR/<scene>/seq-XX/frame-XXXXXX.pose.txt    4x4 world_from_cam (camera x right, y down, z forward)
    DIR/<scene>/TrainSplit.txt, ValSplit.txt, TestSplit.txt   ``sequenceN`` lines
    DIR/labels/train.csv, val.csv, test.csv     reference CSV labels (img_path relative to DIR)
    DIR/scenes.json, DIR/intrinsics.json        scene list (id order) and pinhole intrinsics
    DIR/synth.json                              config, versions, the dataset hash and the coverage
    DIR/contact_sheets/<scene>.png              sample frames and a top-down plot of the trajectories

Scene geometry and textures come from the scene definitions (larpose.synth.scenes) alone; the
trajectories, lighting and sensor noise from ``seed``. Sequences are numbered train first
(seq-01 .. seq-NT), then validation, then test, whichever splits are rendered, and each
sequence's randomness depends on (seed, scene, split, number) only, so ``--splits test --seed 7``
renders held-out test sequences over the same scenes. It writes a complete dataset folder of its
own holding only the test sequences (the other split files empty, their labels header only).

Every sequence is a walk of ``frames_per_sequence`` frames of which every ``<split>_stride``-th is
rendered (frames keep their walk index: frame-000000, frame-000004, ...). Many short-strided
training walks cover a room the way 7Scenes' training sequences do, for the same number of
rendered frames as a few dense ones (``larpose.data.coverage``).

The focal length is 7Scenes' 585 px at 640x480 scaled to the resolution (292.5 px at 320x240),
principal point at the image centre (width / 2, height / 2). The folder is written atomically.
"""

from __future__ import annotations

import hashlib
import logging
import multiprocessing
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from larpose.data.coverage import coverage
from larpose.data.scene_list import SceneList
from larpose.data.sevenscenes import SPLIT_FILES, frame_stem, write_depth_png, write_pose_txt, write_split_file
from larpose.errors import DatasetFormatError
from larpose.fsio import atomic_dir, atomic_write_json
from larpose.provenance import combine_digests, file_sha256, package_versions
from larpose.synth.plan import (
    SPLIT_ORDER,
    TAG_NOISE,
    SequencePlan,
    SynthConfig,
    check_config,
    plan_labels,
    plan_sequences,
    stream,
)
from larpose.synth.png import encode_png_rgb
from larpose.synth.scenes import get_scene
from larpose.synth.shading import SceneRenderer

log = logging.getLogger(__name__)

COLOR_PNG_ZLIB_LEVEL = 1
"""zlib level of colour PNGs: with sensor noise, higher levels cost 1.5-2x the time for 2-4 % less."""
HASH_EXCLUDES = ("synth.json", "contact_sheets/", "coverage/")
"""Files outside synth.json's dataset_hash (``larpose.provenance.dataset_files_hash``): the metadata
file holding it and the plots."""
SYNTH_PACKAGES = ("python", "larpose", "numpy", "pillow", "scikit-image", "matplotlib")
"""The versions synth.json records."""
FRAMES_PER_TASK = 25


# ---------------------------------------------------------------------------------------------
# Rendering tasks (run in worker processes or in this one)


@dataclass(frozen=True)
class _Task:
    plan: SequencePlan
    start: int
    stop: int


_worker_state: dict = {}


def _init_worker(config: SynthConfig, root: Path) -> None:
    _worker_state.clear()
    _worker_state.update(config=config, root=root, renderers={})


def _render_task(task: _Task) -> list[tuple[str, str]]:
    """Render and write frames start..stop-1 of a sequence; returns (relative path, sha256) per file.

    A writer thread encodes and writes frame i while frame i + 1 renders, which hides the
    fsync and rename waits of the per-file atomic writes.
    """
    config: SynthConfig = _worker_state["config"]
    root: Path = _worker_state["root"]
    renderers: dict[str, SceneRenderer] = _worker_state["renderers"]
    plan = task.plan
    if plan.scene not in renderers:
        renderers[plan.scene] = SceneRenderer(get_scene(plan.scene), config.camera())
    renderer = renderers[plan.scene]
    digests: list[tuple[str, str]] = []
    pending: list[Future] = []
    with ThreadPoolExecutor(max_workers=1) as writer:
        for k in range(task.start, task.stop):
            index = int(plan.frame_indices[k])
            noise_rng = stream(config.seed, plan.scene, plan.split, plan.sequence, TAG_NOISE, index)
            rgb, depth = renderer.render(
                plan.poses[k],
                plan.lighting,
                exposure=float(plan.exposure[k]),
                noise_rng=noise_rng,
                noise_std=config.noise_std,
                blur_sigma_px=config.blur_sigma_px,
                vignette=config.vignette,
            )
            stem = f"{plan.seq_dir}/{frame_stem(index)}"
            pending.append(writer.submit(_write_frame, root, stem, rgb, depth, plan.poses[k]))
            if len(pending) > 2:  # at most a couple of frames in memory
                digests += pending.pop(0).result()
        for future in pending:
            digests += future.result()
    return digests


def _write_frame(root: Path, stem: str, rgb: np.ndarray, depth_m: np.ndarray, world_from_cam: np.ndarray) -> list[tuple[str, str]]:
    """Write one frame's three files; returns (relative path, sha256) of each."""
    color = encode_png_rgb(rgb, COLOR_PNG_ZLIB_LEVEL)
    # A plain write: the whole folder becomes visible atomically (atomic_dir), no fsync needed.
    (root / f"{stem}.color.png").write_bytes(color)
    write_depth_png(root / f"{stem}.depth.png", depth_m)
    write_pose_txt(root / f"{stem}.pose.txt", world_from_cam)
    return [
        (f"{stem}.color.png", hashlib.sha256(color).hexdigest()),
        (f"{stem}.depth.png", file_sha256(root / f"{stem}.depth.png")),
        (f"{stem}.pose.txt", file_sha256(root / f"{stem}.pose.txt")),
    ]


def _tasks(plans: list[SequencePlan]) -> list[_Task]:
    return [
        _Task(plan, start, min(start + FRAMES_PER_TASK, len(plan.poses)))
        for plan in plans
        for start in range(0, len(plan.poses), FRAMES_PER_TASK)
    ]


def _render_all(config: SynthConfig, plans: list[SequencePlan], root: Path) -> dict[str, str]:
    tasks = _tasks(plans)
    total = sum(t.stop - t.start for t in tasks)
    digests: dict[str, str] = {}
    with tqdm(total=total, desc="synth", unit="frame") as progress:
        if config.workers == 1:
            _init_worker(config, root)
            for task in tasks:
                digests.update(_render_task(task))
                progress.update(task.stop - task.start)
            _worker_state.clear()
        else:
            context = multiprocessing.get_context("spawn")
            with context.Pool(config.workers, initializer=_init_worker, initargs=(config, root)) as pool:
                for task, result in zip(tasks, pool.imap(_render_task, tasks)):
                    digests.update(result)
                    progress.update(task.stop - task.start)
    return digests


# ---------------------------------------------------------------------------------------------
# The step


def _coverage(plans: list[SequencePlan]) -> dict:
    """larpose.data.coverage of the val and test walks by the training walks (none without both)."""
    train = plan_labels(plans, "train")
    report = {}
    for split in ("val", "test"):
        query = plan_labels(plans, split)
        if len(train) and len(query):
            report[split] = coverage(query, train)
            log.info("%s coverage: %.1f %% within 0.5 m / 30 deg, nearest view %.3f m (mean of medians)", split,
                     100 * report[split]["overall"]["covered_50cm_30deg"], report[split]["overall"]["oracle_position_m"])
    return report


def main(config: SynthConfig, out_dir: str | Path, overwrite: bool = False) -> Path:
    """Render the benchmark described by `config` into `out_dir` (atomically); returns out_dir."""
    check_config(config)
    out_dir = Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise DatasetFormatError(out_dir, "already exists; pass --overwrite to replace it")
    started = time.perf_counter()
    plans = plan_sequences(config)
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        for plan in plans:
            (tmp / plan.seq_dir).mkdir(parents=True, exist_ok=True)
        for name in config.scene_names():
            for split, filename in SPLIT_FILES.items():
                write_split_file(tmp / name / filename, config.sequences(split))
        digests = _render_all(config, plans, tmp)
        for split in SPLIT_ORDER:
            plan_labels(plans, split).write(tmp / "labels" / f"{split}.csv")
        SceneList(config.scene_names()).write(tmp / "scenes.json")
        config.camera().write(tmp / "intrinsics.json")
        for path in tmp.rglob("*"):
            relative = path.relative_to(tmp).as_posix()
            if path.is_file() and relative not in digests:
                digests[relative] = file_sha256(path)
        digest = combine_digests(digests)
        render_s = time.perf_counter() - started
        if config.contact_sheets:
            from larpose.synth.contact_sheet import write_contact_sheets

            write_contact_sheets(tmp, config, plans)
        coverage_report = _coverage(plans)
        config_dict = asdict(config)
        config_dict["scenes"] = list(config.scene_names())
        atomic_write_json(
            tmp / "synth.json",
            {
                "generator": "larpose data synth",
                "config": config_dict,
                "seed": config.seed,
                "scenes": list(config.scene_names()),
                "sequences": {
                    name: {split: config.sequences(split) for split in SPLIT_ORDER} for name in config.scene_names()
                },
                "frames": sum(len(p.poses) for p in plans),
                "coverage": coverage_report,
                "versions": package_versions(SYNTH_PACKAGES),
                "dataset_hash": digest,
                "dataset_hash_files": len(digests),
                "dataset_hash_covers": "sha256 of '<path>  <sha256>\\n' lines of every file, sorted by path, "
                "except synth.json and contact_sheets/",
            },
        )
    log.info("rendered %d frames of %d scenes into %s in %.1f s (contact sheets included: %.1f s)",
             sum(len(p.poses) for p in plans), len(config.scene_names()), out_dir, render_s,
             time.perf_counter() - started)
    return out_dir
