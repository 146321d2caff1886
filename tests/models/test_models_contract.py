"""Contract over every entry of models.MODELS: config round trip, finite outputs, finite gradients everywhere."""

import dataclasses

import pytest

torch = pytest.importorskip("torch")

import models  # noqa: E402
from models import CONFIGS, MODELS, PAERPR, ConcatPAERPR, ImageRPR, MSTransformer, PoseAutoEncoder  # noqa: E402
from models.ms_transformer import MSTransformerConfig  # noqa: E402
from models.pose_autoencoder import PAEConfig  # noqa: E402

S, B, SIZE = 3, 2, 64
TINY_APR = MSTransformerConfig.cpu(S, pretrained_backbone=False, enc_layers_t=1, dec_layers_t=1, enc_layers_rot=1, dec_layers_rot=1)


def _inputs():
    g = torch.Generator().manual_seed(0)
    img = torch.randn(B, 3, SIZE, SIZE, generator=g)
    pose = torch.cat([torch.randn(B, 3, generator=g), torch.nn.functional.normalize(torch.randn(B, 4, generator=g), dim=1)], 1)
    return img, pose, torch.tensor([0, S - 1])


def _apr():
    model = MSTransformer(TINY_APR)
    img, _, scene = _inputs()
    out = model(img, scene)
    return model, TINY_APR, [out.pose, out.scene_logp, out.latent_x, out.latent_q]


def _pae():
    config = PAEConfig(S)
    model = PoseAutoEncoder(config)
    _, pose, scene = _inputs()
    return model, config, list(model(pose, scene))


def _pae_rpr():
    config = CONFIGS["pae_rpr"](visual_encoder="paper")
    model = PAERPR(config, PoseAutoEncoder(PAEConfig(S)), MSTransformer(TINY_APR))
    img, pose, scene = _inputs()
    return model, config, [model(pose, scene, img_b3hw=img)]


def _image_rpr():
    config = CONFIGS["image_rpr"](pretrained_backbone=False)
    model = ImageRPR(config)
    img, _, _ = _inputs()
    return model, config, [model(img, img.flip(0))]


def _concat_pae_rpr():
    config = CONFIGS["concat_pae_rpr"](pretrained_backbone=False)
    model = ConcatPAERPR(config, PoseAutoEncoder(PAEConfig(S)))
    img, pose, scene = _inputs()
    return model, config, [model(img, pose, scene)]


BUILD_AND_RUN = {"apr": _apr, "pae": _pae, "pae_rpr": _pae_rpr, "image_rpr": _image_rpr, "concat_pae_rpr": _concat_pae_rpr}
# Parameters that legitimately get no gradient from these outputs: the RPR's own MS-Transformer is used for its
# latents only, so its scene classifier and pose heads are idle (as in the reference).
NO_GRAD_EXPECTED = {"pae_rpr": ("visual_encoder.scene_embed.", "visual_encoder.regressor_head_")}
OUTPUT_WIDTHS = {"apr": [7, S, 256, 256], "pae": [256, 256], "pae_rpr": [7], "image_rpr": [7], "concat_pae_rpr": [7]}


def test_every_model_has_a_config_and_a_contract_case():
    assert set(MODELS) == set(CONFIGS) == set(BUILD_AND_RUN)


@pytest.mark.parametrize("kind", sorted(MODELS))
def test_model_contract(kind):
    torch.manual_seed(0)
    model, config, outputs = BUILD_AND_RUN[kind]()  # train mode: dropout and batch statistics active
    assert isinstance(model, MODELS[kind]) and isinstance(config, CONFIGS[kind])
    assert CONFIGS[kind](**dataclasses.asdict(config)) == config
    assert [tuple(o.shape) for o in outputs] == [(B, w) for w in OUTPUT_WIDTHS[kind]]
    assert all(torch.isfinite(o).all() for o in outputs)
    sum(o.float().square().mean() for o in outputs).backward()
    idle = [n for n, p in model.named_parameters() if p.grad is None]
    assert [n for n in idle if not n.startswith(NO_GRAD_EXPECTED.get(kind, ()))] == []
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


COMPONENTS = {"pae_rpr": {"pae": PAEConfig(S), "visual_encoder": TINY_APR}, "concat_pae_rpr": {"pae": PAEConfig(S)}}


@pytest.mark.parametrize("kind", sorted(MODELS))
def test_load_rebuilds_every_kind_from_its_checkpoint_dict(kind):
    torch.manual_seed(0)
    model, config, _ = BUILD_AND_RUN[kind]()
    checkpoint = {"kind": kind, "model_config": dataclasses.asdict(config), "state_dict": model.state_dict(),
                  "components": {k: dataclasses.asdict(v) for k, v in COMPONENTS.get(kind, {}).items()}}
    loaded = models.load(checkpoint)
    assert isinstance(loaded, MODELS[kind]) and not loaded.training
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), model.state_dict().values()))
    assert getattr(loaded.config, "pretrained_backbone", False) is False  # the weights came from the checkpoint


def test_constructors_read_no_weights_and_build_reads_imagenets():
    config = dataclasses.replace(TINY_APR, pretrained_backbone=True)
    torch.manual_seed(0)
    fresh = MSTransformer(config).backbone.state_dict()
    built = MSTransformer.build(config).backbone.state_dict()
    torch.manual_seed(0)
    assert all(torch.equal(a, b) for a, b in zip(fresh.values(), MSTransformer(config).backbone.state_dict().values()))
    assert not all(torch.equal(fresh[k], built[k]) for k in fresh)
    assert all(torch.equal(a, b) for a, b in zip(built.values(), MSTransformer.build(config).backbone.state_dict().values()))
