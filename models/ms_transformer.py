"""Multi-scene MS-Transformer APR (Shavit et al., ICCV 2021) with shared pose heads ("EMSTransPoseNet").

Image (B, 3, H, W) -> EfficientNet-Lite0 maps: reduction_4 (112 ch, /16) feeds the position branch and
reduction_3 (40 ch, /8) the orientation branch. Per branch: 1x1 projection to d, a learned 2-D position
embedding (one module shared by both branches), a pre-norm encoder over the H*W tokens and a pre-norm decoder with
one learned query per scene (targets start at zero). Per scene, Linear(2d -> 1) on [latent_x, latent_q] scores the
scene; log-softmax over scenes. The selected scene's decoder outputs go through shared heads d->1024 GELU->3 / ->4.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import nn

from models.efficientnet_lite import EfficientNetLite0, lite0_feature_info, load_imagenet_weights
from models.layers import PoseRegressor, PositionEmbeddingLearned, TransformerDecoder, TransformerEncoder, xavier_init_


@dataclass(frozen=True)
class MSTransformerConfig:
    """MS-Transformer settings. Presets: ``MSTransformerConfig.paper(S)`` and ``MSTransformerConfig.cpu(S)``.

    Differences from the reference (yolish/multi-scene-pose-transformer, EMSTransPoseNet):
    - Backbone: EfficientNet-Lite0 (ImageNet weights from PyPI) instead of EfficientNet-B0 (a pickled
      efficientnet_pytorch model); same strides and widths (40 ch /8, 112 ch /16), no squeeze-excitation, ReLU6.
      Its weights expect inputs normalised with mean 0.5 / std 0.5 (``models.efficientnet_lite``). Layers past the
      deepest map used (reduction_4) are not built: 0.70 M backbone parameters instead of 4.65 M.
    - ``nhead``: the reference configs say ``"nheads": 4`` but the code reads ``nhead`` and silently runs the
      default 8 (research notes §2.2). 8 is what produced the published numbers, so 8 is the default here.
    - Orientation layers: 6/6 as in every PAE-repo config (the MST repo's 7Scenes config says 4/4).
    - Attention is an explicit multi-head module on ``scaled_dot_product_attention`` (same maths as
      ``nn.MultiheadAttention``); no padding mask (all images of a batch share one size).
    - ``cpu`` preset: 2/2 layers per branch so training fits a 2-core machine; otherwise as ``paper``.
    - ``rot_pool``: average-pool the orientation map by this factor before its projection (1 = as the
      reference). The orientation encoder's cost grows with the square of its token count: at 128 px,
      2 turns 256 stride-8 tokens into 64.
    """

    num_scenes: int
    d_model: int = 256
    nhead: int = 8
    enc_layers_t: int = 6
    dec_layers_t: int = 6
    enc_layers_rot: int = 6
    dec_layers_rot: int = 6
    dim_feedforward: int = 256
    dropout: float = 0.1
    pretrained_backbone: bool = True
    feature_t: str = "reduction_4"
    feature_rot: str = "reduction_3"
    position_table_size: int = 50
    rot_pool: int = 1

    @classmethod
    def paper(cls, num_scenes: int, **overrides) -> MSTransformerConfig:
        """The published model: 6/6 layers both branches, d 256, FFN 256, 8 heads, dropout 0.1."""
        return dataclasses.replace(cls(num_scenes=num_scenes), **overrides)

    @classmethod
    def cpu(cls, num_scenes: int, **overrides) -> MSTransformerConfig:
        """2/2 encoder/decoder layers per branch, sized for training on two CPU cores."""
        base = cls(num_scenes=num_scenes, enc_layers_t=2, dec_layers_t=2, enc_layers_rot=2, dec_layers_rot=2)
        return dataclasses.replace(base, **overrides)


@dataclass
class SceneLatents:
    """Decoder outputs of every scene query. latent_*_all: (B, S, d); scene_logp: (B, S) log-probabilities;
    memory: (B, N_t + N_rot, d) both branches' encoder outputs with their position embedding added
    (the image tokens a "tokens" RPR attends to)."""

    latent_x_all: torch.Tensor
    latent_q_all: torch.Tensor
    scene_logp: torch.Tensor
    memory: torch.Tensor


@dataclass
class APROutput:
    """pose (B, 7) = [t (3) metres world, q (4) w first, raw head output, not normalised];
    scene_logp (B, S); scene (B,) int64, the scene whose latents made the pose (given in training, else argmax);
    latent_x, latent_q (B, d): that scene's decoder outputs (what the PAE imitates)."""

    pose: torch.Tensor
    scene_logp: torch.Tensor
    scene: torch.Tensor
    latent_x: torch.Tensor
    latent_q: torch.Tensor


class _Branch(nn.Module):
    """Projection + encoder + decoder of one branch (position or orientation)."""

    def __init__(self, in_channels: int, config: MSTransformerConfig, enc_layers: int, dec_layers: int):
        super().__init__()
        c = config
        self.input_proj = nn.Conv2d(in_channels, c.d_model, kernel_size=1)
        self.encoder = TransformerEncoder(
            c.d_model, c.nhead, enc_layers, c.dim_feedforward, c.dropout, norm_first=True, final_norm=True
        )
        self.decoder = TransformerDecoder(c.d_model, c.nhead, dec_layers, c.dim_feedforward, c.dropout, norm_first=True)
        self.query_embed = nn.Embedding(c.num_scenes, c.d_model)
        xavier_init_(self.encoder)
        xavier_init_(self.decoder)

    def forward(self, features_bchw: torch.Tensor,
                pos_embed: PositionEmbeddingLearned) -> tuple[torch.Tensor, torch.Tensor]:
        """((B, S, d) decoder outputs, one per scene query; (B, h*w, d) encoder memory + position embedding)."""
        src_bdhw = self.input_proj(features_bchw)
        b, d, h, w = src_bdhw.shape
        src_bnd = src_bdhw.flatten(2).transpose(1, 2)
        pos_bnd = pos_embed(h, w)[None].expand(b, -1, -1)
        memory_bnd = self.encoder(src_bnd, pos_bnd)
        query_pos_bsd = self.query_embed.weight[None].expand(b, -1, -1)
        tgt_bsd = torch.zeros_like(query_pos_bsd)
        return self.decoder(tgt_bsd, memory_bnd, pos_bnd, query_pos_bsd), memory_bnd + pos_bnd


class MSTransformer(nn.Module):
    """Multi-scene APR. See the module docstring; shapes on each method. The constructor reads no
    weights (what a checkpoint is loaded into); ``build`` makes a model to train."""

    def __init__(self, config: MSTransformerConfig):
        super().__init__()
        self.config = config
        reduction = {info["name"]: info["reduction"] for info in lite0_feature_info()}
        deepest = max((config.feature_t, config.feature_rot), key=lambda name: reduction[name])
        self.backbone = EfficientNetLite0(last_feature=deepest)  # layers past the deepest map are never built
        c = config
        self.position_embedding = PositionEmbeddingLearned(c.d_model, c.position_table_size)
        self.branch_t = _Branch(self.backbone.feature_channels(c.feature_t), c, c.enc_layers_t, c.dec_layers_t)
        self.branch_rot = _Branch(self.backbone.feature_channels(c.feature_rot), c, c.enc_layers_rot, c.dec_layers_rot)
        self.scene_embed = nn.Linear(2 * c.d_model, 1)
        self.regressor_head_t = PoseRegressor(c.d_model, 3)
        self.regressor_head_rot = PoseRegressor(c.d_model, 4)


    @classmethod
    def build(cls, config: MSTransformerConfig) -> MSTransformer:
        """A model to train: the backbone's ImageNet weights loaded when ``config.pretrained_backbone``."""
        model = cls(config)
        if config.pretrained_backbone:
            load_imagenet_weights(model.backbone)
        return model

    def feature_maps(self, img_b3hw: torch.Tensor) -> dict[str, torch.Tensor]:
        """The backbone maps the branches read, {name: (B, C, h, w)}, of normalised images."""
        return self.backbone.forward_features(img_b3hw, (self.config.feature_t, self.config.feature_rot))

    def encode(self, img_b3hw: torch.Tensor) -> SceneLatents:
        """Every scene's latents and the scene log-probabilities of a batch of normalised images."""
        return self.encode_maps(self.feature_maps(img_b3hw))

    def encode_maps(self, maps: dict[str, torch.Tensor]) -> SceneLatents:
        """encode() from precomputed backbone maps (a frozen backbone's cached features)."""
        map_rot = maps[self.config.feature_rot]
        if self.config.rot_pool > 1:
            map_rot = nn.functional.avg_pool2d(map_rot, self.config.rot_pool)
        latent_x_all, memory_t = self.branch_t(maps[self.config.feature_t], self.position_embedding)
        latent_q_all, memory_rot = self.branch_rot(map_rot, self.position_embedding)
        scene_logit_bs = self.scene_embed(torch.cat([latent_x_all, latent_q_all], dim=-1))[..., 0]
        return SceneLatents(latent_x_all, latent_q_all, torch.log_softmax(scene_logit_bs, dim=1),
                            torch.cat([memory_t, memory_rot], dim=1))

    def forward_heads(self, latent_x: torch.Tensor, latent_q: torch.Tensor) -> torch.Tensor:
        """Pose (..., 7) from latents (..., d); q is the raw head output."""
        return torch.cat([self.regressor_head_t(latent_x), self.regressor_head_rot(latent_q)], dim=-1)

    def pose_all(self, latents: SceneLatents) -> torch.Tensor:
        """(B, S, 7): the heads applied to every scene's latents."""
        return self.forward_heads(latents.latent_x_all, latents.latent_q_all)

    def forward(self, img_b3hw: torch.Tensor, scene: torch.Tensor | None = None) -> APROutput:
        """Pose of the given scene's latents (training, ``scene`` (B,) int64) or of the most likely scene."""
        return self.decode(self.encode(img_b3hw), scene)

    def decode(self, latents: SceneLatents, scene: torch.Tensor | None = None) -> APROutput:
        """forward() after encode(): select the given (or most likely) scene's latents, apply the heads."""
        if scene is None:
            scene = latents.scene_logp.argmax(dim=1)
        index = scene.to(torch.int64)[:, None, None].expand(-1, 1, latents.latent_x_all.shape[-1])
        latent_x = torch.gather(latents.latent_x_all, 1, index)[:, 0]
        latent_q = torch.gather(latents.latent_q_all, 1, index)[:, 0]
        return APROutput(self.forward_heads(latent_x, latent_q), latents.scene_logp, scene, latent_x, latent_q)
