"""Camera pose math, numpy original (``models/pose_torch.py`` is the torch twin).

Conventions, used everywhere in larpose:

- A pose is (t, q): t is the camera centre in world coordinates (metres), q the camera-to-world
  rotation as a unit quaternion, **w first** (w, x, y, z), canonical sign w >= 0.
  ``world_from_cam`` is the matching 4x4 camera-to-world matrix (7Scenes ``.pose.txt``).
- A 7-vector pose is ``[t (3), q (4)]``, as in the reference CSV labels.
- Relative poses follow the reference code: ``t_rel = t2 - t1`` in the **world frame** (not
  rotated into camera 1) and ``R_rel = R1^T R2``, so ``t2 = t1 + t_rel`` and ``R2 = R1 R_rel``.

All functions are batched over leading dimensions ``...`` and accept float32 or float64.
"""

from __future__ import annotations

import numpy as np

RIGID_TOLERANCE = 1e-4
"""Largest |R^T R - I| entry, |det R - 1| and bottom-row deviation accepted as rigid."""


def _check_last(name: str, a: np.ndarray, size: int) -> None:
    if a.shape[-1:] != (size,):
        raise ValueError(f"{name} must have shape (..., {size}), got {a.shape}")


def normalize_quat(q: np.ndarray) -> np.ndarray:
    """Unit quaternion with w >= 0. q: (..., 4) w first, any non-zero norm."""
    q = np.asarray(q)
    _check_last("q", q, 4)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm == 0):
        raise ValueError("cannot normalise a zero quaternion")
    q = q / norm
    return np.where(q[..., :1] < 0, -q, q)


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """(w, -x, -y, -z): the inverse rotation of a unit quaternion. q: (..., 4)."""
    q = np.asarray(q)
    _check_last("q", q, 4)
    return q * np.array([1, -1, -1, -1], dtype=q.dtype)


def _hamilton_table() -> np.ndarray:
    table = np.zeros((4, 4, 4))
    for i, j, k, sign in [(0, 0, 0, 1), (1, 1, 0, -1), (2, 2, 0, -1), (3, 3, 0, -1),
                          (0, 1, 1, 1), (1, 0, 1, 1), (2, 3, 1, 1), (3, 2, 1, -1),
                          (0, 2, 2, 1), (1, 3, 2, -1), (2, 0, 2, 1), (3, 1, 2, 1),
                          (0, 3, 3, 1), (1, 2, 3, 1), (2, 1, 3, -1), (3, 0, 3, 1)]:
        table[i, j, k] = sign
    return table


HAMILTON = _hamilton_table()
"""(4, 4, 4) signs of the Hamilton product: (q1 * q2)_k = sum_ij q1_i q2_j HAMILTON[i, j, k] (w first).
As a table the product is one outer product and one matrix product, a handful of graph nodes (the torch
twin's form inside the refine graphs) instead of sixteen products and twelve sums."""


def quat_multiply(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Hamilton product q1 * q2 (rotation q2 first, then q1), w first, not renormalised."""
    q1, q2 = np.asarray(q1), np.asarray(q2)
    _check_last("q1", q1, 4)
    _check_last("q2", q2, 4)
    return np.einsum("...i,...j,ijk->...k", q1, q2, HAMILTON.astype(np.result_type(q1, q2)))


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (..., 3, 3) of quaternion q (..., 4), w first; q is normalised first."""
    w, x, y, z = np.moveaxis(normalize_quat(q), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def rotmat_to_quat(rot: np.ndarray) -> np.ndarray:
    """Unit quaternion (..., 4), w first, w >= 0, of rotation matrices (..., 3, 3).

    Shepperd's method: each matrix uses the branch of its largest of (trace, diagonal), which
    stays accurate near 180 degrees where the trace branch alone loses precision.
    """
    rot = np.asarray(rot)
    if rot.shape[-2:] != (3, 3):
        raise ValueError(f"rot must have shape (..., 3, 3), got {rot.shape}")
    m = rot
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    diag = np.stack([m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], -1)
    choice = np.argmax(np.concatenate([trace[..., None], diag], -1), -1)
    candidates = np.stack(
        [
            np.stack([1 + trace, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
            np.stack([m[..., 2, 1] - m[..., 1, 2], 1 + 2 * m[..., 0, 0] - trace, m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
            np.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 + 2 * m[..., 1, 1] - trace, m[..., 1, 2] + m[..., 2, 1]], -1),
            np.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 + 2 * m[..., 2, 2] - trace], -1),
        ],
        axis=-2,
    )
    q = np.take_along_axis(candidates, choice[..., None, None], axis=-2)[..., 0, :]
    return normalize_quat(q)


def pose_to_matrix(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    """4x4 ``world_from_cam`` (..., 4, 4) from camera centre t (..., 3) and rotation q (..., 4)."""
    t = np.asarray(t)
    _check_last("t", t, 3)
    rot = quat_to_rotmat(q)
    batch = np.broadcast_shapes(t.shape[:-1], rot.shape[:-2])
    out = np.zeros(batch + (4, 4), dtype=np.result_type(t, rot))
    out[..., :3, :3] = rot
    out[..., :3, 3] = t
    out[..., 3, 3] = 1
    return out


def rigidity_error(world_from_cam: np.ndarray) -> np.ndarray:
    """Largest deviation (...,) of a 4x4 matrix from a rigid transform (orthonormal, det +1)."""
    m = np.asarray(world_from_cam, dtype=np.float64)
    if m.shape[-2:] != (4, 4):
        raise ValueError(f"world_from_cam must have shape (..., 4, 4), got {m.shape}")
    rot = m[..., :3, :3]
    ortho = np.abs(np.swapaxes(rot, -1, -2) @ rot - np.eye(3)).max(axis=(-1, -2))
    det = np.abs(np.linalg.det(rot) - 1)
    bottom = np.abs(m[..., 3, :] - np.array([0, 0, 0, 1])).max(axis=-1)
    return np.maximum(np.maximum(ortho, det), bottom)


def matrix_to_pose(world_from_cam: np.ndarray, tol: float = RIGID_TOLERANCE) -> tuple[np.ndarray, np.ndarray]:
    """(t (..., 3), q (..., 4)) of a 4x4 camera-to-world matrix; ValueError if it is not rigid."""
    m = np.asarray(world_from_cam)
    worst = float(np.max(rigidity_error(m), initial=0.0))
    if worst > tol:
        raise ValueError(f"matrix is not a rigid transform (deviation {worst:.2e} > {tol:.0e})")
    return m[..., :3, 3].copy(), rotmat_to_quat(m[..., :3, :3])


def relative_pose(t1: np.ndarray, q1: np.ndarray, t2: np.ndarray, q2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Relative pose taking pose 1 to pose 2 (reference convention).

    t1, t2: (..., 3) metres, world frame. q1, q2: (..., 4) w first.
    Returns t_rel = t2 - t1 (world frame) and q_rel = q1^-1 * q2, unit, w >= 0.
    """
    return np.asarray(t2) - np.asarray(t1), normalize_quat(quat_multiply(quat_conjugate(normalize_quat(q1)), normalize_quat(q2)))


def apply_relative_pose(t1: np.ndarray, q1: np.ndarray, t_rel: np.ndarray, q_rel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pose 2 from pose 1 and a relative pose (reference convention).

    t1, t_rel: (..., 3) metres, world frame. q1, q_rel: (..., 4) w first, normalised here.
    Returns t2 = t1 + t_rel and q2 = q1 * q_rel, unit, w >= 0.
    """
    return np.asarray(t1) + np.asarray(t_rel), normalize_quat(quat_multiply(normalize_quat(q1), normalize_quat(q_rel)))


def invert_relative_pose(t_rel: np.ndarray, q_rel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The relative pose from 2 back to 1: (-t_rel, conj(q_rel)), so relative_pose(2, 1) exactly."""
    return -np.asarray(t_rel), normalize_quat(quat_conjugate(np.asarray(q_rel)))


def query_from_relative(pose: np.ndarray, rel: np.ndarray, translation_gain: float = 1.0) -> np.ndarray:
    """The query pose (..., 7), unit q w >= 0, that a relative pose `rel` (query -> `pose`, q raw)
    implies: `rel` inverted and applied onto `pose`. `translation_gain` scales the translation applied
    (1: all of it; 0: the query keeps `pose`'s position and takes the relative rotation only).

    One normalisation, of the product: q_pose * conj(q_rel) scaled by any positive factor is the same
    rotation, so normalising its factors first (as invert then apply would) changes nothing."""
    (t_pose, q_pose), (t_rel, q_rel) = split_pose(pose), split_pose(rel)
    return join_pose(t_pose - translation_gain * t_rel, normalize_quat(quat_multiply(q_pose, quat_conjugate(q_rel))))


def quat_mean(q: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Chordal L2 mean rotation (4,) of unit quaternions (N, 4), optionally weighted (N,): the
    eigenvector of the largest eigenvalue of sum w q q^T (sign-blind, so q and -q agree)."""
    q = normalize_quat(np.asarray(q, dtype=np.float64))
    if q.ndim != 2 or len(q) == 0:
        raise ValueError(f"q must have shape (N, 4) with N >= 1, got {q.shape}")
    w = np.ones(len(q)) if weights is None else np.asarray(weights, dtype=np.float64)
    _, vectors = np.linalg.eigh(np.einsum("n,ni,nj->ij", w, q, q))
    return normalize_quat(vectors[:, -1])


def position_error_m(t_est: np.ndarray, t_gt: np.ndarray) -> np.ndarray:
    """L2 distance (...,) in metres between camera centres (..., 3)."""
    return np.linalg.norm(np.asarray(t_est, dtype=np.float64) - np.asarray(t_gt, dtype=np.float64), axis=-1)


def orientation_error_deg(q_est: np.ndarray, q_gt: np.ndarray) -> np.ndarray:
    """Angle (...,) in degrees between rotations: 2 acos(|<q_est, q_gt>|) after normalising.

    The inner product is clamped to [0, 1], so q and -q give 0 and rounding never yields NaN
    (the reference leaves it unclamped and drops the NaNs with nanmedian).
    """
    q_est = normalize_quat(np.asarray(q_est, dtype=np.float64))
    q_gt = normalize_quat(np.asarray(q_gt, dtype=np.float64))
    dot = np.clip(np.abs(np.sum(q_est * q_gt, axis=-1)), 0.0, 1.0)
    return np.degrees(2 * np.arccos(dot))


def rotation_angle_deg(rot: np.ndarray) -> np.ndarray:
    """Rotation angle (...,) in degrees of matrices (..., 3, 3): arccos((tr R - 1) / 2), clamped."""
    rot = np.asarray(rot, dtype=np.float64)
    cos = (rot[..., 0, 0] + rot[..., 1, 1] + rot[..., 2, 2] - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def split_pose(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(t (..., 3), q (..., 4)) of a 7-vector pose (..., 7)."""
    pose = np.asarray(pose)
    _check_last("pose", pose, 7)
    return pose[..., :3], pose[..., 3:]


def join_pose(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    """7-vector pose (..., 7) = [t, q]."""
    return np.concatenate([np.asarray(t), np.asarray(q)], axis=-1)


def normalize_pose(pose: np.ndarray) -> np.ndarray:
    """The 7-vector pose (..., 7) with its quaternion normalised (unit, w >= 0).

    ValueError if any value is not finite or a quaternion's norm is below 1e-6 (no rotation).
    """
    pose = np.asarray(pose, dtype=np.float64)
    t, q = split_pose(pose)
    if not np.isfinite(pose).all():
        raise ValueError("pose values must be finite")
    if np.any(np.linalg.norm(q, axis=-1) < 1e-6):
        raise ValueError("the quaternion (qw, qx, qy, qz) must not be zero")
    return join_pose(t, normalize_quat(q))


def rotation_vector_quat(rotvec: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4), w first, of rotation vectors (..., 3) in radians (axis * angle)."""
    rotvec = np.asarray(rotvec)
    _check_last("rotvec", rotvec, 3)
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    half = angle / 2
    # sin(a/2)/a -> 1/2 as a -> 0
    scale = np.where(angle > 1e-12, np.sin(half) / np.where(angle > 1e-12, angle, 1.0), 0.5)
    return normalize_quat(np.concatenate([np.cos(half), rotvec * scale], axis=-1))


def perturb_pose(pose: np.ndarray, distance_m: float, angle_deg: float, rng: np.random.Generator) -> np.ndarray:
    """Poses (N, 7) moved by exactly `distance_m` along uniformly random directions and turned by
    exactly `angle_deg` about uniformly random axes (in the camera frame: q * q_noise)."""
    t, q = split_pose(np.asarray(pose, dtype=np.float64))
    n = t.shape[0]
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    q_noise = rotation_vector_quat(axis * np.radians(angle_deg))
    return join_pose(t + direction * distance_m, normalize_quat(quat_multiply(q, q_noise)))
