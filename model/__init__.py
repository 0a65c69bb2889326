"""UniTT-Stereo in PyTorch: network, masking, losses, checkpoints, tiled prediction."""

from .checkpoint import build_model, load_model
from .config import PRESETS, ModelConfig, get_preset
from .network import StereoOutput, UniTT
from .predictor import Prediction, Predictor, Reconstruction
from .refine import RefineConfig, refine_disparity

__all__ = [
    "PRESETS", "ModelConfig", "get_preset", "UniTT", "StereoOutput", "build_model",
    "load_model", "Predictor", "Prediction", "Reconstruction", "RefineConfig",
    "refine_disparity",
]
