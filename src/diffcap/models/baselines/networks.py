"""Networks of the comparison methods and ablations, built on DiffCap's transformer encoder.

Every network works in normalised units (z-scored with the method's
:class:`~diffcap.models.config.NormStats`, exactly like DiffCap's); the method models below hold
the statistics as non-persistent buffers with the same helpers as
:class:`~diffcap.models.two_stage.TwoStageModel`. Sampling and sliding windows live in
:mod:`diffcap.inference.methods`, losses in :mod:`diffcap.train.baselines`.

Regressors (no diffusion), each a :class:`FrameRegressor` predicting per frame root-frame
joints (69) and 6D global rotations (144):

- ``imu-only`` (TransPose / PIP manner): the 72 root-normalised IMU values of each frame.
- ``vision-only``: the 99 keypoint values of each frame only. With nothing visible it has nothing
  to go on and fails, as vision methods do. It predicts the pose in the root frame; the root's
  own orientation at capture comes from the pelvis IMU, as for every method here, so that the
  comparison is fair (scores are pelvis-aligned anyway).
- ``robustcap-style``: an inertial branch (the ``imu-only`` network) and a visual branch on
  IMU + keypoints per frame, switched per frame on the mean keypoint confidence
  (:func:`visual_weight`, :func:`fuse_branches`).

Ablations of DiffCap (Tables 1-3 of the paper):

- ``no-diffusion``: DiffCap's JDM and PDM classes regressing ``x0`` in one pass from an all-zero
  ``x_t`` at the fixed level ``T - 1`` (:attr:`BaselineConfig.regress_t`).
- ``one-stage``: one denoiser of 6D rotations laid out like the JDM (IMU per frame, keypoints in
  the condition token), no joint stage.
- ``both-as-condition`` / ``both-as-sequence``: the JDM with IMU and keypoints both in the
  condition token, or both concatenated per frame with ``x_t`` (the prefix token then carries
  the timestep alone, as in the PDM); the second stage is DiffCap's PDM, which never sees
  keypoints.
"""

# jaxtyping shape strings are not forward references.
# ruff: noqa: F722

from __future__ import annotations

from typing import Literal, NamedTuple

import torch
from jaxtyping import Bool, Float, Int
from torch import Tensor, nn

from diffcap.geometry import matrix_to_quat, quat_lerp_sign_checked, quat_to_matrix
from diffcap.indices import NUM_KPTS
from diffcap.models.baselines.config import BaselineConfig
from diffcap.models.config import (
    IMU_DIM,
    JOINT_DIM,
    KPT_CHANNELS,
    ROT_DIM,
    DenoiserConfig,
)
from diffcap.models.denoiser import (
    JointDiffusionModel,
    PoseDiffusionModel,
    SinusoidalPositionalEncoding,
    _EncoderBackbone,
    make_encoder,
)
from diffcap.models.two_stage import Normalizer

__all__ = [
    "KP_FRAME_DIM",
    "BaselineModel",
    "BothAsConditionModel",
    "BothAsSequenceModel",
    "ConditionedDenoiser",
    "Conditioning",
    "FrameRegressor",
    "ImuOnlyModel",
    "NoDiffusionModel",
    "OneStageModel",
    "Placement",
    "RobustCapStyleModel",
    "VisionOnlyModel",
    "build_baseline",
    "fuse_branches",
    "visual_weight",
]

#: Keypoint values per frame: 33 landmarks x (u, v, confidence).
KP_FRAME_DIM = NUM_KPTS * KPT_CHANNELS
#: Where a signal enters a denoiser: concatenated to every frame token, or in the prefix token.
Placement = Literal["sequence", "condition"]


class FrameRegressor(nn.Module):
    """Per-frame features to per-frame outputs through a transformer encoder over the window.

    Linear -> sinusoidal positional encoding -> encoder (sized by ``config``) -> Linear: DiffCap's
    backbone without the prefix token, since there is no timestep or condition to carry.
    """

    def __init__(self, config: DenoiserConfig, in_dim: int, out_dim: int):
        super().__init__()
        self.config = config
        d = config.latent_dim
        self.input_proj = nn.Linear(in_dim, d)
        self.pos_enc = SinusoidalPositionalEncoding(d, config.window, config.dropout)
        self.encoder = make_encoder(config)
        self.output_proj = nn.Linear(d, out_dim)

    def forward(self, frames: Float[Tensor, "batch time in_dim"]) -> Float[Tensor, "batch time out_dim"]:
        if frames.shape[1] > self.config.window:
            raise ValueError(f"{frames.shape[1]} frames exceed the window of {self.config.window}")
        return self.output_proj(self.encoder(self.pos_enc(self.input_proj(frames))))


class Conditioning(NamedTuple):
    """A window's signals laid out for :meth:`ConditionedDenoiser.denoise` (computed once per window)."""

    frames: Float[Tensor, "batch time feat"]
    """Signals concatenated to ``x_t`` frame by frame (``feat`` may be 0)."""
    token: Float[Tensor, "batch dim"]
    """Condition embedding, added to the timestep embedding in the prefix token."""


def _pad_window(x: Tensor, window: int) -> Tensor:
    """(batch, time, feat) flattened to (batch, window * feat), zero-padded after the last frame."""
    batch, time, feat = x.shape
    return nn.functional.pad(x.reshape(batch, time * feat), (0, (window - time) * feat))


class ConditionedDenoiser(nn.Module):
    """An ``x0``-predicting denoiser whose IMU and keypoints each enter per frame or as condition.

    DiffCap's JDM is ``imu_as="sequence", kp_as="condition"``. A signal in the condition is the
    whole window flattened through one Linear (IMU and keypoints have separate projections,
    which together equal one Linear on their concatenation), summed with the timestep
    embedding into the prefix token. ``cond_mask[b]`` False drops sample ``b``'s keypoints: their
    embedding (condition) or their frame inputs (sequence) become zeros.
    """

    def __init__(self, config: DenoiserConfig, out_dim: int, imu_as: Placement, kp_as: Placement):
        super().__init__()
        for name, value in (("imu_as", imu_as), ("kp_as", kp_as)):
            if value not in ("sequence", "condition"):
                raise ValueError(f"{name} must be 'sequence' or 'condition', got {value!r}")
        self.config = config
        self.out_dim = out_dim
        self.imu_as = imu_as
        self.kp_as = kp_as
        frame_dim = out_dim + (IMU_DIM if imu_as == "sequence" else 0)
        frame_dim += KP_FRAME_DIM if kp_as == "sequence" else 0
        self.backbone = _EncoderBackbone(config, frame_dim, out_dim)
        d, n = config.latent_dim, config.window
        self.imu_proj = nn.Linear(n * IMU_DIM, d, bias=False) if imu_as == "condition" else None
        self.kp_proj = nn.Linear(n * KP_FRAME_DIM, d) if kp_as == "condition" else None

    def encode(
        self,
        imu: Float[Tensor, "batch time 72"],
        kp: Float[Tensor, "batch time kpts 3"],
        cond_mask: Bool[Tensor, " batch"] | None = None,
    ) -> Conditioning:
        """Normalised IMU and keypoints to their per-frame and condition parts."""
        batch, time = imu.shape[:2]
        if tuple(imu.shape) != (batch, time, IMU_DIM) or time > self.config.window:
            raise ValueError(
                f"imu must have shape (batch, <= {self.config.window}, 72), got {tuple(imu.shape)}"
            )
        if tuple(kp.shape) != (batch, time, NUM_KPTS, KPT_CHANNELS):
            raise ValueError(
                f"kp must have shape {(batch, time, NUM_KPTS, KPT_CHANNELS)}, got {tuple(kp.shape)}"
            )
        keep = torch.ones(batch, dtype=imu.dtype, device=imu.device)
        if cond_mask is not None:
            if tuple(cond_mask.shape) != (batch,):
                raise ValueError(f"cond_mask must have shape ({batch},), got {tuple(cond_mask.shape)}")
            keep = cond_mask.to(imu.dtype)
        kp = kp.flatten(-2)
        token = imu.new_zeros(batch, self.config.latent_dim)
        frames = []
        if self.imu_proj is None:
            frames.append(imu)
        else:
            token = token + self.imu_proj(_pad_window(imu, self.config.window))
        if self.kp_proj is None:
            frames.append(kp * keep[:, None, None])
        else:
            token = token + self.kp_proj(_pad_window(kp, self.config.window)) * keep[:, None]
        return Conditioning(torch.cat(frames, -1) if frames else imu.new_zeros(batch, time, 0), token)

    def denoise(
        self, x_t: Float[Tensor, "batch time out"], t: Int[Tensor, " batch"], cond: Conditioning
    ) -> Float[Tensor, "batch time out"]:
        """``x0_hat`` given a precomputed :meth:`encode`."""
        if x_t.shape[:2] != cond.frames.shape[:2] or x_t.shape[-1] != self.out_dim:
            raise ValueError(
                f"x_t has shape {tuple(x_t.shape)}, expected (*{tuple(cond.frames.shape[:2])}, "
                f"{self.out_dim})"
            )
        prefix = self.backbone.time_embed(t) + cond.token
        return self.backbone(torch.cat([x_t, cond.frames], dim=-1), prefix)

    def forward(
        self,
        x_t: Float[Tensor, "batch time out"],
        t: Int[Tensor, " batch"],
        imu: Float[Tensor, "batch time 72"],
        kp: Float[Tensor, "batch time kpts 3"],
        cond_mask: Bool[Tensor, " batch"] | None = None,
    ) -> Float[Tensor, "batch time out"]:
        """Predict the clean normalised sample (training's entry point)."""
        return self.denoise(x_t, t, self.encode(imu, kp, cond_mask))


class BaselineModel(Normalizer):
    """A method's networks with its config and normalisation helpers (no ``forward`` of its own
    beyond the networks': inference is :func:`diffcap.inference.methods.predict`)."""

    def __init__(self, config: BaselineConfig):
        super().__init__(config.stats)
        self.config = config

    @property
    def method(self) -> str:
        return self.config.method


def _split(out: Tensor) -> tuple[Tensor, Tensor]:
    return out[..., :JOINT_DIM], out[..., JOINT_DIM:]


class ImuOnlyModel(BaselineModel):
    """``imu-only``: normalised IMU (72 per frame) to normalised joints (69) and rotations (144)."""

    def __init__(self, config: BaselineConfig):
        super().__init__(config)
        self.net = FrameRegressor(config.net, IMU_DIM, JOINT_DIM + ROT_DIM)

    def forward(
        self, imu: Float[Tensor, "batch time 72"]
    ) -> tuple[Float[Tensor, "batch time 69"], Float[Tensor, "batch time 144"]]:
        return _split(self.net(imu))


class VisionOnlyModel(BaselineModel):
    """``vision-only``: normalised keypoints (99 per frame) to normalised joints and rotations."""

    def __init__(self, config: BaselineConfig):
        super().__init__(config)
        self.net = FrameRegressor(config.net, KP_FRAME_DIM, JOINT_DIM + ROT_DIM)

    def forward(
        self, kp: Float[Tensor, "batch time kpts 3"]
    ) -> tuple[Float[Tensor, "batch time 69"], Float[Tensor, "batch time 144"]]:
        return _split(self.net(kp.flatten(-2)))


class RobustCapStyleModel(BaselineModel):
    """``robustcap-style``: inertial branch on IMU, visual branch on IMU + keypoints per frame."""

    def __init__(self, config: BaselineConfig):
        super().__init__(config)
        self.inertial = FrameRegressor(config.net, IMU_DIM, JOINT_DIM + ROT_DIM)
        self.visual = FrameRegressor(config.net, IMU_DIM + KP_FRAME_DIM, JOINT_DIM + ROT_DIM)

    def forward(
        self, imu: Float[Tensor, "batch time 72"], kp: Float[Tensor, "batch time kpts 3"]
    ) -> tuple[tuple[Tensor, Tensor], tuple[Tensor, Tensor]]:
        """Normalised (joints, rotations) of the inertial and of the visual branch."""
        return _split(self.inertial(imu)), _split(self.visual(torch.cat([imu, kp.flatten(-2)], -1)))


def visual_weight(
    conf: Float[Tensor, "*batch"], inertial_below: float, visual_from: float
) -> Float[Tensor, "*batch"]:
    """RobustCap's weight of the visual branch from the mean keypoint confidence ``conf``:
    0 below ``inertial_below``, 1 from ``visual_from``, linear in between."""
    return ((conf - inertial_below) / (visual_from - inertial_below)).clamp(0.0, 1.0)


def fuse_branches(
    weight: Float[Tensor, "*batch"],
    inertial: tuple[Float[Tensor, "*batch 23 3"], Float[Tensor, "*batch 24 3 3"]],
    visual: tuple[Float[Tensor, "*batch 23 3"], Float[Tensor, "*batch 24 3 3"]],
) -> tuple[Float[Tensor, "*batch 23 3"], Float[Tensor, "*batch 24 3 3"]]:
    """Per-frame blend of the branches' root-frame joints (linear, metres) and global rotations
    (sign-checked quaternion lerp), ``weight`` being the visual branch's."""
    w = weight.to(inertial[0].dtype)
    joints = inertial[0] + w[..., None, None] * (visual[0] - inertial[0])
    q = quat_lerp_sign_checked(
        matrix_to_quat(inertial[1]), matrix_to_quat(visual[1]), w[..., None].expand(inertial[1].shape[:-2])
    )
    return joints, quat_to_matrix(q)


class NoDiffusionModel(BaselineModel):
    """``no-diffusion``: DiffCap's JDM and PDM (same classes, so weights are interchangeable),
    trained to regress ``x0`` from ``x_t = 0`` at the fixed level :attr:`BaselineConfig.regress_t`."""

    def __init__(self, config: BaselineConfig):
        super().__init__(config)
        self.jdm = JointDiffusionModel(config.net)
        self.pdm = PoseDiffusionModel(config.net)


class OneStageModel(BaselineModel):
    """``one-stage``: a JDM-shaped denoiser of the 144 normalised 6D rotations, no joint stage."""

    def __init__(self, config: BaselineConfig):
        super().__init__(config)
        self.net = ConditionedDenoiser(config.net, ROT_DIM, imu_as="sequence", kp_as="condition")


class BothAsConditionModel(BaselineModel):
    """``both-as-condition``: the JDM with IMU and keypoints both in the prefix token
    (frame tokens carry only ``x_t``), then DiffCap's PDM."""

    def __init__(self, config: BaselineConfig):
        super().__init__(config)
        self.jdm = ConditionedDenoiser(config.net, JOINT_DIM, imu_as="condition", kp_as="condition")
        self.pdm = PoseDiffusionModel(config.net)


class BothAsSequenceModel(BaselineModel):
    """``both-as-sequence``: the JDM with ``[x_t, IMU, keypoints]`` per frame and no condition
    token (the prefix is the timestep embedding alone), then DiffCap's PDM."""

    def __init__(self, config: BaselineConfig):
        super().__init__(config)
        self.jdm = ConditionedDenoiser(config.net, JOINT_DIM, imu_as="sequence", kp_as="sequence")
        self.pdm = PoseDiffusionModel(config.net)


_MODELS: dict[str, type[BaselineModel]] = {
    "imu-only": ImuOnlyModel,
    "vision-only": VisionOnlyModel,
    "robustcap-style": RobustCapStyleModel,
    "no-diffusion": NoDiffusionModel,
    "one-stage": OneStageModel,
    "both-as-condition": BothAsConditionModel,
    "both-as-sequence": BothAsSequenceModel,
}


def build_baseline(config: BaselineConfig) -> BaselineModel:
    """The (untrained, ``train()``-mode) model of ``config.method``."""
    return _MODELS[config.method](config)
