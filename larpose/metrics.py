"""Localization metrics over per-frame errors: medians per scene, recall at thresholds, CDFs.

Errors come from ``larpose.pose.position_error_m`` and ``orientation_error_deg``. A localization
failure (no estimate, or a non-finite one) counts as infinite error: it is never dropped, so it
lowers recall and can raise a median, as it should.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from larpose.pose import orientation_error_deg, position_error_m

THRESHOLDS: tuple[tuple[float, float], ...] = ((0.05, 5.0), (0.10, 10.0), (0.25, 10.0))
"""(metres, degrees) pairs for recall: the 5cm/5deg, 10cm/10deg and 25cm/10deg accuracies."""
BASELINES = ("chance", "retrieval_top1", "retrieval_topk", "oracle")
"""Pose-estimate names the baselines (``training.retrieval``) add to an evaluation."""


def pose_errors(t_est: np.ndarray, q_est: np.ndarray, t_gt: np.ndarray, q_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame (position_error_m (N,), orientation_error_deg (N,)); non-finite estimates -> inf."""
    t_est, q_est = np.asarray(t_est, dtype=np.float64), np.asarray(q_est, dtype=np.float64)
    failed = ~(np.isfinite(t_est).all(-1) & np.isfinite(q_est).all(-1) & (np.linalg.norm(q_est, axis=-1) > 0))
    safe_t = np.where(failed[..., None], 0.0, t_est)
    safe_q = np.where(failed[..., None], np.array([1.0, 0, 0, 0]), q_est)
    pos = np.where(failed, np.inf, position_error_m(safe_t, t_gt))
    rot = np.where(failed, np.inf, orientation_error_deg(safe_q, q_gt))
    return pos, rot


@dataclass(frozen=True)
class ErrorSummary:
    """Median errors and recalls of one set of frames (one scene, or all)."""

    frames: int
    median_position_m: float
    median_orientation_deg: float
    recall: dict[str, float]  # "5cm_5deg" -> fraction of frames within both thresholds

    def to_dict(self) -> dict:
        return asdict(self)


def threshold_name(metres: float, degrees: float) -> str:
    return f"{round(metres * 100):g}cm_{degrees:g}deg"


def summarize(position_error: np.ndarray, orientation_error: np.ndarray,
              thresholds: Sequence[tuple[float, float]] = THRESHOLDS) -> ErrorSummary:
    pos, rot = np.asarray(position_error, dtype=np.float64), np.asarray(orientation_error, dtype=np.float64)
    if pos.shape != rot.shape or pos.ndim != 1:
        raise ValueError(f"expected two (N,) error arrays, got {pos.shape} and {rot.shape}")
    if pos.size == 0:
        raise ValueError("cannot summarise zero frames")
    if np.isnan(pos).any() or np.isnan(rot).any():
        raise ValueError("errors contain NaN: failures must be +inf, never NaN")
    recall = {threshold_name(m, d): float(np.mean((pos <= m) & (rot <= d))) for m, d in thresholds}
    return ErrorSummary(int(pos.size), float(np.median(pos)), float(np.median(rot)), recall)


def summarize_by_scene(scenes: np.ndarray, position_error: np.ndarray, orientation_error: np.ndarray,
                       scene_order: Sequence[str] | None = None) -> dict:
    """Per-scene summaries plus the papers' headline: the mean over scenes of per-scene medians.

    Returns {"scenes": {name: ErrorSummary dict}, "mean_of_medians": {"position_m", "orientation_deg"},
    "all": ErrorSummary dict over every frame}.
    """
    scenes = np.asarray(scenes)
    names = list(scene_order) if scene_order is not None else sorted(set(scenes.tolist()))
    per_scene = {}
    for name in names:
        mask = scenes == name
        if mask.any():
            per_scene[name] = summarize(position_error[mask], orientation_error[mask])
    if not per_scene:
        raise ValueError("no frames belong to any listed scene")
    return {
        "scenes": {k: v.to_dict() for k, v in per_scene.items()},
        "mean_of_medians": {
            "position_m": float(np.mean([s.median_position_m for s in per_scene.values()])),
            "orientation_deg": float(np.mean([s.median_orientation_deg for s in per_scene.values()])),
        },
        "all": summarize(position_error, orientation_error).to_dict(),
    }


def cdf(errors: np.ndarray, upper: float, points: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative fraction of frames with error <= x, on x in [0, upper] (the paper truncates
    at 0.3 m and 20 degrees). Infinite errors stay in the denominator."""
    errors = np.sort(np.asarray(errors, dtype=np.float64))
    x = np.linspace(0.0, upper, points)
    return x, np.searchsorted(errors, x, side="right") / max(errors.size, 1)


def rank_correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rank correlation of two (N,) arrays (ties get their average rank); NaN if N < 2
    or either array is constant."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"expected two (N,) arrays, got {a.shape} and {b.shape}")
    if a.size < 2:
        return float("nan")
    ra, rb = _average_ranks(a), _average_ranks(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    denominator = np.sqrt((ra**2).sum() * (rb**2).sum())
    return float((ra * rb).sum() / denominator) if denominator > 0 else float("nan")


def _average_ranks(x: np.ndarray) -> np.ndarray:
    order = np.argsort(x, kind="stable")
    ranks = np.empty(x.size)
    ranks[order] = np.arange(x.size, dtype=np.float64)
    _, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    sums = np.bincount(inverse, weights=ranks)
    return sums[inverse] / counts[inverse]
