"""Tiny 7Scenes-layout folders built in tmp_path: 2 scenes, 2 frames per sequence."""

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from larpose.data.sevenscenes import write_pose_txt, write_split_file
from larpose.pose import normalize_quat, pose_to_matrix

# scene -> (train sequences, test sequences); "fire" first so alphabetical order is not file order.
TINY_LAYOUT = {"fire": ([1], [2]), "chess": ([1, 2], [3])}
FRAMES_PER_SEQUENCE = 2


def build_sevenscenes(root: Path, size=(640, 480), layout=TINY_LAYOUT, seed=7) -> dict[str, np.ndarray]:
    """Write a 7Scenes-layout folder; returns {img_path: world_from_cam (4, 4)} of every frame."""
    rng = np.random.default_rng(seed)
    poses = {}
    for scene, (train, test) in layout.items():
        write_split_file(root / scene / "TrainSplit.txt", train)
        write_split_file(root / scene / "TestSplit.txt", test)
        for sequence in train + test:
            seq_dir = root / scene / f"seq-{sequence:02d}"
            seq_dir.mkdir(parents=True)
            for frame in range(FRAMES_PER_SEQUENCE):
                stem = f"frame-{frame:06d}"
                colour = tuple(int(c) for c in rng.integers(0, 256, size=3))
                Image.new("RGB", size, colour).save(seq_dir / f"{stem}.color.png")
                world_from_cam = pose_to_matrix(rng.normal(size=3), normalize_quat(rng.normal(size=4)))
                write_pose_txt(seq_dir / f"{stem}.pose.txt", world_from_cam)
                poses[f"{scene}/seq-{sequence:02d}/{stem}.color.png"] = world_from_cam
    return poses


@pytest.fixture
def tiny_sevenscenes(tmp_path) -> tuple[Path, dict[str, np.ndarray]]:
    root = tmp_path / "tiny7"
    return root, build_sevenscenes(root)
