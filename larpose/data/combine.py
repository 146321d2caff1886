"""``larpose data combine BASE EXTRA... --out DIR``: BASE with the training walks of other datasets added.

A store mapped again (new walks of the same scenes) becomes one training set. Per scene, DIR holds
BASE's training sequences, then each EXTRA's training sequences, then BASE's validation and test
sequences, renumbered in that order (seq-01 ...); validation and test are BASE's alone. Every
dataset must have BASE's scene list and intrinsics. Frames are hard links where the filesystem
allows (copies otherwise). DIR is indexed before it is renamed into place, so a failed combine
leaves nothing behind.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from larpose.data.index import main as index
from larpose.data.intrinsics import INTRINSICS_FILE, Intrinsics
from larpose.data.scene_list import SCENES_FILE, SceneList
from larpose.data.sevenscenes import SPLIT_FILES, read_split_file, sequence_dir_name, write_split_file
from larpose.errors import DatasetFormatError
from larpose.fsio import atomic_dir


def main(base_dir: str | Path, extra_dirs: list[str | Path], out_dir: str | Path, overwrite: bool = False) -> Path:
    """Write the combined dataset DIR (indexed); returns DIR."""
    base_dir, out_dir = Path(base_dir), Path(out_dir)
    scene_list = SceneList.for_dataset(base_dir)
    intrinsics = Intrinsics.read(base_dir / INTRINSICS_FILE)
    extras = [Path(d) for d in extra_dirs]
    for extra in extras:
        scene_list.check_dataset(extra, base_dir)
        if Intrinsics.read(extra / INTRINSICS_FILE) != intrinsics:
            raise DatasetFormatError(extra / INTRINSICS_FILE, f"intrinsics differ from {base_dir}'s")
    with atomic_dir(out_dir, overwrite) as tmp:
        scene_list.write(tmp / SCENES_FILE)
        intrinsics.write(tmp / INTRINSICS_FILE)
        for scene in scene_list.names:
            _combine_scene(scene, base_dir, extras, tmp)
        index(tmp)
    return out_dir


def _combine_scene(scene: str, base_dir: Path, extras: list[Path], out_dir: Path) -> None:
    held_out = ("val", "test") if (base_dir / scene / SPLIT_FILES["val"]).is_file() else ("test",)
    sources = [("train", base_dir), *(("train", extra) for extra in extras), *((s, base_dir) for s in held_out)]
    numbers: dict[str, list[int]] = {split: [] for split in ("train", *held_out)}
    number = 0
    for split, dataset in sources:
        for sequence in read_split_file(dataset / scene / SPLIT_FILES[split]):
            number += 1
            shutil.copytree(dataset / scene / sequence_dir_name(sequence), out_dir / scene / sequence_dir_name(number),
                            copy_function=_link_or_copy)
            numbers[split].append(number)
    for split, sequences in numbers.items():
        write_split_file(out_dir / scene / SPLIT_FILES[split], sequences)


def _link_or_copy(src: str, dst: str) -> str:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)
    return dst
