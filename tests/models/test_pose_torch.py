"""The torch twin agrees with the numpy original, 180-degree cases included."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from larpose import pose  # noqa: E402
from models import pose_torch  # noqa: E402
from tests.core.test_pose import half_turns, random_quat  # noqa: E402


def _t(a):
    return torch.from_numpy(np.asarray(a, dtype=np.float64))


@pytest.fixture
def batch(rng):
    q1 = np.concatenate([random_quat(rng, 60), half_turns()])
    q2 = np.concatenate([random_quat(rng, 60), half_turns()[::-1]])
    return rng.normal(size=(64, 3)), q1, rng.normal(size=(64, 3)), q2


def test_rotation_conversions_agree(batch):
    _, q1, _, _ = batch
    rot_np = pose.quat_to_rotmat(q1)
    np.testing.assert_allclose(pose_torch.quat_to_rotmat(_t(q1)).numpy(), rot_np, atol=1e-12)
    np.testing.assert_allclose(pose_torch.rotmat_to_quat(_t(rot_np)).numpy(), pose.rotmat_to_quat(rot_np), atol=1e-12)


@pytest.mark.parametrize("name", ["relative_pose", "apply_relative_pose"])
def test_relative_pose_functions_agree(batch, name):
    t1, q1, t2, q2 = batch
    out_np = getattr(pose, name)(t1, q1, t2, q2)
    out_t = getattr(pose_torch, name)(_t(t1), _t(q1), _t(t2), _t(q2))
    for a, b in zip(out_np, out_t):
        np.testing.assert_allclose(b.numpy(), a, atol=1e-12)


def test_inverse_and_errors_agree(batch):
    t1, q1, t2, q2 = batch
    for a, b in zip(pose.invert_relative_pose(t1, q1), pose_torch.invert_relative_pose(_t(t1), _t(q1))):
        np.testing.assert_allclose(b.numpy(), a, atol=1e-12)
    np.testing.assert_allclose(pose_torch.position_error_m(_t(t1), _t(t2)).numpy(), pose.position_error_m(t1, t2))
    np.testing.assert_allclose(pose_torch.orientation_error_deg(_t(q1), _t(q2)).numpy(), pose.orientation_error_deg(q1, q2), atol=1e-9)
    np.testing.assert_allclose(pose_torch.orientation_error_deg(_t(q1), -_t(q1)).numpy(), 0.0, atol=1e-5)


def test_query_from_relative_agrees_and_inverts_relative_pose(batch):
    t1, q1, t2, q2 = batch
    query, ref = pose.join_pose(t1, q1), pose.join_pose(t2, q2)
    rel = pose.join_pose(*pose.relative_pose(t1, q1, t2, q2)) * np.r_[1, 1, 1, -2, -2, -2, -2]  # q raw: scaled, sign flipped
    out_np = pose.query_from_relative(ref, rel)
    np.testing.assert_allclose(pose_torch.query_from_relative(_t(ref), _t(rel)).numpy(), out_np, atol=1e-12)
    np.testing.assert_allclose(out_np[:, :3], t1, atol=1e-12)
    assert np.all(pose.orientation_error_deg(out_np[:, 3:], q1) < 1e-5) and np.all(out_np[:, 3] >= 0)


def test_query_from_relative_translation_gain_agrees_and_keeps_the_rotation(batch):
    t1, q1, t2, q2 = batch
    ref = pose.join_pose(t2, q2)
    rel = pose.join_pose(*pose.relative_pose(t1, q1, t2, q2))
    full = pose.query_from_relative(ref, rel)
    for gain in (0.0, 0.4):
        out_np = pose.query_from_relative(ref, rel, gain)
        np.testing.assert_allclose(pose_torch.query_from_relative(_t(ref), _t(rel), gain).numpy(), out_np, atol=1e-12)
        np.testing.assert_allclose(out_np[:, :3], t2 + gain * (t1 - t2), atol=1e-12)
        np.testing.assert_allclose(out_np[:, 3:], full[:, 3:], atol=1e-12)


def test_float32_twin_is_close(batch):
    t1, q1, t2, q2 = batch
    t_rel, q_rel = pose_torch.relative_pose(*(torch.from_numpy(a.astype(np.float32)) for a in batch))
    ref_t, ref_q = pose.relative_pose(t1, q1, t2, q2)
    np.testing.assert_allclose(t_rel.numpy(), ref_t, atol=1e-5)
    assert np.all(pose.orientation_error_deg(q_rel.numpy(), ref_q) < 0.05)


def test_normalize_pose_agrees(batch):
    t1, q1, _, _ = batch
    raw = pose.join_pose(t1, q1 * np.r_[-3.0, -3.0, -3.0, -3.0])
    np.testing.assert_allclose(pose_torch.normalize_pose(_t(raw)).numpy(), pose.normalize_pose(raw), atol=1e-12)
