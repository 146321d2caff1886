"""PAE-based RPR: token layout, modes, and refine_step's inverse-and-apply of the relative pose."""

import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from larpose import pose as np_pose  # noqa: E402
from models import pose_torch  # noqa: E402
from models.ms_transformer import MSTransformer  # noqa: E402
from models.layers import AbsorbedAttention  # noqa: E402
from models.pae_rpr import PAERPR, PAERPRConfig, export_form, with_translation_gain  # noqa: E402
from models.pose_autoencoder import FusedPoseAutoEncoder, PAEConfig, PoseAutoEncoder  # noqa: E402
from tests.models.conftest import NUM_SCENES  # noqa: E402


def _rpr(**overrides) -> PAERPR:
    torch.manual_seed(0)
    return PAERPR(dataclasses.replace(PAERPRConfig(), **overrides), PoseAutoEncoder(PAEConfig(NUM_SCENES))).eval()


def _inputs(b=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    z_x, z_q = torch.randn(b, 256, generator=g), torch.randn(b, 256, generator=g)
    q = pose_torch.normalize_quat(torch.randn(b, 4, generator=g))
    pose = torch.cat([torch.randn(b, 3, generator=g), q], dim=1)
    return z_x, z_q, pose, torch.arange(b) % NUM_SCENES


def test_relative_shape_and_single_encoder_pass():
    rpr = _rpr()
    calls = []
    rpr.encoder.register_forward_hook(lambda module, args, out: calls.append(args[0].shape) and None)
    with torch.no_grad():
        rel = rpr.relative(*_inputs())
    assert rel.shape == (3, 7)
    assert calls == [(3, 6, 256)]


def test_config_defaults_follow_the_reference():
    c = PAERPRConfig()
    assert (c.d_model, c.nhead, c.num_layers, c.dim_feedforward, c.dropout, c.norm_first) == (256, 4, 2, 2048, 0.1, False)
    rpr = _rpr(num_layers=4)
    assert len(rpr.encoder.layers) == 4 and not rpr.encoder.layers[0].norm_first
    assert PAERPRConfig(**dataclasses.asdict(c)) == c


def test_token_type_embedding_breaks_the_image_pae_symmetry():
    """Without token types, swapping the image latents with the PAE latents cannot change the output."""
    z_x, z_q, pose, scene = _inputs()
    for with_types, expect_equal in [(False, True), (True, False)]:
        rpr = _rpr(token_type_embedding=with_types)
        with torch.no_grad():
            p_x, p_q = rpr.pae(pose, scene)
            rel = rpr.relative(z_x, z_q, pose, scene)
            rpr.pae.forward = lambda pose_b7, scene_b: (z_x, z_q)  # the PAE now returns the image latents
            rel_swapped = rpr.relative(p_x, p_q, pose, scene)
        assert torch.allclose(rel, rel_swapped, atol=1e-5) == expect_equal


def test_refine_step_is_pose_composed_with_inverted_relative():
    rpr = _rpr()
    z_x, z_q, pose, scene = _inputs()
    raw_pose = torch.cat([pose[:, :3], -2.0 * pose[:, 3:]], dim=1)  # unnormalised, w <= 0: refine_step normalises
    with torch.no_grad():
        refined, rel = rpr.refine_step_with_relative(z_x, z_q, raw_pose, scene)
        rel_direct = rpr.relative(z_x, z_q, pose, scene)
    torch.testing.assert_close(rel, rel_direct)
    t_inv, q_inv = pose_torch.invert_relative_pose(rel[:, :3], rel[:, 3:])
    t_exp, q_exp = pose_torch.apply_relative_pose(pose[:, :3], pose[:, 3:], t_inv, q_inv)
    torch.testing.assert_close(refined, torch.cat([t_exp, q_exp], 1))
    torch.testing.assert_close(rpr.refine_step(z_x, z_q, raw_pose, scene), refined)
    assert torch.all(refined[:, 3] >= 0)
    torch.testing.assert_close(refined[:, 3:].norm(dim=1), torch.ones(3))


@pytest.mark.parametrize("gain", [0.0, 0.25])
def test_translation_gain_scales_the_step_and_leaves_what_is_regressed(gain):
    rpr = _rpr()
    z_x, z_q, pose, scene = _inputs()
    with torch.no_grad():
        full, rel = rpr.refine_step_with_relative(z_x, z_q, pose, scene)
        assert rpr.translation_gain == 1.0 and with_translation_gain(rpr, gain) is rpr and rpr.translation_gain == gain
        scaled, rel_scaled = rpr.refine_step_with_relative(z_x, z_q, pose, scene)
    torch.testing.assert_close(rel_scaled, rel)  # the same regression, only the step changes
    torch.testing.assert_close(scaled[:, 3:], full[:, 3:])
    torch.testing.assert_close(scaled[:, :3], pose[:, :3] + gain * (full[:, :3] - pose[:, :3]))
    with pytest.raises(ValueError, match="translation_gain"):
        with_translation_gain(rpr, 1.5)


def test_refine_step_recovers_the_query_from_an_exact_relative_pose(rng):
    """If relative() predicted exactly query -> pose (numpy reference math), refine_step returns the query."""
    q_query = np_pose.normalize_quat(rng.normal(size=(3, 4)))
    q_pose = np_pose.normalize_quat(rng.normal(size=(3, 4)))
    t_query, t_pose = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
    t_rel, q_rel = np_pose.relative_pose(t_query, q_query, t_pose, q_pose)
    rpr = _rpr()
    rel_b7 = torch.from_numpy(np.concatenate([t_rel, q_rel], 1)).float()
    rpr.relative = lambda z_x, z_q, pose_b7, scene_b, memory=None: rel_b7
    pose_b7 = torch.from_numpy(np.concatenate([t_pose, q_pose], 1)).float()
    refined = rpr.refine_step(torch.zeros(3, 256), torch.zeros(3, 256), pose_b7, torch.zeros(3, dtype=torch.int64))
    np.testing.assert_allclose(refined[:, :3].numpy(), t_query, atol=1e-5)
    np.testing.assert_allclose(refined[:, 3:].numpy(), q_query, atol=1e-5)


def test_modes_need_matching_visual_encoder(tiny_apr_config, images):
    pae = PoseAutoEncoder(PAEConfig(NUM_SCENES))
    with pytest.raises(ValueError, match="needs an MSTransformer"):
        PAERPR(PAERPRConfig(visual_encoder="paper"), pae)
    with pytest.raises(ValueError, match="needs no visual encoder"):
        PAERPR(PAERPRConfig(), pae, MSTransformer(tiny_apr_config))
    with pytest.raises(ValueError, match="'shared', 'paper' or 'tokens'"):
        PAERPRConfig(visual_encoder="frozen")
    with pytest.raises(RuntimeError, match="shared"):
        PAERPR(PAERPRConfig(), pae).encode_image(images, torch.zeros(2, dtype=torch.int64))


def test_paper_mode_uses_its_own_ms_transformer(tiny_apr_config, images):
    torch.manual_seed(0)
    rpr = PAERPR(PAERPRConfig(visual_encoder="paper"), PoseAutoEncoder(PAEConfig(NUM_SCENES)),
                 MSTransformer(tiny_apr_config)).eval()
    _, _, pose, _ = _inputs(2)
    scene = torch.tensor([1, 2])
    with torch.no_grad():
        out = rpr.visual_encoder(images, scene)
        rel = rpr(pose, scene, img_b3hw=images)
        expected = rpr.relative(out.latent_x, out.latent_q, pose, scene)
    torch.testing.assert_close(rel, expected)
    with pytest.raises(ValueError, match="exactly one"):
        rpr(pose, scene)


def test_tokens_mode_attends_to_the_image_memory():
    """"tokens": the six tokens cross-attend to the APR's memory; other memory, other relative pose."""
    rpr = _rpr(visual_encoder="tokens")
    z_x, z_q, pose, scene = _inputs()
    g = torch.Generator().manual_seed(3)
    memory = torch.randn(3, 10, 256, generator=g)
    with torch.no_grad():
        rel = rpr.relative(z_x, z_q, pose, scene, memory)
        other = rpr.relative(z_x, z_q, pose, scene, memory.flip(1) * 2)
        refined = rpr.refine_step(z_x, z_q, pose, scene, memory)
    assert rel.shape == (3, 7) and refined.shape == (3, 7)
    assert not torch.allclose(rel, other, atol=1e-4)
    with pytest.raises(ValueError, match="needs the APR's memory"):
        rpr.relative(z_x, z_q, pose, scene)
    with pytest.raises(ValueError, match="takes no memory"):
        _rpr().relative(z_x, z_q, pose, scene, memory)


def test_apr_memory_holds_both_branches_tokens(tiny_apr_config, images):
    apr = MSTransformer(tiny_apr_config).eval()
    with torch.no_grad():
        latents = apr.encode(images)
    side = images.shape[-1]
    assert latents.memory.shape == (2, (side // 16) ** 2 + (side // 8) ** 2, 256)


def test_translation_residual_starts_halfway_between_the_encoded_pose_and_the_apr_position():
    """At init the gate is 1/2 and the correction 0: the refined position is the midpoint of the encoded pose's
    and the one the frozen APR head reads from the image latent; the head takes no gradient."""
    rpr = _rpr(translation_residual=True)
    z_x, z_q, pose, scene = _inputs(b=4)
    with torch.no_grad():
        refined = rpr.refine_step(z_x, z_q, pose, scene)
        apr_position = rpr.apr_head_x(z_x)
    torch.testing.assert_close(refined[:, :3], (pose[:, :3] + apr_position) / 2, rtol=1e-5, atol=1e-5)
    assert not any(p.requires_grad for p in rpr.apr_head_x.parameters())
    rel = rpr.relative(z_x, z_q, pose, scene)
    rel[:, :3].sum().backward()
    assert rpr.offset_gate.weight.grad is not None and rpr.offset_embed.weight.grad is not None
    assert all(p.grad is None for p in rpr.apr_head_x.parameters())


@pytest.mark.parametrize("mode", ["shared", "tokens"])
def test_export_form_refines_as_the_trained_rpr_and_leaves_it_untouched(mode):
    rpr = with_translation_gain(_rpr(visual_encoder=mode), 0.5)
    z_x, z_q, pose, scene = _inputs(b=4, seed=5)
    memory = torch.randn(4, 10, 256, generator=torch.Generator().manual_seed(6)) if mode == "tokens" else None
    fused = export_form(rpr).eval()
    with torch.no_grad():
        for got, want in zip(fused.refine_step_with_relative(z_x, z_q, pose, scene, memory),
                             rpr.refine_step_with_relative(z_x, z_q, pose, scene, memory)):
            torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-4)
    assert isinstance(fused.pae, FusedPoseAutoEncoder) and type(rpr.pae) is PoseAutoEncoder
    if mode == "tokens":
        assert all(isinstance(layer.cross_attn, AbsorbedAttention) for layer in fused.encoder.layers)
        assert not any(isinstance(m, AbsorbedAttention) for m in rpr.modules())
