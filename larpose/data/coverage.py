"""``larpose data coverage``: how well a dataset's training views cover its test (or val) views.

An image regressor interpolates between the views it was trained on and behaves much like image
retrieval (Sattler et al., CVPR 2019), so no such method can be expected to localize a view far
from every training view. Per scene and overall this reports:

- chance: every frame predicted at the training centroid with the mean training rotation (the
  error of knowing only the scene);
- oracle nearest view: the training frame closest in pose, cost max(dt / 0.5 m, dq / 30 deg),
  and its position and orientation errors (the bound of any retrieval method);
- covered: the fraction of frames with a training frame within 0.5 m and 30 deg, and within
  0.25 m and 15 deg.

Medians are per scene; "overall" is the mean over scenes of the medians (as every headline in
larpose) and the fraction of all frames for coverage. Errors are those of larpose.pose
(L2 in metres, full rotation angle in degrees).
"""

from __future__ import annotations

import io
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from larpose.data.labels_csv import LabelTable
from larpose.errors import MissingExtraError
from larpose.fsio import atomic_write_bytes, atomic_write_json
from larpose.pose import orientation_error_deg, position_error_m, quat_mean

log = logging.getLogger(__name__)

COVERAGE_THRESHOLDS: tuple[tuple[float, float], ...] = ((0.5, 30.0), (0.25, 15.0))
"""(metres, degrees): a frame is covered at a threshold if a training frame is within both."""
NEAREST_SCALE = COVERAGE_THRESHOLDS[0]
"""The nearest view minimises max(dt / metres, dq / degrees) at this scale."""
COVERAGE_DIR = "coverage"
_CHUNK = 512


@dataclass(frozen=True)
class NearestViews:
    """For each query frame: index (N,) of the nearest reference frame, and its position_m (N,)
    and orientation_deg (N,) distances."""

    index: np.ndarray
    position_m: np.ndarray
    orientation_deg: np.ndarray


def nearest_views(t_query: np.ndarray, q_query: np.ndarray, t_ref: np.ndarray, q_ref: np.ndarray,
                  scale: tuple[float, float] = NEAREST_SCALE) -> NearestViews:
    """The reference view minimising max(dt / scale_m, dq / scale_deg) for each query (chunked)."""
    if len(t_ref) == 0:
        raise ValueError("no reference views")
    index = np.empty(len(t_query), dtype=np.int64)
    for start in range(0, len(t_query), _CHUNK):
        stop = start + _CHUNK
        dt = position_error_m(t_query[start:stop, None], t_ref[None])
        dq = orientation_error_deg(q_query[start:stop, None], q_ref[None])
        index[start:stop] = np.argmin(np.maximum(dt / scale[0], dq / scale[1]), axis=1)
    return NearestViews(index, position_error_m(t_query, t_ref[index]), orientation_error_deg(q_query, q_ref[index]))


def threshold_key(metres: float, degrees: float) -> str:
    return f"covered_{round(metres * 100):g}cm_{degrees:g}deg"


def scene_coverage(query: LabelTable, reference: LabelTable) -> dict[str, float]:
    """Chance, oracle and coverage figures of one scene's query frames against its reference frames."""
    chance_t = reference.t.mean(axis=0)
    chance_q = quat_mean(reference.q)
    near = nearest_views(query.t, query.q, reference.t, reference.q)
    out = {
        "frames": len(query),
        "reference_frames": len(reference),
        "chance_position_m": float(np.median(position_error_m(query.t, chance_t))),
        "chance_orientation_deg": float(np.median(orientation_error_deg(query.q, chance_q))),
        "oracle_position_m": float(np.median(near.position_m)),
        "oracle_orientation_deg": float(np.median(near.orientation_deg)),
    }
    for metres, degrees in COVERAGE_THRESHOLDS:
        out[threshold_key(metres, degrees)] = float(np.mean((near.position_m <= metres) & (near.orientation_deg <= degrees)))
    return out


def coverage(query: LabelTable, reference: LabelTable, scenes: Sequence[str] | None = None) -> dict:
    """{"scenes": {name: scene_coverage}, "overall": ...} over the scenes present in `query`."""
    names = list(scenes) if scenes is not None else sorted(set(query.scene.tolist()))
    per_scene = {}
    for name in names:
        q_rows, r_rows = query.scene == name, reference.scene == name
        if not q_rows.any():
            continue
        if not r_rows.any():
            raise ValueError(f"scene {name!r} has query frames but no reference (training) frames")
        per_scene[name] = scene_coverage(query.select(q_rows), reference.select(r_rows))
    if not per_scene:
        raise ValueError("no query frames")
    frames = np.array([s["frames"] for s in per_scene.values()], dtype=np.float64)
    overall: dict[str, float] = {"frames": int(frames.sum()),
                                 "reference_frames": int(sum(s["reference_frames"] for s in per_scene.values()))}
    for key in ("chance_position_m", "chance_orientation_deg", "oracle_position_m", "oracle_orientation_deg"):
        overall[key] = float(np.mean([s[key] for s in per_scene.values()]))
    for metres, degrees in COVERAGE_THRESHOLDS:
        key = threshold_key(metres, degrees)
        overall[key] = float(np.average([s[key] for s in per_scene.values()], weights=frames))
        overall[f"min_scene_{key}"] = float(min(s[key] for s in per_scene.values()))
    return {"scenes": per_scene, "overall": overall}


def format_table(report: dict, title: str) -> str:
    """A fixed-width text table of a coverage report."""
    head = (f"{'scene':<12}{'frames':>7}{'chance m':>10}{'chance deg':>11}{'oracle m':>10}{'oracle deg':>11}"
            f"{'<=50cm,30deg':>14}{'<=25cm,15deg':>14}")
    rows = [title, head]
    for name, s in [*report["scenes"].items(), ("overall", report["overall"])]:
        rows.append(f"{name:<12}{s['frames']:>7}{s['chance_position_m']:>10.3f}{s['chance_orientation_deg']:>11.2f}"
                    f"{s['oracle_position_m']:>10.3f}{s['oracle_orientation_deg']:>11.2f}"
                    f"{s['covered_50cm_30deg']:>14.1%}{s['covered_25cm_15deg']:>14.1%}")
    return "\n".join(rows)


def write_top_views(out_dir: Path, query: LabelTable, reference: LabelTable, split: str) -> list[Path]:
    """One PNG per scene: training positions faint, query frames coloured by nearest-view distance."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise MissingExtraError("synth", "matplotlib") from None
    paths = []
    for name in sorted(set(query.scene.tolist())):
        q, r = query.select(query.scene == name), reference.select(reference.scene == name)
        near = nearest_views(q.t, q.q, r.t, r.q)
        fig = Figure(figsize=(5.6, 4.6), dpi=90)
        FigureCanvasAgg(fig)
        ax = fig.add_subplot(1, 1, 1)
        ax.scatter(r.t[:, 0], r.t[:, 1], s=2, color="#9aa7b8", alpha=0.35, lw=0, label="training views")
        points = ax.scatter(q.t[:, 0], q.t[:, 1], s=5, c=np.minimum(near.position_m, 1.5), cmap="viridis_r",
                            vmin=0.0, vmax=1.5, lw=0, label=f"{split} views")
        fig.colorbar(points, ax=ax, label="position error of the nearest training view (m)")
        metres, degrees = COVERAGE_THRESHOLDS[0]
        covered = np.mean((near.position_m <= metres) & (near.orientation_deg <= degrees))
        ax.set_title(f"{name}: {split} vs training, {covered:.0%} within {metres:g} m / {degrees:g} deg", fontsize=9)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.legend(loc="upper right", fontsize=7, markerscale=3)
        buffer = io.BytesIO()
        fig.savefig(buffer, format="png", metadata={"Software": None})
        paths.append(atomic_write_bytes(out_dir / f"{split}_{name}.png", buffer.getvalue()))
    return paths


def main(dataset_dir: str | Path, against: str | Path | None = None, out_dir: str | Path | None = None,
         splits: Sequence[str] = ("val", "test"), plots: bool = True) -> dict:
    """Coverage of `dataset_dir`'s query splits by the training split of `against` (default: itself).

    Writes OUT/coverage.json and, with plots, OUT/<split>_<scene>.png (OUT defaults to
    DIR/coverage/, outside the dataset hash); prints a table per split; returns the report.
    """
    from larpose.data.index import load_split

    dataset_dir = Path(dataset_dir)
    train_dir = Path(against) if against is not None else dataset_dir
    out_dir = Path(out_dir) if out_dir is not None else dataset_dir / COVERAGE_DIR
    reference = load_split(train_dir, "train")
    if len(reference) == 0:
        raise ValueError(f"{train_dir} has no training frames to measure coverage against")
    report = {"dataset": str(dataset_dir), "against": str(train_dir), "thresholds": COVERAGE_THRESHOLDS,
              "nearest_scale": NEAREST_SCALE}
    for split in splits:
        query = load_split(dataset_dir, split)
        if len(query) == 0:
            continue
        report[split] = coverage(query, reference)
        print(format_table(report[split], f"{split} frames of {dataset_dir} against the training frames of {train_dir}"))
        if plots:
            write_top_views(out_dir, query, reference, split)
    atomic_write_json(out_dir / "coverage.json", report)
    return report
