"""PAE: NeRF encoding widths and values, branch inputs, determinism of the scene code."""

import math

import pytest

torch = pytest.importorskip("torch")

from models.pose_autoencoder import (  # noqa: E402
    FusedPoseAutoEncoder,
    PAEConfig,
    PoseAutoEncoder,
    encoded_dim,
    positional_encoding,
)


def test_encoding_dims_39_52_13():
    assert positional_encoding(torch.zeros(2, 3), 6).shape == (2, 39)
    assert positional_encoding(torch.zeros(2, 4), 6).shape == (2, 52)
    assert positional_encoding(torch.zeros(2, 1), 6).shape == (2, 13)
    assert [encoded_dim(n, 6, True) for n in (3, 4, 1)] == [39, 52, 13]
    assert encoded_dim(3, 6, False) == 36


def test_encoding_values_no_pi_sin_before_cos():
    v = torch.tensor([[0.5, -2.0]], dtype=torch.float64)
    expected = [0.5, -2.0]
    for f in (1.0, 2.0, 4.0):
        expected += [math.sin(f * 0.5), math.sin(-f * 2.0), math.cos(f * 0.5), math.cos(-f * 2.0)]
    torch.testing.assert_close(positional_encoding(v, 3), torch.tensor([expected], dtype=torch.float64))
    torch.testing.assert_close(positional_encoding(v, 3, include_input=False), torch.tensor([expected[2:]], dtype=torch.float64))


def test_mlp_widths_and_scene_concatenated_to_both_branches():
    pae = PoseAutoEncoder(PAEConfig(num_scenes=7))
    widths = [(m.in_features, m.out_features) for m in pae.x_encoder if isinstance(m, torch.nn.Linear)]
    assert widths == [(52, 64), (64, 128), (128, 256), (256, 256)]
    assert pae.q_encoder[0].in_features == 65
    assert sum(isinstance(m, torch.nn.ReLU) for m in pae.x_encoder) == 3 and not isinstance(pae.x_encoder[-1], torch.nn.ReLU)


def test_forward_matches_manual_composition():
    torch.manual_seed(0)
    pae = PoseAutoEncoder(PAEConfig(num_scenes=3))
    pose = torch.tensor([[0.1, -0.2, 0.3, 0.9, 0.1, -0.3, 0.2], [1.0, 2.0, -1.0, 1.0, 0.0, 0.0, 0.0]])
    scene = torch.tensor([2, 0])
    z_x, z_q = pae(pose, scene)
    s = positional_encoding(torch.tensor([[2.0], [0.0]]), 6)
    torch.testing.assert_close(z_x, pae.x_encoder(torch.cat([positional_encoding(pose[:, :3], 6), s], 1)))
    torch.testing.assert_close(z_q, pae.q_encoder(torch.cat([positional_encoding(pose[:, 3:], 6), s], 1)))
    # A different scene index changes both latents.
    z_x1, z_q1 = pae(pose, torch.tensor([1, 0]))
    assert not torch.allclose(z_x1[0], z_x[0]) and not torch.allclose(z_q1[0], z_q[0])
    torch.testing.assert_close(z_x1[1], z_x[1])


def test_xavier_weights():
    torch.manual_seed(0)
    w = PoseAutoEncoder(PAEConfig(num_scenes=3)).x_encoder[6].weight.detach()
    bound = math.sqrt(6.0 / (256 + 256))
    assert float(w.abs().max()) <= bound and float(w.abs().max()) > 0.95 * bound


@pytest.mark.parametrize("num_freqs,include_input", [(6, True), (4, False)])
def test_fused_pae_is_the_same_function_in_one_mlp(num_freqs, include_input):
    torch.manual_seed(0)
    pae = PoseAutoEncoder(PAEConfig(num_scenes=5, num_freqs=num_freqs, include_input=include_input)).eval()
    for m in pae.modules():
        if isinstance(m, torch.nn.Linear):
            torch.nn.init.normal_(m.bias)
    fused = FusedPoseAutoEncoder(pae).eval()
    pose, scene = torch.randn(6, 7), torch.tensor([0, 4, 2, 1, 3, 4])
    with torch.no_grad():
        for got, want in zip(fused(pose, scene), pae(pose, scene)):
            torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    assert sum(isinstance(m, torch.nn.Linear) for m in fused.modules()) == 4  # both branches' 8 as 4
