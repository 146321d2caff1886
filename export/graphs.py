"""The bundle's graphs as thin nn.Modules over the models' own methods (nothing re-implemented).

Each wrapper's forward takes and returns plain tensors in the order of the bundle contract
(``larpose.bundle.graph_io``), whose names become the ONNX names.

- ``APRGraph``: image (B, 3, H, W) -> scene_logp (B, S), pose_all (B, S, 7) with q unit and
  w >= 0, latent_x_all, latent_q_all (B, S, d) (``MSTransformer.encode`` and ``pose_all``).
- ``ImageEncoderGraph`` ("paper" mode): image -> latent_x_all, latent_q_all (B, S, d) of the
  RPR's own fine-tuned MS-Transformer (``PAERPR.visual_encoder.encode``).
- ``RefineStepGraph``: latent_x, latent_q (B, d), pose (B, 7), scene (B,) int64 ->
  refined_pose (B, 7) (q unit, w >= 0) and rel_pose (B, 7), the raw relative pose from the query
  camera to the input pose (``PAERPR.refine_step_with_relative``: PAE, encoder, heads and the
  pose update). The output is not named "pose": ONNX forbids an output named like an input.
- "tokens" mode: the APR graph also returns ``memory`` (B, M, d), its image tokens, and the refine
  step takes it as a fifth input.
- The refine step is exported in ``models.pae_rpr.export_form``: the same function in fewer, larger
  operators (the PAE as one MLP; the image tokens attended without projecting their keys and values,
  so a step costs the same whether or not it is the first).
"""

from __future__ import annotations

import torch
from torch import nn

from models import pose_torch
from models.ms_transformer import MSTransformer
from models.pae_rpr import PAERPR, export_form


class APRGraph(nn.Module):
    def __init__(self, apr: MSTransformer, with_memory: bool = False):
        super().__init__()
        self.apr = apr
        self.with_memory = with_memory

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, ...]:
        latents = self.apr.encode(image)
        pose_all = pose_torch.normalize_pose(self.apr.pose_all(latents))
        out = (latents.scene_logp, pose_all, latents.latent_x_all, latents.latent_q_all)
        return out + (latents.memory,) if self.with_memory else out


class ImageEncoderGraph(nn.Module):
    def __init__(self, rpr: PAERPR):
        super().__init__()
        if rpr.visual_encoder is None:
            raise ValueError("the RPR has no visual encoder (visual_encoder='shared'): there is no image_encoder graph")
        self.visual_encoder = rpr.visual_encoder

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        latents = self.visual_encoder.encode(image)
        return latents.latent_x_all, latents.latent_q_all


class RefineStepGraph(nn.Module):
    def __init__(self, rpr: PAERPR):
        super().__init__()
        self.rpr = rpr

    def forward(self, latent_x: torch.Tensor, latent_q: torch.Tensor, pose: torch.Tensor,
                scene: torch.Tensor, memory: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        return self.rpr.refine_step_with_relative(latent_x, latent_q, pose, scene, memory)


def build_graphs(apr: MSTransformer, rpr: PAERPR) -> dict[str, nn.Module]:
    """The wrappers a bundle needs, in eval mode: apr, [image_encoder,] refine_step."""
    graphs: dict[str, nn.Module] = {"apr": APRGraph(apr, with_memory=rpr.config.uses_memory)}
    if rpr.visual_encoder is not None:
        graphs["image_encoder"] = ImageEncoderGraph(rpr)
    graphs["refine_step"] = RefineStepGraph(export_form(rpr))
    return {name: module.eval() for name, module in graphs.items()}
