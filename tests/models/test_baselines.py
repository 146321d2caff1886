"""Baseline RPRs: siamese weight sharing, concatenation order, head layout, PAE branch."""

import pytest

torch = pytest.importorskip("torch")
from torch import nn  # noqa: E402

from models.baselines import ConcatPAERPR, ConcatPAERPRConfig, ImageRPR, ImageRPRConfig  # noqa: E402
from models.efficientnet_lite import EfficientNetLite0  # noqa: E402
from models.pose_autoencoder import PAEConfig, PoseAutoEncoder  # noqa: E402

SIZE = 64


def _images(seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(2, 3, SIZE, SIZE, generator=g), torch.randn(2, 3, SIZE, SIZE, generator=g)


def test_image_rpr_is_siamese_and_ordered():
    torch.manual_seed(0)
    model = ImageRPR(ImageRPRConfig(pretrained_backbone=False)).eval()
    assert sum(isinstance(m, EfficientNetLite0) for m in model.modules()) == 1
    query, reference = _images()
    with torch.no_grad():
        rel = model(query, reference)
        zq_x, zq_q = model.image_branch(query)
        zr_x, zr_q = model.image_branch(reference)
        expected = model.heads(torch.cat([zq_x, zr_x], 1), torch.cat([zq_q, zr_q], 1))
        swapped = model(reference, query)
    torch.testing.assert_close(rel, expected, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(rel, swapped)


def test_head_layout_512_512_256_dropout():
    model = ImageRPR(ImageRPRConfig(pretrained_backbone=False, dropout=0.3))
    kinds = [type(m) for m in model.heads.head_x]
    assert kinds == [nn.Linear, nn.ReLU, nn.Linear, nn.ReLU, nn.Dropout, nn.Linear]
    widths = [(m.in_features, m.out_features) for m in model.heads.head_q if isinstance(m, nn.Linear)]
    assert widths == [(512, 512), (512, 256), (256, 4)]
    assert model.heads.head_x[4].p == 0.3
    assert model.image_branch.fc_x[0].in_features == 1280


def test_concat_pae_rpr_uses_the_pae_latents_of_the_reference_pose():
    torch.manual_seed(0)
    pae = PoseAutoEncoder(PAEConfig(3))
    model = ConcatPAERPR(ConcatPAERPRConfig(pretrained_backbone=False), pae).eval()
    query, _ = _images()
    pose = torch.tensor([[0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 0.0], [1.0, -1.0, 0.5, 0.8, 0.6, 0.0, 0.0]])
    scene = torch.tensor([0, 2])
    with torch.no_grad():
        rel = model(query, pose, scene)
        z_x, z_q = model.image_branch(query)
        p_x, p_q = pae(pose, scene)
        expected = model.heads(torch.cat([z_x, model.pae_fc_x(p_x)], 1), torch.cat([z_q, model.pae_fc_q(p_q)], 1))
        other_scene = model(query, pose, torch.tensor([1, 2]))
    torch.testing.assert_close(rel, expected, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(rel[0], other_scene[0]) and torch.allclose(rel[1], other_scene[1])
