"""PAE-based relative pose regressor (the paper's RPR, reference ``VTRPR``) and its refinement step.

Tokens (B, 6, d): [t_x, t_q, z_x_img, z_q_img, z_x_pae, z_q_pae], where t_x, t_q are learned tokens, z_*_img
the query image's latents (MS-Transformer decoder outputs of the scene) and z_*_pae the PAE latents of a pose
(the APR estimate at inference, a reference frame's ground truth in training). A Transformer encoder runs once
(its last layer computes only the outputs at t_x and t_q, the only ones read); they go through LayerNorm and MLP
heads d->1024 GELU->3 / ->4, giving the relative pose FROM the query camera TO the encoded pose:
t_rel = t_pose - t_query (world frame, metres), R_rel = R_query^T R_pose, q_rel raw (not normalised).

``refine_step`` inverts that relative pose and applies it onto the encoded pose, giving the query pose.

With ``visual_encoder="tokens"`` the six tokens also cross-attend, in every layer, to the query image's
spatial tokens (the APR's encoder memory of both branches, ``SceneLatents.memory``): the PAE latents of a
candidate pose meet image evidence the APR's scene latents summarise away. The memory is computed once per
image with the APR and reused by every iteration.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

from models import pose_torch
from models.layers import PoseRegressor, TransformerDecoder, TransformerEncoder, absorb_cross_attention
from models.ms_transformer import MSTransformer
from models.pose_autoencoder import FusedPoseAutoEncoder, PoseAutoEncoder


@dataclass(frozen=True)
class PAERPRConfig:
    """RPR settings. Defaults follow the reference ``VTRPR`` (2 layers, 4 heads, FFN 2048, GELU, dropout 0.1).

    - ``visual_encoder``: ``"paper"`` = the RPR owns an MS-Transformer initialised from the APR and fine-tuned
      jointly (the reference); ``"shared"`` = the frozen APR's own latents are used, so one image pass serves the
      initial estimate and every refinement step (the RPR holds no visual encoder; latents come from outside);
      ``"tokens"`` = as "shared", and the tokens cross-attend to the APR's image tokens (``memory``) too.
    - ``norm_first=False``: post-norm, as the reference's stock ``nn.TransformerEncoderLayer``. (The paper's text
      says pre-norm; the code that produced its numbers is post-norm.)
    - ``num_layers``: the paper ablates 2/4/6/8 and picks 2.
    - ``token_type_embedding`` (not in the reference, default on): a learned vector added to each of the four
      latent tokens (image x, image q, PAE x, PAE q). Without it the encoder is permutation-invariant and can tell
      image from PAE latents only by their content, while the relative translation is antisymmetric in them.
    - The encoder runs once per forward (the reference runs it twice, once per output token, with different
      dropout masks in training). The reference's two LayerNorms (encoder norm, then ``ln``) are kept.
    - ``translation_residual`` (not in the reference, default off): the RPR holds a frozen copy of the APR's
      position head (``apr_head_x``, loaded by ``training.train_rpr``), so the offset the APR implies,
      ``delta = t_pose - apr_head_x(z_x_img)``, is known exactly instead of being learned from two latents. The
      translation token starts from ``rel_x_token + offset_embed(delta)``, and the relative translation is
      ``sigmoid(offset_gate(out_x)) * delta`` (how far to trust the image over the encoded pose) plus the head's
      correction, whose last layer starts at zero.
    - Init as the reference: kaiming-normal weights on the RPR's own Linear layers (attention output and heads
      included; q/k/v projections keep Xavier), zero learned tokens.
    """

    d_model: int = 256
    nhead: int = 4
    num_layers: int = 2
    dim_feedforward: int = 2048
    dropout: float = 0.1
    visual_encoder: Literal["shared", "paper", "tokens"] = "shared"
    norm_first: bool = False
    token_type_embedding: bool = True
    translation_residual: bool = False

    def __post_init__(self) -> None:
        if self.visual_encoder not in ("shared", "paper", "tokens"):
            raise ValueError(f"visual_encoder must be 'shared', 'paper' or 'tokens', got {self.visual_encoder!r}")

    @property
    def uses_memory(self) -> bool:
        """Whether the RPR reads the APR's image tokens (``memory``) besides its scene latents."""
        return self.visual_encoder == "tokens"


class PAERPR(nn.Module):
    """PAE-based RPR. ``pae``: the pretrained multi-scene PAE (a submodule, trainable unless the caller freezes it);
    ``visual_encoder``: an MS-Transformer (required in "paper" mode, absent in "shared" mode).

    ``translation_gain`` (not in the reference; 1 is the reference's step): the fraction of the regressed relative
    translation a refinement step applies; 0 keeps the encoded pose's position and refines the orientation alone.
    An inference setting, not a training one: training reads ``relative``, never the step, so checkpoints do not
    record it and a trained RPR is evaluated or exported with any gain (``with_translation_gain``).
    """

    def __init__(self, config: PAERPRConfig, pae: PoseAutoEncoder, visual_encoder: MSTransformer | None = None):
        super().__init__()
        self.translation_gain = 1.0
        if (config.visual_encoder == "paper") != (visual_encoder is not None):
            raise ValueError(
                f"visual_encoder={config.visual_encoder!r} needs "
                + ("an MSTransformer" if config.visual_encoder == "paper" else "no visual encoder module")
            )
        if pae.config.d_model != config.d_model:
            raise ValueError(f"PAE latents are {pae.config.d_model}-d, the RPR expects {config.d_model}")
        self.config = config
        c = config
        if c.uses_memory:
            self.encoder = TransformerDecoder(c.d_model, c.nhead, c.num_layers, c.dim_feedforward, c.dropout,
                                              norm_first=c.norm_first)
        else:
            self.encoder = TransformerEncoder(c.d_model, c.nhead, c.num_layers, c.dim_feedforward, c.dropout,
                                              norm_first=c.norm_first, final_norm=True)
        self.ln = nn.LayerNorm(c.d_model)
        self.rel_x_token = nn.Parameter(torch.zeros(1, c.d_model))
        self.rel_q_token = nn.Parameter(torch.zeros(1, c.d_model))
        self.token_type = nn.Parameter(torch.randn(4, c.d_model) * 0.02) if c.token_type_embedding else None
        self.rel_regressor_x = PoseRegressor(c.d_model, 3)
        self.rel_regressor_q = PoseRegressor(c.d_model, 4)
        if c.translation_residual:
            self.apr_head_x = PoseRegressor(c.d_model, 3)
            self.apr_head_x.requires_grad_(False)
            self.offset_embed = nn.Linear(3, c.d_model)
            self.offset_gate = nn.Linear(c.d_model, 1)
        for name, m in self.named_modules():
            # The reference's stock attention keeps Xavier on its packed q/k/v projection.
            if isinstance(m, nn.Linear) and not name.endswith(("q_proj", "k_proj", "v_proj")):
                nn.init.kaiming_normal_(m.weight)
        if c.translation_residual:  # start from the gated APR offset, no correction
            nn.init.zeros_(self.rel_regressor_x.fc_o.weight)
            nn.init.zeros_(self.rel_regressor_x.fc_o.bias)
            nn.init.zeros_(self.offset_gate.weight)
            nn.init.zeros_(self.offset_gate.bias)
        self.pae = pae
        self.visual_encoder = visual_encoder

    def encode_image(self, img_b3hw: torch.Tensor, scene_b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Query image latents (B, d) x2 of scene ``scene_b`` from the RPR's own MS-Transformer ("paper" mode)."""
        if self.visual_encoder is None:
            raise RuntimeError("visual_encoder='shared': take the image latents from the APR (latent_*_all)")
        out = self.visual_encoder(img_b3hw, scene_b)
        return out.latent_x, out.latent_q

    def relative(
        self, z_x_img: torch.Tensor, z_q_img: torch.Tensor, pose_b7: torch.Tensor, scene_b: torch.Tensor,
        memory: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Relative pose (B, 7) from the query camera to ``pose_b7``; q raw. scene_b: (B,) int64;
        memory: (B, N, d) the APR's image tokens ("tokens" mode only)."""
        if (memory is not None) != self.config.uses_memory:
            raise ValueError(f"visual_encoder={self.config.visual_encoder!r} "
                             + ("needs the APR's memory tokens" if self.config.uses_memory else "takes no memory"))
        z_x_pae, z_q_pae = self.pae(pose_b7, scene_b)
        latents_b4d = torch.stack([z_x_img, z_q_img, z_x_pae, z_q_pae], dim=1)
        if self.token_type is not None:
            latents_b4d = latents_b4d + self.token_type
        b = latents_b4d.shape[0]
        x_token_bd = self.rel_x_token.expand(b, -1)
        if self.config.translation_residual:
            apr_offset_b3 = pose_b7[:, :3] - self.apr_head_x(z_x_img)
            x_token_bd = x_token_bd + self.offset_embed(apr_offset_b3)
        tokens_b6d = torch.cat([x_token_bd[:, None], self.rel_q_token[None].expand(b, -1, -1), latents_b4d], dim=1)
        # Only the two relative-pose tokens are read: the last layer computes only their outputs.
        if memory is None:
            out_b2d = self.ln(self.encoder(tokens_b6d, keep=2))
        else:
            out_b2d = self.ln(self.encoder(tokens_b6d, memory, None, None, keep=2))
        t_rel_b3 = self.rel_regressor_x(out_b2d[:, 0])
        if self.config.translation_residual:
            t_rel_b3 = torch.sigmoid(self.offset_gate(out_b2d[:, 0])) * apr_offset_b3 + t_rel_b3
        return torch.cat([t_rel_b3, self.rel_regressor_q(out_b2d[:, 1])], dim=-1)

    def refine_step_with_relative(
        self, z_x_img: torch.Tensor, z_q_img: torch.Tensor, pose_b7: torch.Tensor, scene_b: torch.Tensor,
        memory: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(refined pose (B, 7) with unit q, w >= 0; raw relative pose (B, 7) query -> input pose).

        The input q is normalised before encoding (the reference does so between iterations); the relative
        translation is applied scaled by ``translation_gain``.
        """
        pose_b7 = pose_torch.normalize_pose(pose_b7)
        rel_b7 = self.relative(z_x_img, z_q_img, pose_b7, scene_b, memory)
        return pose_torch.query_from_relative(pose_b7, rel_b7, self.translation_gain), rel_b7

    def refine_step(
        self, z_x_img: torch.Tensor, z_q_img: torch.Tensor, pose_b7: torch.Tensor, scene_b: torch.Tensor,
        memory: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """One refinement: the query pose (B, 7), unit q w >= 0, from the image latents and a pose estimate."""
        return self.refine_step_with_relative(z_x_img, z_q_img, pose_b7, scene_b, memory)[0]

    def forward(
        self,
        pose_b7: torch.Tensor,
        scene_b: torch.Tensor,
        *,
        img_b3hw: torch.Tensor | None = None,
        latents: tuple[torch.Tensor, torch.Tensor] | None = None,
        memory: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Training forward: relative pose (B, 7) query -> ``pose_b7`` from the query image ("paper" mode,
        ``img_b3hw``) or from given image latents (``latents=(z_x_img, z_q_img)``, and ``memory`` in
        "tokens" mode)."""
        if (img_b3hw is None) == (latents is None):
            raise ValueError("give exactly one of img_b3hw or latents")
        if latents is None:
            latents = self.encode_image(img_b3hw, scene_b)
        return self.relative(latents[0], latents[1], pose_b7, scene_b, memory)


def with_translation_gain(rpr: PAERPR, gain: float) -> PAERPR:
    """``rpr`` itself, its refinement steps now applying ``gain`` (in [0, 1]) of the regressed translation (the
    weights, and what ``relative`` regresses, unchanged)."""
    if not 0.0 <= gain <= 1.0:
        raise ValueError(f"translation_gain must be in [0, 1], got {gain}")
    rpr.translation_gain = float(gain)
    return rpr


def export_form(rpr: PAERPR) -> PAERPR:
    """A copy of `rpr` whose refinement steps compute the same function in fewer, larger operators (the bundle's
    refine graphs): the PAE as one MLP (``FusedPoseAutoEncoder``) and, in "tokens" mode, the cross-attention to
    the image tokens without key and value projections (``AbsorbedAttention``)."""
    fused = copy.deepcopy(rpr)
    fused.pae = FusedPoseAutoEncoder(fused.pae)
    absorb_cross_attention(fused.encoder)
    return fused
