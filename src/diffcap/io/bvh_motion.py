"""BVH file -> :class:`MotionSequence` on SMPL-24 at 60 fps (units and up axis detected)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal, get_args

import torch

from diffcap.body.motion import MotionSequence
from diffcap.body.retarget import JOINT_MAPS, detect_joint_map, retarget, strip_namespace
from diffcap.body.rig_frames import bone_directions, find_rig
from diffcap.errors import InputError
from diffcap.indices import FPS
from diffcap.io.bvh import read_bvh

UNIT_TO_METRES = {"m": 1.0, "cm": 0.01, "mm": 0.001, "inch": 0.0254}


#: A frame is upright along an axis when head-minus-ankles is within this angle of it, degrees.
_UPRIGHT_DEG = 30.0


def _upright_axis(v: torch.Tensor) -> torch.Tensor:
    """Per row of head-minus-ankles vectors: 1 (Y), 2 (Z) where upright along +Y / +Z, else -1."""
    axis = v.abs().argmax(-1)
    along = v.gather(-1, axis[..., None])[..., 0]
    upright = (along > math.cos(math.radians(_UPRIGHT_DEG)) * v.norm(dim=-1)) & (axis > 0)
    return torch.where(upright, axis, torch.full_like(axis, -1))


def detect_up_and_unit(
    names: list[str], glob_pos: torch.Tensor, map_name: str, rest_pos: torch.Tensor | None = None
) -> tuple[str, float]:
    """Up axis ("y"/"z") and unit (metres per file unit) of a BVH motion (assumes an adult).

    Up: the axis, +Y or +Z, that the rig's rest configuration (``rest_pos``) stands along when
    it stands (a clip of someone lying along +Z is otherwise indistinguishable from standing);
    else the one along which the head is clearly above the ankles in most frames that have it
    clearly above them along either. Unit: from the body's size.
    """
    mp = JOINT_MAPS[map_name]
    idx = {strip_namespace(n): i for i, n in enumerate(names)}

    def at(j: str, pos: torch.Tensor = glob_pos) -> torch.Tensor:
        a = mp[j]
        return pos[..., idx[a if isinstance(a, str) else a[0]], :]

    def head_over_ankles(pos: torch.Tensor) -> torch.Tensor:
        return at("head", pos) - 0.5 * (at("left_ankle", pos) + at("right_ankle", pos))

    votes = _upright_axis(head_over_ankles(glob_pos))
    n_y, n_z = int((votes == 1).sum()), int((votes == 2).sum())
    rest_axis = int(_upright_axis(head_over_ankles(rest_pos))) if rest_pos is not None else -1
    if rest_axis > 0:
        axis = rest_axis
    elif n_y + n_z > 0:
        axis = 1 if n_y >= n_z else 2
    else:
        v = head_over_ankles(glob_pos).mean(0)
        raise ValueError(
            f"the head is never above the ankles along +Y or +Z, nor in the rest pose "
            f"(mean head-ankle {[round(float(x), 2) for x in v]}); give the up axis"
        )
    # Unit from the body's size, not its pose: ankle-knee-hip-pelvis bone lengths plus the pelvis
    # to head distance is about 1.5 m for an adult; take the unit that comes closest to that.
    chain = sum(
        (at(a) - at(b)).norm(dim=-1).mean()
        for a, b in (("left_ankle", "left_knee"), ("left_knee", "left_hip"), ("left_hip", "pelvis"),
                     ("pelvis", "head"))
    )
    unit = min(UNIT_TO_METRES.values(), key=lambda u: abs(math.log(float(chain) * u / 1.5)))
    return ("y" if axis == 1 else "z"), unit


#: How bone frames are fixed when retargeting (see :func:`diffcap.body.retarget.retarget`):
#: "rest", the SMPL T-pose convention of :mod:`diffcap.body.bone_frames` (the rig's measured
#: frames where :mod:`diffcap.body.rig_frames` has them, else the rig's rest when it is a body
#: pose, else the clip's calibration frame; limb twists from the elbows and knees): what a
#: T-pose-calibrated suit measures, the same on every rig. "frame0": the legacy rule, bone
#: directions against the SMPL template in the clip's first frame, which tilts the pelvis and
#: head frames with the rig's build (-50 to +30 degrees). The default is "rest" since session 7,
#: whose shipped model is the first trained on it; models and figures of sessions 1-6 were
#: made with "frame0" (``--twist-reference frame0`` reproduces them).
TWIST_REFERENCE = "rest"
TwistReference = Literal["frame0", "rest"]


def load_bvh(
    path: str | Path,
    *,
    joint_map: str | None = None,
    unit: str = "auto",
    up: str = "auto",
    fps: float = FPS,
    twist_reference: str | None = None,
) -> MotionSequence:
    """Read a BVH file and retarget it onto SMPL-24 (world Y up, metres), resampled to ``fps``."""
    twist = twist_reference or TWIST_REFERENCE
    if twist not in get_args(TwistReference):
        raise ValueError(f"twist_reference must be 'frame0' or 'rest', got {twist!r}")
    bvh = read_bvh(path)
    local = bvh.local_transforms()  # once: the globals, the rest pose and the rig's bones read it
    glob_rot, glob_pos = bvh.global_transforms(local)
    key = joint_map or detect_joint_map(bvh.names, str(path))
    try:
        rest = bvh.rest_positions(local)
        up_d, scale_d = detect_up_and_unit(bvh.names, glob_pos, key, rest)
        scale = scale_d if unit == "auto" else UNIT_TO_METRES[unit]
        up_axis = up_d if up == "auto" else up.lower()
        rig = None
        if twist == "rest":
            rig = find_rig([strip_namespace(n) for n in bvh.names],
                           bone_directions(local[1]), key)
        rt = retarget(bvh.names, glob_rot, glob_pos, joint_map=key, scale=scale, up=up_axis,
                      where=str(path), rest_pos=rest if twist == "rest" else None,
                      rig_frames=None if rig is None else rig.frames)
    except (KeyError, ValueError) as e:
        if isinstance(e, InputError):
            raise
        raise InputError(path, f"cannot retarget onto SMPL-24: {e}") from e
    seq = MotionSequence(
        local_rot=rt.local_rot.float(),
        trans=rt.trans.float(),
        skeleton=rt.skeleton,
        fps=1.0 / bvh.frame_time,
        name=Path(path).stem,
        joint_valid=rt.joint_valid,
        meta={"source": str(path), "format": "bvh", "joint_map": key, "unit_scale": scale,
              "up": up_axis, "source_fps": 1.0 / bvh.frame_time, "twist_reference": twist,
              "bone_frames_from": rt.reference + (f" {rig.name}" if rt.reference == "rig table" else "")},
    )
    return seq.resample(fps)
