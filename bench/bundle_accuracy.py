"""Accuracy and latency of a model bundle on a dataset split, under onnxruntime, optionally against
a second bundle of the same models (int8 against float32).

    python -m bench.bundle_accuracy BUNDLE --data DIR [--split test] [--iterations N]
                                    [--compare OTHER_BUNDLE] [--threads T] [--out FILE.json]
                                    [--record [--keep-baselines]] [--baselines CACHE_DIR]

Every frame of the split goes through the service's ``Localizer`` (the image decoded from its
PNG, the bundle's own preprocessing, the scene classified by the APR, N refinements, N = the
manifest's default). Errors against the ground truth come from ``larpose.metrics``, per method in
the naming of ``training.evaluate.score`` ("apr", "refined_1", ...), so the figures line up with
the run's torch evaluation; a bundle with reference views adds "matched" (the answered pose after
matching, ``larpose.matching``) with the fraction of frames whose PnP pose was taken and, of those,
the fraction off by more than the widest recall threshold (25 cm or 10 deg: a wrong pose taken).
``latency_ms`` is ``Localizer.localize``'s own per-stage timing over the frames (one run each, after
a warm-up), not a load test: see ``larpose bench`` for that.
With ``--compare``, the other bundle is measured the same way and the per-frame distance between
the two bundles' estimates is reported. Prints a summary and writes JSON; asserts nothing.
With ``--record``, each measured bundle's own figures replace the ``metrics`` of its manifest
(``record_metrics``), so an int8 bundle reports what int8 measured, not its float32 parent's;
``--keep-baselines`` carries over the baseline rows it already holds for the same split.
With ``--baselines CACHE_DIR`` (needs the train extra), the baselines of ``training.retrieval``
(chance in the bundle's estimated scene, retrieval top-1/top-k, the oracle nearest view; the
training split as database, descriptors cached under CACHE_DIR) join the methods, so a manifest
carries them beside its own figures.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image
from tqdm import tqdm

from bench.report import write_or_print_json
from larpose.bundle import load_manifest, write_manifest
from larpose.data.index import load_split
from larpose.data.labels_csv import SPLITS
from larpose.data.scene_list import SceneList
from larpose.metrics import BASELINES, THRESHOLDS, pose_errors, summarize_by_scene
from larpose.report.markdown import megabytes
from service.benchmarking import StageStats
from service.pipeline import Localizer


def _pose(pose) -> list[float]:
    return [*pose.position_m, *pose.quaternion_wxyz]


def localize_split(localizer: Localizer, data_dir: Path, split: str, iterations: int,
                   warmup: int = 3) -> tuple[dict[str, np.ndarray], dict[str, list[float]]]:
    """({"apr": (N, 7), "refined_1": ..., "scene": (N,)}, {stage: [ms per frame]}) over the split; with
    reference views also "matched" (the answered pose: PnP's where it was taken, else the last
    refinement's) and "match_accepted" (N,) bool."""
    labels = load_split(data_dir, split)
    localizer.warm_up(warmup, iterations)
    names = ["apr"] + [f"refined_{k}" for k in range(1, iterations + 1)]
    if localizer.matcher is not None:
        names.append("matched")
    poses: dict[str, list[list[float]]] = {name: [] for name in names}
    scenes, accepted = [], []
    timings: dict[str, list[float]] = {"preprocess": [], "apr": [], "refine_sum": [], "total": []}
    for path in tqdm(labels.img_path, desc=f"localize {split}", unit="frame", leave=False):
        with Image.open(data_dir / path) as image:
            result = localizer.localize(image.convert("RGB"), iterations, trace=True)
        poses["apr"].append(_pose(result.apr_pose))
        for k, step in enumerate(result.trace, start=1):
            poses[f"refined_{k}"].append(_pose(step.pose))
        scenes.append(result.scene_id)
        t = result.timings
        for stage, value in (("preprocess", t.preprocess_ms), ("apr", t.apr_ms), ("refine_sum", sum(t.refine_ms)),
                             ("total", t.total_ms)):
            timings[stage].append(value)
        if result.match is not None:
            poses["matched"].append(_pose(result.pose))
            accepted.append(result.match.accepted)
            timings.setdefault("detect", []).append(t.detect_ms)
            timings.setdefault("match", []).append(t.match_ms)
    out = {name: np.asarray(v, dtype=np.float64) for name, v in poses.items()}
    out["scene"] = np.asarray(scenes, dtype=np.int64)
    if accepted:
        out["match_accepted"] = np.asarray(accepted)
    return out, timings


def evaluate_bundle(bundle_dir: str | Path, data_dir: str | Path, split: str = "test",
                    iterations: int | None = None, threads: int = 1,
                    baselines_cache: Path | None = None) -> dict[str, Any]:
    """Figures of one bundle on one split (see the module docstring); "estimates" keeps the poses."""
    bundle_dir, data_dir = Path(bundle_dir), Path(data_dir)
    manifest = load_manifest(bundle_dir, verify=True)
    scene_list = SceneList.for_dataset(data_dir)
    if list(scene_list.names) != manifest.scenes:
        raise ValueError(f"{data_dir} has scenes {list(scene_list.names)}, the bundle {manifest.scenes}")
    iterations = manifest.default_iterations if iterations is None else iterations
    localizer = Localizer(bundle_dir, manifest, threads)
    estimates, timings = localize_split(localizer, data_dir, split, iterations)
    labels = load_split(data_dir, split)
    truth = labels.scene_ids(scene_list)
    baselines = {} if baselines_cache is None else _baselines(baselines_cache, data_dir, split, scene_list,
                                                              estimates["scene"])
    methods = {}
    for name, pose in (estimates | baselines).items():
        if name in ("scene", "match_accepted"):
            continue
        pos, rot = pose_errors(pose[:, :3], pose[:, 3:], labels.t, labels.q)
        methods[name] = summarize_by_scene(labels.scene, pos, rot, scene_order=scene_list.names)
        methods[name]["scene_accuracy"] = float(np.mean(estimates["scene"] == truth))
        if name == "matched":
            taken = estimates["match_accepted"]
            off_m, off_deg = THRESHOLDS[-1]
            off = (pos > off_m) | (rot > off_deg)
            methods[name]["accepted_fraction"] = float(np.mean(taken))
            methods[name]["accepted_off_fraction"] = float(np.mean(off[taken])) if taken.any() else 0.0
    return {
        "bundle": {"dir": str(bundle_dir), "bundle_id": manifest.bundle_id, "quantized": manifest.quantized,
                   "graph_bytes": {n: (bundle_dir / g.file).stat().st_size for n, g in manifest.graphs.items()},
                   "total_bytes": sum(p.stat().st_size for p in bundle_dir.rglob("*") if p.is_file())},
        "dataset": str(data_dir), "split": split, "frames": len(labels), "iterations": iterations,
        "threads": threads, "methods": methods,
        "latency_ms": {stage: asdict(StageStats.of(v)) for stage, v in timings.items()},
        "estimates": estimates,
    }


def _baselines(cache_dir: Path, data_dir: Path, split: str, scene_list: SceneList,
               scene_est: np.ndarray) -> dict[str, np.ndarray]:
    from training.datasets import Split
    from training.retrieval import baseline_poses

    frames, train = (Split.of(load_split(data_dir, s), scene_list) for s in (split, "train"))
    return baseline_poses(Path(cache_dir), data_dir, split, frames, train, scene_est)


def record_metrics(bundle_dir: str | Path, figures: dict[str, Any], keep_baselines: bool = False) -> Path:
    """Write `figures` (``evaluate_bundle`` of this bundle) into its manifest's ``metrics``,
    atomically; the graphs, checksums and bundle_id stay as they are. With `keep_baselines`, the
    baseline rows the manifest already holds for the same split and frame count are carried over
    where `figures` has none (they depend on the training frames and the APR's scene, not on what
    changed since, e.g. the reference views); ``metrics["carried_over"]`` names them. Returns the
    manifest path."""
    bundle_dir = Path(bundle_dir)
    manifest = load_manifest(bundle_dir, verify=True)
    if figures["bundle"]["bundle_id"] != manifest.bundle_id:
        raise ValueError(f"figures of bundle {figures['bundle']['bundle_id']} cannot be recorded in "
                         f"{bundle_dir} ({manifest.bundle_id})")
    methods = dict(figures["methods"])
    carried = []
    if keep_baselines:
        old = manifest.metrics or {}
        if (old.get("split"), old.get("frames")) != (figures["split"], figures["frames"]):
            raise ValueError(f"{bundle_dir}'s metrics are not of the {figures['split']} split's "
                             f"{figures['frames']} frames: no baselines to keep")
        carried = [name for name in BASELINES if name in old["methods"] and name not in methods]
        methods |= {name: old["methods"][name] for name in carried}
    precision = "int8" if manifest.quantized else "float32"
    metrics = {
        "source": f"bench.bundle_accuracy: this bundle under onnxruntime ({precision}, "
                  f"{figures['threads']} thread(s)) on the {figures['split']} split",
        "split": figures["split"],
        "dataset": figures["dataset"],
        "frames": figures["frames"],
        "iterations": figures["iterations"],
        "methods": methods,
    }
    if carried:
        metrics["carried_over"] = carried
    return write_manifest(bundle_dir, manifest.model_copy(update={"metrics": metrics}))


def deviation(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """Per method, the median and max distance between two bundles' estimates of the same frames."""
    out = {}
    for name in a:
        if name in ("scene", "match_accepted") or name not in b:
            continue
        pos, rot = pose_errors(b[name][:, :3], b[name][:, 3:], a[name][:, :3], a[name][:, 3:])
        out[name] = {"median_position_m": float(np.median(pos)), "max_position_m": float(pos.max()),
                     "median_orientation_deg": float(np.median(rot)), "max_orientation_deg": float(rot.max())}
    out["same_scene_fraction"] = {"value": float(np.mean(a["scene"] == b["scene"]))}
    return out


def _line(label: str, figures: dict[str, Any]) -> str:
    cells = []
    for name, summary in figures["methods"].items():
        m = summary["mean_of_medians"]
        cells.append(f"{name} {m['position_m'] * 100:.1f} cm / {m['orientation_deg']:.2f} deg")
    latency = figures["latency_ms"]["total"]
    mb = megabytes(figures["bundle"]["total_bytes"])
    return f"{label}: {'; '.join(cells)}; total p50 {latency['p50_ms']:.1f} ms (p90 {latency['p90_ms']:.1f}); {mb:.1f} MB"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.bundle_accuracy", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("bundle", type=Path, help="model bundle folder")
    parser.add_argument("--data", type=Path, required=True, help="dataset folder the bundle's models were trained on")
    parser.add_argument("--split", choices=SPLITS, default="test")
    parser.add_argument("--iterations", type=int, default=None, help="refinement steps (default: the manifest's)")
    parser.add_argument("--compare", type=Path, default=None, help="a second bundle (e.g. int8) measured likewise")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads")
    parser.add_argument("--out", type=Path, default=None, help="JSON file to write")
    parser.add_argument("--record", action="store_true",
                        help="write each bundle's own figures into its manifest's metrics")
    parser.add_argument("--baselines", type=Path, default=None, metavar="CACHE_DIR",
                        help="add chance, retrieval and oracle rows (descriptors cached in CACHE_DIR/cache)")
    parser.add_argument("--keep-baselines", action="store_true",
                        help="with --record: keep the manifest's baseline rows of the same split")
    args = parser.parse_args(argv)

    runs = {"bundle": evaluate_bundle(args.bundle, args.data, args.split, args.iterations, args.threads,
                                      args.baselines)}
    if args.compare is not None:
        runs["compare"] = evaluate_bundle(args.compare, args.data, args.split, args.iterations, args.threads,
                                          args.baselines)
    result: dict[str, Any] = {k: {kk: vv for kk, vv in v.items() if kk != "estimates"} for k, v in runs.items()}
    print(_line(f"{args.bundle}", runs["bundle"]))
    if "compare" in runs:
        result["deviation"] = deviation(runs["bundle"]["estimates"], runs["compare"]["estimates"])
        print(_line(f"{args.compare}", runs["compare"]))
        final = f"refined_{runs['bundle']['iterations']}" if runs["bundle"]["iterations"] else "apr"
        d = result["deviation"][final]
        print(f"{final} deviation between them: median {d['median_position_m'] * 1e3:.2f} mm / "
              f"{d['median_orientation_deg']:.3f} deg, max {d['max_position_m'] * 1e3:.2f} mm / "
              f"{d['max_orientation_deg']:.3f} deg")
    if args.record:
        for name, figures in runs.items():
            print(f"recorded in {record_metrics(figures['bundle']['dir'], figures, args.keep_baselines)}")
    write_or_print_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
