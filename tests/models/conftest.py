"""Tiny model settings shared by the models tests (CPU, seconds)."""

import pytest

torch = pytest.importorskip("torch")

#: Square input side for model tests: small, but big enough for stride 16 (6x6 tokens at 96).
IMAGE_SIZE = 96
NUM_SCENES = 3


@pytest.fixture
def tiny_apr_config():
    from models.ms_transformer import MSTransformerConfig

    return MSTransformerConfig.cpu(
        NUM_SCENES, pretrained_backbone=False, enc_layers_t=1, dec_layers_t=1, enc_layers_rot=1, dec_layers_rot=1
    )


@pytest.fixture
def images():
    g = torch.Generator().manual_seed(0)
    return torch.randn(2, 3, IMAGE_SIZE, IMAGE_SIZE, generator=g)
