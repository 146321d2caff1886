from pathlib import Path

import numpy as np
import pytest

from larpose.data.index import load_split
from larpose.data.index import main as index
from larpose.data.intrinsics import Intrinsics
from larpose.data.scene_list import SceneList
from larpose.data.sevenscenes import write_split_file
from larpose.errors import DatasetFormatError
from larpose.pose import normalize_quat, orientation_error_deg, quat_multiply, relative_pose, rotation_vector_quat
from tests.training.conftest import TINY, WALL_Z, small_rotation, write_frame
from training.pairs import (
    PAIRS_HEADER,
    CamNetPairsConfig,
    Perturbation,
    _world_points,
    camnet_pairs,
    concat_pairs,
    depth_path_of,
    fit_perturbation,
    flip_pairs,
    keep_pair,
    pairs_from_indices,
    perturbed_pairs,
    read_pairs_csv,
    write_pairs_csv,
)

SHIFTS_PX = (0, 10, 30, 50, 62)
FULL_GRID = CamNetPairsConfig(grid_cols=64, grid_rows=48)


def _shifted_dataset(root: Path, shifts_px=SHIFTS_PX, yaw=None) -> Path:
    """One scene whose train frames look at the wall from translations of k * WALL_Z / fx along x,
    so frame j's pixels reappear |k_j - k_i| px further in frame i: overlap (64 - |dk|) / 64."""
    for i, k in enumerate(shifts_px):
        m = np.eye(4)
        m[0, 3] = k * WALL_Z / TINY.fx
        if yaw is not None:
            m[:3, :3] = small_rotation(yaw[i], 0.0, 0.0)
        write_frame(root, "wall", 1, i, m, TINY, 0)
    write_frame(root, "wall", 2, 0, np.eye(4), TINY, 0)
    write_split_file(root / "wall" / "TrainSplit.txt", [1])
    write_split_file(root / "wall" / "TestSplit.txt", [2])
    SceneList(("wall",)).write(root / "scenes.json")
    TINY.write(root / "intrinsics.json")
    index(root)
    return root


@pytest.fixture(scope="module")
def shifted(tmp_path_factory):
    return _shifted_dataset(tmp_path_factory.mktemp("shifted"))


def test_keep_rule_truth_table():
    r1 = np.array([0.5, 0.41, 0.35, 0.35, 0.2, 0.25, 0.05, 0.2, 0.5, 0.5])
    r2 = np.array([0.5, 0.9, 0.35, 0.35, 0.1, 0.1, 0.1, 0.3, 0.2, 0.5])
    angle = np.array([10, 29, 61, 45, 90, 0, 0, 0, 10, 30])
    expected = [True, True, True, False, True, False, False, False, False, False]
    assert keep_pair(r1, r2, angle).tolist() == expected


def test_overlap_pairs_follow_the_rule_on_known_overlaps(shifted):
    labels = load_split(shifted, "train")
    pairs = camnet_pairs(shifted, labels, SceneList.for_dataset(shifted), Intrinsics.for_dataset(shifted), FULL_GRID)
    got = set(zip(pairs.index_a.tolist(), pairs.index_b.tolist()))
    expected = set()
    for j, kj in enumerate(SHIFTS_PX):
        for i, ki in enumerate(SHIFTS_PX):
            overlap = (64 - abs(kj - ki)) / 64
            if i != j and keep_pair(overlap, overlap, 0.0):
                expected.add((j, i))
    # |dk| = 10, 20, 30, 32, 12 (kept, > 0.4), 50, 52 (kept, 0.05 < r < 0.25), 40 and 62 dropped
    assert got == expected
    assert {(0, 3), (3, 0), (1, 4), (2, 0)} <= got and not {(0, 4), (4, 0), (1, 3), (3, 1)} & got
    t_rel, q_rel = relative_pose(labels.t[pairs.index_a], labels.q[pairs.index_a],
                                 labels.t[pairs.index_b], labels.q[pairs.index_b])
    np.testing.assert_allclose(pairs.rel, np.concatenate([t_rel, q_rel], -1), atol=1e-12)


def test_overlap_pairs_use_the_rotation_angle(tmp_path):
    """Same 32 px shift (r = 0.5 both ways), but 40 degrees apart: neither < 30 nor > 60, dropped."""
    root = _shifted_dataset(tmp_path, shifts_px=(0, 0, 32), yaw=(0.0, np.radians(40), 0.0))
    labels = load_split(root, "train")
    pairs = camnet_pairs(root, labels, SceneList.for_dataset(root), Intrinsics.for_dataset(root), FULL_GRID)
    got = set(zip(pairs.index_a.tolist(), pairs.index_b.tolist()))
    assert (0, 2) in got and (2, 0) in got
    assert not {(0, 1), (1, 0)} & got  # yawed by 40 degrees


def test_regression_depth_is_read_from_the_depth_png(shifted):
    """The reference read `img_path.replace('pose.txt', 'depth.png')` of a .color.png path, i.e. the
    colour image as 8-bit 'depth' (0-0.255 m). Back-projected points must lie on the wall."""
    assert depth_path_of("wall/seq-01/frame-000003.color.png") == Path("wall/seq-01/frame-000003.depth.png")
    with pytest.raises(DatasetFormatError, match=".color.png"):
        depth_path_of("wall/seq-01/frame-000003.pose.txt")
    labels = load_split(shifted, "train")
    points, valid = _world_points(shifted, labels, np.arange(len(labels)), Intrinsics.for_dataset(shifted), FULL_GRID)
    assert valid.all()
    np.testing.assert_allclose(points[..., 2], WALL_Z, atol=1e-3)  # depth is stored in millimetres


def _pairs_fixture(rng, n=6):
    t = rng.normal(size=(n, 3))
    q = normalize_quat(rng.normal(size=(n, 4)))
    from larpose.data.labels_csv import LabelTable

    labels = LabelTable(scene=np.array(["s"] * n), split=np.array(["train"] * n), seq=np.array(["seq-01"] * n),
                        img_path=np.array([f"s/seq-01/frame-{i:06d}.color.png" for i in range(n)]), t=t, q=q)
    scene_ids = np.zeros(n, dtype=np.int64)
    return labels, scene_ids, pairs_from_indices(labels, scene_ids, np.array([0, 1, 2, 3]), np.array([1, 2, 3, 5]))


def test_flip_swaps_and_inverts_exactly(rng):
    labels, scene_ids, pairs = _pairs_fixture(rng)
    mask = np.array([True, False, True, False])
    flipped = flip_pairs(pairs, mask)
    assert flipped.index_a.tolist() == [1, 1, 3, 3] and flipped.index_b.tolist() == [0, 2, 2, 5]
    direct = pairs_from_indices(labels, scene_ids, flipped.index_a, flipped.index_b)
    np.testing.assert_allclose(flipped.rel, direct.rel, atol=1e-12)
    np.testing.assert_array_equal(flipped.pose_a, direct.pose_a)
    np.testing.assert_array_equal(flipped.pose_b, direct.pose_b)
    back = flip_pairs(flipped, mask)
    np.testing.assert_allclose(back.rel, pairs.rel, atol=1e-12)


def test_regression_flip_never_mutates_the_pair_table(rng):
    """The reference flipped `rel_pose`, a numpy view, in place: with num_workers=0 a label flipped in
    one epoch stayed flipped (and was flipped again) in the next. Here epochs share one table."""
    labels, scene_ids, pairs = _pairs_fixture(rng)
    before = {f: getattr(pairs, f).copy() for f in ("index_a", "index_b", "pose_a", "pose_b", "rel")}
    for epoch in range(4):
        flipped = flip_pairs(pairs, np.ones(len(pairs), dtype=bool))
        for f, value in before.items():
            np.testing.assert_array_equal(getattr(pairs, f), value)
            assert not np.shares_memory(getattr(flipped, f), getattr(pairs, f))
        direct = pairs_from_indices(labels, scene_ids, flipped.index_a, flipped.index_b)
        np.testing.assert_allclose(flipped.rel, direct.rel, atol=1e-12)


def test_rejects_flip_of_a_pair_without_reference_image(rng):
    labels, scene_ids, _ = _pairs_fixture(rng)
    perturbed = perturbed_pairs(labels, scene_ids, np.arange(3), Perturbation(), rng)
    with pytest.raises(ValueError, match="reference image"):
        flip_pairs(perturbed, np.array([False, True, False]))


def test_perturbed_pairs_follow_the_noise_model(rng):
    n = 20000
    labels, scene_ids, _ = _pairs_fixture(rng, n)
    noise = Perturbation(position_std_m=(0.1, 0.2, 0.4), rotation_rms_deg=6.0, scale_range=(1.0, 1.0))
    pairs = perturbed_pairs(labels, scene_ids, np.arange(n), noise, np.random.default_rng(0))
    assert (pairs.index_b == -1).all() and pairs.index_a.tolist() == list(range(n))
    np.testing.assert_allclose((pairs.pose_b[:, :3] - pairs.pose_a[:, :3]).std(0), [0.1, 0.2, 0.4], rtol=0.03)
    angle = orientation_error_deg(pairs.pose_b[:, 3:], pairs.pose_a[:, 3:])
    assert np.sqrt(np.mean(angle**2)) == pytest.approx(6.0, rel=0.03)
    t_rel, q_rel = relative_pose(pairs.pose_a[:, :3], pairs.pose_a[:, 3:], pairs.pose_b[:, :3], pairs.pose_b[:, 3:])
    np.testing.assert_allclose(pairs.rel, np.concatenate([t_rel, q_rel], -1), atol=1e-12)
    # ... and fitting recovers the noise from such "estimates"
    fitted = fit_perturbation(pairs.pose_b[:, :3], pairs.pose_b[:, 3:], pairs.pose_a[:, :3], pairs.pose_a[:, 3:])
    np.testing.assert_allclose(fitted.position_std_m, [0.1, 0.2, 0.4], rtol=0.03)
    assert fitted.rotation_rms_deg == pytest.approx(6.0, rel=0.03)


def test_fit_perturbation_exact_values():
    t_gt = np.zeros((2, 3))
    t_est = np.array([[0.3, 0.0, -1.0], [-0.3, 0.4, 1.0]])
    q_gt = np.array([[1.0, 0, 0, 0], [1.0, 0, 0, 0]])
    q_est = np.array([[np.cos(np.radians(5)), np.sin(np.radians(5)), 0, 0], [1.0, 0, 0, 0]])  # 10 and 0 degrees
    fitted = fit_perturbation(t_est, q_est, t_gt, q_gt)
    np.testing.assert_allclose(fitted.position_std_m, [0.3, np.sqrt(0.08), 1.0])
    assert fitted.rotation_rms_deg == pytest.approx(np.sqrt(50.0))


def test_pairs_csv_round_trip_in_the_reference_format(tmp_path, rng):
    labels, scene_ids, pairs = _pairs_fixture(rng)
    both = concat_pairs([pairs, perturbed_pairs(labels, scene_ids, np.arange(2), Perturbation(), rng)])
    scene_list = SceneList(("s",))
    path = write_pairs_csv(tmp_path / "pairs.csv", both, labels, scene_list)
    lines = path.read_text().splitlines()
    assert lines[0] == ("img_path_a,scene_a,scene_id_a,x1_a,x2_a,x3_a,q1_a,q2_a,q3_a,q4_a,"
                        "img_path_b,scene_b,scene_id_b,x1_b,x2_b,x3_b,q1_b,q2_b,q3_b,q4_b,"
                        "x1_ab,x2_ab,x3_ab,q1_ab,q2_ab,q3_ab,q4_ab")
    assert lines[0].split(",") == list(PAIRS_HEADER) and len(lines) == 1 + len(both)
    assert lines[-1].split(",")[10] == ""  # perturbed: no reference image
    back = read_pairs_csv(path, labels, scene_list)
    for f in ("index_a", "index_b", "scene_id", "pose_a", "pose_b", "rel"):
        np.testing.assert_array_equal(getattr(back, f), getattr(both, f))
    assert list(tmp_path.iterdir()) == [path]  # atomic write leaves no temporary file


def test_rejects_malformed_pairs_csv_naming_the_line(tmp_path, rng):
    labels, scene_ids, pairs = _pairs_fixture(rng)
    path = write_pairs_csv(tmp_path / "pairs.csv", pairs, labels, SceneList(("s",)))
    lines = path.read_text().splitlines()
    lines[3] = lines[3].replace(",s,0,", ",s,1,", 1)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetFormatError, match=r"pairs.csv:4: .*scene"):
        read_pairs_csv(path, labels, SceneList(("s",)))
    path.write_text("\n".join(lines[:2] + [lines[2][:40]]) + "\n")  # a partial row
    with pytest.raises(DatasetFormatError, match=r"pairs.csv:3: expected 27 fields"):
        read_pairs_csv(path, labels, SceneList(("s",)))


def test_perturbation_composes_noise_in_the_query_camera_frame(rng):
    """q_b = q_a * q_noise, t_b = t_a + noise; the draws are scale, position noise, rotation noise."""
    labels, scene_ids, _ = _pairs_fixture(rng)
    labels, scene_ids = labels.select(np.arange(3)), scene_ids[:3]
    noise = Perturbation(position_std_m=(0.1, 0.1, 0.1), rotation_rms_deg=5.0, scale_range=(1.0, 1.0))
    pairs = perturbed_pairs(labels, scene_ids, np.arange(3), noise, np.random.default_rng(5))
    draws = np.random.default_rng(5)
    draws.uniform(1.0, 1.0, size=(3, 1))
    t_noise = draws.normal(size=(3, 3)) * 0.1
    q_noise = rotation_vector_quat(draws.normal(size=(3, 3)) * np.radians(5.0) / np.sqrt(3.0))
    np.testing.assert_allclose(pairs.pose_b[:, :3], labels.t + t_noise, atol=1e-12)
    np.testing.assert_allclose(pairs.pose_b[:, 3:], normalize_quat(quat_multiply(labels.q, q_noise)), atol=1e-12)


def test_perturbation_is_fitted_to_recognised_frames_and_scaled(rng):
    pytest.importorskip("torch")
    from training.datasets import Split
    from training.profiles import PerturbationConfig
    from training.train_rpr import perturbation_for

    labels, _, _ = _pairs_fixture(rng)
    labels = labels.select(np.arange(4))
    split = Split.of(labels, SceneList(("s",)))
    pose_pred = split.poses.astype(np.float64).copy()
    pose_pred[0, :3] += [0.2, 0.0, 0.0]
    pose_pred[1, :3] -= [0.2, 0.0, 0.0]
    pose_pred[3, :3] += [50.0, 50.0, 50.0]  # this frame's scene was not recognised
    latents = {"pose_pred": pose_pred, "scene_pred": np.array([0, 0, 0, 1])}
    noise = perturbation_for(PerturbationConfig(source="fit", fit_scale=2.0), latents, split)
    rms_x = np.sqrt((0.2**2 + 0.2**2) / 3)
    np.testing.assert_allclose(noise.position_std_m, [2 * rms_x, 0.0, 0.0], atol=1e-6)
    assert noise.rotation_rms_deg == pytest.approx(0.0, abs=1e-3)
    fixed = PerturbationConfig(source="fixed")
    assert perturbation_for(fixed, latents, split) == fixed.fixed
