"""Elbows held to their hinge: the captured forearm kept where its IMU puts it, the upper arm
turned so that the elbow only bends about its flexion axis.

An elbow is a hinge: the forearm bends about one axis fixed in the upper arm (vertical in the
T-pose frames, :data:`~diffcap.body.bone_frames.HINGES`) and twists about its own length (the
forearm's roll is the forearm IMU's, it needs no elbow). The diffusion's pose gets the forearm's
world orientation from its IMU within a few degrees, but the upper arm, which carries no sensor,
comes out 15-25 degrees off and often bends the elbow sideways (the forearm's long axis 5-7
degrees out of the hinge plane, against 2-3 in the truth of development clips:
``tools/hinge_probe.py``, docs/refinement.md "Session 29"). :func:`hold_elbow_hinges` turns each
upper arm by the smallest rotation that puts the forearm back into the plane perpendicular to the
flexion axis, and turns the elbow back by the same rotation, so the forearm and the hand keep
their world orientation to the bit.

Knees are left alone: every rig's knee carries a constant sideways bend of its own (3-6 degrees
on Bandai-Namco's), and holding the knees to an exact hinge made development captures worse.
Each frame is held on its own, so a stream and an offline capture are held alike.
"""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor

from diffcap.body.bone_frames import HINGES, LIMB_BONES
from diffcap.geometry import rotation_between
from diffcap.indices import JOINT_INDEX as J

#: Hinge joint -> (its upper bone's joint, the flexion axis in the upper bone's T-pose frame,
#: the lower bone's T-pose direction in its own frame).
Hinge = dict[int, tuple[int, tuple[float, float, float], tuple[float, float, float]]]


def _hinges_of(*lower_joints: str) -> Hinge:
    """:data:`~diffcap.body.bone_frames.HINGES` of these lower joints, in :data:`Hinge` form."""
    lows = {J[name] for name in lower_joints}
    return {lower: (upper, axis, LIMB_BONES[lower][1])
            for (upper, lower, _), axis in HINGES.items() if lower in lows}


ELBOW_HINGES: Hinge = _hinges_of("left_elbow", "right_elbow")
#: The knees in the same form (shin straight down), for measuring only: holding them was worse.
KNEE_HINGES: Hinge = _hinges_of("left_knee", "right_knee")


def sideways_bend_deg(local_rot: Float[Tensor, "*batch 24 3 3"], hinges: Hinge = ELBOW_HINGES
                      ) -> Float[Tensor, "*batch hinges"]:
    """How far (degrees, signed along the flexion axis) each hinge's lower bone leaves the plane
    perpendicular to its flexion axis, in the upper bone's frame; 0 for a pure hinge. The last
    axis follows ``hinges``' order."""
    out = []
    for joint, (_, axis, along) in hinges.items():
        bone = local_rot[..., joint, :, :] @ local_rot.new_tensor(along)
        out.append(torch.rad2deg(torch.asin((bone @ local_rot.new_tensor(axis)).clamp(-1, 1))))
    return torch.stack(out, -1)


def hold_elbow_hinges(local_rot: Float[Tensor, "*batch 24 3 3"], hinges: Hinge = ELBOW_HINGES
                      ) -> Float[Tensor, "*batch 24 3 3"]:
    """SMPL-24 local rotations with each elbow (each joint of ``hinges``) bending only about its
    flexion axis (a new tensor).

    Per elbow, Q is the smallest rotation (in the upper arm's frame) taking the forearm's
    direction ``R_elbow @ d`` into the plane perpendicular to the flexion axis ``a``; the upper
    arm becomes ``R_shoulder @ Q^T`` and the elbow ``Q @ R_elbow``, so the forearm's world
    orientation, and every joint's below it, is unchanged; the elbow moves, and the wrist and
    the hand with it by the same shift.
    """
    out = local_rot.clone()
    for elbow, (shoulder, axis, along) in hinges.items():
        a = torch.tensor(axis, dtype=local_rot.dtype, device=local_rot.device)
        d = torch.tensor(along, dtype=local_rot.dtype, device=local_rot.device)
        R = local_rot[..., elbow, :, :]
        forearm = R @ d  # the forearm's direction in the upper arm's frame
        in_plane = forearm - (forearm @ a)[..., None] * a
        # A forearm along the flexion axis itself (90 degrees sideways, never a real elbow)
        # has no nearest in-plane direction: left as it is.
        ok = (in_plane.norm(dim=-1) > 1e-6)[..., None, None]
        Q = torch.where(ok, rotation_between(forearm, in_plane), torch.eye(3, dtype=R.dtype, device=R.device))
        out[..., elbow, :, :] = Q @ R
        out[..., shoulder, :, :] = local_rot[..., shoulder, :, :] @ Q.transpose(-1, -2)
    return out
