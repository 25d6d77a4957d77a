"""The 33 MediaPipe Pose landmarks as 3D world points on the SMPL-24 body.

As in the official synthesis, shoulders, elbows, wrists, hips, knees and ankles ARE the SMPL
joints (the detector's are trained to sit there); the other 21 points (face, hands, feet) are
fixed in the frame of the bone that carries them. The offsets below are for the SMPL neutral
body in its rest frames (+Y up, +Z forward, +X the subject's left) and scale with the subject.
These are where the landmarks really are; what a detector reports of them (its bias, drift and
faults) is :mod:`diffcap.sensors.detector`'s.
"""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor

from diffcap.indices import LANDMARK_JOINTS, MEDIAPIPE_INDEX, NUM_KPTS
from diffcap.sensors._body import body_scale, bone_points, offsets_from_pose

#: The keypoints' reference point (normalisation makes the others relative to it).
LEFT_HIP = MEDIAPIPE_INDEX["left_hip"]
#: Limb landmarks (shoulder/elbow/wrist, hip/knee/ankle of both sides), in MediaPipe order.
LIMB_LANDMARKS: tuple[int, ...] = tuple(sorted(LANDMARK_JOINTS))
#: The limbs as landmark triples: left arm, right arm, left leg, right leg.
LIMBS: tuple[tuple[int, int, int], ...] = ((11, 13, 15), (12, 14, 16), (23, 25, 27), (24, 26, 28))
FACE_LANDMARKS: tuple[int, ...] = tuple(range(11))
HAND_LANDMARKS: tuple[int, ...] = (17, 18, 19, 20, 21, 22)
FOOT_LANDMARKS: tuple[int, ...] = (29, 30, 31, 32)

_HEAD, _L_WRIST, _R_WRIST, _L_ANKLE, _R_ANKLE, _L_FOOT, _R_FOOT = 15, 20, 21, 7, 8, 10, 11

# Bone-fixed landmarks: (landmark, bone, offset in the bone frame in metres, neutral body).
# Face: the SMPL head joint sits at the skull base, about ear height; the eyes are ~9 cm above
# and ~9 cm in front of it. Hands: palms down, thumb forward in the rest T-pose; MediaPipe's
# pinky/index points are the first knuckles, its thumb the second thumb joint. Feet: the heel
# is behind and below the ankle at sole height, the foot index (toe tip) in front of the ball.
_LEFT_FIXED: tuple[tuple[int, int, tuple[float, float, float]], ...] = (
    (1, _HEAD, (0.017, 0.092, 0.095)),  # left_eye_inner
    (2, _HEAD, (0.032, 0.093, 0.090)),  # left_eye
    (3, _HEAD, (0.047, 0.092, 0.080)),  # left_eye_outer
    (7, _HEAD, (0.075, 0.070, 0.000)),  # left_ear
    (9, _HEAD, (0.024, 0.020, 0.095)),  # mouth_left
    (17, _L_WRIST, (0.075, -0.010, -0.035)),  # left_pinky
    (19, _L_WRIST, (0.090, -0.005, 0.025)),  # left_index
    (21, _L_WRIST, (0.045, -0.020, 0.050)),  # left_thumb
    (29, _L_ANKLE, (0.000, -0.070, -0.060)),  # left_heel
    (31, _L_FOOT, (0.000, -0.025, 0.070)),  # left_foot_index
)
_MIRROR = {_L_WRIST: _R_WRIST, _L_ANKLE: _R_ANKLE, _L_FOOT: _R_FOOT, _HEAD: _HEAD}
# Right-side twins: MediaPipe puts each right point right after its left one, except the face
# (right eye points are 4-6, right ear 8, mouth right 10).
_RIGHT_OF = {1: 4, 2: 5, 3: 6, 7: 8, 9: 10, 17: 18, 19: 20, 21: 22, 29: 30, 31: 32}


def _fixed_table() -> tuple[list[int], list[int], Float[Tensor, "points 3"]]:
    """Landmark ids, bones and neutral-body offsets of every bone-fixed landmark."""
    ids, bones, offs = [0], [_HEAD], [(0.0, 0.060, 0.110)]  # nose
    for lm, bone, (x, y, z) in _LEFT_FIXED:
        ids += [lm, _RIGHT_OF[lm]]
        bones += [bone, _MIRROR[bone]]
        offs += [(x, y, z), (-x, y, z)]  # mirror across the sagittal plane (x = left)
    return ids, bones, torch.tensor(offs)



def _foot_points() -> dict[int, Float[Tensor, " 3"]]:
    """The feet's landmarks (heel 29/30 in the ankle's frame, toe tip 31/32 in the foot joint's)
    and their neutral-body offsets (metres), each side's own (the table mirrored)."""
    ids, _, offs = _fixed_table()
    return {lm: offs[ids.index(lm)] for lm in FOOT_LANDMARKS}


#: Landmark -> its offset (metres, neutral body; scale with :func:`~diffcap.sensors._body.body_scale`)
#: in its bone's frame, for the four foot landmarks: the heels in the ankles' frames, the toe tips
#: in the foot joints' (the points the synthesis draws; :mod:`diffcap.inference.feet` fits them).
FOOT_POINTS: dict[int, Float[Tensor, " 3"]] = _foot_points()


def landmarks_from_body(
    global_rot: Float[Tensor, "time joints 3 3"],
    joints: Float[Tensor, "time joints 3"],
    vertex_positions: Float[Tensor, "time 33 3"] | None = None,
    replace_joints: bool = True,
) -> Float[Tensor, "time 33 3"]:
    """World positions (metres) of the 33 MediaPipe landmarks of a posed SMPL-24 body.

    ``vertex_positions`` (world, metres; e.g. SMPL mesh vertices chosen per landmark) replaces
    the bone-fixed estimate; the 12 limb landmarks are then still taken from the joints, as the
    official code does, unless ``replace_joints`` is False (pure pass-through).
    """
    if vertex_positions is not None:
        out = vertex_positions.clone()
        if not replace_joints:
            return out
    else:
        ids, bones, offs = _fixed_table()
        scale = body_scale(offsets_from_pose(global_rot, joints))
        out = joints.new_zeros(joints.shape[0], NUM_KPTS, 3)
        out[:, ids] = bone_points(global_rot, joints, bones, offs.to(joints) * scale)
    lm = list(LANDMARK_JOINTS)
    out[:, lm] = joints[:, [LANDMARK_JOINTS[i] for i in lm]].to(out)
    return out
