"""Tiny 7Scenes-layout datasets for the training tests, built by hand.

Each scene is a textured wall, the plane z = WALL_Z in world coordinates, seen by cameras near the
origin looking along +z; colour and depth are ray-cast exactly, so overlaps between frames are known
in closed form (a translation parallel to the wall by k * WALL_Z / fx shifts the image by k pixels).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from larpose.data.intrinsics import Intrinsics
from larpose.data.scene_list import SceneList
from larpose.data.sevenscenes import write_depth_png, write_pose_txt, write_split_file

WALL_Z = 2.0
TINY = Intrinsics(width=64, height=48, fx=32.0, fy=32.0, cx=31.5, cy=23.5)
SCENES = ("aisle", "shelf")


def texture(scene: int, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 colour of the wall of `scene` at wall coordinates (x, y) metres."""
    f = 3.0 + scene
    rgb = np.stack([
        0.5 + 0.5 * np.sin(f * x + scene),
        0.5 + 0.5 * np.sin(f * y - scene),
        0.5 + 0.5 * np.sin(2.0 * (x + y) + 2 * scene),
    ], axis=-1)
    return np.round(255 * rgb).astype(np.uint8)


def render(world_from_cam: np.ndarray, intr: Intrinsics, scene: int) -> tuple[np.ndarray, np.ndarray]:
    """(rgb (H, W, 3) uint8, depth (H, W) metres) of the wall seen from world_from_cam."""
    u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height), indexing="xy")
    ray_cam = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, dtype=float)], -1)
    ray_world = ray_cam @ world_from_cam[:3, :3].T
    centre = world_from_cam[:3, 3]
    depth = (WALL_Z - centre[2]) / ray_world[..., 2]  # the camera-frame ray has z = 1
    point = centre + depth[..., None] * ray_world
    return texture(scene, point[..., 0], point[..., 1]), depth


def write_frame(root: Path, scene_name: str, seq: int, index: int, world_from_cam: np.ndarray,
                intr: Intrinsics, scene: int) -> None:
    folder = root / scene_name / f"seq-{seq:02d}"
    folder.mkdir(parents=True, exist_ok=True)
    rgb, depth = render(world_from_cam, intr, scene)
    Image.fromarray(rgb).save(folder / f"frame-{index:06d}.color.png")
    write_depth_png(folder / f"frame-{index:06d}.depth.png", depth)
    write_pose_txt(folder / f"frame-{index:06d}.pose.txt", world_from_cam)


def small_rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """(3, 3) rotation from small angles in radians (about y, x, z)."""
    cy, sy, cx, sx, cz, sz = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    r_y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    r_x = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    r_z = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return r_y @ r_x @ r_z


def build_dataset(root: Path, frames_per_seq: int = 12, test_frames: int = 8, seed: int = 0) -> Path:
    """Two scenes, train sequences 1 and 2, test sequence 3, indexed with `larpose data index`."""
    from larpose.data.index import main as index

    rng = np.random.default_rng(seed)
    for scene, name in enumerate(SCENES):
        for seq, n in ((1, frames_per_seq), (2, frames_per_seq), (3, test_frames)):
            phase = rng.uniform(0, 2 * np.pi, size=6)
            for i in range(n):
                s = i / max(n - 1, 1) * 2 * np.pi
                m = np.eye(4)
                m[:3, :3] = small_rotation(0.15 * np.sin(s + phase[0]), 0.1 * np.sin(s + phase[1]), 0.05 * np.sin(phase[2]))
                m[:3, 3] = [0.4 * np.sin(s + phase[3]), 0.3 * np.sin(s + phase[4]), 0.2 * np.sin(s + phase[5])]
                write_frame(root, name, seq, i, m, TINY, scene)
        write_split_file(root / name / "TrainSplit.txt", [1, 2])
        write_split_file(root / name / "TestSplit.txt", [3])
    SceneList(SCENES).write(root / "scenes.json")
    TINY.write(root / "intrinsics.json")
    index(root)
    return root


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_dataset(tmp_path_factory.mktemp("tiny") / "data")


@pytest.fixture(scope="session")
def smoke_run(tiny_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Every stage trained with the smoke profile on the tiny dataset (apr, pae, rpr, baselines)."""
    pytest.importorskip("torch")
    from training import train_apr, train_baselines, train_pae, train_rpr
    from training.profiles import SMOKE

    run_dir = tmp_path_factory.mktemp("smoke") / "run"
    for module in (train_apr, train_pae, train_rpr, train_baselines):
        module.main(SMOKE, tiny_dataset, run_dir)
    return run_dir
