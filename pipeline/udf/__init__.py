"""Local-patch unsigned-distance network (LoSF-UDF style): model, synthetic data, training, inference."""

from .config import MODEL_PRESETS, ModelConfig, TrainConfig
from .infer import UDFPredictor, load_predictor
from .model import LocalUDFNet, count_params, flops_per_query, normalise_patches

K = 128  # points per patch

__all__ = [
    "K",
    "MODEL_PRESETS",
    "LocalUDFNet",
    "ModelConfig",
    "TrainConfig",
    "UDFPredictor",
    "count_params",
    "flops_per_query",
    "load_predictor",
    "normalise_patches",
]
