"""The two transformer-encoder denoisers: JDM (joint positions) and PDM (6D rotations).

Both predict the clean sample ``x0`` from a noisy ``x_t``, an integer noise level ``t`` and their
conditioning signals; they know nothing of the noise schedule (see :mod:`diffcap.diffusion`).
Every input is expected in normalised units (z-scored with the model's
:class:`~diffcap.models.config.NormStats`); :mod:`diffcap.models.two_stage` does that.

Token layout, shared by both: one prefix token followed by one token per frame,
``[prefix, e^1, ..., e^N]``, plus a sinusoidal positional encoding over all ``N + 1`` tokens; the
prefix's output is dropped and the frame outputs are projected back to the data dimension.

- JDM prefix = timestep embedding + keypoint embedding (the paper's condition ``c``).
- PDM prefix = timestep embedding alone. The paper says only that ``m``, ``theta_t`` and ``p_0``
  share one input projection and that the PDM "closely resembles" the JDM, so ``t`` enters the
  PDM where it enters the JDM: as the prepended token (MDM's layout), not added to every frame.
"""

# jaxtyping shape strings are not forward references.
# ruff: noqa: F722

from __future__ import annotations

import math

import torch
from jaxtyping import Bool, Float, Int
from torch import Tensor, nn

from diffcap.indices import NUM_KPTS
from diffcap.models.config import (
    IMU_DIM,
    JOINT_DIM,
    KPT_CHANNELS,
    ROT_DIM,
    DenoiserConfig,
)

__all__ = [
    "JointDiffusionModel",
    "PoseDiffusionModel",
    "SinusoidalPositionalEncoding",
    "TimestepEmbedding",
    "sinusoidal_embedding",
]


def sinusoidal_embedding(
    positions: Float[Tensor, " n"] | Int[Tensor, " n"], dim: int, max_period: float = 10000.0
) -> Float[Tensor, "n dim"]:
    """Transformer sinusoids ``[sin(p w_i), cos(p w_i)]``, ``w_i = max_period^(-i / (dim/2))``."""
    half = dim // 2
    freqs = torch.exp(
        -math.log(max_period)
        * torch.arange(half, dtype=torch.float32, device=positions.device)
        / half
    )
    angles = positions.float()[:, None] * freqs[None, :]
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)


class TimestepEmbedding(nn.Module):
    """Noise level ``t`` to a ``D``-vector: sinusoid -> Linear -> SiLU -> Linear."""

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim
        self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, t: Int[Tensor, " batch"]) -> Float[Tensor, "batch dim"]:
        return self.mlp(sinusoidal_embedding(t, self.dim))


class SinusoidalPositionalEncoding(nn.Module):
    """Adds fixed sinusoids over the token axis, then dropout (as in the original transformer)."""

    pe: Tensor

    def __init__(self, dim: int, max_len: int, dropout: float):
        super().__init__()
        self.register_buffer(
            "pe", sinusoidal_embedding(torch.arange(max_len), dim), persistent=False
        )
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Float[Tensor, "batch tokens dim"]) -> Float[Tensor, "batch tokens dim"]:
        if x.shape[1] > self.pe.shape[0]:
            raise ValueError(f"{x.shape[1]} tokens exceed the encoding's {self.pe.shape[0]}")
        return self.dropout(x + self.pe[: x.shape[1]].to(x.dtype))


def make_encoder(config: DenoiserConfig) -> nn.TransformerEncoder:
    """The transformer encoder of a :class:`DenoiserConfig` (batch first; a final LayerNorm
    when pre-norm)."""
    layer = nn.TransformerEncoderLayer(
        d_model=config.latent_dim,
        nhead=config.num_heads,
        dim_feedforward=config.ff_dim,
        dropout=config.dropout,
        activation=config.activation,
        batch_first=True,
        norm_first=config.norm_first,
    )
    return nn.TransformerEncoder(
        layer,
        num_layers=config.num_layers,
        norm=nn.LayerNorm(config.latent_dim) if config.norm_first else None,
        enable_nested_tensor=False,
    )


class _EncoderBackbone(nn.Module):
    """Per-frame input projection, prefix token, positional encoding, encoder, output projection."""

    def __init__(self, config: DenoiserConfig, in_dim: int, out_dim: int):
        super().__init__()
        self.config = config
        d = config.latent_dim
        self.input_proj = nn.Linear(in_dim, d)
        self.time_embed = TimestepEmbedding(d)
        self.pos_enc = SinusoidalPositionalEncoding(d, config.window + 1, config.dropout)
        self.encoder = make_encoder(config)
        self.output_proj = nn.Linear(d, out_dim)

    def forward(
        self, frames: Float[Tensor, "batch time in_dim"], prefix: Float[Tensor, "batch dim"]
    ) -> Float[Tensor, "batch time out_dim"]:
        if frames.shape[1] > self.config.window:
            raise ValueError(f"{frames.shape[1]} frames exceed the window of {self.config.window}")
        tokens = torch.cat([prefix[:, None, :], self.input_proj(frames)], dim=1)
        hidden = self.encoder(self.pos_enc(tokens))
        return self.output_proj(hidden[:, 1:])


def _check_batch_time(name: str, x: Tensor, batch: int, time: int, feat: tuple[int, ...]) -> None:
    if tuple(x.shape) != (batch, time, *feat):
        raise ValueError(f"{name} must have shape {(batch, time, *feat)}, got {tuple(x.shape)}")


class JointDiffusionModel(nn.Module):
    """JDM ``f_p(p_t, t, m, k)``: root-frame joint positions (23 x 3) from IMU and keypoints.

    Frame token = Linear([p_t (69), imu (72)]); condition token = TimestepMLP(t) + Linear(k) with
    ``k`` the window's ``window x 33 x 3`` keypoints flattened. A window shorter than
    ``config.window`` has its keypoints zero-padded at the end to the full window (zeros are the
    mean in normalised units), so the condition projection always sees the same layout.
    """

    def __init__(self, config: DenoiserConfig):
        super().__init__()
        self.config = config
        self.backbone = _EncoderBackbone(config, JOINT_DIM + IMU_DIM, JOINT_DIM)
        self.kp_proj = nn.Linear(config.window * NUM_KPTS * KPT_CHANNELS, config.latent_dim)

    def encode_keypoints(
        self,
        kp: Float[Tensor, "batch time kpts 3"],
        cond_mask: Bool[Tensor, " batch"] | None = None,
    ) -> Float[Tensor, "batch dim"]:
        """The keypoint part of the condition token; zero where ``cond_mask`` is False.

        Independent of the noise level, so a sampler computes it once per window.
        """
        batch, time = kp.shape[:2]
        if tuple(kp.shape[2:]) != (NUM_KPTS, KPT_CHANNELS) or time > self.config.window:
            raise ValueError(
                f"kp must have shape (batch, <= {self.config.window}, {NUM_KPTS}, {KPT_CHANNELS}), "
                f"got {tuple(kp.shape)}"
            )
        flat = kp.reshape(batch, time * NUM_KPTS * KPT_CHANNELS)
        pad = (self.config.window - time) * NUM_KPTS * KPT_CHANNELS
        if pad:
            flat = nn.functional.pad(flat, (0, pad))
        emb = self.kp_proj(flat)
        if cond_mask is not None:
            if tuple(cond_mask.shape) != (batch,):
                raise ValueError(
                    f"cond_mask must have shape ({batch},), got {tuple(cond_mask.shape)}"
                )
            emb = emb * cond_mask.to(emb.dtype)[:, None]
        return emb

    def denoise(
        self,
        x_t: Float[Tensor, "batch time 69"],
        t: Int[Tensor, " batch"],
        imu: Float[Tensor, "batch time 72"],
        kp_emb: Float[Tensor, "batch dim"],
    ) -> Float[Tensor, "batch time 69"]:
        """``x0_hat`` given a precomputed :meth:`encode_keypoints` embedding."""
        batch, time = x_t.shape[:2]
        _check_batch_time("x_t", x_t, batch, time, (JOINT_DIM,))
        _check_batch_time("imu", imu, batch, time, (IMU_DIM,))
        prefix = self.backbone.time_embed(t) + kp_emb
        return self.backbone(torch.cat([x_t, imu], dim=-1), prefix)

    def forward(
        self,
        x_t: Float[Tensor, "batch time 69"],
        t: Int[Tensor, " batch"],
        imu: Float[Tensor, "batch time 72"],
        kp: Float[Tensor, "batch time kpts 3"],
        cond_mask: Bool[Tensor, " batch"] | None = None,
    ) -> Float[Tensor, "batch time 69"]:
        """Predict clean normalised joints; ``cond_mask[b]`` False drops sample ``b``'s keypoints
        (training's condition drop, and IMU-only inference). ``None`` keeps every condition."""
        return self.denoise(x_t, t, imu, self.encode_keypoints(kp, cond_mask))


class PoseDiffusionModel(nn.Module):
    """PDM ``f_theta(theta_t, t, m, p_0)``: root-frame 6D global rotations of the 24 joints.

    Frame token = Linear([theta_t (144), JDM joints (69), imu (72)]); the timestep embedding is
    the prepended token. No keypoints: they reach the PDM only through the JDM's joints.
    """

    def __init__(self, config: DenoiserConfig):
        super().__init__()
        self.config = config
        self.backbone = _EncoderBackbone(config, ROT_DIM + JOINT_DIM + IMU_DIM, ROT_DIM)

    def forward(
        self,
        x_t: Float[Tensor, "batch time 144"],
        t: Int[Tensor, " batch"],
        joints: Float[Tensor, "batch time 69"],
        imu: Float[Tensor, "batch time 72"],
    ) -> Float[Tensor, "batch time 144"]:
        """Predict clean normalised 6D rotations from noisy ones, JDM joints and IMU."""
        batch, time = x_t.shape[:2]
        _check_batch_time("x_t", x_t, batch, time, (ROT_DIM,))
        _check_batch_time("joints", joints, batch, time, (JOINT_DIM,))
        _check_batch_time("imu", imu, batch, time, (IMU_DIM,))
        prefix = self.backbone.time_embed(t)
        return self.backbone(torch.cat([x_t, joints, imu], dim=-1), prefix)
