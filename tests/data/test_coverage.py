"""Coverage figures on hand-made poses: chance, the oracle nearest view and the covered fractions."""

import json

import numpy as np
import pytest

from larpose.data.coverage import coverage, main, nearest_views, scene_coverage
from larpose.data.labels_csv import LabelTable
from larpose.pose import normalize_quat, orientation_error_deg, quat_mean


def yaw_quat(deg: float) -> np.ndarray:
    half = np.radians(deg) / 2
    return np.array([np.cos(half), 0.0, 0.0, np.sin(half)])


def table(scene: str, split: str, t: list, yaw_deg: list) -> LabelTable:
    n = len(t)
    return LabelTable(scene=[scene] * n, split=[split] * n, seq=["seq-01"] * n,
                      img_path=[f"{scene}/seq-01/frame-{i:06d}.color.png" for i in range(n)],
                      t=np.asarray(t, dtype=float), q=np.stack([yaw_quat(d) for d in yaw_deg]))


@pytest.mark.parametrize("offset_m, yaw_deg, covered", [
    (0.4, 20.0, True),
    (0.6, 20.0, False),
    (0.4, 40.0, False),
    (0.0, 29.0, True),
])
def test_covered_within_half_metre_and_thirty_degrees(offset_m, yaw_deg, covered):
    train = table("a", "train", [[0.0, 0.0, 1.5], [5.0, 5.0, 1.5]], [0.0, 0.0])
    test = table("a", "test", [[offset_m, 0.0, 1.5]], [yaw_deg])
    figures = scene_coverage(test, train)
    assert figures["covered_50cm_30deg"] == (1.0 if covered else 0.0)
    assert figures["covered_25cm_15deg"] == 0.0 or (offset_m <= 0.25 and yaw_deg <= 15)
    assert figures["oracle_position_m"] == pytest.approx(offset_m)
    assert figures["oracle_orientation_deg"] == pytest.approx(yaw_deg)


def test_nearest_view_trades_distance_against_angle():
    """Cost max(dt / 0.5 m, dq / 30 deg): a frame 0.3 m and 0 deg away (0.6) beats one 0 m and 25 deg (0.83)."""
    t_ref = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0]])
    q_ref = np.stack([yaw_quat(25.0), yaw_quat(0.0)])
    near = nearest_views(np.zeros((1, 3)), yaw_quat(0.0)[None], t_ref, q_ref)
    assert near.index.tolist() == [1]
    assert near.position_m[0] == pytest.approx(0.3)
    assert near.orientation_deg[0] == pytest.approx(0.0, abs=1e-6)


def test_chance_is_the_centroid_and_mean_rotation():
    train = table("a", "train", [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]], [-10.0, 10.0])
    test = table("a", "test", [[1.0, 1.0, 0.0]], [30.0])
    figures = scene_coverage(test, train)
    assert figures["chance_position_m"] == pytest.approx(1.0)
    assert figures["chance_orientation_deg"] == pytest.approx(30.0)


def test_quat_mean_is_sign_blind_and_weighted():
    q = np.stack([yaw_quat(-20.0), -yaw_quat(20.0)])
    assert orientation_error_deg(quat_mean(q), yaw_quat(0.0)) == pytest.approx(0.0, abs=1e-6)
    weighted = quat_mean(q, weights=np.array([1.0, 0.0]))
    assert orientation_error_deg(weighted, normalize_quat(yaw_quat(-20.0))) == pytest.approx(0.0, abs=1e-6)


def test_overall_is_mean_of_medians_and_frame_weighted_coverage():
    train = LabelTable.concat([table("a", "train", [[0, 0, 0]], [0]), table("b", "train", [[0, 0, 0]], [0])])
    test = LabelTable.concat([table("a", "test", [[0.1, 0, 0]] * 3, [0] * 3), table("b", "test", [[2.0, 0, 0]], [0])])
    report = coverage(test, train)
    assert report["overall"]["oracle_position_m"] == pytest.approx((0.1 + 2.0) / 2)
    assert report["overall"]["covered_50cm_30deg"] == pytest.approx(3 / 4)
    assert report["overall"]["min_scene_covered_50cm_30deg"] == 0.0


def test_a_scene_without_training_frames_is_an_error():
    with pytest.raises(ValueError, match="no reference"):
        coverage(table("b", "test", [[0, 0, 0]], [0]), table("a", "train", [[0, 0, 0]], [0]))


def test_main_scores_a_held_out_folder_against_a_training_folder(tmp_path):
    train_dir, held_out = tmp_path / "train", tmp_path / "held_out"
    table("a", "train", [[0, 0, 0], [1, 0, 0]], [0, 0]).write(train_dir / "labels" / "train.csv")
    table("a", "test", [[0.2, 0, 0]], [10]).write(held_out / "labels" / "test.csv")
    LabelTable.empty().write(held_out / "labels" / "train.csv")
    report = main(held_out, against=train_dir, plots=False)
    written = json.loads((held_out / "coverage" / "coverage.json").read_text())
    assert written["test"]["overall"]["covered_50cm_30deg"] == report["test"]["overall"]["covered_50cm_30deg"] == 1.0
    assert "val" not in report
    with pytest.raises(ValueError, match="no training frames"):
        main(held_out, plots=False)
