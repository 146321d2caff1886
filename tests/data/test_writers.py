"""Round trips of the writers the renderer uses: poses, depth, labels, scene list, intrinsics."""

import numpy as np
import pytest

from larpose.data.intrinsics import SEVEN_SCENES, Intrinsics
from larpose.data.labels_csv import LabelTable
from larpose.data.scene_list import SceneList
from larpose.data.sevenscenes import read_depth_png, read_pose_txt, write_depth_png, write_pose_txt
from larpose.pose import normalize_quat, pose_to_matrix


def test_pose_txt_round_trip_is_exact(tmp_path, rng):
    world_from_cam = pose_to_matrix(rng.normal(size=3) * 5, normalize_quat(rng.normal(size=4)))
    path = write_pose_txt(tmp_path / "frame-000000.pose.txt", world_from_cam)
    assert path.read_text().count("\n") == 4
    np.testing.assert_array_equal(read_pose_txt(path), world_from_cam)


def test_write_pose_txt_refuses_a_non_rigid_matrix(tmp_path):
    with pytest.raises(ValueError, match="rigid"):
        write_pose_txt(tmp_path / "p.txt", np.diag([2.0, 1.0, 1.0, 1.0]))
    assert not (tmp_path / "p.txt").exists()


def test_depth_png_round_trip_in_millimetres(tmp_path):
    depth_m = np.array([[0.0, 1.2344, 1.2346, np.inf], [-1.0, 65.534, 65.535, np.nan]])
    path = write_depth_png(tmp_path / "d.depth.png", depth_m)
    got = read_depth_png(path)
    assert got.dtype == np.float32 and got.shape == (2, 4)
    expected = np.array([[0.0, 1.234, 1.235, 0.0], [0.0, 65.534, 0.0, 0.0]], dtype=np.float32)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-6)


def test_labels_round_trip_keeps_every_float(tmp_path, rng):
    q = normalize_quat(rng.normal(size=(5, 4)))
    table = LabelTable(
        scene=["b", "a", "b", "a", "a"],
        split=["train"] * 3 + ["test"] * 2,
        seq=["seq-01"] * 5,
        img_path=[f"x/seq-01/frame-{i:06d}.color.png" for i in range(5)],
        t=rng.normal(size=(5, 3)) * 1e3,
        q=q,
    )
    back = LabelTable.read(table.write(tmp_path / "labels" / "train.csv"))
    for name in ("scene", "split", "seq", "img_path"):
        np.testing.assert_array_equal(getattr(back, name), getattr(table, name))
    np.testing.assert_array_equal(back.t, table.t)
    np.testing.assert_array_equal(back.q, table.q)
    np.testing.assert_array_equal(back.source_lines, [2, 3, 4, 5, 6])


def test_scene_list_and_intrinsics_round_trip(tmp_path):
    scenes = SceneList(("shelf", "aisle", "checkout"))
    back = SceneList.read(scenes.write(tmp_path / "scenes.json"))
    assert back.names == ("shelf", "aisle", "checkout") and back.id_of("checkout") == 2
    assert Intrinsics.read(SEVEN_SCENES.write(tmp_path / "intrinsics.json")) == SEVEN_SCENES
