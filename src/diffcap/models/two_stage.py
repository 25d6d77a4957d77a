"""The two-stage model (JDM then PDM) with its normalisation, and one-window sampling.

:class:`TwoStageModel` holds both denoisers and the :class:`~diffcap.models.config.NormStats` of
its config as non-persistent buffers (they are saved in ``config.json``, not in the weights), so
``model.to(device)`` moves everything. :func:`sample_window` is the inference of one window:
z-score the inputs, DDIM-sample the JDM, feed its normalised joints to the PDM, DDIM-sample the
PDM, and undo the z-scoring of both outputs. The PDM sees the JDM joints in normalised units, as
training must feed them too.
"""

# jaxtyping shape strings are not forward references.
# ruff: noqa: F722

from __future__ import annotations

from collections.abc import Callable

import torch
from jaxtyping import Bool, Float
from torch import Tensor, nn

from diffcap.diffusion.ddim import DdimSampler, DenoiseFn, classifier_free_guidance
from diffcap.indices import NUM_KPTS
from diffcap.models.config import (
    IMU_DIM,
    JOINT_DIM,
    KPT_CHANNELS,
    NUM_POS_JOINTS,
    NUM_ROT_JOINTS,
    ROT_DIM,
    ModelConfig,
)
from diffcap.models.denoiser import JointDiffusionModel, PoseDiffusionModel

__all__ = ["Normalizer", "TwoStageModel", "jdm_denoiser", "sample_window", "window_confidence"]


class Normalizer(nn.Module):
    """The z-scoring of model inputs and targets with the statistics of a config's ``stats``,
    held as non-persistent buffers (saved in ``config.json``, not in the weights)."""

    imu_mean: Tensor
    imu_std: Tensor
    kp_mean: Tensor
    kp_std: Tensor
    joints_mean: Tensor
    joints_std: Tensor
    rot6d_mean: Tensor
    rot6d_std: Tensor

    def __init__(self, stats):
        super().__init__()
        for name in ("imu", "kp", "joints", "rot6d"):
            for kind in ("mean", "std"):
                key = f"{name}_{kind}"
                self.register_buffer(key, getattr(stats, key).clone(), persistent=False)

    def norm_imu(self, imu: Float[Tensor, "*batch 72"]) -> Float[Tensor, "*batch 72"]:
        """Z-score pelvis-relative IMU features."""
        return (imu - self.imu_mean) / self.imu_std

    def norm_kp(self, kp: Float[Tensor, "*batch kpts 3"]) -> Float[Tensor, "*batch kpts 3"]:
        """Z-score preprocessed keypoints (u, v on the Z = 1 plane, root-relative; confidence)."""
        return (kp - self.kp_mean) / self.kp_std

    def norm_joints(self, joints: Float[Tensor, "*batch 23 3"]) -> Float[Tensor, "*batch 69"]:
        """Z-score root-frame joint positions (metres) and flatten them to the JDM layout."""
        return ((joints - self.joints_mean) / self.joints_std).flatten(-2)

    def denorm_joints(self, x: Float[Tensor, "*batch 69"]) -> Float[Tensor, "*batch 23 3"]:
        """Inverse of :meth:`norm_joints`: root-frame joint positions in metres."""
        return x.unflatten(-1, (NUM_POS_JOINTS, 3)) * self.joints_std + self.joints_mean

    def norm_rot6d(self, rot6d: Float[Tensor, "*batch 24 6"]) -> Float[Tensor, "*batch 144"]:
        """Z-score root-frame 6D global rotations and flatten them to the PDM layout."""
        return ((rot6d - self.rot6d_mean) / self.rot6d_std).flatten(-2)

    def denorm_rot6d(self, x: Float[Tensor, "*batch 144"]) -> Float[Tensor, "*batch 24 6"]:
        """Inverse of :meth:`norm_rot6d` (not re-orthogonalised: use ``sixd_to_matrix``)."""
        return x.unflatten(-1, (NUM_ROT_JOINTS, 6)) * self.rot6d_std + self.rot6d_mean




class TwoStageModel(Normalizer):
    """JDM + PDM built from a :class:`ModelConfig`, with (de)normalisation helpers.

    There is no ``forward``: training calls ``model.jdm`` and ``model.pdm`` directly, inference
    calls :func:`sample_window`.
    """

    def __init__(self, config: ModelConfig):
        super().__init__(config.stats)
        #: Capture settings the checkpoint was made with (``{"refine": {...}}``), read by
        #: :class:`diffcap.inference.pipeline.Pipeline`; the capture config decides whether they apply.
        self.capture_defaults: dict = {}
        self.config = config
        self.jdm = JointDiffusionModel(config.jdm)
        self.pdm = PoseDiffusionModel(config.pdm)


def window_confidence(model: Normalizer, kp_n: Float[Tensor, "batch time kpts 3"]) -> Float[Tensor, " batch"]:
    """Mean keypoint confidence (0..1) of each window, read back from its normalised keypoints."""
    conf = kp_n[..., 2] * model.kp_std[:, 2] + model.kp_mean[:, 2]
    return conf.float().mean(dim=(1, 2)).clamp(0.0, 1.0)


def jdm_denoiser(
    model: TwoStageModel,
    imu_n: Float[Tensor, "batch time 72"],
    kp_n: Float[Tensor, "batch time kpts 3"],
    kp_emb: Float[Tensor, "batch dim"],
    guidance: float = 1.0,
    guided_at: Callable[[int], bool] | None = None,
) -> DenoiseFn:
    """The JDM as a DDIM ``x0`` predictor for normalised IMU windows and their keypoint token.

    ``guidance`` is the classifier-free guidance scale ``w``: other than 1, every step also
    predicts with the token dropped (zero, as in training's condition drop) and returns
    ``x0_u + w' (x0_c - x0_u)``, the scale weighted by how much the detector saw in the
    windows' normalised keypoints ``kp_n``: ``w' = 1 + (w - 1) c`` with ``c`` the window's mean
    keypoint confidence (:func:`window_confidence`): a window the subject is out of is sampled
    plainly, as RobustCap trusts its visual branch by mean confidence. Windows whose token is
    zero come out as with ``w = 1`` either way. ``guided_at(t)`` (the sampler's
    :meth:`~diffcap.diffusion.ddim.DdimSampler.guided_at`) says which steps are guided; the
    others take one plain conditional pass. The output is float32 even under bf16 autocast,
    so the sampler's arithmetic stays fp32.
    """
    def plain(x_t: Tensor, t: Tensor) -> Tensor:
        return model.jdm.denoise(x_t, t, imu_n, kp_emb).float()

    if guidance == 1.0:
        return plain
    scale = 1.0 + (guidance - 1.0) * window_confidence(model, kp_n)
    emb2, imu2 = torch.cat([kp_emb, torch.zeros_like(kp_emb)]), torch.cat([imu_n, imu_n])
    guided = classifier_free_guidance(lambda x_t, t: model.jdm.denoise(x_t, t, imu2, emb2).float(), scale)
    if guided_at is None:
        return guided
    # One timestep per call (the sampler's): a constant when the loop is traced for ONNX.
    return lambda x_t, t: guided(x_t, t) if guided_at(int(t[0])) else plain(x_t, t)


@torch.no_grad()
def sample_window(
    model: TwoStageModel,
    imu: Float[Tensor, "batch time 72"],
    kp: Float[Tensor, "batch time kpts 3"],
    cond_mask: Bool[Tensor, " batch"] | None = None,
    sampler: DdimSampler | None = None,
    generator: torch.Generator | None = None,
) -> tuple[Float[Tensor, "batch time 23 3"], Float[Tensor, "batch time 24 6"]]:
    """Joints and rotations of one window (``time <= window``) by JDM then PDM DDIM sampling.

    Inputs are un-normalised: ``imu`` pelvis-relative (54 orientation entries, then 18
    accelerations), ``kp`` preprocessed keypoints. ``cond_mask[b]`` False ignores sample ``b``'s
    keypoints (``None`` keeps all). ``sampler`` defaults to the model config's; ``generator``
    draws the initial noise of both stages; the sampler's ``guidance`` applies to the JDM's
    keypoint condition. Returns root-frame joint positions (metres, pelvis
    removed) and root-frame 6D global rotations. Put the model in ``eval()`` mode first.
    """
    batch, time = imu.shape[:2]
    if tuple(imu.shape) != (batch, time, IMU_DIM):
        raise ValueError(f"imu must have shape (batch, time, {IMU_DIM}), got {tuple(imu.shape)}")
    if tuple(kp.shape) != (batch, time, NUM_KPTS, KPT_CHANNELS):
        raise ValueError(
            f"kp must have shape {(batch, time, NUM_KPTS, KPT_CHANNELS)}, got {tuple(kp.shape)}"
        )
    if sampler is None:
        sampler = DdimSampler.from_config(model.config.sampler)
    imu_n, kp_n = model.norm_imu(imu), model.norm_kp(kp)
    kp_emb = model.jdm.encode_keypoints(kp_n, cond_mask)
    joints_n = sampler.jdm.sample(
        jdm_denoiser(model, imu_n, kp_n, kp_emb, sampler.jdm.guidance, sampler.jdm.guided_at),
        (batch, time, JOINT_DIM),
        generator,
        device=imu.device,
        dtype=imu.dtype,
    )

    def pdm_fn(x_t: Tensor, t: Tensor) -> Tensor:
        return model.pdm(x_t, t, joints_n, imu_n)

    rot_n = sampler.sample(
        pdm_fn, (batch, time, ROT_DIM), generator, device=imu.device, dtype=imu.dtype
    )
    return model.denorm_joints(joints_n), model.denorm_rot6d(rot_n)
