"""The SMPL-24 kinematic tree, a subject's rest skeleton, and batched forward / inverse kinematics.

World frame of the whole project: Y up, metres, gravity along -Y; the SMPL rest pose is a
T-pose facing +Z with the subject's left along +X. A *local* rotation maps a joint's frame to
its parent's; a *global* rotation maps it to the world (or, for root-relative quantities, to the
root frame, as each function says).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

from diffcap.indices import NUM_JOINTS, PARENTS

#: The two hand ends; BVH sources rarely have them, and our metrics leave them out.
HAND_END_JOINTS = (22, 23)
#: The 22 joints every source provides (all but the hand ends): the joints of our MPJPE.
EVAL_JOINTS = tuple(j for j in range(NUM_JOINTS) if j not in HAND_END_JOINTS)

#: Offsets (metres, parent frame, rest T-pose) of the SMPL neutral template, rounded to mm.
#: Used where a source gives no bone lengths (a default body); real subjects carry their own.
SMPL_NEUTRAL_OFFSETS: tuple[tuple[float, float, float], ...] = (
    (0.0, 0.0, 0.0), (0.059, -0.082, -0.014), (-0.060, -0.091, -0.011), (0.004, 0.109, -0.027),
    (0.043, -0.375, 0.005), (-0.043, -0.383, -0.005), (0.005, 0.136, 0.003),
    (-0.015, -0.398, -0.036), (0.019, -0.400, -0.038), (0.0, 0.053, 0.026),
    (0.041, -0.062, 0.122), (-0.035, -0.062, 0.130), (-0.013, 0.213, -0.033),
    (0.072, 0.120, -0.019), (-0.083, 0.119, -0.010), (0.010, 0.089, 0.050),
    (0.123, 0.045, -0.019), (-0.113, 0.048, -0.009), (0.255, -0.014, -0.027),
    (-0.261, -0.014, -0.006), (0.266, 0.013, -0.001), (-0.269, 0.007, -0.006),
    (0.087, -0.011, -0.011), (-0.089, -0.009, -0.010),
)  # fmt: skip


def children_of(parents: tuple[int, ...] = PARENTS) -> list[list[int]]:
    """Children lists of a tree given by its parent indices."""
    kids: list[list[int]] = [[] for _ in parents]
    for j, p in enumerate(parents):
        if p >= 0:
            kids[p].append(j)
    return kids


@dataclass(frozen=True)
class Skeleton:
    """One subject's rest skeleton on the SMPL-24 tree.

    ``offsets[j]`` is joint ``j``'s position in its parent's frame in the rest T-pose, metres
    (``offsets[0]`` is unused and zero: the root is placed by the translation).
    """

    offsets: Float[Tensor, "joints 3"]

    @staticmethod
    def smpl_neutral() -> Skeleton:
        return Skeleton(torch.tensor(SMPL_NEUTRAL_OFFSETS, dtype=torch.float32))

    def rest_joints(self) -> Float[Tensor, "joints 3"]:
        """Joint positions of the rest T-pose, root at the origin (metres, body frame)."""
        eye = torch.eye(3).expand(NUM_JOINTS, 3, 3)
        return forward_kinematics(eye, self.offsets)[1]

    def bone_lengths(self) -> Float[Tensor, " joints"]:
        return self.offsets.norm(dim=-1)


def local_to_global(local_rot: Float[Tensor, "*batch joints 3 3"]) -> Float[Tensor, "*batch joints 3 3"]:
    """Chain local rotations down the SMPL-24 tree into global ones (same frame as the root's)."""
    glob = [local_rot[..., 0, :, :]]
    for j in range(1, NUM_JOINTS):
        glob.append(glob[PARENTS[j]] @ local_rot[..., j, :, :])
    return torch.stack(glob, dim=-3)


def global_to_local(global_rot: Float[Tensor, "*batch joints 3 3"]) -> Float[Tensor, "*batch joints 3 3"]:
    """Inverse kinematics for rotations: ``R_local[j] = R_global[parent]^T R_global[j]``."""
    parent = global_rot[..., [max(p, 0) for p in PARENTS], :, :]
    local = parent.transpose(-1, -2) @ global_rot
    return torch.cat([global_rot[..., :1, :, :], local[..., 1:, :, :]], dim=-3)


#: Up to this many poses, forward kinematics runs in NumPy: its per-operation cost is a few
#: times lower than torch's, and a streaming window (60 poses) is all per-operation cost.
_NUMPY_FK_MAX_POSES = 128


def _numpy_path(local_rot: Tensor, offsets: Tensor) -> bool:
    return (local_rot.device.type == "cpu" and offsets.device.type == "cpu"
            and not (local_rot.requires_grad or offsets.requires_grad)
            and local_rot.dtype == offsets.dtype
            and math.prod(local_rot.shape[:-3]) <= _NUMPY_FK_MAX_POSES)


def _forward_kinematics_numpy(local_rot: Tensor, offsets: Tensor) -> tuple[Tensor, Tensor]:
    """The same chain as :func:`forward_kinematics` (no gradient, CPU), in NumPy."""
    rot = local_rot.numpy()
    off = offsets.numpy()
    glob = np.empty_like(rot)
    pos = np.zeros((*rot.shape[:-3], NUM_JOINTS, 3), dtype=rot.dtype)
    glob[..., 0, :, :] = rot[..., 0, :, :]
    for j in range(1, NUM_JOINTS):
        p = PARENTS[j]
        rp = glob[..., p, :, :]
        np.matmul(rp, rot[..., j, :, :], out=glob[..., j, :, :])
        pos[..., j, :] = pos[..., p, :] + (rp @ off[..., j, :, None])[..., 0]
    return torch.from_numpy(glob), torch.from_numpy(pos)


def forward_kinematics(
    local_rot: Float[Tensor, "*batch joints 3 3"],
    offsets: Float[Tensor, "*#batch joints 3"],
    root_pos: Float[Tensor, "*#batch 3"] | None = None,
) -> tuple[Float[Tensor, "*batch joints 3 3"], Float[Tensor, "*batch joints 3"]]:
    """Global rotations and joint positions from local rotations and rest offsets.

    Positions are in the root rotation's frame (world when the root rotation is world), metres,
    with the pelvis at ``root_pos`` (zero when not given).
    """
    batch = local_rot.shape[:-3]
    offsets = offsets.expand(*batch, NUM_JOINTS, 3)
    if _numpy_path(local_rot, offsets):
        glob, joints = _forward_kinematics_numpy(local_rot, offsets)
    else:
        rots = [local_rot[..., 0, :, :]]
        pos = [torch.zeros(*batch, 3, dtype=local_rot.dtype, device=local_rot.device)]
        for j in range(1, NUM_JOINTS):
            p = PARENTS[j]
            rots.append(rots[p] @ local_rot[..., j, :, :])
            pos.append(pos[p] + (rots[p] @ offsets[..., j, :, None])[..., 0])
        glob = torch.stack(rots, dim=-3)
        joints = torch.stack(pos, dim=-2)
    if root_pos is not None:
        joints = joints + root_pos[..., None, :]
    return glob, joints
