"""Helpers shared by the sensor models: a subject's rest offsets and size recovered from a pose.

Sensor sites and face/hand landmarks are bone-fixed points. They are described once for the
SMPL neutral body and scaled to the subject, so that the synthesis needs nothing but the posed
joints: rest offsets are rigid, hence readable from any posed frame.
"""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor

from diffcap.body.skeleton import SMPL_NEUTRAL_OFFSETS
from diffcap.indices import NUM_JOINTS, PARENTS

#: Sum of the SMPL neutral bone lengths over joints 1-21 (hand ends excluded), metres.
_NEUTRAL_BONE_SUM = float(torch.tensor(SMPL_NEUTRAL_OFFSETS)[1:22].norm(dim=-1).sum())


def offsets_from_pose(
    global_rot: Float[Tensor, "time joints 3 3"], joints: Float[Tensor, "time joints 3"]
) -> Float[Tensor, "joints 3"]:
    """Rest offsets (metres, parent frame) read back from posed world rotations and positions.

    Averaged over frames so that slightly non-rigid inputs (e.g. mesh-regressed joints) still
    give one skeleton; for FK output every frame gives the same answer.
    """
    parent = [max(p, 0) for p in PARENTS]
    rel = joints - joints[:, parent]
    local = (global_rot[:, parent].transpose(-1, -2) @ rel[..., None])[..., 0]
    local[:, 0] = 0.0
    return local.mean(0)


def body_scale(offsets: Float[Tensor, "joints 3"]) -> Float[Tensor, ""]:
    """The subject's size relative to the SMPL neutral body (1.0 = neutral), from bone lengths."""
    assert offsets.shape[-2] == NUM_JOINTS
    return offsets[1:22].norm(dim=-1).sum() / _NEUTRAL_BONE_SUM


def bone_points(
    global_rot: Float[Tensor, "time joints 3 3"],
    joints: Float[Tensor, "time joints 3"],
    bones: list[int] | tuple[int, ...],
    local: Float[Tensor, "points 3"],
) -> Float[Tensor, "time points 3"]:
    """World positions (metres) of points fixed in the frames of ``bones`` at offsets ``local``."""
    idx = list(bones)
    local = local.to(global_rot)
    return joints[:, idx] + (global_rot[:, idx] @ local[None, :, :, None])[..., 0]
