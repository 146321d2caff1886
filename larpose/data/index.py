"""``larpose data index DIR``: the reference CSV labels of a 7Scenes-layout folder.

Writes ``DIR/labels/train.csv``, ``val.csv`` and ``test.csv`` (every scene together, each scene
split by its TrainSplit.txt / ValSplit.txt / TestSplit.txt; a missing ValSplit.txt is an empty
validation split, as in 7Scenes, and val.csv is written only if some scene has one), ``DIR/scenes.json`` if absent (alphabetical; an existing list is
kept and must name exactly the scene folders) and ``DIR/intrinsics.json`` if absent (the 7Scenes
defaults, allowed only when the images are 640x480). Everything is checked before anything is
written; the labels folder is replaced atomically. Re-running is cheap to reason about: if the
labels on disk are byte-identical to the new ones nothing is written, otherwise an existing
labels folder is an error unless ``overwrite``.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Literal

import numpy as np
from PIL import Image
from tqdm import tqdm

from larpose.data.intrinsics import INTRINSICS_FILE, SEVEN_SCENES, Intrinsics
from larpose.data.labels_csv import SPLITS, LabelTable
from larpose.data.scene_list import SCENES_FILE, SceneList
from larpose.data.sevenscenes import (
    OPTIONAL_SPLITS,
    SPLIT_FILES,
    Frame,
    check_splits_disjoint,
    list_frames,
    list_scenes,
    read_pose_txt,
)
from larpose.errors import DatasetFormatError
from larpose.fsio import atomic_dir
from larpose.pose import matrix_to_pose

log = logging.getLogger(__name__)

LABELS_DIR = "labels"


def main(dataset_dir: str | Path, overwrite: bool = False) -> Path:
    """Index `dataset_dir`; returns the labels folder ``DIR/labels``."""
    dataset_dir = Path(dataset_dir)
    scene_list = _scene_list(dataset_dir)
    frames = {split: [] for split in SPLITS}
    for scene in scene_list.names:
        check_splits_disjoint(dataset_dir / scene)
        for split in SPLITS:
            frames[split].extend(list_frames(dataset_dir, scene, split))
    all_frames = [frame for split in SPLITS for frame in frames[split]]
    if not all_frames:
        raise DatasetFormatError(dataset_dir, "no frames: every split file is empty")
    intrinsics_path = dataset_dir / INTRINSICS_FILE
    if intrinsics_path.is_file():
        intrinsics = Intrinsics.read(intrinsics_path)
    else:
        intrinsics = _default_intrinsics(dataset_dir, all_frames[0])

    poses: dict[Path, tuple[np.ndarray, np.ndarray]] = {}
    for frame in tqdm(all_frames, desc=f"indexing {dataset_dir.name}", unit="frame"):
        _check_image_size(frame, intrinsics)
        poses[frame.pose_path] = matrix_to_pose(read_pose_txt(frame.pose_path))
    tables = {split: _table(frames[split], poses) for split in SPLITS}
    for split in OPTIONAL_SPLITS:  # written only where some scene has the split file
        if not any((dataset_dir / scene / SPLIT_FILES[split]).is_file() for scene in scene_list.names):
            del tables[split]

    labels_dir = dataset_dir / LABELS_DIR
    if labels_dir.exists() and not overwrite:
        if _labels_match(labels_dir, tables):
            log.info("%s is up to date", labels_dir)
            return labels_dir
        raise DatasetFormatError(
            labels_dir, "already exists with other labels; pass --overwrite (overwrite=True) to replace it"
        )
    if not (dataset_dir / SCENES_FILE).is_file():
        scene_list.write(dataset_dir / SCENES_FILE)
    if not intrinsics_path.is_file():
        intrinsics.write(intrinsics_path)
    with atomic_dir(labels_dir, overwrite=True) as tmp:
        for split, table in tables.items():
            table.write(tmp / f"{split}.csv")
    log.info("wrote %s labels of %d scenes to %s", ", ".join(f"{len(t)} {s}" for s, t in tables.items()),
             len(scene_list), labels_dir)
    return labels_dir


def load_split(dataset_dir: str | Path, split: Literal["train", "val", "test"]) -> LabelTable:
    """The labels of one split, ``DIR/labels/<split>.csv`` (an empty table for a missing optional
    split: folders indexed before the validation split existed)."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    path = Path(dataset_dir) / LABELS_DIR / f"{split}.csv"
    if split in OPTIONAL_SPLITS and not path.is_file():
        return LabelTable.empty()
    if not path.is_file():
        raise DatasetFormatError(path, f"label file is missing; run `larpose data index {dataset_dir}` first")
    return LabelTable.read(path)


def _scene_list(dataset_dir: Path) -> SceneList:
    """DIR/scenes.json if present (it must name exactly the scene folders), else alphabetical."""
    found = list_scenes(dataset_dir)
    path = dataset_dir / SCENES_FILE
    if not path.is_file():
        if not found:
            raise DatasetFormatError(dataset_dir, "no scene folders (sub-folders with TrainSplit.txt or TestSplit.txt)")
        return SceneList(tuple(found))
    scene_list = SceneList.read(path)
    unlisted = sorted(set(found) - set(scene_list.names))
    if unlisted:
        raise DatasetFormatError(
            path, f"unknown scene folders {unlisted}: not in the scene list {list(scene_list.names)}"
        )
    for name in scene_list.names:
        for split, split_file in SPLIT_FILES.items():
            split_path = dataset_dir / name / split_file
            if split not in OPTIONAL_SPLITS and not split_path.is_file():
                raise DatasetFormatError(split_path, f"split file of listed scene {name!r} is missing")
    return scene_list


def _default_intrinsics(dataset_dir: Path, frame: Frame) -> Intrinsics:
    size = _image_size(frame.color_path)
    if size != (SEVEN_SCENES.width, SEVEN_SCENES.height):
        raise DatasetFormatError(
            dataset_dir / INTRINSICS_FILE,
            f"missing, and the images are {size[0]}x{size[1]}, not 7Scenes' 640x480, so no default applies; "
            'write it first, e.g. {"width": W, "height": H, "fx": ..., "fy": ..., "cx": ..., "cy": ..., '
            '"depth_unit_m": 0.001}',
        )
    return SEVEN_SCENES


def _image_size(path: Path) -> tuple[int, int]:
    if not path.is_file():
        raise DatasetFormatError(path, "colour image is missing")
    try:
        with Image.open(path) as image:
            return image.size
    except OSError as exc:
        raise DatasetFormatError(path, f"cannot read the image: {exc}") from None


def _check_image_size(frame: Frame, intrinsics: Intrinsics) -> None:
    size = _image_size(frame.color_path)
    if size != (intrinsics.width, intrinsics.height):
        raise DatasetFormatError(
            frame.color_path, f"is {size[0]}x{size[1]}, the intrinsics say {intrinsics.width}x{intrinsics.height}"
        )


def _table(frames: list[Frame], poses: dict[Path, tuple[np.ndarray, np.ndarray]]) -> LabelTable:
    return LabelTable(
        scene=np.array([f.scene for f in frames], dtype=np.str_),
        split=np.array([f.split for f in frames], dtype=np.str_),
        seq=np.array([f.seq for f in frames], dtype=np.str_),
        img_path=np.array([f.img_path for f in frames], dtype=np.str_),
        t=np.array([poses[f.pose_path][0] for f in frames], dtype=np.float64).reshape(-1, 3),
        q=np.array([poses[f.pose_path][1] for f in frames], dtype=np.float64).reshape(-1, 4),
    )


def _labels_match(labels_dir: Path, tables: dict[str, LabelTable]) -> bool:
    """Whether the split files on disk are exactly the files this run would write."""
    on_disk = sorted(p.name for p in labels_dir.iterdir())
    if on_disk != sorted(f"{split}.csv" for split in tables):
        return False
    return all(
        (labels_dir / f"{split}.csv").read_text(encoding="utf-8") == table.to_csv() for split, table in tables.items()
    )
