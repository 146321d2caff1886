import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from larpose import pose


def random_quat(rng, n):
    return pose.normalize_quat(rng.normal(size=(n, 4)))


def half_turns():
    """Quaternions of 180-degree rotations about x, y, z and a diagonal: each Shepperd branch."""
    axes = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0]], dtype=np.float64)
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return np.concatenate([np.zeros((4, 1)), axes], axis=1)


def test_quat_to_rotmat_matches_scipy(rng):
    q = random_quat(rng, 64)
    expected = Rotation.from_quat(q, scalar_first=True).as_matrix()
    np.testing.assert_allclose(pose.quat_to_rotmat(q), expected, atol=1e-12)


def test_rotmat_to_quat_matches_scipy_and_is_canonical(rng):
    rot = Rotation.random(64, random_state=3).as_matrix()
    q = pose.rotmat_to_quat(rot)
    ref = Rotation.from_matrix(rot).as_quat(scalar_first=True)
    ref = np.where(ref[:, :1] < 0, -ref, ref)
    np.testing.assert_allclose(q, ref, atol=1e-12)
    assert np.all(q[:, 0] >= 0)


@pytest.mark.parametrize("q", list(half_turns()))
def test_rotmat_round_trip_at_180_degrees(q):
    rot = pose.quat_to_rotmat(q)
    back = pose.rotmat_to_quat(rot)
    assert pose.orientation_error_deg(back, q) < 1e-6
    np.testing.assert_allclose(pose.quat_to_rotmat(back), rot, atol=1e-12)
    assert pose.rotation_angle_deg(rot) == pytest.approx(180.0)


def test_quat_multiply_matches_scipy_composition(rng):
    q1, q2 = random_quat(rng, 32), random_quat(rng, 32)
    expected = (Rotation.from_quat(q1, scalar_first=True) * Rotation.from_quat(q2, scalar_first=True)).as_matrix()
    np.testing.assert_allclose(pose.quat_to_rotmat(pose.quat_multiply(q1, q2)), expected, atol=1e-12)


def test_matrix_round_trip(rng):
    t, q = rng.normal(size=(16, 3)), random_quat(rng, 16)
    t2, q2 = pose.matrix_to_pose(pose.pose_to_matrix(t, q))
    np.testing.assert_allclose(t2, t)
    np.testing.assert_allclose(q2, q, atol=1e-12)


def test_rejects_non_rigid_matrix():
    m = np.eye(4)
    m[0, 0] = 1.1
    with pytest.raises(ValueError, match="not a rigid"):
        pose.matrix_to_pose(m)
    m = np.eye(4)
    m[2, 2] = -1  # a reflection: orthonormal but det -1
    with pytest.raises(ValueError, match="not a rigid"):
        pose.matrix_to_pose(m)


def test_convention_relative_translation_is_world_frame():
    t1, q1 = np.array([1.0, 2, 3]), pose.rotmat_to_quat(Rotation.from_euler("z", 90, degrees=True).as_matrix())
    t2, q2 = np.array([1.0, 3, 3]), np.array([1.0, 0, 0, 0])
    t_rel, q_rel = pose.relative_pose(t1, q1, t2, q2)
    np.testing.assert_allclose(t_rel, [0, 1, 0])  # not rotated into camera 1's frame
    # R_rel = R1^T R2: a -90 degree turn about z
    np.testing.assert_allclose(pose.quat_to_rotmat(q_rel), Rotation.from_euler("z", -90, degrees=True).as_matrix(), atol=1e-12)


def test_applying_relative_pose_gives_target_and_inverse_gives_source(rng):
    t1, q1, t2, q2 = rng.normal(size=(8, 3)), random_quat(rng, 8), rng.normal(size=(8, 3)), random_quat(rng, 8)
    t_rel, q_rel = pose.relative_pose(t1, q1, t2, q2)
    t2b, q2b = pose.apply_relative_pose(t1, q1, t_rel, q_rel)
    np.testing.assert_allclose(t2b, t2, atol=1e-12)
    assert np.all(pose.orientation_error_deg(q2b, q2) < 1e-6)
    t_inv, q_inv = pose.invert_relative_pose(t_rel, q_rel)
    t21, q21 = pose.relative_pose(t2, q2, t1, q1)
    np.testing.assert_allclose(t_inv, t21, atol=1e-12)
    assert np.all(pose.orientation_error_deg(q_inv, q21) < 1e-6)
    t1b, q1b = pose.apply_relative_pose(t2, q2, t_inv, q_inv)
    np.testing.assert_allclose(t1b, t1, atol=1e-12)
    assert np.all(pose.orientation_error_deg(q1b, q1) < 1e-6)


def test_errors_of_pose_with_itself_are_zero_and_sign_invariant(rng):
    t, q = rng.normal(size=(16, 3)), random_quat(rng, 16)
    assert np.all(pose.position_error_m(t, t) == 0)
    # acos has slope -inf at 1: one float64 ulp below 1 reads as ~1e-6 degrees.
    np.testing.assert_allclose(pose.orientation_error_deg(q, q), 0.0, atol=1e-5)
    np.testing.assert_allclose(pose.orientation_error_deg(q, -q), 0.0, atol=1e-5)
    np.testing.assert_allclose(pose.orientation_error_deg(3 * q, q), 0.0, atol=1e-5)  # normalised first


def test_orientation_error_matches_scipy_and_reaches_180(rng):
    q1, q2 = random_quat(rng, 32), random_quat(rng, 32)
    rel = Rotation.from_quat(q1, scalar_first=True).inv() * Rotation.from_quat(q2, scalar_first=True)
    np.testing.assert_allclose(pose.orientation_error_deg(q1, q2), np.degrees(rel.magnitude()), atol=1e-6)
    assert pose.orientation_error_deg(np.array([1.0, 0, 0, 0]), np.array([0.0, 1, 0, 0])) == pytest.approx(180.0)


def test_position_error_is_euclidean():
    assert pose.position_error_m(np.array([0.0, 3, 4]), np.zeros(3)) == pytest.approx(5.0)


def test_rejects_wrong_shapes_and_zero_quaternion():
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\)"):
        pose.normalize_quat(np.zeros(3))
    with pytest.raises(ValueError, match="zero quaternion"):
        pose.normalize_quat(np.zeros(4))


def test_rotation_vector_quat_known_values_and_matches_scipy(rng):
    q = pose.rotation_vector_quat(np.array([[0.0, 0.0, np.pi / 2], [0.0, 0.0, 0.0], [np.pi, 0.0, 0.0]]))
    np.testing.assert_allclose(q, [[np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)], [1, 0, 0, 0], [0, 1, 0, 0]], atol=1e-12)
    rotvec = rng.normal(size=(50, 3))
    want = Rotation.from_rotvec(rotvec).as_quat()[:, [3, 0, 1, 2]]
    np.testing.assert_allclose(pose.rotation_vector_quat(rotvec), pose.normalize_quat(want), atol=1e-12)


def test_perturb_pose_moves_and_turns_by_exactly_the_amounts_in_spread_directions(rng):
    truth = np.concatenate([rng.normal(size=(2000, 3)), random_quat(rng, 2000)], axis=1)
    moved = pose.perturb_pose(truth, 0.3, 10.0, rng)
    np.testing.assert_allclose(pose.position_error_m(moved[:, :3], truth[:, :3]), 0.3, rtol=1e-12)
    np.testing.assert_allclose(pose.orientation_error_deg(moved[:, 3:], truth[:, 3:]), 10.0, atol=1e-6)
    directions = (moved[:, :3] - truth[:, :3]) / 0.3
    assert np.abs(directions.mean(axis=0)).max() < 0.1  # no preferred direction


def test_normalize_pose_normalises_and_rejects_non_finite_and_zero_rotation():
    out = pose.normalize_pose(np.array([1.0, 2, 3, -2, 0, 0, 0]))
    np.testing.assert_allclose(out, [1, 2, 3, 1, 0, 0, 0])
    with pytest.raises(ValueError, match="finite"):
        pose.normalize_pose(np.array([np.nan, 0, 0, 1, 0, 0, 0]))
    with pytest.raises(ValueError, match="finite"):
        pose.normalize_pose(np.array([0, 0, 0, np.inf, 0, 0, 0]))
    with pytest.raises(ValueError, match="zero"):
        pose.normalize_pose(np.zeros(7))
    with pytest.raises(ValueError, match=r"\(\.\.\., 7\)"):
        pose.normalize_pose(np.zeros(6))
