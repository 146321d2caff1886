"""Runtime and model size of a trained run (the paper's "Runtime and Memory Requirements").

- Sizes: parameters and float32 weight bytes per model (the RPR split into its PAE, its own
  visual encoder in "paper" mode, and the refiner proper), checkpoint file sizes (they also hold
  the optimizer state), and the ONNX graph sizes of the run's bundle.
- Latency at batch 1 on this machine's CPU with the profile's thread count: the APR forward, the
  query's image latents ("paper" mode only; "shared" reuses the APR's) and one refine step, in
  torch and, with a bundle, in onnxruntime with the service's session options (each graph alone;
  the service's own benchmark route times the whole request).

The bundle is `bundle` if given, else RUN_DIR exported by ``larpose export`` (run as a command, so
training never imports the exporter) into `bundle_out`. Writes one JSON atomically; kept while
the run's checkpoints are unchanged.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from larpose.bundle import MEMORY, graph_io, load_manifest
from larpose.fsio import atomic_write_json, read_json
from larpose.preprocess import preprocess_image
from larpose.provenance import file_sha256
from larpose.sessions import cpu_session
from training.checkpoint import load_checkpoint, load_model
from training.datasets import FrameImages, load_dataset
from training.evaluate import query_latents
from training.loop import torch_threads
from training.profiles import Profile
from training.transforms import load_rgb

log = logging.getLogger(__name__)

CHECKPOINTS = ("apr.pt", "pae.pt", "rpr.pt")
EXPORT_TIMEOUT_S = 3600


def timing_stats_ms(fn: Callable[[], Any], repeats: int, warmup: int) -> dict[str, float]:
    """`warmup` untimed calls, then {"median_ms", "p90_ms", "mean_ms", "repeats"} of `repeats` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1e3)
    values = np.asarray(times)
    return {"median_ms": float(np.median(values)), "p90_ms": float(np.percentile(values, 90)),
            "mean_ms": float(values.mean()), "repeats": repeats}


def _parameters(state_dict: dict[str, torch.Tensor], prefix: str = "", exclude: tuple[str, ...] = ()) -> int:
    return sum(v.numel() for k, v in state_dict.items()
               if k.startswith(prefix) and not k.startswith(exclude) and v.is_floating_point())


def model_sizes(run_dir: Path) -> dict[str, Any]:
    """{checkpoint file: {"file_bytes", "parameters", "weights_bytes"}} plus the RPR's parts.

    Parameters count floating-point state (weights and batch-norm statistics), 4 bytes each."""
    out: dict[str, Any] = {}
    for name in CHECKPOINTS:
        path = run_dir / name
        state = load_checkpoint(path)["state_dict"]
        count = _parameters(state)
        out[name] = {"file_bytes": path.stat().st_size, "parameters": count, "weights_bytes": 4 * count}
        if name == "rpr.pt":
            out[name]["parts"] = {
                "pae": _parameters(state, "pae."),
                "visual_encoder": _parameters(state, "visual_encoder."),
                "refiner": _parameters(state, exclude=("pae.", "visual_encoder.")),
            }
    return out


@torch.no_grad()
def torch_latency(run_dir: Path, data_dir: Path, profile: Profile, repeats: int, warmup: int) -> dict[str, Any]:
    """Batch-1 latencies of the APR, the query latents ("paper" mode) and one refine step."""
    apr, rpr = load_model(run_dir / "apr.pt", "apr"), load_model(run_dir / "rpr.pt", "pae_rpr")
    _, _, test = load_dataset(data_dir)
    image = FrameImages(data_dir, test.labels, profile.image).test_batch(np.array([0]))
    with torch_threads(profile.num_threads):
        out = apr(image)
        z_x, z_q, memory = query_latents(apr, rpr, image, out.scene)
        pose = out.pose
        figures = {"apr": timing_stats_ms(lambda: apr(image), repeats, warmup),
                   "refine_step": timing_stats_ms(lambda: rpr.refine_step(z_x, z_q, pose, out.scene, memory),
                                                  repeats, warmup)}
        if rpr.config.visual_encoder == "paper":
            figures["image_latents"] = timing_stats_ms(lambda: rpr.encode_image(image, out.scene), repeats, warmup)
    return {"threads": profile.num_threads, "input": [1, 3, profile.image.crop, profile.image.crop],
            "visual_encoder": rpr.config.visual_encoder, "stages": figures}


def export_bundle(run_dir: Path, bundle_dir: Path) -> tuple[Path | None, str | None]:
    """(bundle, None) after ``larpose export RUN_DIR --out BUNDLE --overwrite``, or (None, why not)."""
    command = [sys.executable, "-m", "larpose.cli", "export", str(run_dir), "--out", str(bundle_dir), "--overwrite"]
    log.info("runtime: exporting %s to %s", run_dir, bundle_dir)
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=EXPORT_TIMEOUT_S, check=False)
    except subprocess.TimeoutExpired:
        return None, f"larpose export took longer than {EXPORT_TIMEOUT_S} s"
    if done.returncode != 0:
        tail = (done.stderr or done.stdout).strip().splitlines()[-3:]
        return None, f"larpose export exited with {done.returncode}: " + " | ".join(tail)
    return bundle_dir, None


def onnx_figures(bundle_dir: Path, threads: int, repeats: int, warmup: int) -> dict[str, Any]:
    """Graph file sizes and batch-1 onnxruntime latencies of each graph of a bundle."""
    manifest = load_manifest(bundle_dir, verify=True)
    sessions = {name: cpu_session(bundle_dir / spec.file, threads) for name, spec in manifest.graphs.items()}
    sample = manifest.samples[0]
    image = preprocess_image(load_rgb(bundle_dir / sample.file), manifest.preprocess)[None]
    apr_outputs = list(graph_io(manifest.visual_encoder)["apr"][1])
    scene_logp, pose_all, latent_x_all, latent_q_all, *memory = sessions["apr"].run(apr_outputs, {"image": image})
    scene = int(np.argmax(scene_logp[0]))
    feeds = {"latent_x": np.ascontiguousarray(latent_x_all[:, scene]),
             "latent_q": np.ascontiguousarray(latent_q_all[:, scene]),
             "pose": np.ascontiguousarray(pose_all[:, scene]), "scene": np.array([scene], dtype=np.int64)}
    feeds |= {MEMORY: memory[0]} if memory else {}
    stages = {"apr": timing_stats_ms(lambda: sessions["apr"].run(None, {"image": image}), repeats, warmup),
              "refine_step": timing_stats_ms(lambda: sessions["refine_step"].run(None, feeds), repeats, warmup)}
    if "image_encoder" in sessions:
        stages["image_latents"] = timing_stats_ms(lambda: sessions["image_encoder"].run(None, {"image": image}),
                                                  repeats, warmup)
    files = {name: (bundle_dir / spec.file).stat().st_size for name, spec in manifest.graphs.items()}
    return {"bundle": str(bundle_dir), "bundle_id": manifest.bundle_id, "quantized": manifest.quantized,
            "threads": threads, "graph_bytes": files, "stages": stages}


def main(run_dir: str | Path, data_dir: str | Path, out_json: str | Path, *, profile: Profile,
         bundle: Path | None = None, bundle_out: Path | None = None, overwrite: bool = False,
         repeats: int = 50, warmup: int = 5) -> Path:
    """Measure RUN_DIR into `out_json` (kept if it describes these very checkpoints and, when `bundle` is
    given, that bundle); returns its path."""
    run_dir, data_dir, out_json = Path(run_dir), Path(data_dir), Path(out_json)
    checkpoints = {name: file_sha256(run_dir / name) for name in CHECKPOINTS}
    if out_json.is_file() and not overwrite:
        kept = read_json(out_json)
        same_bundle = bundle is None or kept.get("onnx", {}).get("bundle_id") == load_manifest(bundle).bundle_id
        if kept.get("checkpoints") == checkpoints and same_bundle:
            log.info("runtime: %s is up to date, skipping", out_json)
            return out_json
    result: dict[str, Any] = {"run_dir": str(run_dir), "checkpoints": checkpoints, "cpus": os.cpu_count(),
                              "sizes": model_sizes(run_dir),
                              "torch": torch_latency(run_dir, data_dir, profile, repeats, warmup)}
    reason = None
    if bundle is None and bundle_out is not None:
        bundle, reason = export_bundle(run_dir, bundle_out)
    if bundle is not None:
        result["onnx"] = onnx_figures(bundle, profile.num_threads, repeats, warmup)
    else:
        result["onnx_unavailable"] = reason or "no bundle given"
    return atomic_write_json(out_json, result)
