"""The paper's comparison methods and ablations: configs, networks and checkpoints.

See :mod:`diffcap.models.baselines.networks` for what each method is, and
:mod:`diffcap.inference.methods` / :mod:`diffcap.train.baselines` for running and training them.
"""

from diffcap.models.baselines.checkpoint import (
    load_method,
    load_weights,
    read_method,
    read_method_config,
    save_method_checkpoint,
)
from diffcap.models.baselines.config import (
    BASELINE_METHODS,
    DIFFUSION_METHODS,
    LIVE_THRESHOLDS,
    METHOD_NAMES,
    OFFLINE_THRESHOLDS,
    TRAINABLE_METHODS,
    TWO_STAGE_METHODS,
    BaselineConfig,
)
from diffcap.models.baselines.networks import (
    BaselineModel,
    BothAsConditionModel,
    BothAsSequenceModel,
    ConditionedDenoiser,
    FrameRegressor,
    ImuOnlyModel,
    NoDiffusionModel,
    OneStageModel,
    RobustCapStyleModel,
    VisionOnlyModel,
    build_baseline,
    fuse_branches,
    visual_weight,
)

__all__ = [
    "BASELINE_METHODS",
    "DIFFUSION_METHODS",
    "LIVE_THRESHOLDS",
    "METHOD_NAMES",
    "OFFLINE_THRESHOLDS",
    "TRAINABLE_METHODS",
    "TWO_STAGE_METHODS",
    "BaselineConfig",
    "BaselineModel",
    "BothAsConditionModel",
    "BothAsSequenceModel",
    "ConditionedDenoiser",
    "FrameRegressor",
    "ImuOnlyModel",
    "NoDiffusionModel",
    "OneStageModel",
    "RobustCapStyleModel",
    "VisionOnlyModel",
    "build_baseline",
    "fuse_branches",
    "load_method",
    "load_weights",
    "read_method",
    "read_method_config",
    "save_method_checkpoint",
    "visual_weight",
]
