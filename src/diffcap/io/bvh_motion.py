"""BVH file -> :class:`MotionSequence` on SMPL-24 at 60 fps (units and up axis detected)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal, get_args

import torch

from diffcap.body.motion import MotionSequence
from diffcap.body.retarget import JOINT_MAPS, detect_joint_map, retarget, strip_namespace
from diffcap.errors import InputError
from diffcap.indices import FPS
from diffcap.io.bvh import read_bvh

UNIT_TO_METRES = {"m": 1.0, "cm": 0.01, "mm": 0.001, "inch": 0.0254}


def detect_up_and_unit(names: list[str], glob_pos: torch.Tensor, map_name: str) -> tuple[str, float]:
    """Up axis ("y"/"z") from head-above-ankles, unit from the body's size (assumes an adult)."""
    mp = JOINT_MAPS[map_name]
    idx = {strip_namespace(n): i for i, n in enumerate(names)}

    def at(j: str) -> torch.Tensor:
        a = mp[j]
        return glob_pos[:, idx[a if isinstance(a, str) else a[0]]]

    v = (at("head") - 0.5 * (at("left_ankle") + at("right_ankle"))).mean(0)
    axis = int(v.abs().argmax())
    if axis == 0 or v[axis] < 0:
        raise ValueError(f"head is not above the ankles along +Y or +Z (mean head-ankle {v.tolist()})")
    # Unit from the body's size, not its pose: ankle-knee-hip-pelvis bone lengths plus the pelvis
    # to head distance is about 1.5 m for an adult; take the unit that comes closest to that.
    chain = sum(
        (at(a) - at(b)).norm(dim=-1).mean()
        for a, b in (("left_ankle", "left_knee"), ("left_knee", "left_hip"), ("left_hip", "pelvis"),
                     ("pelvis", "head"))
    )
    unit = min(UNIT_TO_METRES.values(), key=lambda u: abs(math.log(float(chain) * u / 1.5)))
    return ("y" if axis == 1 else "z"), unit


#: How bone twists are fixed when retargeting (see :func:`diffcap.body.retarget.retarget`):
#: "frame0" by the body's forward axis in the clip's first frame (what the shipped model was
#: trained with), "rest" by the rig's rest configuration (the same for every clip of a rig; the
#: next model will be trained with it). Changing it changes every bone frame the model sees.
TWIST_REFERENCE = "frame0"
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
    glob_rot, glob_pos = bvh.global_transforms()
    key = joint_map or detect_joint_map(bvh.names, str(path))
    try:
        up_d, scale_d = detect_up_and_unit(bvh.names, glob_pos, key)
        scale = scale_d if unit == "auto" else UNIT_TO_METRES[unit]
        up_axis = up_d if up == "auto" else up.lower()
        rt = retarget(bvh.names, glob_rot, glob_pos, joint_map=key, scale=scale, up=up_axis,
                      where=str(path), rest_pos=bvh.rest_positions() if twist == "rest" else None)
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
              "up": up_axis, "source_fps": 1.0 / bvh.frame_time, "twist_reference": twist},
    )
    return seq.resample(fps)
