"""The JDM / PDM denoisers, their typed config, the two-stage pipeline and checkpoints."""

from diffcap.models.checkpoint import load_checkpoint, read_checkpoint_config, save_checkpoint
from diffcap.models.config import PRESETS, DenoiserConfig, ModelConfig, NormStats
from diffcap.models.denoiser import JointDiffusionModel, PoseDiffusionModel
from diffcap.models.two_stage import TwoStageModel, sample_window

__all__ = [
    "PRESETS",
    "DenoiserConfig",
    "JointDiffusionModel",
    "ModelConfig",
    "NormStats",
    "PoseDiffusionModel",
    "TwoStageModel",
    "load_checkpoint",
    "read_checkpoint_config",
    "sample_window",
    "save_checkpoint",
]
