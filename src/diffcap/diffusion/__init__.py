"""The diffusion process as plain tensors (cosine schedule) and the DDIM sampler."""

from diffcap.diffusion.ddim import DdimSampler, DenoiseFn, SamplerConfig, Spacing, ddim_timesteps
from diffcap.diffusion.schedule import NoiseSchedule, cosine_schedule

__all__ = [
    "DdimSampler",
    "DenoiseFn",
    "NoiseSchedule",
    "SamplerConfig",
    "Spacing",
    "cosine_schedule",
    "ddim_timesteps",
]
