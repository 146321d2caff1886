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
import json
import logging
import multiprocessing
import platform
import time
import zlib
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Literal

import numpy as np
from tqdm import tqdm

from larpose.data.coverage import coverage
from larpose.data.intrinsics import SEVEN_SCENES, Intrinsics
from larpose.data.labels_csv import LabelTable
from larpose.data.scene_list import SceneList
from larpose.data.sevenscenes import (
    SPLIT_FILES,
    frame_stem,
    sequence_dir_name,
    write_depth_png,
    write_pose_txt,
    write_split_file,
)
from larpose.errors import DatasetFormatError, LarposeError
from larpose.fsio import atomic_dir, atomic_write_json
from larpose.pose import matrix_to_pose
from larpose.synth.png import encode_png_rgb
from larpose.synth.raycast import PinholeCamera, SceneGeometry
from larpose.synth.scenes import SCENES, Scene, get_scene
from larpose.synth.textures import TextureAtlas
from larpose.synth.trajectories import TrajectoryConfig, sample_trajectory, smooth_noise

log = logging.getLogger(__name__)

SPLIT_CODES = {"train": 0, "test": 1, "val": 2}
SPLIT_ORDER = ("train", "val", "test")
"""Sequence numbering order of the splits."""
COLOR_PNG_ZLIB_LEVEL = 1
"""zlib level of colour PNGs: with sensor noise, higher levels cost 1.5-2x the time for 2-4 % less."""
HASH_EXCLUDES = ("synth.json", "contact_sheets/", "coverage/")
"""Files outside the dataset hash: the metadata file holding it and the plots."""
FRAMES_PER_TASK = 25


@dataclass(frozen=True)
class SynthConfig:
    """What to render. Lengths in metres, sizes in pixels, noise in 8-bit intensity levels."""

    scenes: tuple[str, ...] | None = None
    """Scene names (default: all of larpose.synth.scenes.SCENES, in that order)."""
    train_sequences: int = 32
    val_sequences: int = 2
    test_sequences: int = 2
    frames_per_sequence: int = 250
    """Frames of one walk (2 cm apart); every `<split>_stride`-th is rendered."""
    train_stride: int = 8
    """32 training walks of every 8th frame (7,168 frames) cover the test walks 95 % within
    0.5 m / 30 deg; 4 dense walks (7,000 frames) covered 37 % (larpose.data.coverage)."""
    val_stride: int = 2
    test_stride: int = 1
    width: int = 320
    height: int = 240
    seed: int = 0
    """Trajectory, lighting and noise seed (non-negative); geometry and textures do not depend on it."""
    splits: Literal["train", "val", "test", "all"] = "all"
    noise_std: float = 2.0
    """Gaussian sensor noise; 0 turns it off."""
    blur_sigma_px: float = 0.6
    """Gaussian optical blur; 0 turns it off."""
    vignette: float = 0.2
    """Relative darkening in the image corners; 0 turns it off."""
    vary_lighting: bool = True
    """Per-sequence gain, colour temperature and light placement, per-frame exposure drift.
    Off: one neutral, view-independent lighting for every frame."""
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    workers: int = 2
    """Rendering processes; 1 renders in this process."""
    contact_sheets: bool = True

    def scene_names(self) -> tuple[str, ...]:
        return tuple(SCENES) if self.scenes is None else tuple(self.scenes)

    def sequence_count(self, split: str) -> int:
        return {"train": self.train_sequences, "val": self.val_sequences, "test": self.test_sequences}[split]

    def stride(self, split: str) -> int:
        return {"train": self.train_stride, "val": self.val_stride, "test": self.test_stride}[split]

    def sequences(self, split: str) -> list[int]:
        """Sequence numbers of a split (empty if the split is not rendered)."""
        if self.splits not in (split, "all"):
            return []
        first = 1 + sum(self.sequence_count(s) for s in SPLIT_ORDER[: SPLIT_ORDER.index(split)])
        return list(range(first, first + self.sequence_count(split)))

    def camera(self) -> PinholeCamera:
        return PinholeCamera(
            width=self.width,
            height=self.height,
            fx=SEVEN_SCENES.fx * self.width / SEVEN_SCENES.width,
            fy=SEVEN_SCENES.fy * self.height / SEVEN_SCENES.height,
            cx=self.width / 2,
            cy=self.height / 2,
        )


def check_config(config: SynthConfig) -> None:
    """LarposeError listing every problem of a config (unknown scene, nothing to render, ...)."""
    problems = []
    unknown = [s for s in config.scene_names() if s not in SCENES]
    if unknown:
        problems.append(f"unknown scenes {unknown}; the scenes are {list(SCENES)}")
    if len(set(config.scene_names())) != len(config.scene_names()) or not config.scene_names():
        problems.append("scenes must be distinct and at least one")
    if config.splits not in (*SPLIT_ORDER, "all"):
        problems.append(f"splits must be train, val, test or all, got {config.splits!r}")
    elif min(config.sequence_count(s) for s in SPLIT_ORDER) < 0:
        problems.append("sequence counts must be non-negative")
    elif min(config.stride(s) for s in SPLIT_ORDER) < 1:
        problems.append("frame strides must be at least 1")
    elif not any(config.sequences(s) for s in SPLIT_ORDER):
        problems.append(f"no sequences to render for splits={config.splits!r}")
    if config.frames_per_sequence < 1 or config.width < 8 or config.height < 8:
        problems.append("need at least 1 frame per sequence and 8x8 pixels")
    if config.seed < 0:
        problems.append(f"seed must be non-negative, got {config.seed}")
    if config.workers < 1:
        problems.append("workers must be at least 1")
    if problems:
        raise LarposeError("synth config: " + "; ".join(problems))


# ---------------------------------------------------------------------------------------------
# Randomness


def stream(seed: int, scene: str, split: str, sequence: int, *tags: int) -> np.random.Generator:
    """The generator of one purpose (tags) of one sequence; independent of the other scenes."""
    return np.random.default_rng([seed, zlib.crc32(scene.encode()), SPLIT_CODES[split], sequence, *tags])


TAG_TRAJECTORY, TAG_LIGHTING, TAG_NOISE = 0, 1, 2


# ---------------------------------------------------------------------------------------------
# Lighting and the frame renderer


@dataclass(frozen=True)
class Lighting:
    """Illumination of one sequence: shade = ambient + directional * max(0, n . sun) + lamp term.

    color: RGB multipliers (colour temperature); gain: overall exposure; sun: (3,) unit vector
    towards the directional light; lamp: strength of the scene's point lamp.
    """

    gain: float = 1.0
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    sun: tuple[float, float, float] = (0.3, 0.5, 0.812404)
    ambient: float = 0.6
    directional: float = 0.3
    lamp: float = 0.35


NEUTRAL_LIGHTING = Lighting()


def sample_lighting(rng: np.random.Generator) -> Lighting:
    """Random indoor lighting: warm to cool white, dimmer or brighter, light from anywhere above."""
    warmth = rng.uniform(-1.0, 1.0)  # -1 cool daylight .. +1 warm tungsten
    color = (1.0 + 0.12 * warmth, 1.0, 1.0 - 0.15 * warmth)
    azimuth, elevation = rng.uniform(0, 2 * np.pi), rng.uniform(np.radians(25), np.radians(75))
    sun = (np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation))
    return Lighting(
        gain=float(rng.uniform(0.75, 1.2)),
        color=tuple(float(c) for c in color),
        sun=tuple(float(s) for s in sun),
        ambient=float(rng.uniform(0.45, 0.7)),
        directional=float(rng.uniform(0.15, 0.4)),
        lamp=float(rng.uniform(0.0, 0.6)),
    )


class SceneRenderer:
    """Renders colour and depth of one scene at one resolution (textures built once)."""

    def __init__(self, scene: Scene, camera: PinholeCamera):
        self.scene = scene
        self.camera = camera
        texture_ids = {name: i for i, name in enumerate(scene.texture_names)}
        self.geometry = SceneGeometry(scene, texture_ids)
        self.atlas = TextureAtlas.build([scene.textures[name] for name in scene.texture_names])
        self.rays_cam = camera.rays_cam()
        x = self.rays_cam[:, :, 0] * camera.fx / max(camera.cx, 1.0)
        y = self.rays_cam[:, :, 1] * camera.fy / max(camera.cy, 1.0)
        self._radius2 = ((x * x + y * y) / 2).astype(np.float32)  # 0 at the centre, 1 in the corners
        self._ray_len = np.sqrt((self.rays_cam**2).sum(axis=2)).reshape(-1)
        self._focal = np.float32(0.5 * (camera.fx + camera.fy))
        self._lamp = np.asarray(scene.lamp, dtype=np.float32)
        g = self.geometry
        self._face_tables = tuple(np.ascontiguousarray(t.T) for t in (g.face_u, g.face_v, g.face_normal))

    def render(
        self,
        world_from_cam: np.ndarray,
        lighting: Lighting = NEUTRAL_LIGHTING,
        exposure: float = 1.0,
        noise_rng: np.random.Generator | None = None,
        noise_std: float = 0.0,
        blur_sigma_px: float = 0.0,
        vignette: float = 0.0,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(rgb (H, W, 3) uint8, depth (H, W) float32 z-depth in metres) seen from world_from_cam (4, 4)."""
        h, w = self.camera.height, self.camera.width
        depth, face, dx, dy, dz = self.geometry.cast_image(world_from_cam, self.camera, self.rays_cam)
        origin = np.asarray(world_from_cam, dtype=np.float32)[:3, 3]
        t, f = depth.reshape(-1), face.reshape(-1)
        dx, dy, dz = dx.reshape(-1), dy.reshape(-1), dz.reshape(-1)
        px, py, pz = origin[0] + t * dx, origin[1] + t * dy, origin[2] + t * dz
        g = self.geometry
        fu, fv, normal = (np.take(table, f, axis=1) for table in self._face_tables)  # (4, P), (4, P), (3, P)
        u = fu[0] * px + fu[1] * py + fu[2] * pz + fu[3]
        v = fv[0] * px + fv[1] * py + fv[2] * pz + fv[3]
        ray_len = self._ray_len  # rotations keep lengths: |d| is |ray_cam|
        cos = np.abs(normal[0] * dx + normal[1] * dy + normal[2] * dz) / ray_len
        footprint = t * ray_len / (self._focal * np.sqrt(np.maximum(cos, 0.05)))
        albedo = self.atlas.sample(g.face_texture[f], u, v, footprint)

        sun = np.asarray(lighting.sun, dtype=np.float32)
        face_shade = lighting.ambient + lighting.directional * np.maximum((g.face_normal * sun).sum(axis=1), 0.0)
        shade = face_shade[f]
        if lighting.lamp > 0:
            lx, ly, lz = self._lamp[0] - px, self._lamp[1] - py, self._lamp[2] - pz
            dist2 = lx * lx + ly * ly + lz * lz
            facing = (normal[0] * lx + normal[1] * ly + normal[2] * lz) / np.sqrt(dist2 + 1e-6)
            shade = shade + np.float32(lighting.lamp) * np.maximum(facing, 0.0) * (4.0 / (4.0 + dist2))
        gain = np.asarray(lighting.color, dtype=np.float32) * np.float32(lighting.gain * exposure)
        rgb = (albedo * shade[:, None] * gain).reshape(h, w, 3)
        if vignette > 0:
            rgb *= (1.0 - np.float32(vignette) * self._radius2)[:, :, None]
        if blur_sigma_px > 0:
            rgb = gaussian_blur(rgb, blur_sigma_px)
        if noise_std > 0:
            if noise_rng is None:
                raise ValueError("noise_std > 0 needs a noise_rng")
            rgb += noise_rng.standard_normal(rgb.shape, dtype=np.float32) * np.float32(noise_std)
        return np.clip(np.rint(rgb), 0, 255).astype(np.uint8), depth


def gaussian_blur(image: np.ndarray, sigma_px: float) -> np.ndarray:
    """Separable Gaussian blur of (H, W, C) float32, edges repeated."""
    radius = max(1, round(2 * sigma_px))
    weights = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma_px) ** 2).astype(np.float32)
    weights /= weights.sum()
    for axis in (0, 1):
        pad = [(0, 0)] * image.ndim
        pad[axis] = (radius, radius)
        padded = np.pad(image, pad, mode="edge")
        n = image.shape[axis]
        out = np.zeros_like(image)
        for i, weight in enumerate(weights):
            out += weight * (padded[i : i + n] if axis == 0 else padded[:, i : i + n])
        image = out
    return image


# ---------------------------------------------------------------------------------------------
# Planning: trajectories and lighting of every sequence


@dataclass(frozen=True)
class SequencePlan:
    """One sequence to render: frame_indices (N,) along the walk, poses (N, 4, 4) world_from_cam,
    exposure (N,) per frame."""

    scene: str
    split: str
    sequence: int
    frame_indices: np.ndarray
    poses: np.ndarray
    lighting: Lighting
    exposure: np.ndarray

    @property
    def seq_dir(self) -> str:
        return f"{self.scene}/{sequence_dir_name(self.sequence)}"


def plan_sequences(config: SynthConfig) -> list[SequencePlan]:
    """Trajectories and lighting of every sequence of the config (deterministic in config.seed)."""
    plans = []
    for name in config.scene_names():
        scene = get_scene(name)
        geometry = SceneGeometry(scene, {t: i for i, t in enumerate(scene.texture_names)})
        for split in SPLIT_ORDER:
            for sequence in config.sequences(split):
                rng = stream(config.seed, name, split, sequence, TAG_TRAJECTORY)
                poses = sample_trajectory(scene, geometry, config.frames_per_sequence, rng, config.trajectory)
                n = config.frames_per_sequence
                if config.vary_lighting:
                    light_rng = stream(config.seed, name, split, sequence, TAG_LIGHTING)
                    lighting = sample_lighting(light_rng)
                    exposure = 1.0 + 0.04 * smooth_noise(light_rng, n, 30.0)
                else:
                    lighting, exposure = NEUTRAL_LIGHTING, np.ones(n)
                kept = np.arange(0, n, config.stride(split))
                plans.append(SequencePlan(name, split, sequence, kept, poses[kept], lighting, exposure[kept]))
    return plans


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
# Hashing


def file_sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def combine_digests(digests: dict[str, str]) -> str:
    """sha256 over lines ``<relative path>  <file sha256>\\n`` sorted by path (POSIX separators)."""
    h = hashlib.sha256()
    for path in sorted(digests):
        h.update(f"{path}  {digests[path]}\n".encode())
    return h.hexdigest()


def _hashed(relative: str) -> bool:
    return not any(relative == e or relative.startswith(e) for e in HASH_EXCLUDES)


def dataset_hash(root: str | Path) -> str:
    """The dataset hash of a rendered folder, recomputed from its files (as stored in synth.json)."""
    root = Path(root)
    digests = {
        p.relative_to(root).as_posix(): file_sha256(p)
        for p in root.rglob("*")
        if p.is_file() and _hashed(p.relative_to(root).as_posix())
    }
    return combine_digests(digests)


# ---------------------------------------------------------------------------------------------
# The step


def intrinsics_of(config: SynthConfig) -> Intrinsics:
    cam = config.camera()
    return Intrinsics(width=cam.width, height=cam.height, fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, depth_unit_m=0.001)


def _labels(plans: list[SequencePlan], split: str) -> LabelTable:
    rows = [(p, k) for p in plans if p.split == split for k in range(len(p.poses))]
    t = np.zeros((len(rows), 3))
    q = np.zeros((len(rows), 4))
    for r, (plan, k) in enumerate(rows):
        t[r], q[r] = matrix_to_pose(plan.poses[k])
    return LabelTable(
        scene=np.array([p.scene for p, _ in rows], dtype=np.str_),
        split=np.array([split] * len(rows), dtype=np.str_),
        seq=np.array([sequence_dir_name(p.sequence) for p, _ in rows], dtype=np.str_),
        img_path=np.array([f"{p.seq_dir}/{frame_stem(int(p.frame_indices[k]))}.color.png" for p, k in rows],
                          dtype=np.str_),
        t=t,
        q=q,
    )


def _coverage(plans: list[SequencePlan]) -> dict:
    """larpose.data.coverage of the val and test walks by the training walks (none without both)."""
    train = _labels(plans, "train")
    report = {}
    for split in ("val", "test"):
        query = _labels(plans, split)
        if len(train) and len(query):
            report[split] = coverage(query, train)
            log.info("%s coverage: %.1f %% within 0.5 m / 30 deg, nearest view %.3f m (mean of medians)", split,
                     100 * report[split]["overall"]["covered_50cm_30deg"], report[split]["overall"]["oracle_position_m"])
    return report


def _versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for package in ("larpose", "numpy", "pillow", "scikit-image", "matplotlib"):
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            versions[package] = "not installed"
    return versions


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
            _labels(plans, split).write(tmp / "labels" / f"{split}.csv")
        SceneList(config.scene_names()).write(tmp / "scenes.json")
        intrinsics_of(config).write(tmp / "intrinsics.json")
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
                "versions": _versions(),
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
