"""The diffusion process as plain tensors (cosine schedule) and the DDIM sampler."""

from diffcap.diffusion.ddim import (
    DdimSampler,
    DenoiseFn,
    SamplerConfig,
    Spacing,
    classifier_free_guidance,
    ddim_timesteps,
)
from diffcap.diffusion.schedule import NoiseSchedule, cosine_schedule

__all__ = [
    "DdimSampler",
    "DenoiseFn",
    "NoiseSchedule",
    "SamplerConfig",
    "Spacing",
    "classifier_free_guidance",
    "cosine_schedule",
    "ddim_timesteps",
]
