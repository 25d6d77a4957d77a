"""The pieces of DiffCap's diffusion loss that the baselines share (paper, Sec. 4.1).

x0-prediction: a network sees ``x_t`` at a uniformly drawn level of the cosine schedule and is
trained with the MSE to the clean ``x0``; the keypoint condition of a window is dropped with
probability ``cond_drop_prob`` (classifier-free guidance). Draws come from the caller's generator,
in the order the functions are called.
"""

from __future__ import annotations

import torch
from jaxtyping import Bool, Float, Int
from torch import Tensor

from diffcap.body.skeleton import forward_kinematics, global_to_local
from diffcap.diffusion.schedule import cosine_schedule
from diffcap.geometry import sixd_to_matrix
from diffcap.indices import PARENTS

__all__ = ["alphas_cumprod", "fk_loss", "keep_mask", "noised"]


def alphas_cumprod(num_train_timesteps: int, device: torch.device) -> Float[Tensor, " levels"]:
    """``abar_t`` of the cosine schedule, float32 on ``device``."""
    return cosine_schedule(num_train_timesteps).alphas_cumprod.float().to(device)


def keep_mask(batch: int, cond_drop_prob: float, generator: torch.Generator,
              device: torch.device) -> Bool[Tensor, " batch"]:
    """Per window: keep the keypoint condition (True) or drop it, with ``cond_drop_prob``."""
    return (torch.rand(batch, generator=generator) >= cond_drop_prob).to(device)


def noised(
    x0: Float[Tensor, "batch time dim"], abar: Float[Tensor, " levels"], generator: torch.Generator,
    first_step: int | None = None, first_step_share: float = 0.0,
) -> tuple[Float[Tensor, "batch time dim"], Int[Tensor, " batch"]]:
    """``x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps`` at uniformly drawn levels ``t``; ``(x_t, t)``.

    With ``first_step`` (a sampler's first, noisiest timestep) each window takes that level
    instead with probability ``first_step_share``: the level a one-step sampler answers from,
    trained more often than the uniform draw's 1 in ``len(abar)``."""
    t = torch.randint(0, len(abar), (x0.shape[0],), generator=generator)
    if first_step is not None and first_step_share > 0.0:
        at_first = torch.rand(x0.shape[0], generator=generator) < first_step_share
        t = torch.where(at_first, torch.full_like(t, int(first_step)), t)
    t = t.to(x0.device)
    noise = torch.randn(x0.shape, generator=generator).to(x0.device)
    a = abar[t].reshape(-1, 1, 1)
    return a.sqrt() * x0 + (1 - a).sqrt() * noise, t


def as_first_step(
    x_t: Float[Tensor, "batch time dim"], t: Int[Tensor, " batch"], first_step: int, share: float,
    generator: torch.Generator,
) -> tuple[Float[Tensor, "batch time dim"], Int[Tensor, " batch"]]:
    """With probability ``share`` per window, ``(x_t, t)`` replaced by what a DDIM sampler feeds
    its network first: pure standard-normal noise labelled ``first_step`` (with the official
    spacing that label is below T - 1 although the input holds no signal)."""
    at_first = torch.rand(x_t.shape[0], generator=generator) < share
    pure = torch.randn(x_t.shape, generator=generator).to(x_t)
    at = at_first.to(x_t.device)
    return torch.where(at[:, None, None], pure, x_t), torch.where(at, torch.full_like(t, first_step), t)


#: :func:`fk_loss` measures in decimetres, so that its size is near the normalised rotation MSE's.
FK_LOSS_UNIT_M = 0.1


def fk_loss(pred_rot6d: Float[Tensor, "*batch 24 6"], true_rot6d: Float[Tensor, "*batch 24 6"],
            offsets_m: Float[Tensor, "24 3"]) -> Float[Tensor, ""]:
    """Mean squared distance (decimetres squared) between the joints that two poses give on one
    skeleton: ``pred_rot6d`` and ``true_rot6d`` are 6D global joint rotations in the pelvis frame
    (the PDM's target, ``rot6d_root``), ``offsets_m`` the rest offsets (metres, parent frames)
    both are built on. Joints, not rotations: a bone's twist about itself moves no joint."""
    pred, true = (joints_of(r, offsets_m.to(r.dtype)) for r in (pred_rot6d, true_rot6d))
    return ((pred - true) / FK_LOSS_UNIT_M).pow(2).sum(-1).mean()


def joints_of(rot6d_root: Float[Tensor, "*batch 24 6"],
              offsets_m: Float[Tensor, "24 3"]) -> Float[Tensor, "*batch 24 3"]:
    """The joints (metres, pelvis frame, the pelvis at 0) of 6D global rotations in the pelvis
    frame (``rot6d_root``) on the rest offsets ``offsets_m`` (parent frames)."""
    return forward_kinematics(global_to_local(sixd_to_matrix(rot6d_root)), offsets_m)[1]


def canonical_joints(rot6d_root: Float[Tensor, "*batch time 24 6"],
                     joints_root: Float[Tensor, "*batch time 23 3"],
                     offsets_m: Float[Tensor, "24 3"]) -> Float[Tensor, "*batch time 23 3"]:
    """The window's pose on one canonical skeleton at the subject's size: joints 1-23 (metres,
    pelvis frame, the pelvis at 0) of the global rotations ``rot6d_root`` on ``offsets_m`` (the
    canonical rest offsets, parent frames) scaled by the window's size, the ratio of the bone
    total of ``joints_root`` (the rig's own joints) to the canonical one. Every rig then gives
    the same joints for the same rotations: where a rig places its joints (its hips, its
    spine) leaves the target."""
    parents = torch.tensor(PARENTS[1:])
    full = torch.cat([torch.zeros_like(joints_root[..., :1, :]), joints_root], -2)
    rig_total = (full[..., 1:, :] - full[..., parents, :]).norm(dim=-1).sum(-1).mean(-1)  # (*batch,)
    offsets = offsets_m.to(joints_root)
    scale = (rig_total / offsets[1:].norm(dim=-1).sum())[..., None, None, None]  # (*batch, 1, 1, 1)
    return joints_of(rot6d_root, offsets)[..., 1:, :] * scale
