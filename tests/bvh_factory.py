"""Builds BVH files in the layouts the readers must handle (tests only)."""

from __future__ import annotations

import numpy as np

from diffcap.io.bvh import BvhJoint, BvhMotion

# (name, parent name, offset in cm along the rig's own axes)
BANDAI_TREE = [
    ("joint_Root", None, (0, 0, 0)), ("Hips", "joint_Root", (0, 94, 0)),
    ("Spine", "Hips", (0, 15.7, 0)), ("Chest", "Spine", (0, 9.0, 0)),
    ("Neck", "Chest", (0, 16.4, 0)), ("Head", "Neck", (0, 6.5, 0)),
    ("Shoulder_L", "Chest", (5.0, 13.0, 0)), ("UpperArm_L", "Shoulder_L", (12, 0, 0)),
    ("LowerArm_L", "UpperArm_L", (24.3, 0, 0)), ("Hand_L", "LowerArm_L", (22.3, 0, 0)),
    ("Shoulder_R", "Chest", (-5.0, 13.0, 0)), ("UpperArm_R", "Shoulder_R", (-12, 0, 0)),
    ("LowerArm_R", "UpperArm_R", (-24.3, 0, 0)), ("Hand_R", "LowerArm_R", (-22.3, 0, 0)),
    ("UpperLeg_L", "Hips", (9, -6.5, 0)), ("LowerLeg_L", "UpperLeg_L", (0, -39, 0)),
    ("Foot_L", "LowerLeg_L", (0, -41, 0)), ("Toes_L", "Foot_L", (0, -6, 11.7)),
    ("UpperLeg_R", "Hips", (-9, -6.5, 0)), ("LowerLeg_R", "UpperLeg_R", (0, -39, 0)),
    ("Foot_R", "LowerLeg_R", (0, -41, 0)), ("Toes_R", "Foot_R", (0, -6, 11.7)),
]  # fmt: skip
END_SITES = {"Head": (0, 10, 0), "Hand_L": (0, 0, 0), "Hand_R": (0, 0, 0),
             "Toes_L": (0, 0, 5), "Toes_R": (0, 0, 5)}  # fmt: skip


def make_bvh(
    frames: int = 40,
    order: str = "ZXY",
    six_channels_everywhere: bool = True,
    z_up: bool = False,
    unit_scale: float = 1.0,
    seed: int = 0,
    max_angle_deg: float = 40.0,
) -> BvhMotion:
    """A Bandai-named skeleton with random smooth motion; optionally Z-up and rescaled."""
    rng = np.random.default_rng(seed)
    conv = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float) if z_up else np.eye(3)
    joints: list[BvhJoint] = []
    names: list[str] = []
    rot = ["Xrotation", "Yrotation", "Zrotation"]
    rot_ch = [rot["XYZ".index(a)] for a in order]
    for name, parent, off in BANDAI_TREE:
        p = names.index(parent) if parent else -1
        offset = conv @ np.array(off, float) * unit_scale
        pos6 = six_channels_everywhere or p < 0
        ch = (["Xposition", "Yposition", "Zposition"] if pos6 else []) + rot_ch
        joints.append(BvhJoint(name, p, offset, ch))
        names.append(name)
        if name in END_SITES:
            joints.append(BvhJoint(name + "_End", len(names) - 1,
                                   conv @ np.array(END_SITES[name], float) * unit_scale, [], True))
            names.append(name + "_End")
    t = np.linspace(0, 2 * np.pi, frames)
    cols = []
    for j in joints:
        if not j.channels:
            continue
        if "Xposition" in j.channels:
            if j.parent < 0:
                pos = np.stack([30 * np.sin(t), 2 * np.cos(3 * t), 50 * t], -1) * unit_scale
                pos = pos @ conv.T
            else:
                pos = np.repeat(j.offset[None], frames, 0)
            cols.append(pos)
        phase = rng.uniform(0, 2 * np.pi, 3)
        amp = rng.uniform(0, max_angle_deg, 3)
        cols.append(amp * np.sin(t[:, None] * rng.integers(1, 3, 3) + phase))
    return BvhMotion(joints, 1 / 30, np.concatenate(cols, axis=1))
