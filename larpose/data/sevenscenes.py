"""The 7Scenes folder layout: frames, pose files, depth PNGs and split files.

    DIR/<scene>/TrainSplit.txt, TestSplit.txt     lines ``sequence1``, ``sequence2``, ... (= seq-01, seq-02)
    DIR/<scene>/seq-XX/frame-XXXXXX.color.png     8-bit RGB
    DIR/<scene>/seq-XX/frame-XXXXXX.depth.png     uint16, depth in millimetres, 0 and 65535 = invalid
    DIR/<scene>/seq-XX/frame-XXXXXX.pose.txt      4x4 world_from_cam, 4 lines of 4 floats, metres
"""

from __future__ import annotations

import io
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from PIL import Image

from larpose.errors import DatasetFormatError
from larpose.fsio import atomic_write_bytes, atomic_write_text
from larpose.pose import RIGID_TOLERANCE, rigidity_error

SPLIT_FILES = {"train": "TrainSplit.txt", "val": "ValSplit.txt", "test": "TestSplit.txt"}
OPTIONAL_SPLITS = ("val",)
"""Splits whose file may be absent (7Scenes itself has no validation split): absent means empty."""
DEPTH_INVALID = (0, 65535)
"""Raw depth PNG values that mean "no measurement"."""

_SEQUENCE_LINE = re.compile(r"sequence(\d+)", re.IGNORECASE)
_COLOR_NAME = re.compile(r"frame-(\d+)\.color\.png")


@dataclass(frozen=True)
class Frame:
    """One 7Scenes frame; ``img_path`` is the colour image's path relative to the dataset folder."""

    scene: str
    split: Literal["train", "val", "test"]
    seq: str
    frame_index: int
    img_path: str
    color_path: Path
    depth_path: Path
    pose_path: Path


def sequence_dir_name(sequence: int) -> str:
    """``seq-01`` for sequence 1 (the folder a split file's ``sequence1`` names)."""
    return f"seq-{sequence:02d}"


def frame_stem(frame_index: int) -> str:
    """``frame-000007`` for frame 7."""
    return f"frame-{frame_index:06d}"


def read_pose_txt(path: str | Path) -> np.ndarray:
    """(4, 4) float64 world_from_cam of a ``.pose.txt``; DatasetFormatError naming the line.

    Checks: 4 lines of 4 finite floats (blank lines after them are ignored), bottom row
    0 0 0 1 (line 4) and a rotation block that is orthonormal with det +1 (lines 1-3, reported
    as line 1), within larpose.pose.RIGID_TOLERANCE.
    """
    path = Path(path)
    lines = _read_lines(path, "pose file")
    while lines and not lines[-1].strip():
        lines.pop()
    rows = []
    for number, text in enumerate(lines, start=1):
        if number > 4:
            raise DatasetFormatError(path, f"expected 4 lines, got {len(lines)}", line=number)
        fields = text.split()
        if len(fields) != 4:
            raise DatasetFormatError(path, f"expected 4 numbers, got {len(fields)}", line=number)
        row = []
        for value in fields:
            try:
                number_value = float(value)
            except ValueError:
                raise DatasetFormatError(path, f"not a number: {value!r}", line=number) from None
            if not math.isfinite(number_value):
                raise DatasetFormatError(path, f"not finite: {value!r}", line=number)
            row.append(number_value)
        rows.append(row)
    if len(rows) != 4:
        raise DatasetFormatError(path, f"expected 4 lines, got {len(rows)}", line=max(len(rows), 1))
    world_from_cam = np.array(rows, dtype=np.float64)
    if np.abs(world_from_cam[3] - [0, 0, 0, 1]).max() > RIGID_TOLERANCE:
        raise DatasetFormatError(path, f"bottom row must be 0 0 0 1, got {lines[3].strip()!r}", line=4)
    error = float(rigidity_error(world_from_cam))
    if error > RIGID_TOLERANCE:
        raise DatasetFormatError(
            path,
            f"lines 1-3 are not a rigid transform (rotation off by {error:.2e} > {RIGID_TOLERANCE:.0e})",
            line=1,
        )
    return world_from_cam


def write_pose_txt(path: str | Path, world_from_cam: np.ndarray) -> Path:
    """Write a (4, 4) rigid world_from_cam atomically, 4 lines of 4 floats (repr, exact)."""
    m = np.asarray(world_from_cam, dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"world_from_cam must have shape (4, 4), got {m.shape}")
    if not np.isfinite(m).all() or float(rigidity_error(m)) > RIGID_TOLERANCE:
        raise ValueError("world_from_cam is not a finite rigid transform")
    text = "".join(" ".join(repr(float(v)) for v in row) + "\n" for row in m)
    return atomic_write_text(path, text)


def read_split_file(path: str | Path) -> list[int]:
    """Sequence numbers of a ``TrainSplit.txt`` / ``TestSplit.txt`` (``sequence3`` -> 3), file order."""
    return [sequence for sequence, _ in _read_split_lines(Path(path))]


def write_split_file(path: str | Path, sequences: list[int]) -> Path:
    """Write a split file atomically, one ``sequenceN`` line per sequence."""
    if len(set(sequences)) != len(sequences) or any(s < 0 for s in sequences):
        raise ValueError(f"sequences must be distinct non-negative integers, got {sequences}")
    return atomic_write_text(path, "".join(f"sequence{s}\n" for s in sequences))


def check_splits_disjoint(scene_dir: str | Path) -> None:
    """DatasetFormatError (naming the later split file and the line) if a sequence is in two splits."""
    scene_dir = Path(scene_dir)
    seen: dict[int, str] = {}
    for split, name in SPLIT_FILES.items():
        path = scene_dir / name
        if split in OPTIONAL_SPLITS and not path.is_file():
            continue
        for sequence, line in _read_split_lines(path):
            if sequence in seen:
                raise DatasetFormatError(path, f"sequence {sequence} is also in {seen[sequence]}", line=line)
            seen[sequence] = name


def read_depth_png(path: str | Path, depth_unit_m: float = 0.001) -> np.ndarray:
    """(H, W) float32 depth in metres of a uint16 depth PNG; 0 where invalid (raw 0 or 65535)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetFormatError(path, "depth image is missing")
    try:
        with Image.open(path) as image:
            if image.mode not in ("I;16", "I;16B", "I;16L", "I"):
                raise DatasetFormatError(path, f"not a 16-bit single-channel depth PNG (mode {image.mode})")
            raw = np.asarray(image).astype(np.int64)
    except OSError as exc:
        raise DatasetFormatError(path, f"cannot read the image: {exc}") from None
    if raw.min(initial=0) < 0 or raw.max(initial=0) > 65535:
        raise DatasetFormatError(path, "depth values outside the uint16 range")
    depth_m = (raw * depth_unit_m).astype(np.float32)
    depth_m[np.isin(raw, DEPTH_INVALID)] = 0.0
    return depth_m


def write_depth_png(path: str | Path, depth_m: np.ndarray, depth_unit_m: float = 0.001) -> Path:
    """Write (H, W) depth in metres as a uint16 PNG of depth / depth_unit_m, rounded, atomically.

    Non-finite, non-positive and unrepresentable depths (rounding to 0 or above 65534 counts,
    i.e. beyond 65.534 m in millimetres) are stored as 0 = invalid.
    """
    depth_m = np.asarray(depth_m, dtype=np.float64)
    if depth_m.ndim != 2:
        raise ValueError(f"depth_m must have shape (H, W), got {depth_m.shape}")
    with np.errstate(invalid="ignore"):
        counts = np.where(np.isfinite(depth_m), np.rint(depth_m / depth_unit_m), 0.0)
    counts[(counts <= 0) | (counts >= 65535)] = 0
    buffer = io.BytesIO()
    Image.fromarray(counts.astype(np.uint16)).save(buffer, format="PNG")
    return atomic_write_bytes(path, buffer.getvalue())


def list_scenes(dataset_dir: str | Path) -> list[str]:
    """Names of the sub-folders holding a TrainSplit.txt or TestSplit.txt, alphabetical."""
    dataset_dir = Path(dataset_dir)
    if not dataset_dir.is_dir():
        raise DatasetFormatError(dataset_dir, "dataset folder is missing")
    return sorted(
        child.name
        for child in dataset_dir.iterdir()
        if child.is_dir() and any((child / name).is_file() for name in SPLIT_FILES.values())
    )


def list_frames(dataset_dir: str | Path, scene: str, split: Literal["train", "val", "test"]) -> list[Frame]:
    """Frames of one scene and split: sequences in split-file order, frames by index (none for an
    optional split without its file).

    Every sequence named by the split file must exist and hold at least one colour image, and
    every colour image needs its ``.pose.txt`` (the depth PNG is optional and not checked).
    """
    if split not in SPLIT_FILES:
        raise ValueError(f"split must be one of {tuple(SPLIT_FILES)}, got {split!r}")
    dataset_dir = Path(dataset_dir)
    scene_dir = dataset_dir / scene
    split_path = scene_dir / SPLIT_FILES[split]
    if split in OPTIONAL_SPLITS and not split_path.is_file():
        return []
    frames = []
    for sequence, line in _read_split_lines(split_path):
        seq = sequence_dir_name(sequence)
        seq_dir = scene_dir / seq
        if not seq_dir.is_dir():
            raise DatasetFormatError(split_path, f"names sequence {sequence} but {seq_dir} is missing", line=line)
        indices = sorted(
            int(m.group(1)) for p in seq_dir.iterdir() if (m := _COLOR_NAME.fullmatch(p.name))
        )
        if not indices:
            raise DatasetFormatError(split_path, f"sequence {sequence}: {seq_dir} has no frame-*.color.png", line=line)
        for index in indices:
            stem = frame_stem(index)
            frame = Frame(
                scene=scene,
                split=split,
                seq=seq,
                frame_index=index,
                img_path=f"{scene}/{seq}/{stem}.color.png",
                color_path=seq_dir / f"{stem}.color.png",
                depth_path=seq_dir / f"{stem}.depth.png",
                pose_path=seq_dir / f"{stem}.pose.txt",
            )
            if not frame.pose_path.is_file():
                raise DatasetFormatError(frame.pose_path, f"pose file of {frame.color_path.name} is missing")
            frames.append(frame)
    return frames


def _read_lines(path: Path, what: str) -> list[str]:
    if not path.is_file():
        raise DatasetFormatError(path, f"{what} is missing")
    try:
        return path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError:
        raise DatasetFormatError(path, "not UTF-8 text") from None


def _read_split_lines(path: Path) -> list[tuple[int, int]]:
    """(sequence, line number) of each non-blank line of a split file."""
    out: list[tuple[int, int]] = []
    seen: dict[int, int] = {}
    for line, text in enumerate(_read_lines(path, "split file"), start=1):
        text = text.strip()
        if not text:
            continue
        match = _SEQUENCE_LINE.fullmatch(text)
        if not match:
            raise DatasetFormatError(path, f"expected 'sequenceN', got {text!r}", line=line)
        sequence = int(match.group(1))
        if sequence in seen:
            raise DatasetFormatError(
                path, f"sequence {sequence} is listed again (first on line {seen[sequence]})", line=line
            )
        seen[sequence] = line
        out.append((sequence, line))
    return out
