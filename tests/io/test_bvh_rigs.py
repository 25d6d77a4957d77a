"""BVH reading of the new rigs: joint maps (ACCAD, CMU-Daz), up axis of clips that never stand,
files built by hand, and a rig's measured bone frames."""

import math

import numpy as np
import pytest
import torch

from bvh_factory import make_bvh
from diffcap.body.retarget import detect_joint_map
from diffcap.body.rig_frames import RigFrames, bone_directions
from diffcap.indices import JOINT_INDEX as J
from diffcap.io.bvh import BvhJoint, BvhMotion, format_bvh, parse_bvh, read_bvh, write_bvh
from diffcap.io.bvh_motion import detect_up_and_unit, load_bvh
from rig_factory import accad_rig, bandai_rig, daz_rig, source_motion, write_rig

ACCAD = ["Hips", "ToSpine", "Spine", "Spine1", "Neck", "Head"] + [
    f"{s}{b}" for s in ("Left", "Right")
    for b in ("Shoulder", "Arm", "ForeArm", "Hand", "UpLeg", "Leg", "Foot", "ToeBase")
]  # fmt: skip
DAZ = ["hip", "abdomen", "chest", "neck", "head", "leftEye", "rightEye"] + [
    f"{s}{b}" for s in "lr"
    for b in ("Collar", "Shldr", "ForeArm", "Hand", "Thumb1", "Mid1", "Buttock", "Thigh", "Shin", "Foot",
              "Foot_End")
]  # fmt: skip


def test_new_rigs_are_detected_by_their_names():
    assert detect_joint_map(ACCAD) == "accad"
    assert detect_joint_map(DAZ) == "cmu_daz"
    # MotionBuilder naming with finger joints stays the CMU MotionBuilder map.
    assert detect_joint_map(ACCAD + ["LeftHandIndex1", "RightHandIndex1"]) == "cmu_motionbuilder"


@pytest.mark.parametrize("rig", [accad_rig, daz_rig])
def test_new_rigs_reproduce_the_source_joints(rig, tmp_path):
    motion = source_motion(seconds=1.0)
    write_rig(rig(), motion, tmp_path / "m.bvh")
    seq = load_bvh(tmp_path / "m.bvh", twist_reference="frame0")  # positions do not depend on it
    assert seq.meta["unit_scale"] == 0.01 and seq.meta["up"] == "y" and len(seq) == len(motion)
    err = (seq.joints() - motion.joints())[:, :22].norm(dim=-1).max()
    assert err < 1e-3, float(err)


def test_a_clip_lying_along_z_keeps_the_rigs_y_up(tmp_path):
    """Someone lying along +Z looks like someone standing along Z; the rest decides."""
    motion = source_motion(seconds=1.0)
    lie = torch.tensor([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # +Y (head) onto +Z
    motion.local_rot[:, 0] = lie @ motion.local_rot[:, 0]
    motion.trans[:] = motion.trans @ lie.T
    write_rig(bandai_rig(), motion, tmp_path / "lie.bvh")
    m = read_bvh(tmp_path / "lie.bvh")
    _, pos = m.global_transforms()
    assert detect_up_and_unit(m.names, pos, "bandai", m.rest_positions()) == ("y", 0.01)
    with pytest.raises(ValueError, match="never above"):  # without the rest: no upright frame
        detect_up_and_unit(m.names, pos[:, :, [1, 0, 2]] * torch.tensor([1.0, 1, -1], dtype=pos.dtype),
                           "bandai")
    z_up = make_bvh(frames=10, z_up=True)
    _, zpos = z_up.global_transforms()
    assert detect_up_and_unit(z_up.names, zpos, "bandai", z_up.rest_positions())[0] == "z"


def test_format_writes_frames_in_hierarchy_order():
    # Joints listed root, hand, hips-child: the file lists them depth first; values follow.
    joints = [
        BvhJoint("root", -1, np.zeros(3), ["Xposition", "Yposition", "Zposition", "Zrotation"]),
        BvhJoint("a", 0, np.array([1.0, 0, 0]), ["Zrotation"]),
        BvhJoint("b", 0, np.array([0.0, 1, 0]), ["Zrotation"]),
        BvhJoint("a2", 1, np.array([1.0, 0, 0]), ["Zrotation"]),
    ]
    m = BvhMotion(joints, 0.1, np.array([[0.0, 0, 0, 10, 20, 30, 40]]))
    back = parse_bvh(format_bvh(m))
    assert back.names == ["root", "a", "a2", "b"]
    _, p0 = m.global_transforms()
    _, p1 = back.global_transforms()
    assert torch.allclose(p0[:, [0, 1, 3, 2]], p1, atol=1e-6)


def test_rest_positions_follow_position_channels():
    m = make_bvh(frames=3)  # six channels on every joint
    ji = m.index("LowerArm_L")
    col = sum(len(j.channels) for j in m.joints[:ji])
    m.channels[:, col] = 50.0  # the elbow 50 units out along the parent's x
    rest = m.rest_positions()
    assert float(rest[ji, 0] - rest[m.index("UpperArm_L"), 0]) == 50.0


def test_a_rig_in_the_table_gets_its_measured_frames(tmp_path, monkeypatch):
    """Every clip of a rig whose rest is no body pose gets the table's frames when it has them."""
    import diffcap.io.bvh_motion as bvh_motion

    motion = source_motion(seconds=1.0)
    write_rig(bandai_rig(along_x=True), motion, tmp_path / "x.bvh")
    m = read_bvh(tmp_path / "x.bvh")
    own = load_bvh(tmp_path / "x.bvh", twist_reference="rest")
    assert own.meta["bone_frames_from"].startswith("frame ")
    # A table entry whose frames are the clip's own, turned: the reader must use it.
    turn = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=torch.float64)
    from diffcap.body.retarget import calibrate_clip

    R, P = m.global_transforms()
    Q, _ = calibrate_clip(m.names, R, P, m.rest_positions(), joint_map="bandai", scale=0.01)
    rig = RigFrames("x-1", "bandai", tuple(m.names), bone_directions(m.local_transforms()[1]), Q @ turn, 3)
    monkeypatch.setattr(bvh_motion, "find_rig", lambda names, dirs, key: rig if key == "bandai" else None)
    seq = load_bvh(tmp_path / "x.bvh", twist_reference="rest")
    assert seq.meta["bone_frames_from"] == "rig table x-1"
    from diffcap.body import local_to_global

    G0, G1 = local_to_global(own.local_rot.double()), local_to_global(seq.local_rot.double())
    assert torch.allclose(G1[:, J["head"]], G0[:, J["head"]] @ turn.to(G0), atol=1e-4)
    body = slice(0, 22)  # the hand ends the rig lacks hang off the (turned) wrist frames
    assert math.isclose(float((seq.joints() - own.joints())[:, body].norm(dim=-1).max()), 0.0, abs_tol=1e-4)


def test_real_accad_and_daz_clips_when_present():
    """On the unpacked datasets (skipped elsewhere): maps, units, rate, joints on the source."""
    from pathlib import Path

    clips = [Path("/work/data/accad/accad/Male2_bvh/Male2_B3_Walk.bvh"),
             Path("/work/data/cmudaz/cmu-daz/08/08_01.bvh")]
    if not all(c.exists() for c in clips):
        pytest.skip("ACCAD / CMU-Daz not unpacked here")
    for clip, key in zip(clips, ("accad", "cmu_daz"), strict=True):
        m = read_bvh(clip)
        fps = 1.0 / m.frame_time
        seq = load_bvh(clip, twist_reference="rest")
        assert seq.meta["joint_map"] == key and seq.meta["unit_scale"] == 0.01 and seq.meta["up"] == "y"
        assert seq.fps == 60.0 and len(seq) == round((m.num_frames - 1) * 60 / fps) + 1
        rest = seq.skeleton.rest_joints()
        assert 1.2 < float(rest[J["head"], 1] - rest[J["left_ankle"], 1]) < 1.8


def test_write_read_keeps_a_hand_built_motion(tmp_path):
    motion = source_motion(seconds=0.5)
    pos = write_rig(daz_rig(), motion, tmp_path / "d.bvh")
    write_bvh(read_bvh(tmp_path / "d.bvh"), tmp_path / "d2.bvh")
    _, p = read_bvh(tmp_path / "d2.bvh").global_transforms()
    assert (p[:, :1] / 100 - pos[:, :1]).norm(dim=-1).max() < 1e-5
