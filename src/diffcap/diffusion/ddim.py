"""DDIM sampling (Song et al. 2021) for a network that predicts the clean sample ``x_0``.

With ``tau_1 > ... > tau_K`` the visited timesteps, ``abar`` the schedule's cumulative alphas,
``t = tau_k`` and ``abar_prev = abar[tau_{k+1}]`` (``1`` after the last step), one step is

    eps_hat = (x_t - sqrt(abar_t) x0_hat) / sqrt(1 - abar_t)
    sigma   = eta * sqrt((1 - abar_prev) / (1 - abar_t)) * sqrt(1 - abar_t / abar_prev)
    x_prev  = sqrt(abar_prev) x0_hat + sqrt(1 - abar_prev - sigma^2) eps_hat + sigma z,

which, substituting ``eps_hat``, is ``x_prev = a_k x0_hat + b_k x_t + sigma_k z`` with

    b_k = sqrt(1 - abar_prev - sigma^2) / sqrt(1 - abar_t)
    a_k = sqrt(abar_prev) - b_k sqrt(abar_t).

``a_k``, ``b_k`` and ``sigma_k`` are computed once in float64 when the sampler is built. Because
the last step lands on ``abar_prev = 1`` (diffusers' ``set_alpha_to_one=True``; guided
diffusion's respaced ``alphas_cumprod_prev[0] = 1``) the sampler returns the network's last
``x0_hat`` unchanged.

Classifier-free guidance (Ho & Salimans 2022) works on the same ``x0`` predictions: with
``x0_c`` the prediction given the condition ``c`` and ``x0_u`` the one with ``c`` dropped (the
model learns both because training drops ``c`` with probability 0.1),

    x0_hat = x0_u + w (x0_c - x0_u),

``w = 1`` being plain conditional sampling, which is what the authors' sampler does (their guidance
flag is read by no model). :func:`classifier_free_guidance` applies it.
"""

# jaxtyping shape strings are not forward references.
# ruff: noqa: F722

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Literal

import torch
from jaxtyping import Float, Int
from torch import Tensor

from diffcap.diffusion.schedule import NoiseSchedule, cosine_schedule

__all__ = [
    "Spacing",
    "SamplerConfig",
    "DdimSampler",
    "ddim_timesteps",
    "DenoiseFn",
    "check_guidance",
    "classifier_free_guidance",
]

Spacing = Literal["official", "trailing"]

#: ``denoise_fn(x_t, t) -> x0_hat`` with ``t`` a ``(batch,)`` int64 tensor of one timestep.
DenoiseFn = Callable[[Tensor, Tensor], Tensor]


@dataclass(frozen=True)
class SamplerConfig:
    """Diffusion settings shared by training (``num_train_timesteps``) and DDIM inference."""

    num_train_timesteps: int = 1000
    """``T``: the number of noise levels of the cosine schedule used in training."""
    num_steps: int = 5
    """``K``: DDIM steps at inference (the paper uses 5)."""
    spacing: Spacing = "official"
    """``"official"``: guided diffusion's ``ddimK`` respacing, ``{800, 600, 400, 200, 0}`` for K=5;
    ``"trailing"``: ``{999, 799, 599, 399, 199}``, which starts from a truly noisy level (Lin et
    al. 2024: sampling from pure noise at a level that still holds signal biases the first step;
    with few steps the official spacing starts far from ``T``: ``{500, 0}`` for K=2)."""
    eta: float = 0.0
    """DDIM stochasticity: 0 is deterministic (the paper), 1 is DDPM-like ancestral noise."""
    guidance: float = 1.0
    """``w``: classifier-free guidance scale of the condition (the JDM's keypoints); 1 is plain
    conditional sampling as in the authors' code, larger values lean harder on the camera."""
    jdm_ddim_steps: int | None = None
    """DDIM steps of the JDM when they differ from ``num_steps`` (then the PDM's only); None:
    ``num_steps`` for both, as in the paper."""
    guided_steps: int | None = None
    """How many of the JDM's first (noisiest) steps apply ``guidance``; the later ones are plain
    conditional steps, one network pass instead of two. None: every step."""
    jdm_spacing: Spacing | None = None
    """Timestep spacing of the JDM when it differs from ``spacing`` (then the PDM's only); None:
    ``spacing`` for both."""

    def __post_init__(self) -> None:
        for name in ("spacing", "jdm_spacing"):
            v = getattr(self, name)
            if v not in ("official", "trailing") and not (name == "jdm_spacing" and v is None):
                raise ValueError(f"{name} must be 'official' or 'trailing', got {v!r}")
        if self.eta < 0.0:
            raise ValueError(f"eta must be >= 0, got {self.eta}")
        check_guidance(self.guidance)
        ddim_timesteps(self.num_steps, self.num_train_timesteps, self.spacing)
        if self.jdm_ddim_steps is not None or self.jdm_spacing is not None:
            steps = self.num_steps if self.jdm_ddim_steps is None else self.jdm_ddim_steps
            ddim_timesteps(steps, self.num_train_timesteps, self.jdm_spacing or self.spacing)
        g = self.guided_steps
        if g is not None and (isinstance(g, bool) or not isinstance(g, int) or g < 0):
            raise ValueError(f"guided_steps must be an integer >= 0 or None, got {self.guided_steps!r}")

    def for_jdm(self) -> SamplerConfig:
        """The JDM's sampling: ``jdm_ddim_steps`` steps (``num_steps`` without them), spaced by
        ``jdm_spacing`` (``spacing`` without it)."""
        return replace(self, num_steps=self.jdm_ddim_steps or self.num_steps,
                       spacing=self.jdm_spacing or self.spacing, jdm_ddim_steps=None, jdm_spacing=None)


def ddim_timesteps(
    num_steps: int = 5, num_train_timesteps: int = 1000, spacing: Spacing = "official"
) -> tuple[int, ...]:
    """The timesteps DDIM visits, noisiest first.

    ``"official"`` reproduces guided diffusion's ``space_timesteps(T, "ddimK")`` used by the
    authors (through MDM): the smallest stride ``s`` with ``len(range(0, T, s)) == K``; for ``K``
    dividing ``T`` this equals diffusers' ``"leading"`` spacing. ``"trailing"`` is diffusers'
    ``round(arange(T, 0, -T/K)) - 1``.
    """
    if not 1 <= num_steps <= num_train_timesteps:
        raise ValueError(f"num_steps must be in 1..{num_train_timesteps}, got {num_steps}")
    if spacing == "official":
        for stride in range(1, num_train_timesteps + 1):
            steps = range(0, num_train_timesteps, stride)
            if len(steps) == num_steps:
                return tuple(reversed(steps))
        raise ValueError(f"no integer stride gives {num_steps} of {num_train_timesteps} steps")
    if spacing == "trailing":
        ratio = num_train_timesteps / num_steps
        return tuple(round(num_train_timesteps - k * ratio) - 1 for k in range(num_steps))
    raise ValueError(f"spacing must be 'official' or 'trailing', got {spacing!r}")


class DdimSampler:
    """Deterministic (``eta = 0``) or stochastic DDIM over precomputed per-step coefficients."""

    timesteps: Int[Tensor, " K"]
    """Visited timesteps, noisiest first."""
    coef_x0: Float[Tensor, " K"]
    """``a_k``: weight of ``x0_hat`` in ``x_prev`` (float64)."""
    coef_xt: Float[Tensor, " K"]
    """``b_k``: weight of ``x_t`` in ``x_prev`` (float64)."""
    sigma: Float[Tensor, " K"]
    """``sigma_k``: standard deviation of the fresh noise added at step ``k`` (float64)."""

    guidance: float
    """``w`` of :func:`classifier_free_guidance` for denoisers that have a condition to drop."""
    guided_min_t: int
    """The lowest timestep whose step is guided (the last one's: every step; above the first
    one's: none)."""
    jdm: DdimSampler
    """The sampler of the JDM's stage: this one, or one with the config's ``jdm_ddim_steps``."""

    def __init__(self, schedule: NoiseSchedule, timesteps: Sequence[int], eta: float = 0.0,
                 guidance: float = 1.0, guided_steps: int | None = None):
        steps = [int(t) for t in timesteps]
        if not steps or any(a <= b for a, b in zip(steps, steps[1:], strict=False)):
            raise ValueError(f"timesteps must be non-empty and strictly decreasing, got {steps}")
        if steps[0] >= schedule.num_timesteps or steps[-1] < 0:
            raise ValueError(f"timesteps must lie in 0..{schedule.num_timesteps - 1}")
        if eta < 0.0:
            raise ValueError(f"eta must be >= 0, got {eta}")
        self.eta = float(eta)
        self.guidance = check_guidance(guidance)
        g = len(steps) if guided_steps is None else min(int(guided_steps), len(steps))
        self.guided_min_t = steps[g - 1] if g > 0 else steps[0] + 1
        self.jdm = self
        self.timesteps = torch.tensor(steps, dtype=torch.long)
        abar = schedule.alphas_cumprod.to(torch.float64)[self.timesteps]
        abar_prev = torch.cat([abar[1:], abar.new_ones(1)])
        sigma = eta * ((1 - abar_prev) / (1 - abar) * (1 - abar / abar_prev)).clamp_min(0).sqrt()
        self.coef_xt = (1 - abar_prev - sigma**2).clamp_min(0).sqrt() / (1 - abar).sqrt()
        self.coef_x0 = abar_prev.sqrt() - self.coef_xt * abar.sqrt()
        self.sigma = sigma
        # Python floats for the loop: a scalar-times-tensor is the cheapest per-step arithmetic.
        self._steps = tuple(
            zip(steps, self.coef_x0.tolist(), self.coef_xt.tolist(), sigma.tolist(), strict=True)
        )

    @classmethod
    def from_config(cls, config: SamplerConfig) -> DdimSampler:
        """The sampler over the cosine schedule that ``config`` describes."""
        schedule = cosine_schedule(config.num_train_timesteps)
        steps = ddim_timesteps(config.num_steps, config.num_train_timesteps, config.spacing)
        sampler = cls(schedule, steps, eta=config.eta, guidance=config.guidance,
                      guided_steps=config.guided_steps)
        if config.jdm_ddim_steps not in (None, config.num_steps) or \
                config.jdm_spacing not in (None, config.spacing):
            sampler.jdm = cls.from_config(config.for_jdm())
        return sampler

    def guided_at(self, t: int) -> bool:
        """Whether the step at timestep ``t`` applies the guidance (``guided_steps``)."""
        return t >= self.guided_min_t

    @property
    def num_steps(self) -> int:
        """``K``, the number of network evaluations per sample."""
        return len(self._steps)

    def step(
        self,
        k: int,
        x_t: Float[Tensor, "*shape"],
        x0_hat: Float[Tensor, "*shape"],
        noise: Float[Tensor, "*shape"] | None = None,
    ) -> Float[Tensor, "*shape"]:
        """Step ``k`` (0-based) from ``x_{tau_k}`` to ``x_{tau_{k+1}}`` given the prediction.

        ``noise`` is the standard normal ``z``; it is required when ``sigma_k > 0``.
        """
        _, a, b, s = self._steps[k]
        x_prev = a * x0_hat + b * x_t
        if s > 0.0:
            if noise is None:
                raise ValueError(f"step {k} has sigma {s:.3g} > 0 and needs noise")
            x_prev = x_prev + s * noise
        return x_prev

    def sample(
        self,
        denoise_fn: DenoiseFn,
        shape: Sequence[int],
        generator: torch.Generator | None = None,
        x_T: Tensor | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> Tensor:
        """Run the ``K`` DDIM steps from ``x_T`` (standard normal unless given) to ``x_0``.

        ``shape`` starts with the batch size; ``denoise_fn`` gets ``x_t`` and a ``(batch,)``
        int64 timestep tensor. With the official spacing ``x_T`` is pure noise even though the
        first visited level is ``t = 800`` (``abar ~ 0.1``), as in the authors' sampler.
        ``generator`` draws ``x_T`` and, when ``eta > 0``, the per-step noise.
        """
        if x_T is None:
            x = torch.randn(tuple(shape), generator=generator, device=device, dtype=dtype)
        else:
            if tuple(x_T.shape) != tuple(shape):
                raise ValueError(f"x_T has shape {tuple(x_T.shape)}, expected {tuple(shape)}")
            x = x_T
        batch = x.shape[0]
        for k, (t, _, _, s) in enumerate(self._steps):
            t_batch = torch.full((batch,), t, dtype=torch.long, device=x.device)
            x0_hat = denoise_fn(x, t_batch)
            noise = None
            if s > 0.0:
                noise = torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)
            x = self.step(k, x, x0_hat, noise)
        return x


def check_guidance(scale: float) -> float:
    """``scale`` as a float if it is a valid guidance scale (finite, >= 0), else ValueError."""
    if not 0.0 <= scale < float("inf"):
        raise ValueError(f"guidance must be finite and >= 0, got {scale}")
    return float(scale)


def classifier_free_guidance(pair_fn: DenoiseFn, scale: float | Tensor) -> DenoiseFn:
    """A denoiser of ``batch`` samples from ``pair_fn``, which denoises ``2 * batch``: the first
    half with the condition, the second half with it dropped. Returns ``x0_u + w (x0_c - x0_u)``
    at ``w = scale``, a number or one per sample (``(batch,)``); one network call on the doubled
    batch per step."""

    def fn(x_t: Tensor, t: Tensor) -> Tensor:
        batch = x_t.shape[0]
        out = pair_fn(torch.cat([x_t, x_t]), torch.cat([t, t]))
        x0_c, x0_u = out[:batch], out[batch:]
        w = scale.reshape(batch, *([1] * (x_t.dim() - 1))).to(out) if torch.is_tensor(scale) else scale
        return x0_u + w * (x0_c - x0_u)

    return fn
