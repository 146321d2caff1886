"""Eager PyTorch pipelines from a training run's checkpoints (this module imports torch).

- ``EagerPipeline.localize``: the service pipeline in eager mode: the very wrappers that
  ``larpose export`` turns into the bundle's graphs (``export.graphs``), run by torch instead of
  onnxruntime, with the same preprocessing and the same encode-once flow as the Localizer.
- ``EagerPipeline.naive``: the same wrappers in the paper's flow, the image encoded again before
  every iteration (the APR graph in "shared" mode, the image encoder in "paper" mode), as
  ``bench.sessions.GraphSessions.naive`` does under onnxruntime.

Both run under ``torch.inference_mode`` with the `threads` intra-op threads each call names.
(``training.evaluate`` encodes once, like the service, so it is not the naive flow.)
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from bench.sessions import iteration_costs
from bench.timing import RunTimings
from export.graphs import build_graphs
from larpose.bundle import BundleManifest
from larpose.errors import CheckpointError
from larpose.preprocess import preprocess_image
from models.pae_rpr import with_translation_gain
from training.checkpoint import load_model
from training.loop import torch_threads

CHECKPOINTS = {"apr": "apr.pt", "rpr": "rpr.pt"}
"""What ``larpose train all`` writes into RUN_DIR and the pipelines need."""


class EagerPipeline:
    """The APR and PAE-RPR of RUN_DIR in eval mode; `manifest` gives the preprocessing."""

    def __init__(self, run_dir: str | Path, manifest: BundleManifest):
        run_dir = Path(run_dir)
        self.apr = load_model(run_dir / CHECKPOINTS["apr"], "apr")
        self.rpr = load_model(run_dir / CHECKPOINTS["rpr"], "pae_rpr")
        if self.apr.config.num_scenes != len(manifest.scenes):
            raise CheckpointError(run_dir / CHECKPOINTS["apr"], f"has {self.apr.config.num_scenes} scenes, the "
                                                                f"bundle {len(manifest.scenes)}: not the same models")
        if self.rpr.config.visual_encoder != manifest.visual_encoder:
            raise CheckpointError(run_dir / CHECKPOINTS["rpr"],
                                  f"uses visual_encoder={self.rpr.config.visual_encoder!r}, "
                                  f"the bundle {manifest.visual_encoder!r}")
        self.graphs = build_graphs(self.apr, with_translation_gain(self.rpr, manifest.translation_gain))
        self.manifest = manifest

    def _input(self, image: Image.Image) -> torch.Tensor:
        return torch.from_numpy(preprocess_image(image, self.manifest.preprocess)[None])

    def localize(self, image: Image.Image, iterations: int, threads: int) -> tuple[np.ndarray, RunTimings]:
        """(final pose (7,), timings): preprocess, apr, image_encode ("paper"), refine_step and iteration
        (bench.sessions.iteration_costs) per iteration, total."""
        with torch_threads(threads), torch.inference_mode():
            start = time.perf_counter()
            x_b3hw = self._input(image)
            after_pre = time.perf_counter()
            scene_logp, pose_all, latent_x_all, latent_q_all, *memory = self.graphs["apr"](x_b3hw)
            after_apr = time.perf_counter()
            scene_id = int(scene_logp[0].argmax())
            scene_b = torch.tensor([scene_id], dtype=torch.int64)
            pose_b7 = pose_all[:, scene_id]
            timings: RunTimings = {"preprocess": (after_pre - start) * 1e3, "apr": (after_apr - after_pre) * 1e3}
            refine_ms = []
            if iterations > 0:
                if "image_encoder" in self.graphs:
                    latent_x_all, latent_q_all = self.graphs["image_encoder"](x_b3hw)
                    timings["image_encode"] = (time.perf_counter() - after_apr) * 1e3
                latent_x, latent_q = latent_x_all[:, scene_id], latent_q_all[:, scene_id]
                for _ in range(iterations):
                    t0 = time.perf_counter()
                    pose_b7, _ = self.graphs["refine_step"](latent_x, latent_q, pose_b7, scene_b, *memory)
                    refine_ms.append((time.perf_counter() - t0) * 1e3)
            timings["refine_step"] = refine_ms
            timings["iteration"] = iteration_costs(refine_ms, timings.get("image_encode"))
            timings["total"] = (time.perf_counter() - start) * 1e3
        return pose_b7[0].numpy().astype(np.float64), timings

    def naive(self, image: Image.Image, iterations: int, threads: int) -> tuple[np.ndarray, RunTimings]:
        """(final pose (7,), timings): preprocess, apr, then per iteration reencode, refine_step and
        their sum (iteration); total."""
        encoder = self.graphs.get("image_encoder", self.graphs["apr"])
        with torch_threads(threads), torch.inference_mode():
            start = time.perf_counter()
            x_b3hw = self._input(image)
            after_pre = time.perf_counter()
            scene_logp, pose_all, *_ = self.graphs["apr"](x_b3hw)
            after_apr = time.perf_counter()
            scene_id = int(scene_logp[0].argmax())
            scene_b = torch.tensor([scene_id], dtype=torch.int64)
            pose_b7 = pose_all[:, scene_id]
            reencode_ms, refine_ms = [], []
            for _ in range(iterations):
                t0 = time.perf_counter()
                encoded = encoder(x_b3hw)
                if self.rpr.config.uses_memory:  # the APR graph: latents, then the image tokens
                    latent_x_all, latent_q_all, memory = encoded[-3:]
                    extra = (memory,)
                else:  # either graph ends with the two latents
                    latent_x_all, latent_q_all = encoded[-2:]
                    extra = ()
                t1 = time.perf_counter()
                pose_b7, _ = self.graphs["refine_step"](latent_x_all[:, scene_id], latent_q_all[:, scene_id],
                                                        pose_b7, scene_b, *extra)
                t2 = time.perf_counter()
                reencode_ms.append((t1 - t0) * 1e3)
                refine_ms.append((t2 - t1) * 1e3)
            end = time.perf_counter()
        return pose_b7[0].numpy().astype(np.float64), {
            "preprocess": (after_pre - start) * 1e3, "apr": (after_apr - after_pre) * 1e3, "reencode": reencode_ms,
            "refine_step": refine_ms, "iteration": [a + b for a, b in zip(reencode_ms, refine_ms)],
            "total": (end - start) * 1e3}
