"""MS-Transformer: shapes, scene selection (ground truth in training, argmax otherwise), configs."""

import dataclasses

import pytest

torch = pytest.importorskip("torch")

from models.ms_transformer import MSTransformer, MSTransformerConfig  # noqa: E402
from tests.models.conftest import IMAGE_SIZE, NUM_SCENES  # noqa: E402


@pytest.fixture
def apr(tiny_apr_config):
    torch.manual_seed(0)
    return MSTransformer(tiny_apr_config).eval()


def test_encode_shapes_and_log_softmax(apr, images):
    with torch.no_grad():
        latents = apr.encode(images)
    assert latents.latent_x_all.shape == (2, NUM_SCENES, 256)
    assert latents.latent_q_all.shape == (2, NUM_SCENES, 256)
    assert latents.scene_logp.shape == (2, NUM_SCENES)
    torch.testing.assert_close(latents.scene_logp.exp().sum(1), torch.ones(2))
    assert apr.pose_all(latents).shape == (2, NUM_SCENES, 7)


def test_projections_take_widths_from_feature_info(apr):
    assert apr.branch_t.input_proj.in_channels == 112
    assert apr.branch_rot.input_proj.in_channels == 40


def test_token_grids_follow_the_feature_strides(apr, images):
    seen = {}

    def record(name):
        def hook(module, args, out):
            seen[name] = out.shape

        return hook

    apr.branch_t.encoder.register_forward_hook(record("t"))
    apr.branch_rot.encoder.register_forward_hook(record("rot"))
    with torch.no_grad():
        apr.encode(images)
    assert seen["t"] == (2, (IMAGE_SIZE // 16) ** 2, 256)
    assert seen["rot"] == (2, (IMAGE_SIZE // 8) ** 2, 256)


def test_rot_pool_shrinks_the_orientation_tokens_and_maps_give_the_same_latents(tiny_apr_config, images):
    torch.manual_seed(0)
    apr = MSTransformer(dataclasses.replace(tiny_apr_config, rot_pool=2)).eval()
    seen = {}
    apr.branch_rot.encoder.register_forward_hook(lambda module, args, out: seen.update(rot=out.shape))
    with torch.no_grad():
        from_images = apr.encode(images)
        from_maps = apr.encode_maps(apr.feature_maps(images))
    assert seen["rot"] == (2, (IMAGE_SIZE // 16) ** 2, 256)
    torch.testing.assert_close(from_maps.latent_q_all, from_images.latent_q_all)
    torch.testing.assert_close(apr.decode(from_maps).pose, apr(images).pose)


def test_scene_selection_argmax_without_scene(apr, images):
    with torch.no_grad():
        latents = apr.encode(images)
        out = apr(images)
    b = torch.arange(2)
    expected_scene = latents.scene_logp.argmax(1)
    assert out.scene.dtype == torch.int64
    assert torch.equal(out.scene, expected_scene)
    torch.testing.assert_close(out.latent_x, latents.latent_x_all[b, expected_scene])
    torch.testing.assert_close(out.pose, apr.pose_all(latents)[b, expected_scene])


def test_scene_selection_uses_given_scene(apr, images):
    with torch.no_grad():
        latents = apr.encode(images)
        argmax = latents.scene_logp.argmax(1)
        given = (argmax + 1) % NUM_SCENES  # never the argmax, so a selection bug shows
        out = apr(images, given)
    b = torch.arange(2)
    assert torch.equal(out.scene, given)
    torch.testing.assert_close(out.latent_x, latents.latent_x_all[b, given])
    torch.testing.assert_close(out.latent_q, latents.latent_q_all[b, given])
    torch.testing.assert_close(out.pose, apr.forward_heads(out.latent_x, out.latent_q))
    torch.testing.assert_close(out.scene_logp, latents.scene_logp)


def test_position_table_rejects_large_maps(tiny_apr_config):
    apr = MSTransformer(dataclasses.replace(tiny_apr_config, position_table_size=4)).eval()
    with pytest.raises(ValueError, match="exceeds the position table"):
        apr.encode(torch.zeros(1, 3, 96, 96))


def test_presets_and_round_trip():
    paper = MSTransformerConfig.paper(7)
    assert (paper.enc_layers_t, paper.dec_layers_t, paper.enc_layers_rot, paper.dec_layers_rot) == (6, 6, 6, 6)
    assert (paper.d_model, paper.dim_feedforward, paper.nhead, paper.dropout) == (256, 256, 8, 0.1)
    cpu = MSTransformerConfig.cpu(7, pretrained_backbone=False)
    assert (cpu.enc_layers_t, cpu.dec_layers_t, cpu.enc_layers_rot, cpu.dec_layers_rot) == (2, 2, 2, 2)
    assert not cpu.pretrained_backbone
    assert MSTransformerConfig(**dataclasses.asdict(cpu)) == cpu
    with pytest.raises(TypeError):
        MSTransformerConfig(**dataclasses.asdict(cpu), nheads=4)
