"""Writes one world motion on differently built BVH skeletons (tests only).

The rigs differ in everything a BVH file lets a rig differ in: joint names (four built-in maps
and one registered here), rest pose (T-pose, A-pose, arms hanging with the collars lowered,
a T-pose turned to face +X, every bone
along its own +X with random twists as Bandai-Namco's and ACCAD's male rigs do), extra joints
(a fixed lumbar joint, a spine joint between the SMPL ones, a rig root on the floor, twist bones
that split a segment's twist, buttock joints), position channels on every joint, channel
orders, units (cm, mm, m), up axis (Y, Z) and frame rate (60, 120 fps). Every rig joint sits
on a point of one body and turns with one of its segments, so each file holds the same world
motion exactly (test_rig_independence checks the writer itself).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from diffcap.body import Skeleton, forward_kinematics, global_to_local
from diffcap.body.motion import MotionSequence
from diffcap.body.retarget import UP_TO_Y, _sided, register_joint_map
from diffcap.body.skeleton import SMPL_NEUTRAL_OFFSETS
from diffcap.data.procedural import procedural_walk
from diffcap.geometry import axis_angle_to_matrix, matrix_slerp, rotation_between
from diffcap.indices import JOINT_INDEX, PARENTS
from diffcap.io.bvh import BvhJoint, BvhMotion, write_bvh
from diffcap.io.export import export_bvh

J = JOINT_INDEX
SIDES = (("left", "L", 1.0), ("right", "R", -1.0))


def make_body() -> Skeleton:
    """A left-right symmetric body with straight limbs along the T-pose axes and an SMPL-like
    trunk: the pelvis -> spine1 bone leans back, the head joint sits forward of the neck, and
    spine3 halfway between spine2 and the neck (where the built-in maps anchor it)."""
    off = torch.tensor(SMPL_NEUTRAL_OFFSETS, dtype=torch.float64)
    for _, _, s in SIDES:
        k = 0 if s > 0 else 1
        off[J["left_hip"] + k] = torch.tensor([0.06 * s, -0.085, -0.012])
        off[J["left_knee"] + k] = torch.tensor([0.0, -0.38, 0.0])
        off[J["left_ankle"] + k] = torch.tensor([0.0, -0.40, 0.0])
        off[J["left_foot"] + k] = torch.tensor([0.03 * s, -0.06, 0.125])
        off[J["left_collar"] + k] = torch.tensor([0.075 * s, 0.04, -0.02])
        off[J["left_shoulder"] + k] = torch.tensor([0.12 * s, 0.045, -0.019])
        off[J["left_elbow"] + k] = torch.tensor([0.26 * s, 0.0, 0.0])
        off[J["left_wrist"] + k] = torch.tensor([0.25 * s, 0.0, 0.0])
        off[J["left_hand"] + k] = torch.tensor([0.085 * s, 0.0, 0.0])
    off[J["spine3"]] = off[J["neck"]] = torch.tensor([0.0, 0.133, -0.004])
    return Skeleton(off.float())


BODY = make_body()


def source_motion(seconds: float = 2.5, seed: int = 3, spine1_still: bool = False) -> MotionSequence:
    """Half a second of T-pose, half a second turning into a procedural walk, then the walk
    (60 fps, world Y up); spine3 never turns, since three of the rigs have no joint there."""
    walk = procedural_walk(seconds=seconds, seed=seed, skeleton=BODY, gestures=True)
    rot = walk.local_rot.double()
    if spine1_still:
        rot[:, J["spine1"]] = torch.eye(3, dtype=rot.dtype)
    assert torch.allclose(rot[:, J["spine3"]], torch.eye(3, dtype=rot.dtype))
    tpose = torch.eye(3, dtype=rot.dtype).expand(30, 24, 3, 3).clone()
    tpose[:, 0] = rot[0, 0]
    w = torch.linspace(0, 1, 32, dtype=rot.dtype)[1:-1, None].expand(30, 24)
    blend = matrix_slerp(tpose[:1].expand(30, 24, 3, 3), rot[:1].expand(30, 24, 3, 3), w)
    local = torch.cat([tpose, blend, rot])
    trans = torch.cat([walk.trans[:1].expand(60, 3), walk.trans]).double()
    return MotionSequence(local.float(), trans.float(), BODY, 60.0, name="rig_test")


@dataclass
class RigJoint:
    name: str
    parent: str | None
    at: str | tuple[str, tuple[float, float, float]]
    """An SMPL joint's place, or (SMPL joint, offset from it in the T-pose, metres)."""
    seg: int
    """The SMPL segment the joint rides on and turns with."""
    twist: float = 0.0
    """Amplitude (rad) of a twist about the segment's bone that this joint does not carry
    (a twist bone further down carries it)."""
    end: bool = False
    six: bool = False
    """Position channels on this joint too (Bandai-Namco puts six on every joint)."""


@dataclass
class Rig:
    joints: list[RigJoint]
    rest: dict[int, torch.Tensor] = field(default_factory=dict)
    """World orientation of SMPL segments in the rig's rest configuration (default identity:
    the T-pose); a segment not given takes its parent's."""
    up: str = "y"
    unit: float = 100.0
    """File units per metre."""
    fps: float = 60.0
    order: str = "ZXY"
    root_order: str | None = None
    root_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)


def euler_deg(R: torch.Tensor, order: str) -> torch.Tensor:
    """Angles (degrees) with R = R_a(x) R_b(y) R_c(z) for ``order`` "abc" (BVH's intrinsic order)."""
    i, j, k = ("XYZ".index(a) for a in order)
    s = 1.0 if (j - i) % 3 == 1 else -1.0  # cyclic orders (XYZ, YZX, ZXY) or not
    b = torch.asin((s * R[..., i, k]).clamp(-1.0, 1.0))
    a = torch.atan2(-s * R[..., j, k], R[..., k, k])
    c = torch.atan2(-s * R[..., i, j], R[..., i, i])
    return torch.rad2deg(torch.stack([a, b, c], dim=-1))


def _point(at, tpose: torch.Tensor) -> torch.Tensor:
    if isinstance(at, str):
        return tpose[J[at]]
    return tpose[J[at[0]]] + torch.tensor(at[1], dtype=tpose.dtype)


def _bone_axis(seg: int, tpose: torch.Tensor) -> torch.Tensor:
    kids = [c for c in range(24) if PARENTS[c] == seg]
    d = tpose[kids[0]] - tpose[seg] if kids else tpose[seg] - tpose[PARENTS[seg]]
    return d / d.norm()


def write_rig(rig: Rig, seq: MotionSequence, path) -> torch.Tensor:
    """Write ``seq`` on ``rig`` as BVH; returns the rig joints' world positions (F, K, 3), m."""
    seq = seq.resample(rig.fps)
    G, X = forward_kinematics(seq.local_rot.double(), BODY.offsets.double(), seq.trans.double())
    tpose = BODY.rest_joints().double()
    P = torch.eye(3, dtype=torch.float64).repeat(24, 1, 1)
    ridden = {k.seg for k in rig.joints}
    for j in range(24):
        # A segment no rig joint rides on cannot hold a pose of its own in the rest either.
        own = rig.rest.get(j) if j in ridden else None
        P[j] = own if own is not None else (P[PARENTS[j]] if j else torch.eye(3, dtype=torch.float64))
    X_rest = forward_kinematics(global_to_local(P), BODY.offsets.double())[1]
    C = UP_TO_Y[rig.up]
    t = torch.arange(len(seq), dtype=torch.float64) / rig.fps
    names = [k.name for k in rig.joints]
    pos, pos_rest, W = [], [], []
    for k in rig.joints:
        q = _point(k.at, tpose) - tpose[k.seg]
        pos.append(X[:, k.seg] + G[:, k.seg] @ q)
        pos_rest.append(X_rest[k.seg] + P[k.seg] @ q)
        tw = axis_angle_to_matrix(_bone_axis(k.seg, tpose)[None] * (k.twist * torch.sin(2.2 * t))[:, None])
        W.append(C.T @ G[:, k.seg] @ tw @ P[k.seg].T @ C)  # the joint's frame in file axes
    joints, cols = [], []
    for k, Wk, pr in zip(rig.joints, W, pos_rest, strict=True):
        p = names.index(k.parent) if k.parent else -1
        offset = (rig.unit * (C.T @ (pr - (pos_rest[p] if p >= 0 else 0.0)))).numpy()
        if p < 0:
            offset = np.array(rig.root_offset, dtype=float)
        order = rig.root_order if (p < 0 and rig.root_order) else rig.order
        ch = [] if k.end else [f"{a}rotation" for a in order]
        if p < 0 or k.six:
            ch = ["Xposition", "Yposition", "Zposition"] + ch
        joints.append(BvhJoint(k.name, p, offset, ch, k.end))
        if k.end:
            continue
        if p < 0:
            cols.append(rig.unit * (pos[0] @ C).numpy())
        elif k.six:
            cols.append(np.repeat(offset[None], len(seq), 0))
        local = Wk if p < 0 else W[p].transpose(-1, -2) @ Wk
        cols.append(euler_deg(local, order).numpy())
    write_bvh(BvhMotion(joints, 1.0 / rig.fps, np.concatenate(cols, axis=1)), path)
    return torch.stack(pos, 1)


def _limbs(names: dict[str, str], side: str, s: str, arm_twist: float = 0.0) -> list[RigJoint]:
    """Arm and leg joints of one side; ``names`` maps SMPL joint -> rig name with {S}."""
    n = {k: v.replace("{S}", s) for k, v in names.items()}
    sj = lambda b: J[f"{side}_{b}"]  # noqa: E731
    out = [
        RigJoint(n["collar"], n["chest"], f"{side}_collar", sj("collar")),
        RigJoint(n["shoulder"], n["collar"], f"{side}_shoulder", sj("shoulder"), twist=arm_twist),
        RigJoint(n["elbow"], n["shoulder"], f"{side}_elbow", sj("elbow")),
        RigJoint(n["wrist"], n["elbow"], f"{side}_wrist", sj("wrist")),
        RigJoint(n["hip"], n["pelvis"], f"{side}_hip", sj("hip")),
        RigJoint(n["knee"], n["hip"], f"{side}_knee", sj("knee")),
        RigJoint(n["ankle"], n["knee"], f"{side}_ankle", sj("ankle")),
        RigJoint(n["foot"], n["ankle"], f"{side}_foot", sj("foot")),
    ]
    return out


def _a_pose(deg: float, turn: torch.Tensor | None = None) -> dict[int, torch.Tensor]:
    """Rest orientations: arms lowered ``deg`` in the frontal plane, all turned by ``turn``."""
    turn = torch.eye(3, dtype=torch.float64) if turn is None else turn
    rest = {0: turn}
    for side, _, s in SIDES:
        rest[J[f"{side}_shoulder"]] = turn @ axis_angle_to_matrix(
            torch.tensor([0.0, 0.0, -s * math.radians(deg)], dtype=torch.float64))
    return rest


def bandai_rig(along_x: bool = False, spine_at="spine1", head_at="head") -> Rig:
    """Bandai-Namco names, a rig root on the floor, six channels on every joint; ``along_x``
    builds its rest with every bone along the joint's own +X (randomly twisted about it)."""
    names = dict(chest="Chest", pelvis="Hips", collar="Shoulder_{S}", shoulder="UpperArm_{S}",
                 elbow="LowerArm_{S}", wrist="Hand_{S}", hip="UpperLeg_{S}", knee="LowerLeg_{S}",
                 ankle="Foot_{S}", foot="Toes_{S}")
    joints = [
        RigJoint("joint_Root", None, ("pelvis", (0.0, -0.9, 0.0)), 0, six=True),
        RigJoint("Hips", "joint_Root", "pelvis", 0, six=True),
        RigJoint("Spine", "Hips", spine_at, 3, six=True),
        RigJoint("Chest", "Spine", "spine2", 6, six=True),
        RigJoint("Neck", "Chest", "neck", 12, six=True),
        RigJoint("Head", "Neck", head_at, 15, six=True),
        RigJoint("Head_End", "Head", ("head", (0.0, 0.15, 0.0)), 15, end=True),
    ]
    for side, s, _ in SIDES:
        joints += [RigJoint(k.name, k.parent, k.at, k.seg, six=True) for k in _limbs(names, side, s)]
    rest: dict[int, torch.Tensor] = {}
    if along_x:
        gen = torch.Generator().manual_seed(7)
        tpose = BODY.rest_joints().double()
        for j in range(24):
            d = _bone_axis(j, tpose)
            twist = axis_angle_to_matrix(torch.tensor([1.0, 0, 0], dtype=torch.float64)
                                         * float(torch.rand((), generator=gen) * 2 * math.pi))
            rest[j] = twist @ rotation_between(d, torch.tensor([1.0, 0, 0], dtype=torch.float64))
    return Rig(joints, rest=rest)


def lowered_rig() -> Rig:
    """Bandai-Namco's names on a rest with the arms hanging and the collars lowered 25 degrees
    (a rig built in its actor's relaxed stance, as calibration frames are, not a T-pose)."""
    rig = bandai_rig()
    for _, _, s in SIDES:
        side = "left" if s > 0 else "right"
        down = lambda deg, s=s: axis_angle_to_matrix(torch.tensor([0.0, 0.0, -s * math.radians(deg)],  # noqa: E731
                                                                 dtype=torch.float64))
        rig.rest[J[f"{side}_collar"]] = down(25.0)
        rig.rest[J[f"{side}_shoulder"]] = down(85.0)
    return rig


def accad_rig() -> Rig:
    """ACCAD names (MotionBuilder, no fingers) with its fixed lumbar joint, a far-off root
    OFFSET, centimetres, and a T-pose rest turned to face +X."""
    names = dict(chest="Spine1", pelvis="Hips", collar="{S}Shoulder", shoulder="{S}Arm",
                 elbow="{S}ForeArm", wrist="{S}Hand", hip="{S}UpLeg", knee="{S}Leg", ankle="{S}Foot",
                 foot="{S}ToeBase")
    joints = [
        RigJoint("Hips", None, "pelvis", 0),
        RigJoint("ToSpine", "Hips", ("pelvis", (0.0, 0.014, -0.07)), 0),
        RigJoint("Spine", "ToSpine", "spine1", 3),
        RigJoint("Spine1", "Spine", "spine2", 6),
        RigJoint("Neck", "Spine1", "neck", 12),
        RigJoint("Head", "Neck", "head", 15),
        RigJoint("Head_End", "Head", ("head", (0.0, 0.16, 0.03)), 15, end=True),
    ]
    for side, s, _ in SIDES:
        joints += _limbs(names, side, "Left" if s == "L" else "Right")
    turn = axis_angle_to_matrix(torch.tensor([0.0, math.pi / 2, 0.0], dtype=torch.float64))
    return Rig(joints, rest={0: turn}, root_offset=(-147.8, 11.19, 83.27))


def daz_rig() -> Rig:
    """CMU-Daz names: the hip joint at thigh level, buttock joints, no toe joint (the foot's End
    Site), an A-pose rest (arms 40 degrees down), 120 fps, root channels Z Y X."""
    names = dict(chest="chest", pelvis="{S}Buttock", collar="{S}Collar", shoulder="{S}Shldr",
                 elbow="{S}ForeArm", wrist="{S}Hand", hip="{S}Thigh", knee="{S}Shin", ankle="{S}Foot",
                 foot="{S}Foot_End")
    tpose = BODY.rest_joints().double()
    below = tuple((tpose[J["pelvis"]] - tpose[J["spine1"]]).tolist())  # pelvis = hip-abdomen middle
    joints = [
        RigJoint("hip", None, ("pelvis", below), 0),
        RigJoint("abdomen", "hip", "spine1", 3),
        RigJoint("chest", "abdomen", "spine2", 6),
        RigJoint("neck", "chest", "neck", 12),
        RigJoint("head", "neck", "head", 15),
        RigJoint("head_End", "head", ("head", (0.0, 0.1, 0.02)), 15, end=True),
    ]
    for side, s, _ in SIDES:
        s = s.lower()
        joints.append(RigJoint(f"{s}Buttock", "hip", (f"{side}_hip", (0.0, 0.02, 0.01)), 0))
        limbs = _limbs(names, side, s)
        limbs[-1] = RigJoint(f"{s}Foot_End", f"{s}Foot", f"{side}_foot", J[f"{side}_ankle"], end=True)
        joints += limbs
        joints.append(RigJoint(f"{s}Mid1", f"{s}Hand", f"{side}_hand", J[f"{side}_wrist"]))
    return Rig(joints, rest=_a_pose(40.0), fps=120.0, root_order="ZYX")


ZUP_MAP = _sided({
    "pelvis": "Pelvis", "spine1": "Spine", "spine2": "Chest", "spine3": "UpperChest",
    "neck": "Neck", "head": "Head",
    "{side}_hip": "Thigh_{S}", "{side}_knee": "Calf_{S}", "{side}_ankle": "Foot_{S}",
    "{side}_foot": "Toe_{S}", "{side}_collar": "Clavicle_{S}",
    "{side}_shoulder": ("UpperArmTwist_{S}", "UpperArm_{S}", 1.0),
    "{side}_elbow": ("ForeArmTwist_{S}", "ForeArm_{S}", 1.0),
    "{side}_wrist": "Hand_{S}", "{side}_hand": "Finger_{S}",
}, "L", "R")  # fmt: skip


def zup_rig() -> Rig:
    """Z up, millimetres, channels X Y Z, an extra spine joint, and twist bones half-way along
    the upper arm and the forearm that carry part of the segment's twist."""
    names = dict(chest="UpperChest", pelvis="Pelvis", collar="Clavicle_{S}", shoulder="UpperArm_{S}",
                 elbow="ForeArm_{S}", wrist="Hand_{S}", hip="Thigh_{S}", knee="Calf_{S}",
                 ankle="Foot_{S}", foot="Toe_{S}")
    tpose = BODY.rest_joints().double()
    joints = [
        RigJoint("Pelvis", None, "pelvis", 0),
        RigJoint("Spine", "Pelvis", "spine1", 3),
        RigJoint("SpineMid", "Spine", ("spine1", tuple((0.5 * BODY.offsets[J["spine2"]]).tolist())), 3),
        RigJoint("Chest", "SpineMid", "spine2", 6),
        RigJoint("UpperChest", "Chest", "spine3", 9),
        RigJoint("Neck", "UpperChest", "neck", 12),
        RigJoint("Head", "Neck", "head", 15),
    ]
    for side, s, _ in SIDES:
        limbs = _limbs(names, side, s, arm_twist=0.5)
        for b, child in (("shoulder", "elbow"), ("elbow", "wrist")):
            i = next(i for i, k in enumerate(limbs) if k.at == f"{side}_{b}")
            mid = tuple((0.5 * (tpose[J[f"{side}_{child}"]] - tpose[J[f"{side}_{b}"]])).tolist())
            twist = RigJoint(limbs[i].name.replace("_", "Twist_"), limbs[i].name, (f"{side}_{b}", mid),
                             J[f"{side}_{b}"])
            limbs[i].twist = 0.5 if b == "shoulder" else -0.6
            limbs[i + 1].parent = twist.name
            limbs.insert(i + 1, twist)
        joints += limbs
        joints.append(RigJoint(f"Finger_{s}", f"Hand_{s}", f"{side}_hand", J[f"{side}_wrist"]))
    return Rig(joints, up="z", unit=1000.0, order="XYZ")


def all_rigs(tmp_path, motion: MotionSequence) -> dict[str, tuple]:
    """Write ``motion`` on every rig here and with the repo's own BVH writer (SMPL names):
    {name: (path, rig joint positions (F, K, 3) m or None, Rig or None)}."""
    register_joint_map("test_zup", ZUP_MAP)
    out = {}
    for name, rig in (("bandai", bandai_rig()), ("accad", accad_rig()), ("cmu_daz", daz_rig()),
                      ("test_zup", zup_rig()), ("bandai_along_x", bandai_rig(along_x=True)),
                      ("bandai_lowered", lowered_rig())):
        path = tmp_path / f"{name}.bvh"
        out[name] = (path, write_rig(rig, motion, path), rig)
    smpl = tmp_path / "smpl.bvh"
    export_bvh(smpl, motion.local_rot, motion.trans, BODY.offsets, motion.fps)
    out["smpl"] = (smpl, None, None)
    return out


