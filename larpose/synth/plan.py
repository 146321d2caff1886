"""What ``larpose data synth`` renders, decided before any pixel: the config, the random streams,
and every sequence's trajectory, lighting and labels (no rendering; see larpose.synth.render).

Each sequence's randomness depends on (seed, scene, split, number) only (``stream``), so a config
rendering more or other splits plans the same walks for the sequences it shares.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from larpose.data.intrinsics import SEVEN_SCENES, Intrinsics
from larpose.data.labels_csv import LabelTable
from larpose.data.sevenscenes import frame_stem, sequence_dir_name
from larpose.errors import LarposeError
from larpose.pose import matrix_to_pose
from larpose.synth.raycast import SceneGeometry
from larpose.synth.scenes import SCENES, get_scene
from larpose.synth.shading import NEUTRAL_LIGHTING, Lighting, sample_lighting
from larpose.synth.trajectories import TrajectoryConfig, sample_trajectory, smooth_noise

SPLIT_CODES = {"train": 0, "test": 1, "val": 2}
SPLIT_ORDER = ("train", "val", "test")
"""Sequence numbering order of the splits."""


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

    def camera(self) -> Intrinsics:
        """7Scenes' focal length scaled to the resolution, principal point at the image centre."""
        return Intrinsics(
            width=self.width,
            height=self.height,
            fx=SEVEN_SCENES.fx * self.width / SEVEN_SCENES.width,
            fy=SEVEN_SCENES.fy * self.height / SEVEN_SCENES.height,
            cx=self.width / 2,
            cy=self.height / 2,
            depth_unit_m=0.001,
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



def plan_labels(plans: list[SequencePlan], split: str) -> LabelTable:
    """The reference labels of a split's planned frames (img_path relative to the dataset folder)."""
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
