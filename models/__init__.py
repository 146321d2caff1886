"""larpose torch models: one family per module, each with its frozen config dataclass beside it.

``MODELS[kind]`` is the model class and ``CONFIGS[kind]`` its config class, for the checkpoint ``kind`` values
("apr", "pae", "pae_rpr", "image_rpr", "concat_pae_rpr"). Constructors: ``MSTransformer(cfg)``,
``PoseAutoEncoder(cfg)``, ``ImageRPR(cfg)``; ``PAERPR(cfg, pae, visual_encoder=None)`` and
``ConcatPAERPR(cfg, pae)`` take their built PAE (and MS-Transformer) as modules.
"""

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

__all__ = [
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
]
