"""Retargeting a BVH skeleton onto SMPL-24 through joint-name maps.

Each SMPL joint is *anchored* on a source joint (or on a point part-way along a source bone,
or, when the source lacks it, on a default offset) and turns with that source joint (its
*driver*). A constant per-joint rotation ``Q_j`` (the SMPL bone frame in the driver's local
frame, a property of the rig) makes the SMPL frames follow SMPL's own convention (T-pose =
identity, facing +Z, left = +X): ``R_smpl = R_driver Q``. With a rest configuration (the
``"rest"`` rule) Q comes from the T-pose convention of :mod:`diffcap.body.bone_frames`, or from
the rig's frames measured over its clips (:mod:`diffcap.body.rig_frames`); without, from the
legacy per-clip rule (:func:`_frame0_corrections`). Because Q is constant and the rest offsets
are measured in the same frames, forward kinematics of the result reproduces the source joint
positions exactly wherever the source chain between two anchors is rigid.

A twist bone that carries part of a segment's twist is handled by anchoring on the joint but
driving with the twist bone below it, e.g. ``("UpperArmTwist_L", "UpperArm_L", 1.0)``.

Adding a skeleton: call :func:`register_joint_map` with a dict from every SMPL joint name to a
source joint name, to ``(driver, other, fraction)`` for the point ``fraction`` of the way from
source joint ``driver`` to source joint ``other`` that turns with ``driver``, or to ``None`` for
a joint the source lacks (it is then placed at the SMPL template offset, scaled to the subject,
and marked invalid). Or pass the same dict as JSON with ``diffcap synth --joint-map FILE``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import torch

from diffcap.body.bone_frames import (
    arms_down_collars,
    body_frame,
    calibration_frame,
    hinge_frames,
    rest_is_body_pose,
    tpose_frames,
)
from diffcap.body.skeleton import SMPL_NEUTRAL_OFFSETS, Skeleton, children_of, global_to_local
from diffcap.errors import InputError
from diffcap.indices import JOINT_INDEX, JOINT_NAMES, NUM_JOINTS, PARENTS

Anchor = str | tuple[str, str, float] | None
JointMap = dict[str, Anchor]


def _sided(template: dict[str, Anchor], left: str, right: str) -> JointMap:
    """Expand ``{side}`` in a template into the left and right SMPL joints."""
    out: JointMap = {}
    for k, v in template.items():
        if "{side}" not in k:
            out[k] = v
            continue
        for smpl_side, src_side in (("left", left), ("right", right)):
            def fill(s: str, src_side: str = src_side) -> str:
                return s.replace("{S}", src_side)
            if isinstance(v, tuple):
                vv: Anchor = (fill(v[0]), fill(v[1]), v[2])
            elif isinstance(v, str):
                vv = fill(v)
            else:
                vv = None
            out[k.replace("{side}", smpl_side)] = vv
    return out


JOINT_MAPS: dict[str, JointMap] = {
    # Bandai-Namco Research Motiondataset 1 and 2.
    "bandai": _sided({
        "pelvis": "Hips", "spine1": "Spine", "spine2": "Chest", "spine3": ("Chest", "Neck", 0.5),
        "neck": "Neck", "head": "Head",
        "{side}_hip": "UpperLeg_{S}", "{side}_knee": "LowerLeg_{S}", "{side}_ankle": "Foot_{S}",
        "{side}_foot": "Toes_{S}", "{side}_collar": "Shoulder_{S}", "{side}_shoulder": "UpperArm_{S}",
        "{side}_elbow": "LowerArm_{S}", "{side}_wrist": "Hand_{S}", "{side}_hand": None,
    }, "L", "R"),
    # CMU converted onto the iClone CC_Base rig (the shared cmu-iclone set).
    "cc_base": _sided({
        "pelvis": "CC_Base_Pelvis", "spine1": "CC_Base_Waist", "spine2": "CC_Base_Spine01",
        "spine3": "CC_Base_Spine02", "head": "CC_Base_Head",
        # The neck sits at NeckTwist01 but turns with NeckTwist02, which carries the head.
        "neck": ("CC_Base_NeckTwist02", "CC_Base_NeckTwist01", 1.0),
        "{side}_hip": "CC_Base_{S}_Thigh", "{side}_knee": "CC_Base_{S}_Calf",
        "{side}_ankle": "CC_Base_{S}_Foot", "{side}_foot": "CC_Base_{S}_ToeBase",
        "{side}_collar": "CC_Base_{S}_Clavicle", "{side}_shoulder": "CC_Base_{S}_Upperarm",
        "{side}_elbow": "CC_Base_{S}_Forearm", "{side}_wrist": "CC_Base_{S}_Hand",
        "{side}_hand": "CC_Base_{S}_Mid1",
    }, "L", "R"),
    # The usual CMU BVH conversion (MotionBuilder naming).
    "cmu_motionbuilder": _sided({
        "pelvis": "Hips", "spine1": "Spine", "spine2": "Spine1", "spine3": ("Spine1", "Neck", 0.5),
        "neck": "Neck", "head": "Head",
        "{side}_hip": "{S}UpLeg", "{side}_knee": "{S}Leg", "{side}_ankle": "{S}Foot",
        "{side}_foot": "{S}ToeBase", "{side}_collar": "{S}Shoulder", "{side}_shoulder": "{S}Arm",
        "{side}_elbow": "{S}ForeArm", "{side}_wrist": "{S}Hand", "{side}_hand": "{S}HandIndex1",
    }, "Left", "Right"),
    # ACCAD (MotionBuilder naming without finger joints; ToSpine, a lumbar joint that never
    # turns, is passed over: the SMPL spine starts at Spine, about as high above the hips).
    "accad": _sided({
        "pelvis": "Hips", "spine1": "Spine", "spine2": "Spine1", "spine3": ("Spine1", "Neck", 0.5),
        "neck": "Neck", "head": "Head",
        "{side}_hip": "{S}UpLeg", "{side}_knee": "{S}Leg", "{side}_ankle": "{S}Foot",
        "{side}_foot": "{S}ToeBase", "{side}_collar": "{S}Shoulder", "{side}_shoulder": "{S}Arm",
        "{side}_elbow": "{S}ForeArm", "{side}_wrist": "{S}Hand", "{side}_hand": None,
    }, "Left", "Right"),
    # CMU on the Daz gen3/gen4 rig (cgspeed's Daz-friendly release). The rig's hip joint sits at
    # the level of the thighs; the SMPL pelvis is put halfway up to the abdomen (about 8 cm above
    # the thighs, as on SMPL). The rig has no toe joint: the foot's End Site is the toe.
    "cmu_daz": _sided({
        "pelvis": ("hip", "abdomen", 0.5), "spine1": "abdomen", "spine2": "chest",
        "spine3": ("chest", "neck", 0.5), "neck": "neck", "head": "head",
        "{side}_hip": "{S}Thigh", "{side}_knee": "{S}Shin", "{side}_ankle": "{S}Foot",
        "{side}_foot": "{S}Foot_End", "{side}_collar": "{S}Collar", "{side}_shoulder": "{S}Shldr",
        "{side}_elbow": "{S}ForeArm", "{side}_wrist": "{S}Hand", "{side}_hand": "{S}Mid1",
    }, "l", "r"),
    # Mixamo (the "mixamorig:" namespace is stripped before matching).
    "mixamo": _sided({
        "pelvis": "Hips", "spine1": "Spine", "spine2": "Spine1", "spine3": "Spine2",
        "neck": "Neck", "head": "Head",
        "{side}_hip": "{S}UpLeg", "{side}_knee": "{S}Leg", "{side}_ankle": "{S}Foot",
        "{side}_foot": "{S}ToeBase", "{side}_collar": "{S}Shoulder", "{side}_shoulder": "{S}Arm",
        "{side}_elbow": "{S}ForeArm", "{side}_wrist": "{S}Hand", "{side}_hand": "{S}HandMiddle1",
    }, "Left", "Right"),
    # Our own BVH export (diffcap capture --out X.bvh): SMPL-24 names.
    "smpl": {n: n for n in JOINT_NAMES},
    # Ubisoft LAFAN1.
    "lafan1": _sided({
        "pelvis": "Hips", "spine1": "Spine", "spine2": "Spine1", "spine3": "Spine2",
        "neck": "Neck", "head": "Head",
        "{side}_hip": "{S}UpLeg", "{side}_knee": "{S}Leg", "{side}_ankle": "{S}Foot",
        "{side}_foot": "{S}Toe", "{side}_collar": "{S}Shoulder", "{side}_shoulder": "{S}Arm",
        "{side}_elbow": "{S}ForeArm", "{side}_wrist": "{S}Hand", "{side}_hand": None,
    }, "Left", "Right"),
}  # fmt: skip


def register_joint_map(name: str, mapping: JointMap) -> None:
    """Add a skeleton naming; ``mapping`` must name every SMPL-24 joint (see module docstring)."""
    missing = [j for j in JOINT_NAMES if j not in mapping]
    if missing:
        raise ValueError(f"joint map {name!r} lacks SMPL joints {missing}")
    JOINT_MAPS[name] = {k: (tuple(v) if isinstance(v, list) else v) for k, v in mapping.items()}


def strip_namespace(name: str) -> str:
    return re.sub(r"^.*[:|]", "", name)


def _anchor_names(a: Anchor) -> list[str]:
    if a is None:
        return []
    return [a] if isinstance(a, str) else [a[0], a[1]]


def detect_joint_map(source_names: list[str], where: str = "<bvh>") -> str:
    """The first registered map whose source joints all exist in the file."""
    have = {strip_namespace(n) for n in source_names}
    best, best_missing = None, None
    for key, mp in JOINT_MAPS.items():
        missing = sorted({n for a in mp.values() for n in _anchor_names(a)} - have)
        if not missing:
            return key
        if best_missing is None or len(missing) < len(best_missing):
            best, best_missing = key, missing
    raise InputError(
        where,
        f"skeleton matches no known joint map (closest {best!r} lacks {best_missing}); "
        "give one with --joint-map (see diffcap.body.retarget)",
    )


#: Y-up conversions: rotation taking the source's up axis onto +Y (right-handed).
UP_TO_Y = {
    "y": torch.eye(3, dtype=torch.float64),
    "z": torch.tensor([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]], dtype=torch.float64),
}


@dataclass
class Retargeted:
    local_rot: torch.Tensor  # (F, 24, 3, 3) world-frame root, float64
    trans: torch.Tensor  # (F, 3) metres, world
    skeleton: Skeleton
    joint_valid: torch.Tensor  # (24,) bool
    source_joints: torch.Tensor  # (F, 24, 3) anchor positions from the source FK, metres, world
    map_name: str
    #: Where the bone frames were fixed: "frame0" (the legacy rule), "rig table" (the rig's
    #: measured frames), "rest" (the rig's rest configuration) or "frame K" (the clip's
    #: calibration frame K, at the source's frame rate), with " + hinges" when limbs took their
    #: twist from the elbows and knees.
    reference: str = "frame0"


def _frame_from(v1: torch.Tensor, v2: torch.Tensor) -> torch.Tensor:
    """Orthonormal frame (columns) with first axis along v1, second in the v1-v2 plane."""
    e1 = v1 / v1.norm()
    e2 = v2 - (v2 @ e1) * e1
    if e2.norm() < 1e-6:
        raise ValueError("degenerate reference directions")
    e2 = e2 / e2.norm()
    return torch.stack([e1, e2, torch.linalg.cross(e1, e2)], dim=-1)


def _frame0_corrections(
    R_ref: torch.Tensor, pos_ref: torch.Tensor, valid: torch.Tensor, where: str
) -> torch.Tensor:
    """The legacy per-clip rule (what the shipped model was trained with): ``T`` (24, 3, 3).

    Each bone's direction in the reference frame (the clip's first) is turned onto the SMPL
    template's, the twist fixed by the body's forward axis in that frame. The pelvis "bone" is
    pelvis -> spine1 and the head's is neck -> head, so both tilt with where a rig puts those
    joints; :func:`diffcap.body.bone_frames.tpose_frames` replaces this for ``"rest"``.
    """
    J = JOINT_INDEX
    tmpl = torch.tensor(SMPL_NEUTRAL_OFFSETS, dtype=R_ref.dtype)
    kids = children_of()
    main_child = {j: (kids[j][0] if kids[j] else None) for j in range(NUM_JOINTS)}
    main_child[0], main_child[9] = 3, 12  # pelvis -> spine1, spine3 -> neck
    up_w = torch.tensor([0.0, 1, 0], dtype=R_ref.dtype)
    lateral = pos_ref[J["left_hip"]] - pos_ref[J["right_hip"]]
    lateral = lateral - (lateral @ up_w) * up_w
    forward = torch.linalg.cross(lateral, up_w)
    if forward.norm() < 1e-6:
        raise InputError(where, "cannot find the body's facing (hips and spine are parallel)")
    forward, lateral = forward / forward.norm(), lateral / lateral.norm()
    ez, ex = torch.tensor([0.0, 0, 1], dtype=R_ref.dtype), torch.tensor([1.0, 0, 0], dtype=R_ref.dtype)
    T = torch.zeros(NUM_JOINTS, 3, 3, dtype=R_ref.dtype)
    for j in range(NUM_JOINTS):
        if not valid[j]:  # a joint the source lacks turns with its parent (identity local rotation)
            T[j] = T[PARENTS[j]]
            continue
        c = main_child[j]
        if c is not None and valid[c]:
            w1, c1 = pos_ref[c] - pos_ref[j], tmpl[c]
        else:
            w1, c1 = pos_ref[j] - pos_ref[PARENTS[j]], tmpl[j]
        if w1.norm() < 1e-4:  # zero-length source bone: use the parent's bone
            w1, c1 = pos_ref[j] - pos_ref[PARENTS[j]], tmpl[j]
        c1 = c1 / c1.norm()
        w2, c2 = (lateral, ex) if abs(float(c1[2])) > 0.7 else (forward, ez)
        Rb = R_ref[j]
        T[j] = _frame_from(c1, c2) @ _frame_from(Rb.T @ w1, Rb.T @ w2).T
    return T


def _anchored(names, glob_rot, glob_pos, joint_map, scale, up, where):
    """The map's key, Y-up source rotations (F, J, 3, 3), anchor positions (F, 24, 3) in metres,
    each SMPL joint's driver, which joints the source has, and the anchor function."""
    names = [strip_namespace(n) for n in names]
    key = joint_map or detect_joint_map(names, where)
    mp = JOINT_MAPS[key]
    C = UP_TO_Y[up].to(glob_rot)
    R_src = C @ glob_rot
    P_src = scale * (glob_pos @ C.T)
    idx = {n: i for i, n in enumerate(names)}

    drivers = torch.zeros(NUM_JOINTS, dtype=torch.long)
    valid = torch.ones(NUM_JOINTS, dtype=torch.bool)

    def anchor_positions(P: torch.Tensor) -> torch.Tensor:
        out = torch.zeros(*P.shape[:-2], NUM_JOINTS, 3, dtype=P.dtype)
        for j, jn in enumerate(JOINT_NAMES):
            a = mp[jn]
            if isinstance(a, str):
                out[..., j, :] = P[..., idx[a], :]
            elif a is not None:
                out[..., j, :] = (1 - a[2]) * P[..., idx[a[0]], :] + a[2] * P[..., idx[a[1]], :]
        return out

    for j, jn in enumerate(JOINT_NAMES):
        a = mp[jn]
        if a is None:
            valid[j] = False
            drivers[j] = -1
        else:
            drivers[j] = idx[a if isinstance(a, str) else a[0]]
    # A joint the source lacks inherits its parent's driver (it moves rigidly with the parent).
    for j in range(NUM_JOINTS):
        if drivers[j] < 0:
            drivers[j] = drivers[PARENTS[j]]
    return key, R_src, anchor_positions(P_src), drivers, valid, anchor_positions


def _reference_frames(
    R_drv: torch.Tensor, pos: torch.Tensor, valid: torch.Tensor, pos_rest: torch.Tensor, C: torch.Tensor
) -> tuple[torch.Tensor, str, float]:
    """Q (24, 3, 3) of one clip by the T-pose convention (:mod:`diffcap.body.bone_frames`).

    Reference pose: the rig's rest when it is a body pose, else the clip's calibration frame.
    Upper arms, forearms, thighs and shins whose elbow or knee bends enough take their twist
    from the hinge instead (:func:`~diffcap.body.bone_frames.hinge_frames`), and their children
    follow them. ``R_drv`` (F, 24, 3, 3): each SMPL joint's driver's rotation (Y up); ``pos``
    (F, 24, 3) and ``pos_rest`` (24, 3): anchors in the clip and in the rest (metres, Y up);
    ``C``: the file-to-Y-up rotation. The collars are then re-based on the clip's arms-down
    frames (:func:`~diffcap.body.bone_frames.arms_down_collars`). Returns Q, where the reference
    was ("rest" or "frame K", "+ hinges" when any hinge counted, "+ arms-down collars" when a
    collar was re-based) and the calibration frame's distance from a T- or N-pose (degrees; 0
    for a rest).
    """
    body = rest_is_body_pose(pos_rest, valid)
    if body is not None:
        # In the rest configuration every global rotation is C (the identity in the file's axes).
        ref_pos, R_ref, reference, cost = pos_rest, C.expand(NUM_JOINTS, 3, 3), "rest", 0.0
    else:
        k, cost = calibration_frame(pos)
        up = torch.tensor([0.0, 1.0, 0.0], dtype=R_drv.dtype)
        ref_pos, R_ref, reference, body = pos[k], R_drv[k], f"frame {k}", body_frame(pos[k], up)
    prior = R_ref.transpose(-1, -2) @ tpose_frames(ref_pos, body, valid)
    hinges = hinge_frames(R_drv, pos, valid, prior)
    if hinges:
        reference += " + hinges"
    known = {j: R_ref[j] @ q for j, q in hinges.items()}
    Q = R_ref.transpose(-1, -2) @ tpose_frames(ref_pos, body, valid, known)
    collars = arms_down_collars(R_drv @ Q[None], pos, valid)
    for j, turn in collars.items():  # the collars' identity: arms down, whatever the reference
        Q[j] = Q[j] @ turn
    if collars:
        reference += " + arms-down collars"
    return Q, reference, cost


def calibrate_clip(
    names: list[str],
    glob_rot: torch.Tensor,
    glob_pos: torch.Tensor,
    rest_pos: torch.Tensor,
    *,
    joint_map: str | None = None,
    scale: float = 0.01,
    up: str = "y",
) -> tuple[torch.Tensor, float]:
    """One clip's estimate of its rig's bone frames, Q (24, 3, 3), as :func:`retarget` finds
    them without a table, and the calibration frame's distance from a T- or N-pose (degrees)."""
    _, R_src, pos, drivers, valid, anchor = _anchored(
        names, glob_rot, glob_pos, joint_map, scale, up, "<bvh>"
    )
    C = UP_TO_Y[up].to(glob_rot)
    pos_rest = anchor(scale * (rest_pos.to(R_src) @ C.T))
    Q, _, cost = _reference_frames(R_src[:, drivers], pos, valid, pos_rest, C)
    return Q, cost


def retarget(
    names: list[str],
    glob_rot: torch.Tensor,
    glob_pos: torch.Tensor,
    *,
    joint_map: str | None = None,
    scale: float = 0.01,
    up: str = "y",
    where: str = "<bvh>",
    rest_pos: torch.Tensor | None = None,
    rig_frames: torch.Tensor | None = None,
) -> Retargeted:
    """Map a source skeleton's global rotations (F, J, 3, 3) and positions (F, J, 3) onto SMPL-24.

    ``scale`` converts the source unit to metres (0.01 for centimetres); ``up`` is the source's
    up axis ("y" or "z"). Bone frames: without ``rest_pos``, the legacy per-clip rule
    (:func:`_frame0_corrections` on the first frame); with ``rest_pos`` (J, 3: the source joints
    with every rotation zero, file units and axes), the rig's measured frames ``rig_frames``
    when given (24, 3, 3: each SMPL bone frame in its driver's local frame,
    :mod:`diffcap.body.rig_frames`), else the T-pose convention on this clip
    (:func:`_reference_frames`). Returns SMPL-24 local rotations, pelvis translation, the
    subject's rest offsets (metres) and which joints the source has.
    """
    key, R_src, pos, drivers, valid, anchor_positions = _anchored(
        names, glob_rot, glob_pos, joint_map, scale, up, where
    )
    C = UP_TO_Y[up].to(glob_rot)
    # Q[j]: the SMPL bone frame of joint j in its driver's local frame (a property of the rig),
    # so that R_smpl = R_src[driver] Q.
    if rest_pos is None:
        Q = _frame0_corrections(R_src[0, drivers], pos[0], valid, where).transpose(-1, -2)
        reference = "frame0"
    elif rig_frames is not None:
        Q, reference = rig_frames.to(R_src), "rig table"
    else:
        pos_rest = anchor_positions(scale * (rest_pos.to(R_src) @ C.T))
        Q, reference, _ = _reference_frames(R_src[:, drivers], pos, valid, pos_rest, C)

    R_smpl = R_src[:, drivers] @ Q[None]
    tmpl = torch.tensor(SMPL_NEUTRAL_OFFSETS, dtype=R_src.dtype)
    offsets = torch.zeros(NUM_JOINTS, 3, dtype=R_src.dtype)
    for j in range(1, NUM_JOINTS):
        p = PARENTS[j]
        if valid[j]:
            offsets[j] = R_smpl[0, p].T @ (pos[0, j] - pos[0, p])
        else:
            # Scale the template offset to the subject by its parent bone's length.
            ratio = offsets[p].norm() / tmpl[p].norm().clamp_min(1e-6)
            offsets[j] = tmpl[j] * ratio
            pos[:, j] = pos[:, p] + (R_smpl[:, p] @ offsets[j])
    return Retargeted(
        local_rot=global_to_local(R_smpl),
        trans=pos[:, 0].clone(),
        skeleton=Skeleton(offsets.float()),
        joint_valid=valid,
        source_joints=pos,
        map_name=key,
        reference=reference,
    )
