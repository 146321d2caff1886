"""Pose and scene losses (reference ``CameraPoseLoss`` of the MS-Transformer / PAE repos)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class CameraPoseLoss(nn.Module):
    """Pose loss on 7-vectors [t (3) metres, q (4) w first].

    l_x = mean_b ||t - t_gt||_2; l_q = mean_b ||q/|q| - q_gt/|q_gt|||_2.
    learnable: loss = l_x exp(-s_x) + s_x + l_q exp(-s_q) + s_q (homoscedastic weights, s_x/s_q trained);
    fixed: loss = s_x l_x + s_q l_q. Reference inits: 7Scenes s_x=0, s_q=-3; Cambridge s_x=-3, s_q=-6.5.
    ``sign_invariant`` (not in the reference, default off): l_q uses min(|q - q_gt|, |q + q_gt|), since q and -q
    are the same rotation; the ground truth has w >= 0, so this only matters near 180-degree rotations.
    """

    def __init__(self, learnable: bool = True, s_x: float = 0.0, s_q: float = -3.0, sign_invariant: bool = False):
        super().__init__()
        self.learnable = learnable
        self.sign_invariant = sign_invariant
        self.s_x = nn.Parameter(torch.tensor(float(s_x)), requires_grad=learnable)
        self.s_q = nn.Parameter(torch.tensor(float(s_q)), requires_grad=learnable)

    def forward(self, est_b7: torch.Tensor, gt_b7: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(loss, l_x, l_q), all scalars."""
        l_x = (est_b7[:, :3] - gt_b7[:, :3]).norm(dim=1).mean()
        q_est = F.normalize(est_b7[:, 3:], dim=1)
        q_gt = F.normalize(gt_b7[:, 3:], dim=1)
        dist_q = (q_est - q_gt).norm(dim=1)
        if self.sign_invariant:
            dist_q = torch.minimum(dist_q, (q_est + q_gt).norm(dim=1))
        l_q = dist_q.mean()
        if self.learnable:
            loss = l_x * torch.exp(-self.s_x) + self.s_x + l_q * torch.exp(-self.s_q) + self.s_q
        else:
            loss = self.s_x * l_x + self.s_q * l_q
        return loss, l_x, l_q


def scene_nll_loss(scene_logp_bs: torch.Tensor, scene_b: torch.Tensor) -> torch.Tensor:
    """Mean negative log-likelihood of the true scene (B,) int64 under log-probabilities (B, S)."""
    return F.nll_loss(scene_logp_bs, scene_b.to(torch.int64))
