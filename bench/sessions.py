"""The bundle's graphs driven directly, for what ``service.pipeline.Localizer`` does not do.

- ``GraphSessions.naive``: the paper's flow (the reference code's test loop) under onnxruntime:
  every refinement iteration encodes the image again (``apr.onnx`` in "shared" mode,
  ``image_encoder.onnx`` in "paper" mode) before its ``refine_step``, where the Localizer encodes once.
- ``GraphSessions.batched``: a batch of preprocessed images through the graphs' dynamic batch
  dimension (scene = each image's argmax), refined `iterations` times.

Sessions use the service's own options (``larpose.sessions``), so the figures
compare like with like. ``localizer_timings`` turns one ``Localizer.localize`` call into the same
per-stage milliseconds (bench.timing.RunTimings).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from PIL import Image

from bench.timing import RunTimings
from larpose.bundle import MEMORY, BundleManifest, graph_io
from larpose.preprocess import preprocess_image
from larpose.sessions import cpu_session
from service.pipeline import Localizer


def localizer_timings(localizer: Localizer, image: Image.Image, iterations: int) -> RunTimings:
    """One ``localize`` call as per-stage milliseconds (preprocess through the last stage)."""
    t = localizer.localize(image, iterations).timings
    out: RunTimings = {"preprocess": t.preprocess_ms, "apr": t.apr_ms, "refine_step": list(t.refine_ms),
                       "iteration": iteration_costs(t.refine_ms, t.image_encode_ms), "total": t.total_ms}
    if t.image_encode_ms is not None:
        out["image_encode"] = t.image_encode_ms
    if t.detect_ms is not None:
        out["detect"] = t.detect_ms
    if t.match_ms is not None:
        out["match"] = t.match_ms
    return out


def iteration_costs(refine_ms: list[float], image_encode_ms: float | None) -> list[float]:
    """What each iteration of an encode-once pipeline costs: its refine_step, plus, for the first
    one in "paper" mode, the image encoder that only refinement needs."""
    costs = list(refine_ms)
    if costs and image_encode_ms is not None:
        costs[0] += image_encode_ms
    return costs


class GraphSessions:
    """One onnxruntime session per graph of a bundle, with the service's session options."""

    def __init__(self, bundle_dir: str | Path, manifest: BundleManifest, threads: int):
        self.manifest = manifest
        self._sessions = {name: cpu_session(Path(bundle_dir) / spec.file, threads)
                          for name, spec in manifest.graphs.items()}

    def _run(self, name: str, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        return self._sessions[name].run(list(graph_io(self.manifest.visual_encoder)[name][1]), feeds)

    def _image_latents(self, x_b3hw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Every scene's image latents (B, S, d) x2, the APR's ("shared", "tokens", with its image
        tokens (B, M, d)) or the image encoder's ("paper"; no tokens)."""
        if self.manifest.visual_encoder == "paper":
            latent_x_all, latent_q_all = self._run("image_encoder", {"image": x_b3hw})
            return latent_x_all, latent_q_all, None
        _, _, latent_x_all, latent_q_all, *memory = self._run("apr", {"image": x_b3hw})
        return latent_x_all, latent_q_all, memory[0] if memory else None

    def _refine(self, latent_x_bd: np.ndarray, latent_q_bd: np.ndarray, pose_b7: np.ndarray,
                scene_b: np.ndarray, memory: np.ndarray | None) -> np.ndarray:
        feeds = {"latent_x": latent_x_bd, "latent_q": latent_q_bd, "pose": pose_b7, "scene": scene_b}
        refined_b7, _ = self._run("refine_step", feeds | ({MEMORY: memory} if memory is not None else {}))
        return refined_b7

    def naive(self, image: Image.Image, iterations: int) -> tuple[np.ndarray, RunTimings]:
        """(final pose (7,), timings) of one image, re-encoding it before every iteration.

        Stages: preprocess, apr, then per iteration reencode, refine_step and their sum (iteration); total.
        """
        start = time.perf_counter()
        x_b3hw = preprocess_image(image, self.manifest.preprocess)[None]
        after_pre = time.perf_counter()
        scene_logp, pose_all, *_ = self._run("apr", {"image": x_b3hw})
        after_apr = time.perf_counter()
        scene_id = int(np.argmax(scene_logp[0]))
        scene_b = np.array([scene_id], dtype=np.int64)
        pose_b7 = np.ascontiguousarray(pose_all[:, scene_id])
        reencode_ms, refine_ms = [], []
        for _ in range(iterations):
            t0 = time.perf_counter()
            latent_x_all, latent_q_all, memory = self._image_latents(x_b3hw)
            t1 = time.perf_counter()
            pose_b7 = self._refine(np.ascontiguousarray(latent_x_all[:, scene_id]),
                                   np.ascontiguousarray(latent_q_all[:, scene_id]), pose_b7, scene_b, memory)
            t2 = time.perf_counter()
            reencode_ms.append((t1 - t0) * 1e3)
            refine_ms.append((t2 - t1) * 1e3)
        end = time.perf_counter()
        return pose_b7[0], {"preprocess": (after_pre - start) * 1e3, "apr": (after_apr - after_pre) * 1e3,
                            "reencode": reencode_ms, "refine_step": refine_ms,
                            "iteration": [a + b for a, b in zip(reencode_ms, refine_ms)], "total": (end - start) * 1e3}

    def batched(self, x_b3hw: np.ndarray, iterations: int) -> tuple[np.ndarray, RunTimings]:
        """(final poses (B, 7), timings) of preprocessed images (B, 3, H, W) float32, encoded once.

        Stages: apr, image_encode ("paper" and iterations > 0), refine_step (per iteration), total.
        """
        start = time.perf_counter()
        scene_logp, pose_all, latent_x_all, latent_q_all, *memory = self._run("apr", {"image": x_b3hw})
        memory = memory[0] if memory else None
        after_apr = time.perf_counter()
        rows = np.arange(len(x_b3hw))
        scene_b = np.argmax(scene_logp, axis=1).astype(np.int64)
        pose_b7 = np.ascontiguousarray(pose_all[rows, scene_b])
        timings: RunTimings = {"apr": (after_apr - start) * 1e3}
        refine_ms = []
        if iterations > 0:
            if self.manifest.visual_encoder == "paper":
                latent_x_all, latent_q_all, memory = self._image_latents(x_b3hw)
                timings["image_encode"] = (time.perf_counter() - after_apr) * 1e3
            latent_x_bd = np.ascontiguousarray(latent_x_all[rows, scene_b])
            latent_q_bd = np.ascontiguousarray(latent_q_all[rows, scene_b])
            for _ in range(iterations):
                t0 = time.perf_counter()
                pose_b7 = self._refine(latent_x_bd, latent_q_bd, pose_b7, scene_b, memory)
                refine_ms.append((time.perf_counter() - t0) * 1e3)
        timings["refine_step"] = refine_ms
        timings["total"] = (time.perf_counter() - start) * 1e3
        return pose_b7, timings
