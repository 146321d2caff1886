"""Baseline RPRs of the paper's Table 1 (reference ``models/rpr/RPR.py``): plain concatenation, no attention.

Both predict the relative pose (B, 7) FROM the query camera TO the reference: t_rel = t_ref - t_query (world
frame, metres), R_rel = R_query^T R_ref, q raw.
- ``ImageRPR``: a siamese CNN (one EfficientNet-Lite0 on both images), global average pool (1280) ->
  FC 256 + ReLU for x and for q per image, concat [query, reference] (512) -> heads.
- ``ConcatPAERPR``: the CNN and FCs on the query image only; the reference pose through the PAE, then its own
  Linear(256, 256) + ReLU per branch; concat -> heads.
Heads: Linear(512, 512) ReLU Linear(512, 256) ReLU Dropout Linear(256, 3 | 4).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from models.efficientnet_lite import HEAD_CHANNELS, EfficientNetLite0, load_imagenet_weights
from models.pose_autoencoder import PoseAutoEncoder


@dataclass(frozen=True)
class ImageRPRConfig:
    """Image-based RPR. Differences from the reference: EfficientNet-Lite0 backbone (the paper lists ResNet34,
    ResNet50 and EfficientNet-B0; the reference config uses ResNet50); the dropout rate is ours (0.1)."""

    d_latent: int = 256
    hidden_dims: tuple[int, ...] = (512, 256)
    dropout: float = 0.1
    pretrained_backbone: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden_dims", tuple(self.hidden_dims))


@dataclass(frozen=True)
class ConcatPAERPRConfig:
    """PAE-based concatenation RPR. Same differences as ``ImageRPRConfig``; also, the reference's PAE variant
    cannot run as shipped (``main_rpr.py`` reads ``pae_rpr`` but ``RPR`` builds its PAE only for ``virtual_rpr``)."""

    d_latent: int = 256
    hidden_dims: tuple[int, ...] = (512, 256)
    dropout: float = 0.1
    pretrained_backbone: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden_dims", tuple(self.hidden_dims))


class _ImageBranch(nn.Module):
    """Lite0 -> global average pool -> (FC+ReLU for x, FC+ReLU for q), each (B, d_latent)."""

    def __init__(self, d_latent: int):
        super().__init__()
        self.backbone = EfficientNetLite0(last_feature="reduction_5")  # up to the 1280-ch head conv, no classifier
        self.fc_x = nn.Sequential(nn.Linear(HEAD_CHANNELS, d_latent), nn.ReLU())
        self.fc_q = nn.Sequential(nn.Linear(HEAD_CHANNELS, d_latent), nn.ReLU())

    def forward(self, img_b3hw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        feat_bc = self.backbone.forward_features(img_b3hw, ("reduction_5",))["reduction_5"].mean(dim=(2, 3))
        return self.fc_x(feat_bc), self.fc_q(feat_bc)


class _ConcatHeads(nn.Module):
    """Translation and rotation MLPs over concatenated latents (B, 2 d_latent) -> rel pose (B, 7)."""

    def __init__(self, d_latent: int, hidden_dims: tuple[int, ...], dropout: float):
        super().__init__()
        self.head_x = _mlp(2 * d_latent, hidden_dims, dropout, 3)
        self.head_q = _mlp(2 * d_latent, hidden_dims, dropout, 4)

    def forward(self, cat_x: torch.Tensor, cat_q: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.head_x(cat_x), self.head_q(cat_q)], dim=-1)


def _mlp(in_dim: int, hidden_dims: tuple[int, ...], dropout: float, out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in hidden_dims:
        layers += [nn.Linear(in_dim, width), nn.ReLU()]
        in_dim = width
    layers += [nn.Dropout(dropout), nn.Linear(in_dim, out_dim)]
    return nn.Sequential(*layers)


def _with_pretrained_backbone(model: ImageRPR | ConcatPAERPR) -> ImageRPR | ConcatPAERPR:
    if model.config.pretrained_backbone:
        load_imagenet_weights(model.image_branch.backbone)
    return model


class ImageRPR(nn.Module):
    """forward(query_img (B,3,H,W), reference_img (B,3,H,W)) -> rel pose (B, 7) query -> reference."""

    def __init__(self, config: ImageRPRConfig):
        super().__init__()
        self.config = config
        self.image_branch = _ImageBranch(config.d_latent)
        self.heads = _ConcatHeads(config.d_latent, config.hidden_dims, config.dropout)

    @classmethod
    def build(cls, config: ImageRPRConfig) -> ImageRPR:
        """A model to train: the backbone's ImageNet weights loaded when ``config.pretrained_backbone``."""
        return _with_pretrained_backbone(cls(config))

    def forward(self, query_img_b3hw: torch.Tensor, reference_img_b3hw: torch.Tensor) -> torch.Tensor:
        b = query_img_b3hw.shape[0]
        z_x, z_q = self.image_branch(torch.cat([query_img_b3hw, reference_img_b3hw], dim=0))
        return self.heads(torch.cat([z_x[:b], z_x[b:]], dim=-1), torch.cat([z_q[:b], z_q[b:]], dim=-1))


class ConcatPAERPR(nn.Module):
    """forward(query_img (B,3,H,W), reference_pose (B,7), scene (B,) int64) -> rel pose (B, 7) query -> reference.

    ``pae``: the pretrained multi-scene PAE (a submodule; the caller decides whether it is frozen)."""

    def __init__(self, config: ConcatPAERPRConfig, pae: PoseAutoEncoder):
        super().__init__()
        self.config = config
        self.image_branch = _ImageBranch(config.d_latent)
        self.pae = pae
        d_pae = pae.config.d_model
        self.pae_fc_x = nn.Sequential(nn.Linear(d_pae, config.d_latent), nn.ReLU())
        self.pae_fc_q = nn.Sequential(nn.Linear(d_pae, config.d_latent), nn.ReLU())
        self.heads = _ConcatHeads(config.d_latent, config.hidden_dims, config.dropout)

    @classmethod
    def build(cls, config: ConcatPAERPRConfig, pae: PoseAutoEncoder) -> ConcatPAERPR:
        """A model to train on `pae`: the backbone's ImageNet weights loaded when ``config.pretrained_backbone``."""
        return _with_pretrained_backbone(cls(config, pae))

    def forward(self, query_img_b3hw: torch.Tensor, reference_pose_b7: torch.Tensor, scene_b: torch.Tensor) -> torch.Tensor:
        z_x, z_q = self.image_branch(query_img_b3hw)
        p_x, p_q = self.pae(reference_pose_b7, scene_b)
        return self.heads(torch.cat([z_x, self.pae_fc_x(p_x)], dim=-1), torch.cat([z_q, self.pae_fc_q(p_q)], dim=-1))
