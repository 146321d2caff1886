"""Torch twin of ``larpose.pose``: same names, same argument order, same conventions, batched.

t: camera centre in world coordinates (metres); q: camera-to-world rotation, w first, w >= 0;
relative poses: t_rel = t2 - t1 (world frame), R_rel = R1^T R2. Everything here is traceable
by ``torch.export`` (no data-dependent Python control flow), so it runs inside ONNX graphs.
"""

from __future__ import annotations

import torch

from larpose.pose import HAMILTON

_EPS = 1e-12
_HAMILTON_16x4 = torch.from_numpy(HAMILTON.reshape(16, 4))


def normalize_quat(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternion with w >= 0. q: (..., 4) w first."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    return torch.where(q[..., :1] < 0, -q, q)


def quat_conjugate(q: torch.Tensor) -> torch.Tensor:
    """(w, -x, -y, -z). q: (..., 4)."""
    return torch.cat([q[..., :1], -q[..., 1:]], dim=-1)


def quat_multiply(q1: torch.Tensor, q2: torch.Tensor) -> torch.Tensor:
    """Hamilton product q1 * q2, w first, not renormalised: one outer product and one matrix product
    (``larpose.pose.HAMILTON``), five graph nodes once exported."""
    outer = (q1.unsqueeze(-1) * q2.unsqueeze(-2)).flatten(-2)
    return outer @ _HAMILTON_16x4.to(outer)  # its dtype and device


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4), normalised first."""
    w, x, y, z = normalize_quat(q).unbind(-1)
    return torch.stack(
        [
            torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        dim=-2,
    )


def rotmat_to_quat(rot: torch.Tensor) -> torch.Tensor:
    """Unit quaternions (..., 4), w >= 0, of rotation matrices (..., 3, 3) (Shepperd's method)."""
    m = rot
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    diag = torch.stack([m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], -1)
    choice = torch.cat([trace[..., None], diag], -1).argmax(-1)
    candidates = torch.stack(
        [
            torch.stack([1 + trace, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
            torch.stack([m[..., 2, 1] - m[..., 1, 2], 1 + 2 * m[..., 0, 0] - trace, m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
            torch.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 + 2 * m[..., 1, 1] - trace, m[..., 1, 2] + m[..., 2, 1]], -1),
            torch.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 + 2 * m[..., 2, 2] - trace], -1),
        ],
        dim=-2,
    )
    index = choice[..., None, None].expand(*choice.shape, 1, 4)
    return normalize_quat(torch.gather(candidates, -2, index)[..., 0, :])


def relative_pose(t1: torch.Tensor, q1: torch.Tensor, t2: torch.Tensor, q2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """t_rel = t2 - t1 (world frame), q_rel = q1^-1 * q2 (unit, w >= 0)."""
    return t2 - t1, normalize_quat(quat_multiply(quat_conjugate(normalize_quat(q1)), normalize_quat(q2)))


def apply_relative_pose(t1: torch.Tensor, q1: torch.Tensor, t_rel: torch.Tensor, q_rel: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """t2 = t1 + t_rel, q2 = q1 * q_rel (inputs normalised, output unit with w >= 0)."""
    return t1 + t_rel, normalize_quat(quat_multiply(normalize_quat(q1), normalize_quat(q_rel)))


def invert_relative_pose(t_rel: torch.Tensor, q_rel: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(-t_rel, conj(q_rel)): the relative pose from 2 back to 1."""
    return -t_rel, normalize_quat(quat_conjugate(q_rel))


def query_from_relative(pose: torch.Tensor, rel: torch.Tensor, translation_gain: float = 1.0) -> torch.Tensor:
    """The query pose (..., 7), unit q w >= 0, that a relative pose ``rel`` (query -> ``pose``, q raw) implies;
    ``translation_gain`` scales the translation applied (0: ``pose``'s position kept). One normalisation, of
    the product (as ``larpose.pose.query_from_relative``)."""
    (t_pose, q_pose), (t_rel, q_rel) = split_pose(pose), split_pose(rel)
    if translation_gain != 1.0:  # a Python constant: exported graphs hold no op for the default
        t_rel = translation_gain * t_rel
    return join_pose(t_pose - t_rel, normalize_quat(quat_multiply(q_pose, quat_conjugate(q_rel))))


def position_error_m(t_est: torch.Tensor, t_gt: torch.Tensor) -> torch.Tensor:
    """L2 distance (...,) in metres."""
    return (t_est - t_gt).norm(dim=-1)


def orientation_error_deg(q_est: torch.Tensor, q_gt: torch.Tensor) -> torch.Tensor:
    """2 acos(|<q_est, q_gt>|) in degrees after normalising, inner product clamped to [0, 1]."""
    dot = (normalize_quat(q_est) * normalize_quat(q_gt)).sum(-1).abs().clamp(0.0, 1.0)
    return torch.rad2deg(2 * torch.acos(dot))


def normalize_pose(pose: torch.Tensor) -> torch.Tensor:
    """The 7-vector pose (..., 7) with its quaternion normalised (unit, w >= 0). Traceable, so unchecked
    (the numpy original rejects non-finite values and zero quaternions)."""
    t, q = split_pose(pose)
    return join_pose(t, normalize_quat(q))


def split_pose(pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(t (..., 3), q (..., 4)) of a 7-vector pose (..., 7)."""
    return pose[..., :3], pose[..., 3:]


def join_pose(t: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """7-vector pose (..., 7) = [t, q]."""
    return torch.cat([t, q], dim=-1)
