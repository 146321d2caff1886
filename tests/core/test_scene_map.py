"""Scene maps: plan axes seen from above, thinned training positions, adding one to a bundle."""

import json
import stat
from pathlib import Path

import numpy as np
import pytest

from larpose.bundle import load_manifest, write_bundle
from larpose.data.labels_csv import LabelTable
from larpose.errors import BundleError, ChecksumMismatch
from larpose.pose import rotmat_to_quat
from larpose.scene_map import SCENE_MAP_NAME, add_scene_map, build_scene_map, load_scene_map, plan_axes, scene_plan
from tests.core.test_bundle import _build

# Camera axes (x right, y down, z forward) as world columns.
Z_UP_LOOKING_ALONG_X = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=float)
Z_DOWN_LOOKING_ALONG_X = np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]], dtype=float)


def _quats(rot: np.ndarray, n: int) -> np.ndarray:
    return np.repeat(rotmat_to_quat(rot)[None], n, axis=0)


@pytest.mark.parametrize(("rot", "axes"), [
    (Z_UP_LOOKING_ALONG_X, (0, 1)),  # the rendered benchmark: x right, y up on the page
    (Z_DOWN_LOOKING_ALONG_X, (1, 0)),  # seen from -z: swapped, or the plan would be mirrored
    (np.eye(3), (0, 2)),  # 7Scenes-like, camera y = world y points down: x right, z up on the page
])
def test_plan_axes_look_from_above_unmirrored(rot, axes):
    assert plan_axes(_quats(rot, 3)) == axes
    right, up = np.eye(3)[list(axes)]
    assert np.cross(right, up) @ -rot[:, 1] > 0  # right x up points at the viewer above


def test_scene_plan_thins_to_a_grid_that_covers_every_camera():
    rng = np.random.default_rng(0)
    t = np.column_stack([rng.uniform(0, 6, 2000), rng.uniform(-1, 3, 2000), rng.uniform(1.2, 1.8, 2000)])
    plan = scene_plan(t, _quats(Z_UP_LOOKING_ALONG_X, len(t)), max_points=120)
    points = np.array(plan.points)
    assert len(points) <= 120 and plan.grid_m > 0.1  # 2000 random positions needed a coarser grid
    assert len(points) == len(np.unique(np.floor(t[:, :2] / plan.grid_m), axis=0))  # one per occupied cell
    nearest = np.abs(t[:, None, :2] - points[None]).max(axis=-1).min(axis=1)
    assert nearest.max() <= plan.grid_m + 0.005  # every camera shares a cell with a kept one
    low, high = np.array(plan.extent_min), np.array(plan.extent_max)
    assert np.all(low <= t[:, :2].min(axis=0)) and np.all(high >= t[:, :2].max(axis=0))
    assert np.all((points >= low) & (points <= high))
    assert plan.frames == 2000


def _labels(scenes: list[str], n: int = 50) -> LabelTable:
    rng = np.random.default_rng(1)
    return LabelTable(
        scene=np.array(scenes * n), split=np.array(["train"] * n * len(scenes)),
        seq=np.array(["seq-01"] * n * len(scenes)),
        img_path=np.array([f"x/{i}.png" for i in range(n * len(scenes))]),
        t=rng.uniform(0, 3, (n * len(scenes), 3)), q=_quats(Z_UP_LOOKING_ALONG_X, n * len(scenes)),
    )


def test_build_scene_map_leaves_out_scenes_without_frames():
    assert set(build_scene_map(_labels(["a"]), ["a", "b"]).scenes) == {"a"}
    with pytest.raises(ValueError, match="no training frame"):
        build_scene_map(_labels(["c"]), ["a", "b"])


def test_add_scene_map_to_an_existing_bundle(tmp_path: Path):
    bundle = write_bundle(tmp_path / "bundle", _build)
    assert load_manifest(bundle).scene_map is None
    csv = _labels(["a", "b"]).write(tmp_path / "train.csv")
    path = add_scene_map(bundle, csv)
    manifest = load_manifest(bundle, verify=True)
    assert manifest.scene_map.file == SCENE_MAP_NAME and SCENE_MAP_NAME in manifest.files()
    assert load_scene_map(bundle, manifest.scene_map) == build_scene_map(LabelTable.read(csv), ["a", "b"])
    assert stat.S_IMODE(path.stat().st_mode) == stat.S_IMODE((bundle / "manifest.json").stat().st_mode) == 0o644
    with pytest.raises(BundleError, match="has a scene map"):
        add_scene_map(bundle, csv)
    add_scene_map(bundle, csv, overwrite=True)
    plan = json.loads(path.read_text())
    plan["scenes"]["a"]["frames"] += 1
    path.write_text(json.dumps(plan))
    with pytest.raises(ChecksumMismatch):
        load_manifest(bundle, verify=True)
