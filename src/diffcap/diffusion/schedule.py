"""The forward (noising) process: the cosine variance schedule and ``q_sample``.

Notation follows the paper (Eq. 1-2) and DDPM: ``alpha_t = 1 - beta_t``, ``abar_t`` is the
running product of ``alpha`` up to and including ``t``, and

    x_t = sqrt(abar_t) x_0 + sqrt(1 - abar_t) eps,   eps ~ N(0, I).

Timesteps are 0-indexed: ``t`` runs over ``0 .. T-1`` and ``abar[t]`` is the cumulative product
of the first ``t + 1`` alphas (the guided-diffusion / diffusers convention). The schedule is plain
tensors in float64 so that samplers can derive their coefficients without rounding drift.
"""

# jaxtyping shape strings are not forward references.
# ruff: noqa: F722

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from jaxtyping import Float, Int
from torch import Tensor

__all__ = ["NoiseSchedule", "cosine_schedule", "COSINE_OFFSET", "MAX_BETA"]

#: Nichol & Dhariwal's small offset ``s`` that keeps ``beta_0`` from being vanishingly small.
COSINE_OFFSET = 0.008
#: Betas are clipped here so that the last steps do not become singular.
MAX_BETA = 0.999


@dataclass(frozen=True, eq=False)
class NoiseSchedule:
    """A discrete variance schedule of ``T`` steps, as plain float64 tensors."""

    betas: Float[Tensor, " T"]
    """Per-step noise variance ``beta_t``."""
    alphas: Float[Tensor, " T"]
    """``alpha_t = 1 - beta_t``."""
    alphas_cumprod: Float[Tensor, " T"]
    """``abar_t = prod_{i <= t} alpha_i``; decreasing from ~1 to ~0."""

    @property
    def num_timesteps(self) -> int:
        """``T``, the number of training timesteps."""
        return int(self.betas.shape[0])

    def q_sample(
        self,
        x0: Float[Tensor, "batch ..."],
        t: Int[Tensor, " batch"],
        noise: Float[Tensor, "batch ..."],
    ) -> Float[Tensor, "batch ..."]:
        """Noise clean data to level ``t``: ``sqrt(abar_t) x0 + sqrt(1 - abar_t) noise``.

        ``t`` holds one integer timestep per batch element, in ``0 .. T-1``; the result has
        ``x0``'s dtype and device.
        """
        if t.shape != x0.shape[:1]:
            raise ValueError(f"t must have shape ({x0.shape[0]},), got {tuple(t.shape)}")
        abar = self.alphas_cumprod.to(x0.device)[t.long()].to(x0.dtype)
        abar = abar.reshape(-1, *([1] * (x0.dim() - 1)))
        return abar.sqrt() * x0 + (1.0 - abar).sqrt() * noise


def cosine_schedule(
    num_timesteps: int = 1000, offset: float = COSINE_OFFSET, max_beta: float = MAX_BETA
) -> NoiseSchedule:
    """Nichol & Dhariwal's cosine schedule (diffusers' ``squaredcos_cap_v2``).

    ``f(u) = cos((u + s) / (1 + s) * pi / 2)^2`` and ``beta_t = min(1 - f((t+1)/T) / f(t/T),
    max_beta)`` for ``t = 0 .. T-1``.
    """
    if num_timesteps < 1:
        raise ValueError(f"num_timesteps must be >= 1, got {num_timesteps}")

    def f(u: Tensor) -> Tensor:
        return torch.cos((u + offset) / (1.0 + offset) * math.pi / 2.0) ** 2

    u = torch.arange(num_timesteps + 1, dtype=torch.float64) / num_timesteps
    abar_continuous = f(u)
    betas = (1.0 - abar_continuous[1:] / abar_continuous[:-1]).clamp(max=max_beta)
    alphas = 1.0 - betas
    return NoiseSchedule(betas=betas, alphas=alphas, alphas_cumprod=torch.cumprod(alphas, dim=0))
