"""CameraPoseLoss and the scene NLL on hand-computed inputs."""

import math

import pytest

torch = pytest.importorskip("torch")

from models.losses import CameraPoseLoss, scene_nll_loss  # noqa: E402

EST = torch.tensor([[1.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0], [0.0, 0.0, 3.0, 0.0, 1.0, 0.0, 0.0]])
GT = torch.tensor([[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0], [0.0, 4.0, 0.0, 1.0, 0.0, 0.0, 0.0]])
L_X = (1.0 + 5.0) / 2  # |(1,0,0)| and |(0,-4,3)|
L_Q = (0.0 + math.sqrt(2.0)) / 2  # (1,0,0,0) vs itself; (0,1,0,0) vs (1,0,0,0)


def test_learnable_loss_values():
    loss, l_x, l_q = CameraPoseLoss(learnable=True, s_x=0.5, s_q=-3.0)(EST, GT)
    assert float(l_x.detach()) == pytest.approx(L_X)
    assert float(l_q.detach()) == pytest.approx(L_Q)
    assert float(loss.detach()) == pytest.approx(L_X * math.exp(-0.5) + 0.5 + L_Q * math.exp(3.0) - 3.0, rel=1e-6)


def test_fixed_loss_values_and_no_grad_to_weights():
    criterion = CameraPoseLoss(learnable=False, s_x=1.0, s_q=0.0)
    loss, _, _ = criterion(EST, GT)
    assert float(loss.detach()) == pytest.approx(L_X)
    assert not criterion.s_x.requires_grad and not criterion.s_q.requires_grad


def test_learnable_gradient_on_s_x():
    criterion = CameraPoseLoss(learnable=True, s_x=0.0, s_q=-3.0)
    loss, _, _ = criterion(EST, GT)
    loss.backward()
    # d/ds_x (l_x e^-s_x + s_x) = 1 - l_x e^-s_x
    assert float(criterion.s_x.grad) == pytest.approx(1.0 - L_X)
    assert float(criterion.s_q.grad) == pytest.approx(1.0 - L_Q * math.exp(3.0), rel=1e-6)


def test_sign_invariant_quaternion_distance():
    est = GT.clone()
    est[:, 3:] = -est[:, 3:]
    assert float(CameraPoseLoss(sign_invariant=False)(est, GT)[2].detach()) == pytest.approx(2.0)
    assert float(CameraPoseLoss(sign_invariant=True)(est, GT)[2].detach()) == pytest.approx(0.0, abs=1e-7)


def test_scene_nll():
    logp = torch.log(torch.tensor([[0.7, 0.2, 0.1], [0.25, 0.25, 0.5]]))
    assert float(scene_nll_loss(logp, torch.tensor([0, 2]))) == pytest.approx(-(math.log(0.7) + math.log(0.5)) / 2)
