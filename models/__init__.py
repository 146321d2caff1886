"""larpose torch models: one family per module, each with its frozen config dataclass beside it.

``MODELS[kind]`` is the model class and ``CONFIGS[kind]`` its config class, for the checkpoint ``kind`` values
("apr", "pae", "pae_rpr", "image_rpr", "concat_pae_rpr"). Constructors: ``MSTransformer(cfg)``,
``PoseAutoEncoder(cfg)``, ``ImageRPR(cfg)``; ``PAERPR(cfg, pae, visual_encoder=None)`` and
``ConcatPAERPR(cfg, pae)`` take their built PAE (and MS-Transformer) as modules. Constructors read no
weights; ``build`` (on the models with a backbone) loads the ImageNet weights a training run starts from,
and ``load`` rebuilds any checkpoint's model from its configs.
"""

import dataclasses
from typing import Any

from torch import nn

from models.baselines import ConcatPAERPR, ConcatPAERPRConfig, ImageRPR, ImageRPRConfig
from models.ms_transformer import MSTransformer, MSTransformerConfig
from models.pae_rpr import PAERPR, PAERPRConfig
from models.pose_autoencoder import PAEConfig, PoseAutoEncoder

MODELS = {
    "apr": MSTransformer,
    "pae": PoseAutoEncoder,
    "pae_rpr": PAERPR,
    "image_rpr": ImageRPR,
    "concat_pae_rpr": ConcatPAERPR,
}

CONFIGS = {
    "apr": MSTransformerConfig,
    "pae": PAEConfig,
    "pae_rpr": PAERPRConfig,
    "image_rpr": ImageRPRConfig,
    "concat_pae_rpr": ConcatPAERPRConfig,
}

COMPONENT_KINDS = {"pae": "pae", "visual_encoder": "apr"}
"""A checkpoint's ``components`` entry -> the kind of the submodule it configures (the constructor keyword)."""


def _loaded_config(kind: str, config: dict[str, Any]) -> Any:
    """The config of a model loaded from a checkpoint: its weights come from the file, so it says
    ``pretrained_backbone=False`` where it has the field (rebuilding from it reads no ImageNet weights)."""
    out = CONFIGS[kind](**config)
    has_backbone = any(f.name == "pretrained_backbone" for f in dataclasses.fields(out))
    return dataclasses.replace(out, pretrained_backbone=False) if has_backbone else out


def load(checkpoint: dict[str, Any]) -> nn.Module:
    """The model of a checkpoint dict (``kind``, ``model_config``, ``state_dict`` and, for models built
    on others, ``components``: {keyword: config dict or None}), in eval mode."""
    parts = {
        name: MODELS[COMPONENT_KINDS[name]](_loaded_config(COMPONENT_KINDS[name], config))
        for name, config in (checkpoint.get("components") or {}).items()
        if config is not None
    }
    kind = checkpoint["kind"]
    model = MODELS[kind](_loaded_config(kind, checkpoint["model_config"]), **parts)
    model.load_state_dict(checkpoint["state_dict"])
    return model.eval()


__all__ = [
    "COMPONENT_KINDS",
    "CONFIGS",
    "MODELS",
    "ConcatPAERPR",
    "ConcatPAERPRConfig",
    "ImageRPR",
    "ImageRPRConfig",
    "MSTransformer",
    "MSTransformerConfig",
    "PAEConfig",
    "PAERPR",
    "PAERPRConfig",
    "PoseAutoEncoder",
    "load",
]
