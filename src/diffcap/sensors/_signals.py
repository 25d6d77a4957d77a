"""Small seeded signal helpers for the capture conditions: smooth and AR(1) noise, gap filling, smoothing."""

from __future__ import annotations

import math

import numpy as np
import torch
from jaxtyping import Bool, Float
from torch import Tensor


def _gaussian_kernel(sigma_frames: float, dtype: torch.dtype) -> Tensor:
    half = max(1, int(math.ceil(3 * sigma_frames)))
    x = torch.arange(-half, half + 1, dtype=dtype)
    k = torch.exp(-0.5 * (x / max(sigma_frames, 1e-6)) ** 2)
    return k / k.sum()


def smooth_normal(
    frames: int, shape: tuple[int, ...], sigma_frames: float, generator: torch.Generator
) -> Float[Tensor, " time *shape"]:
    """Temporally correlated standard-normal noise (unit std per sample, Gaussian kernel)."""
    k = _gaussian_kernel(sigma_frames, torch.float32)
    width = int(math.prod(shape))
    white = torch.randn(width, 1, frames + k.numel() - 1, generator=generator)
    out = torch.nn.functional.conv1d(white, k.view(1, 1, -1)) / k.square().sum().sqrt()
    return out[:, 0].T.reshape(frames, *shape)


def ar1_normal(
    frames: int, corr_frames: Float[Tensor, " *shape"], generator: torch.Generator
) -> Float[Tensor, " time *shape"]:
    """Stationary AR(1) (discrete Ornstein-Uhlenbeck) noise, unit std, one channel per element of
    ``corr_frames``: autocorrelation ``exp(-lag / corr_frames)``, so it falls to 1/e at that lag."""
    phi = torch.exp(-1.0 / corr_frames.double().clamp_min(1e-6)).numpy()
    white = torch.randn(frames, *corr_frames.shape, generator=generator, dtype=torch.float64).numpy()
    gain = np.sqrt(1.0 - phi**2)
    out = np.empty_like(white)
    if frames:
        out[0] = white[0]
    for t in range(1, frames):  # a recursion: 1e4 frames take milliseconds
        out[t] = phi * out[t - 1] + gain * white[t]
    return torch.from_numpy(out).float()


def smooth_in_time(x: Float[Tensor, " time *rest"], sigma_frames: float) -> Float[Tensor, " time *rest"]:
    """Gaussian low-pass along time with edge replication (the length is kept)."""
    if sigma_frames <= 0 or x.shape[0] < 2:
        return x
    k = _gaussian_kernel(sigma_frames, x.dtype)
    pad = k.numel() // 2
    flat = x.reshape(x.shape[0], -1).T[:, None]  # (channels, 1, time)
    flat = torch.nn.functional.pad(flat, (pad, pad), mode="replicate")
    out = torch.nn.functional.conv1d(flat, k.view(1, 1, -1))
    return out[:, 0].T.reshape(x.shape)


def fill_nearest(
    x: Float[Tensor, " time *rest"], valid: Bool[Tensor, " time"]
) -> Float[Tensor, " time *rest"]:
    """Replace frames where ``valid`` is False by the nearest earlier (else later) valid frame."""
    if bool(valid.all()) or not bool(valid.any()):
        return x
    idx = torch.arange(x.shape[0])
    last = torch.cummax(torch.where(valid, idx, -1), 0).values
    nxt = torch.flip(torch.cummin(torch.flip(torch.where(valid, idx, x.shape[0]), [0]), 0).values, [0])
    src = torch.where(last >= 0, last, nxt)
    return x[src]


def uniform(generator: torch.Generator, lo: float, hi: float, *shape: int) -> Tensor:
    """U(lo, hi) samples (a scalar tensor when no shape is given)."""
    return lo + (hi - lo) * torch.rand(tuple(shape), generator=generator)
