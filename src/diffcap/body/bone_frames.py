"""SMPL-24 bone frames of the T-pose convention, found on a source rig's reference pose.

A body-worn IMU suit calibrated in a T-pose reports every segment as the identity in that pose
(facing +Z, left +X, Y up) and afterwards the segment's rotation from it. A BVH file only
fixes a bone's frame through its rest configuration (all rotations zero), and rigs build that
very differently: a T-pose, an A-pose, turned to face +X or to stand along Z, or no body pose
at all (Bandai-Namco, CMU on the iClone rig and ACCAD's male rigs put every bone along one of
its own axes, so the rest is a line or a knot). Geometry alone gives each bone's direction;
the twist about a bone with one child is never visible in one pose. The convention here:

- **Body frame** ``B``: left from the hip joints, up from the reference pose's up axis. It is
  the frame of the pelvis, of every spine joint, the neck, the head and the collars. Where a
  rig puts its first spine joint, how its spine curves or where its head joint sits therefore
  never tilts a frame (reading the pelvis frame from the pelvis -> first spine joint bone, as
  the legacy rule does, pitches it by -24 to +19 degrees on our rigs).
- **Limbs** (upper arm, forearm, hand; thigh, shin): the parent's frame turned by the
  smallest rotation that takes the ideal T-pose direction (arms along the shoulder line, legs
  straight down) onto the bone's direction, measured in the parent's frame; a bone within
  :data:`SNAP_DEG` of its T-pose direction counts as in it (that is the rig's, or the subject's,
  own build). So an A-pose or arms-down (N-pose) reference gives the frames a suit calibrated
  in that pose would assume: arms lowered in the frontal plane, palms towards the body.
- **Hinges** (:func:`hinge_frames`): where a clip bends an elbow or a knee enough, the upper
  arm and forearm, or thigh and shin, are turned about their bones until the flexion axis lies
  as in the T-pose (vertical at the elbow, left-right at the knee): their twist is read from
  the motion instead of assumed in one pose.
- **Feet and toes** turn with the shin in the reference pose (flat on the floor).
- **Collars** (:func:`arms_down_collars`): the body frame would keep the reference's collar
  posture, and a reference with the arms raised (a T-pose rest) raises the collars too, by
  about 30 degrees against the arms-down references of the rig tables: the same shoulder
  position then meant a collar turned 30 degrees on one rig and none on another. Where the
  frames come from a reference pose, each collar is turned to its median posture over the
  clip's frames whose upper arms hang down, so that on every rig the identity is a collar
  with the arms down.

:func:`rest_is_body_pose` says whether a rig's rest configuration can serve as the reference;
where it cannot, :func:`calibration_frame` picks the frame of the clip closest to a standing
T- or N-pose, as a suit's calibration would.
"""

from __future__ import annotations

import math

import torch
from jaxtyping import Bool, Float
from torch import Tensor

from diffcap.body.rig_frames import rotation_median
from diffcap.geometry import axis_angle_to_matrix, rotation_between
from diffcap.indices import JOINT_INDEX, NUM_JOINTS, PARENTS

J = JOINT_INDEX
#: A limb bone closer than this to its T-pose direction counts as in the T-pose, degrees.
SNAP_DEG = 20.0

#: Limb joint -> (its child, the bone's T-pose direction in the parent's frame).
LIMB_BONES: dict[int, tuple[int, tuple[float, float, float]]] = {
    J["left_shoulder"]: (J["left_elbow"], (1.0, 0.0, 0.0)),
    J["left_elbow"]: (J["left_wrist"], (1.0, 0.0, 0.0)),
    J["left_wrist"]: (J["left_hand"], (1.0, 0.0, 0.0)),
    J["right_shoulder"]: (J["right_elbow"], (-1.0, 0.0, 0.0)),
    J["right_elbow"]: (J["right_wrist"], (-1.0, 0.0, 0.0)),
    J["right_wrist"]: (J["right_hand"], (-1.0, 0.0, 0.0)),
    J["left_hip"]: (J["left_knee"], (0.0, -1.0, 0.0)),
    J["left_knee"]: (J["left_ankle"], (0.0, -1.0, 0.0)),
    J["right_hip"]: (J["right_knee"], (0.0, -1.0, 0.0)),
    J["right_knee"]: (J["right_ankle"], (0.0, -1.0, 0.0)),
}
#: The leg joints of :data:`LIMB_BONES` (a rest pose keeps the legs within 45 degrees of down).
LEG_JOINTS = frozenset(J[f"{s}_{b}"] for s in ("left", "right") for b in ("hip", "knee"))


def _unit(v: Tensor) -> Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def _angle_deg(a: Tensor, b: Tensor) -> Tensor:
    cos = (_unit(a) * _unit(b)).sum(-1).clamp(-1.0, 1.0)
    return torch.rad2deg(torch.acos(cos))


def body_frame(joints: Float[Tensor, "joints 3"], up: Float[Tensor, " 3"]) -> Float[Tensor, "3 3"]:
    """Columns left, up, forward: left from the hip joints made orthogonal to ``up``."""
    up = _unit(up)
    left = joints[J["left_hip"]] - joints[J["right_hip"]]
    left = _unit(left - (left @ up) * up)
    return torch.stack([left, up, torch.linalg.cross(left, up)], dim=-1)


def tpose_frames(
    joints: Float[Tensor, "joints 3"],
    body: Float[Tensor, "3 3"],
    valid: Bool[Tensor, " joints"],
    known: dict[int, Tensor] | None = None,
) -> Float[Tensor, "joints 3 3"]:
    """World orientation of every SMPL-24 bone in a reference pose, by the module's convention.

    ``joints``: the reference pose's joint positions (world); ``body``: its body frame (see
    :func:`body_frame`); ``valid``: which joints the source has (a missing child leaves its
    limb in the T-pose direction relative to the parent); ``known``: frames found otherwise
    (:func:`hinge_frames`), which their children then follow.
    """
    known = known or {}
    frames = [body]
    for j in range(1, NUM_JOINTS):
        parent = frames[PARENTS[j]]
        frame = parent
        if j in known:
            frame = known[j]
        elif j in LIMB_BONES:
            child, ideal = LIMB_BONES[j]
            bone = joints[child] - joints[j]
            if valid[child] and valid[j] and bone.norm() > 1e-6:
                local = parent.T @ bone
                d = torch.tensor(ideal, dtype=joints.dtype)
                if _angle_deg(local, d) > SNAP_DEG:
                    frame = parent @ rotation_between(d, local)
        frames.append(frame)
    return torch.stack(frames)


#: Hinges: (upper joint, lower joint, child) -> where flexion's axis upper x lower points in the
#: T-pose frames of both bones. Elbows flex the forearm forward (left arm: +X onto +Z, about
#: -Y), knees the shin backward (about +X).
HINGES: dict[tuple[int, int, int], tuple[float, float, float]] = {
    (J["left_shoulder"], J["left_elbow"], J["left_wrist"]): (0.0, -1.0, 0.0),
    (J["right_shoulder"], J["right_elbow"], J["right_wrist"]): (0.0, 1.0, 0.0),
    (J["left_hip"], J["left_knee"], J["left_ankle"]): (1.0, 0.0, 0.0),
    (J["right_hip"], J["right_knee"], J["right_ankle"]): (1.0, 0.0, 0.0),
}
#: A hinge counts when it bends by at least this much in enough frames, degrees.
HINGE_MIN_BEND_DEG = 15.0
#: ... summed sin(bend) over those frames (about a second of walking), and ...
HINGE_MIN_EVIDENCE = 10.0
#: ... when its axis keeps still in both bones: |mean axis| / mean |axis| at least this.
HINGE_MIN_CONSISTENCY = 0.8


def hinge_frames(
    rot: Float[Tensor, "time joints 3 3"],
    joints: Float[Tensor, "time joints 3"],
    valid: Bool[Tensor, " joints"],
    prior: Float[Tensor, "joints 3 3"],
) -> dict[int, Float[Tensor, "3 3"]]:
    """Frames of the upper arms, forearms, thighs and shins in their bones' own local frames,
    from how the elbows and knees bend over a clip.

    ``rot``: each SMPL joint's driver's world rotation (its local frame, any rig); ``joints``:
    world positions. A bone's direction is rigid in its frame; elbows and knees are hinges, so
    the flexion axis (upper bone x lower bone) keeps still in both bones' frames too, and it is
    the anatomical one (:data:`HINGES`). The twist of these bones is then read from the motion
    rather than assumed in one pose: each of ``prior``'s frames (those found in one pose, same
    layout as the result) is turned about its bone until the hinge axis lies as in the T-pose;
    its swing stays. The axis's sense is the prior's, so a clip that bends a joint the wrong way
    (or a rig that flexes about the opposite axis) cannot turn a bone over. Returns {joint: Q}
    with Q (columns: the SMPL bone axes in the driver's local frame) for both bones of every
    hinge bent clearly and consistently enough.
    """
    out: dict[int, Tensor] = {}
    for (a, b, c), axis in HINGES.items():
        if not (valid[a] and valid[b] and valid[c]):
            continue
        upper, lower = joints[:, b] - joints[:, a], joints[:, c] - joints[:, b]
        n = torch.linalg.cross(_unit(upper), _unit(lower))  # |n| = sin(bend)
        bend = _angle_deg(upper, lower)
        use = (bend > HINGE_MIN_BEND_DEG) & (bend < 170.0)
        if float(n.norm(dim=-1)[use].sum()) < HINGE_MIN_EVIDENCE:
            continue
        found = {}
        for j, bone in ((a, upper), (b, lower)):
            local_n = (rot[:, j].transpose(-1, -2) @ n[..., None])[..., 0][use]
            mean = local_n.sum(0)
            if float(mean.norm() / local_n.norm(dim=-1).sum()) < HINGE_MIN_CONSISTENCY:
                break
            local_bone = (rot[:, j].transpose(-1, -2) @ bone[..., None])[..., 0].mean(0)
            # In the prior's bone frame: keep its swing, turn it about the bone until the hinge
            # axis lies where the T-pose puts it.
            d = _unit(prior[j].T @ local_bone)
            h = prior[j].T @ mean
            h0 = torch.tensor(axis, dtype=rot.dtype)
            h, h0 = h - (h @ d) * d, h0 - (h0 @ d) * d
            if float(h @ h0) < 0:  # the sense from the prior (see the docstring)
                h = -h
            angle = torch.atan2(d @ torch.linalg.cross(h0, h), h0 @ h)
            found[j] = prior[j] @ axis_angle_to_matrix(d * angle)
        else:
            out.update(found)
    return out


def _axis_snap(v: Tensor) -> Tensor:
    """The signed coordinate axis nearest to ``v``."""
    out = torch.zeros_like(v)
    k = int(v.abs().argmax())
    out[k] = math.copysign(1.0, float(v[k]))
    return out


def rest_is_body_pose(joints: Float[Tensor, "joints 3"], valid: Bool[Tensor, " joints"]) -> Tensor | None:
    """The body frame of a rig's rest configuration, or None when the rest is no body pose.

    A body pose here: the trunk (pelvis -> neck) within 30 degrees of a coordinate axis, the
    hips level to it within 30 degrees and along an axis, both legs within 45 degrees of
    straight down and both arms within 100 degrees of the shoulder line (T, A or N pose).
    The frame returned is axis-aligned: rigs build their rest facing along an axis, and a
    slightly tilted trunk or uneven hips are the rig's build, not a pose.
    """
    trunk = joints[J["neck"]] - joints[J["pelvis"]]
    up = _axis_snap(trunk)
    left = joints[J["left_hip"]] - joints[J["right_hip"]]
    if _angle_deg(trunk, up) > 30 or abs(float(_unit(left) @ up)) > math.sin(math.radians(30)):
        return None
    left_axis = _axis_snap(left - (left @ up) * up)
    if _angle_deg(left, left_axis) > 30:
        return None
    body = torch.stack([left_axis, up, torch.linalg.cross(left_axis, up)], dim=-1)
    frames = tpose_frames(joints, body, valid)
    for j, (child, ideal) in LIMB_BONES.items():
        if not (valid[child] and valid[j]):
            continue
        parent = frames[PARENTS[j]]
        local = parent.T @ (joints[child] - joints[j])
        limit = 45.0 if j in LEG_JOINTS else 100.0
        if _angle_deg(local, torch.tensor(ideal, dtype=joints.dtype)) > limit:
            return None
    return body


def calibration_frame(joints: Float[Tensor, "time joints 3"]) -> tuple[int, float]:
    """The frame closest to a standing T- or N-pose (world Y up), and its distance from one.

    Distance, degrees: trunk from vertical, every leg bone from straight down, elbows from
    straight, upper arms out of the frontal plane (a T, A or N pose keeps them in it).
    """
    up = torch.tensor([0.0, 1.0, 0.0], dtype=joints.dtype)
    cost = _angle_deg(joints[:, J["neck"]] - joints[:, J["pelvis"]], up)
    left = joints[:, J["left_hip"]] - joints[:, J["right_hip"]]
    forward = _unit(torch.linalg.cross(left, up.expand_as(left)))
    for j in sorted(LEG_JOINTS):
        cost = cost + _angle_deg(joints[:, LIMB_BONES[j][0]] - joints[:, j], -up)
    for side in ("left", "right"):
        s, e, w = (J[f"{side}_{b}"] for b in ("shoulder", "elbow", "wrist"))
        upper, fore = joints[:, e] - joints[:, s], joints[:, w] - joints[:, e]
        cost = cost + _angle_deg(upper, fore)
        cost = cost + torch.rad2deg(torch.asin((_unit(upper) * forward).sum(-1).abs().clamp(max=1.0)))
    k = int(cost.argmin())
    return k, float(cost[k])


#: Collars (their shoulder) and the chain that says whether the arm hangs: (collar, shoulder, elbow).
COLLAR_ARMS = tuple((J[f"{s}_collar"], J[f"{s}_shoulder"], J[f"{s}_elbow"]) for s in ("left", "right"))
#: An upper arm within this of straight down (in the spine3 frame) hangs, degrees; a clip with
#: too few such frames (an arm holding something all along) takes those within the second ...
ARMS_DOWN_DEG = (35.0, 60.0)
#: ... and a collar is re-based when at least this many frames of the clip are within one.
ARMS_DOWN_MIN_FRAMES = 30


def arms_down_collars(
    glob: Float[Tensor, "time joints 3 3"],
    joints: Float[Tensor, "time joints 3"],
    valid: Bool[Tensor, " joints"],
) -> dict[int, Tensor]:
    """Per collar, the turn ``X`` of its bone frame (right-multiplied: ``Q' = Q X``) that makes its
    median local rotation over the clip's arms-down frames the identity.

    ``glob``: the clip's SMPL-24 world bone frames as found so far; ``joints``: its joint positions
    (metres, Y up). An arm hangs where its upper arm (shoulder -> elbow) is within the first
    angle of :data:`ARMS_DOWN_DEG` of straight down in the spine3 frame (the second where fewer
    than :data:`ARMS_DOWN_MIN_FRAMES` frames are within the first); a collar without that
    many frames within either, or with a joint the source lacks, is left as it is. Frames
    with a non-finite rotation or position are not counted. (The count is of frames, not
    seconds: at 120 fps a quarter second is enough.)
    """
    out = {}
    spine3 = glob[:, J["spine3"]]
    down = torch.tensor([0.0, -1.0, 0.0], dtype=glob.dtype, device=glob.device)
    for collar, shoulder, elbow in COLLAR_ARMS:
        if not (valid[collar] and valid[shoulder] and valid[elbow]):
            continue
        local = spine3.transpose(-1, -2) @ glob[:, collar]
        upper = torch.einsum("tji,tj->ti", spine3, joints[:, elbow] - joints[:, shoulder])
        finite = torch.isfinite(local).flatten(-2).all(-1) & torch.isfinite(upper).all(-1)
        angle = _angle_deg(upper, down.expand_as(upper))
        hangs = next((a for a in ((angle <= limit) & finite for limit in ARMS_DOWN_DEG)
                      if int(a.sum()) >= ARMS_DOWN_MIN_FRAMES), None)
        if hangs is None:
            continue
        out[collar] = rotation_median(local[hangs]).transpose(-1, -2)
    return out

