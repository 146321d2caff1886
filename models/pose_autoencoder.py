"""Multi-scene camera pose auto-encoder (PAE, Shavit & Keller, ECCV 2022): pose + scene -> APR-like latents.

The pose position t (3) and quaternion q (4, raw, not normalised) and the scene index (as a float scalar) are each
NeRF-encoded [v, sin(f v), cos(f v) for f in 1, 2, 4, ..., 2^(L-1)] (no pi factor). The encoded scene is
concatenated to both branches: x: 39 + 13 = 52 -> 64 -> 128 -> 256 -> d; q: 52 + 13 = 65 -> ... -> d (L = 6),
ReLU between layers, none after the last. The latents imitate the MS-Transformer's selected-scene decoder
outputs and decode through the APR's own heads.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass(frozen=True)
class PAEConfig:
    """PAE settings. Same as the reference ``MultiSCenePoseEncoder`` (PAE repo): 6 frequencies 2^0..2^5 without
    pi, input included, MLP widths 64-128-256, Xavier-uniform weights and PyTorch-default biases."""

    num_scenes: int
    d_model: int = 256
    num_freqs: int = 6
    include_input: bool = True
    hidden_dims: tuple[int, ...] = (64, 128, 256)

    def __post_init__(self) -> None:
        # asdict() turns the tuple into a list in JSON round trips; keep the frozen value hashable.
        object.__setattr__(self, "hidden_dims", tuple(self.hidden_dims))


def positional_encoding(v: torch.Tensor, num_freqs: int, include_input: bool = True) -> torch.Tensor:
    """NeRF encoding without pi: (..., n) -> (..., n*(include_input + 2*num_freqs)).

    Order: [v, sin(1 v), cos(1 v), sin(2 v), cos(2 v), ...], each sin/cos on the whole vector. One sin and one
    cos over every frequency at once (a handful of graph ops instead of four per frequency).
    """
    freqs_f1 = (2.0 ** torch.arange(num_freqs, dtype=v.dtype, device=v.device))[:, None]
    fv = v[..., None, :] * freqs_f1  # (..., L, n)
    waves = torch.stack([torch.sin(fv), torch.cos(fv)], dim=-2).flatten(-3)  # (..., L * 2 * n) in the order above
    return torch.cat([v, waves], dim=-1) if include_input else waves


def encoded_dim(n: int, num_freqs: int, include_input: bool) -> int:
    """Width of ``positional_encoding`` of an n-vector."""
    return n * (int(include_input) + 2 * num_freqs)


def _mlp(in_dim: int, hidden_dims: tuple[int, ...], out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in hidden_dims:
        layers += [nn.Linear(in_dim, width), nn.ReLU()]
        in_dim = width
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


class PoseAutoEncoder(nn.Module):
    """forward(pose (B, 7), scene (B,) int64 or float) -> (z_x (B, d), z_q (B, d))."""

    def __init__(self, config: PAEConfig):
        super().__init__()
        self.config = config
        c = config
        scene_dim = encoded_dim(1, c.num_freqs, c.include_input)
        self.x_encoder = _mlp(encoded_dim(3, c.num_freqs, c.include_input) + scene_dim, c.hidden_dims, c.d_model)
        self.q_encoder = _mlp(encoded_dim(4, c.num_freqs, c.include_input) + scene_dim, c.hidden_dims, c.d_model)
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(self, pose_b7: torch.Tensor, scene_b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        c = self.config
        scene_b1 = scene_b.to(pose_b7.dtype).reshape(-1, 1)
        enc_s = positional_encoding(scene_b1, c.num_freqs, c.include_input)
        enc_x = positional_encoding(pose_b7[:, :3], c.num_freqs, c.include_input)
        enc_q = positional_encoding(pose_b7[:, 3:], c.num_freqs, c.include_input)
        z_x = self.x_encoder(torch.cat([enc_x, enc_s], dim=-1))
        z_q = self.q_encoder(torch.cat([enc_q, enc_s], dim=-1))
        return z_x, z_q


class FusedPoseAutoEncoder(nn.Module):
    """A trained ``PoseAutoEncoder`` as one MLP, for export: the same function in 21 ONNX nodes instead of 47.

    [t, q, scene] is encoded once (columns slot-major, ``k * 8 + j`` for slot k of scalar j), the first layer
    reads both branches' columns of it (``Linear(8 * slots, h_x + h_q)``, each branch's weights at its own
    columns, zeros elsewhere) and the later layers hold the two branches side by side (``torch.block_diag``):
    the zeros are exact, under per-channel int8 too. forward: as ``PoseAutoEncoder``.
    """

    def __init__(self, pae: PoseAutoEncoder):
        super().__init__()
        self.config = c = pae.config
        slots = int(c.include_input) + 2 * c.num_freqs
        scene = 7  # the scalar index of the scene in [t (3), q (4), scene]
        x_cols = [k * 8 + j for k in range(slots) for j in range(3)] + [k * 8 + scene for k in range(slots)]
        q_cols = [k * 8 + 3 + j for k in range(slots) for j in range(4)] + [k * 8 + scene for k in range(slots)]
        x_linears = [m for m in pae.x_encoder if isinstance(m, nn.Linear)]
        q_linears = [m for m in pae.q_encoder if isinstance(m, nn.Linear)]
        layers: list[nn.Module] = []
        with torch.no_grad():
            for i, (lx, lq) in enumerate(zip(x_linears, q_linears)):
                if i == 0:
                    weight = lx.weight.new_zeros(lx.out_features + lq.out_features, 8 * slots)
                    weight[:lx.out_features, x_cols] = lx.weight
                    weight[lx.out_features:, q_cols] = lq.weight
                else:
                    weight = torch.block_diag(lx.weight, lq.weight)
                fused = nn.Linear(weight.shape[1], weight.shape[0])
                fused.weight.copy_(weight)
                fused.bias.copy_(torch.cat([lx.bias, lq.bias]))
                layers += [fused, nn.ReLU()]
        self.mlp = nn.Sequential(*layers[:-1])

    def forward(self, pose_b7: torch.Tensor, scene_b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        c = self.config
        values_b8 = torch.cat([pose_b7, scene_b.to(pose_b7.dtype).reshape(-1, 1)], dim=-1)
        z_b2d = self.mlp(positional_encoding(values_b8, c.num_freqs, c.include_input))
        return z_b2d[:, :c.d_model], z_b2d[:, c.d_model:]
