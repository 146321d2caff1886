"""The refiner's own power, from priors at known distances from the truth, and what the
convergence signal says about the error.

    python -m bench.prior_refinement [--bundle DIR] [--data DIR] [--split test] [--frames-per-scene N]
                                     [--seed S] [--threads T] [--out FILE.json]

Frames: ``--data`` (a 7Scenes-layout folder with ``labels/<split>.csv``), up to N per scene drawn
without replacement (seeded), or, without ``--data``, the bundle's own sample images. Each frame's
ground-truth pose is moved by exactly d metres in a uniformly random direction and turned by
exactly a degrees about a uniformly random axis (``larpose.pose.perturb_pose``), for each
(d, a) of 0.1/0.3/0.5 m x 5/10/20 deg, and refined 1..3 times from there by the service's
``Localizer`` (``prior_poses``) with the true scene requested, so the APR plays no part; with
reference views in the bundle, "matched" is the answered pose (PnP from the third step's pose
where it was taken).

Confidence: from the APR start (scene classified, as a client without a prior gets it) after the
bundle's default iterations, the final error of frames flagged ``converged`` against the rest, and
Spearman's rank correlation of the last step with the final error; likewise for the spread of K
refinements started from the APR estimate moved by 0.1 m / 5 deg (random directions): the mean
distance (m) and angle (deg) of the K results from their first.
Medians are over all frames pooled. Prints figures and writes JSON; asserts nothing.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from larpose.argtypes import integer_at_least
from bench.report import write_or_print_json
from larpose.bundle import load_manifest
from larpose.data.index import load_split
from larpose.data.labels_csv import SPLITS
from larpose.metrics import pose_errors, rank_correlation
from larpose.pose import join_pose, perturb_pose
from service.pipeline import LocalizationResult, Localizer
from service.settings import DEFAULT_BUNDLE_DIR

DISTANCES_M = (0.1, 0.3, 0.5)
ANGLES_DEG = (5.0, 10.0, 20.0)
ITERATIONS = 3
SPREAD_STARTS = 4
SPREAD_OFFSET = (0.1, 5.0)
"""(metres, degrees) by which each spread start is moved from the APR estimate."""
BATCH = 8


def load_frames(bundle_dir: Path, data_dir: Path | None, split: str, per_scene: int,
                rng: np.random.Generator) -> tuple[list[np.ndarray], np.ndarray, list[str], str]:
    """(RGB images, ground-truth poses (N, 7), scene names, source description)."""
    if data_dir is None:
        manifest = load_manifest(bundle_dir)
        paths = [bundle_dir / s.file for s in manifest.samples]
        truth = np.array([[*s.t, *s.q] for s in manifest.samples])
        scenes = [s.scene for s in manifest.samples]
        source = f"{bundle_dir}: the bundle's {len(paths)} sample images"
    else:
        labels = load_split(data_dir, split)
        keep = np.sort(np.concatenate([
            rng.choice(np.flatnonzero(labels.scene == name), size=min(per_scene, int(np.sum(labels.scene == name))),
                       replace=False)
            for name in dict.fromkeys(labels.scene.tolist())
        ]))
        paths = [data_dir / labels.img_path[i] for i in keep]
        truth = join_pose(labels.t[keep], labels.q[keep])
        scenes = [str(labels.scene[i]) for i in keep]
        source = f"{data_dir}: {len(keep)} frames of the {split} split (at most {per_scene} per scene)"
    images = []
    for path in paths:
        with Image.open(path) as image:
            images.append(np.asarray(image.convert("RGB")))
    return images, truth, scenes, source


def _vector(result: LocalizationResult, iteration: int) -> list[float]:
    """The APR's pose (iteration 0) or the pose after `iteration` refinements, as a 7-vector."""
    pose = result.apr_pose if iteration == 0 else result.trace[iteration - 1].pose
    return [*pose.position_m, *pose.quaternion_wxyz]


def run_batches(localizer: Localizer, images: list[np.ndarray], scenes: list[str] | None, iterations: int,
                priors: np.ndarray | None, match: bool | None = None) -> list[LocalizationResult]:
    """Every frame through ``localize_batch`` in batches of frames of one scene (or all, classified);
    `match` as ``localize_batch``'s (None: whenever the bundle has reference views)."""
    results: list[LocalizationResult | None] = [None] * len(images)
    groups = {None: list(range(len(images)))} if scenes is None else {
        name: [i for i, s in enumerate(scenes) if s == name] for name in dict.fromkeys(scenes)}
    for scene, members in groups.items():
        for start in range(0, len(members), BATCH):
            rows = members[start:start + BATCH]
            out = localizer.localize_batch([images[i] for i in rows], iterations, scene=scene,
                                           prior_poses=None if priors is None else priors[rows], trace=True,
                                           match=match)
            for i, result in zip(rows, out):
                results[i] = result
    return results


def _medians(estimates: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    pos, rot = pose_errors(estimates[:, :3], estimates[:, 3:], truth[:, :3], truth[:, 3:])
    return {"position_m": float(np.median(pos)), "orientation_deg": float(np.median(rot))}


def prior_table(localizer: Localizer, images, truth, scenes, rng) -> list[dict[str, Any]]:
    rows = []
    for distance_m in DISTANCES_M:
        for angle_deg in ANGLES_DEG:
            priors = perturb_pose(truth, distance_m, angle_deg, rng)
            results = run_batches(localizer, images, scenes, ITERATIONS, priors)
            row = {"distance_m": distance_m, "angle_deg": angle_deg, "start": _medians(priors, truth)}
            for k in (1, ITERATIONS):
                row[f"refined_{k}"] = _medians(np.array([_vector(r, k) for r in results]), truth)
            if localizer.matcher is not None:
                row["matched"] = _medians(np.array([[*r.pose.position_m, *r.pose.quaternion_wxyz] for r in results]),
                                          truth)
                row["matched"]["accepted_fraction"] = float(np.mean([r.match.accepted for r in results]))
            rows.append(row)
            print(f"prior {distance_m:.1f} m / {angle_deg:4.1f} deg: " + "; ".join(
                f"{name} {m['position_m']:.3f} m / {m['orientation_deg']:.2f} deg"
                for name, m in row.items() if isinstance(m, dict)))
    return rows


def _split_by(flag: np.ndarray, pos: np.ndarray, rot: np.ndarray) -> dict[str, Any]:
    def part(mask):
        if not mask.any():
            return {"frames": 0, "median_position_m": None, "median_orientation_deg": None}
        return {"frames": int(mask.sum()), "median_position_m": float(np.median(pos[mask])),
                "median_orientation_deg": float(np.median(rot[mask]))}

    return {"converged": part(flag), "not_converged": part(~flag)}


def confidence(localizer: Localizer, images, truth, rng) -> dict[str, Any]:
    iterations = localizer.manifest.default_iterations
    results = run_batches(localizer, images, None, iterations, None, match=False)
    final = np.array([_vector(r, iterations) for r in results])
    pos, rot = pose_errors(final[:, :3], final[:, 3:], truth[:, :3], truth[:, 3:])
    step_m = np.array([r.last_step_m for r in results])
    step_deg = np.array([r.last_step_deg for r in results])
    converged = np.array([r.converged for r in results])
    apr = np.array([_vector(r, 0) for r in results])
    runs = [final]
    for _ in range(SPREAD_STARTS - 1):
        starts = perturb_pose(apr, *SPREAD_OFFSET, rng)
        runs.append(np.array([_vector(r, iterations)
                              for r in run_batches(localizer, images, None, iterations, starts, match=False)]))
    spread = [pose_errors(run[:, :3], run[:, 3:], final[:, :3], final[:, 3:]) for run in runs[1:]]
    spread_m = np.mean([s[0] for s in spread], axis=0)
    spread_deg = np.mean([s[1] for s in spread], axis=0)
    scene_p = np.array([r.scene_confidence for r in results])
    out = {
        "iterations": iterations,
        "rule": {"max_step_m": localizer.convergence.max_step_m, "max_step_deg": localizer.convergence.max_step_deg},
        "by_converged": _split_by(converged, pos, rot),
        "last_step_quartiles_m": np.quantile(step_m, [0.25, 0.5, 0.75]).tolist(),
        "last_step_quartiles_deg": np.quantile(step_deg, [0.25, 0.5, 0.75]).tolist(),
        # null where a signal is constant over the frames (gain 0: every last step moves 0 m): no ranking.
        "rank_correlation": {name: None if np.isnan(value) else value for name, value in {
            "last_step_m_vs_position_error": rank_correlation(step_m, pos),
            "last_step_deg_vs_orientation_error": rank_correlation(step_deg, rot),
            "spread_m_vs_position_error": rank_correlation(spread_m, pos),
            "spread_deg_vs_orientation_error": rank_correlation(spread_deg, rot),
            "scene_probability_vs_position_error": rank_correlation(scene_p, pos),
        }.items()},
        "spread": {"starts": SPREAD_STARTS, "offset_m": SPREAD_OFFSET[0], "offset_deg": SPREAD_OFFSET[1],
                   "median_m": float(np.median(spread_m)), "median_deg": float(np.median(spread_deg))},
    }
    c = out["by_converged"]
    print(f"confidence after {iterations} iterations from the APR: converged "
          + "; ".join(f"{k} {v['frames']} frames" + (f" {v['median_position_m']:.3f} m / {v['median_orientation_deg']:.2f} deg"
                      if v["frames"] else "") for k, v in c.items()))
    print("rank correlation: " + ", ".join(f"{k} " + ("none (constant)" if v is None else f"{v:+.3f}")
                                           for k, v in out["rank_correlation"].items()))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.prior_refinement", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--bundle", type=Path, default=DEFAULT_BUNDLE_DIR, help="model bundle folder")
    parser.add_argument("--data", type=Path, default=None, help="dataset folder (default: the bundle's samples)")
    parser.add_argument("--split", choices=SPLITS, default="test")
    parser.add_argument("--frames-per-scene", type=integer_at_least(1), default=50)
    parser.add_argument("--seed", type=int, default=0, help="seeds the frame draw and every perturbation")
    parser.add_argument("--threads", type=integer_at_least(1), default=1, help="onnxruntime intra-op threads")
    parser.add_argument("--out", type=Path, default=None, help="JSON file to write (default: stdout)")
    args = parser.parse_args(argv)

    rng = np.random.default_rng(args.seed)
    localizer = Localizer.from_bundle(args.bundle, args.threads)
    images, truth, scenes, source = load_frames(args.bundle, args.data, args.split, args.frames_per_scene, rng)
    print(f"{localizer.manifest.bundle_id} on {source}")
    result = {
        "bundle_id": localizer.manifest.bundle_id, "frames": source, "frame_count": len(images),
        "seed": args.seed, "threads": args.threads,
        "prior": prior_table(localizer, images, truth, scenes, rng),
        "confidence": confidence(localizer, images, truth, rng),
    }
    write_or_print_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
