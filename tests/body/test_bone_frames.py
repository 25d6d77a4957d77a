"""Bone frames of the T-pose convention: the rest as a reference, the calibration frame, hinges,
and per-rig frames measured over clips."""

import math

import pytest
import torch

from diffcap.body import Skeleton, forward_kinematics
from diffcap.body.bone_frames import (
    body_frame,
    calibration_frame,
    hinge_frames,
    rest_is_body_pose,
    tpose_frames,
)
from diffcap.body.rig_frames import RigFrames, bone_directions, find_rig, rotation_median
from diffcap.geometry import axis_angle_to_matrix, geodesic_angle
from diffcap.indices import JOINT_INDEX as J
from diffcap.indices import NUM_JOINTS

VALID = torch.ones(NUM_JOINTS, dtype=torch.bool)
_name = {i: n for n, i in J.items()}.__getitem__
EYE = torch.eye(3, dtype=torch.float64)


def _posed(glob: torch.Tensor, skeleton: Skeleton | None = None) -> torch.Tensor:
    """Joints of the SMPL neutral body (or ``skeleton``) with global rotations (..., 24, 3, 3)."""
    from diffcap.body import global_to_local

    off = (skeleton or Skeleton.smpl_neutral()).offsets.double()
    return forward_kinematics(global_to_local(glob), off)[1]


def _aa(x: float, y: float, z: float) -> torch.Tensor:
    return axis_angle_to_matrix(torch.tensor([x, y, z], dtype=torch.float64))


def test_a_t_pose_of_any_build_is_the_identity_everywhere():
    """The SMPL neutral body's own T-pose (limbs up to 10 degrees off the axes, uneven hips)."""
    joints = _posed(EYE.repeat(NUM_JOINTS, 1, 1))
    body = rest_is_body_pose(joints, VALID)
    assert body is not None and torch.equal(body, EYE)
    frames = tpose_frames(joints, body, VALID)
    assert torch.allclose(frames, EYE.expand_as(frames))


def test_an_a_pose_rest_lowers_the_arms_by_the_measured_angle():
    glob = EYE.repeat(NUM_JOINTS, 1, 1)
    straight = Skeleton(Skeleton.smpl_neutral().offsets.clone())
    straight.offsets[[J["left_elbow"], J["left_wrist"]]] = torch.tensor([[0.26, 0, 0], [0.25, 0, 0]])
    down = _aa(0, 0, -math.radians(40))
    for j in ("left_shoulder", "left_elbow", "left_wrist", "left_hand"):
        glob[J[j]] = down
    frames = tpose_frames(_posed(glob, straight), EYE, VALID)
    assert float(geodesic_angle(frames[J["left_elbow"]], down)) < 1e-6
    assert torch.allclose(frames[J["right_elbow"]], EYE) and torch.allclose(frames[J["left_knee"]], EYE)


@pytest.mark.parametrize("turn, up", [((0, math.pi / 2, 0), 1), ((-math.pi / 2, 0, 0), 2)])
def test_a_turned_or_z_up_rest_gives_its_axis_aligned_body_frame(turn, up):
    R = _aa(*turn)
    body = rest_is_body_pose(_posed(R.repeat(NUM_JOINTS, 1, 1)), VALID)
    assert body is not None and torch.allclose(body, R, atol=1e-9)
    assert abs(float(body[up, 1])) == 1.0


def test_a_rest_with_every_bone_along_one_axis_is_no_body_pose():
    # Bandai-Namco's rest: every bone along +X, so the legs point where the trunk does.
    glob = EYE.repeat(NUM_JOINTS, 1, 1)
    for j in range(NUM_JOINTS):
        glob[j] = _aa(0, 0, -math.pi / 2)  # the trunk lies along +X ...
    for j in ("left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle"):
        glob[J[j]] = _aa(0, 0, math.pi / 2)  # ... and so do the legs
    assert rest_is_body_pose(_posed(glob), VALID) is None


def test_calibration_frame_is_the_most_neutral_standing_frame():
    n = 40
    glob = EYE.repeat(n, NUM_JOINTS, 1, 1)
    bend = torch.linspace(0.3, 1.2, n)
    for t in range(n):  # elbows and knees bent, except in frame 23
        if t == 23:
            continue
        for j in ("left_elbow", "right_elbow", "left_wrist", "right_wrist"):
            glob[t, J[j]] = _aa(0, float(bend[t]) * (1 if "left" in j else -1), 0)
        for j in ("left_knee", "right_knee", "left_ankle", "right_ankle"):
            glob[t, J[j]] = _aa(float(bend[t]), 0, 0)
    k, cost = calibration_frame(_posed(glob))
    assert k == 23 and cost < 50  # the neutral body's own limbs are 5-10 degrees off straight


def _straight_limbs() -> Skeleton:
    off = Skeleton.smpl_neutral().offsets.clone()
    for j, v in (("elbow", (0.26, 0, 0)), ("wrist", (0.25, 0, 0)), ("hand", (0.085, 0, 0)),
                 ("knee", (0, -0.38, 0)), ("ankle", (0, -0.40, 0))):
        off[J[f"left_{j}"]] = torch.tensor(v)
        off[J[f"right_{j}"]] = torch.tensor(v) * torch.tensor([-1.0, 1, 1])
    return Skeleton(off)


def _hinge_clip(rig_twist: torch.Tensor, n: int = 90):
    """Elbows and knees flexing on a body with straight limbs, in the T-pose otherwise; every
    bone's driver has a rig-local frame turned by ``rig_twist`` about +X (a rig's joint axes)."""
    t = torch.linspace(0, 2 * math.pi, n, dtype=torch.float64)
    glob = EYE.repeat(n, NUM_JOINTS, 1, 1)
    flex = 0.8 * (1 + torch.sin(t))[:, None] * torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    glob[:, J["left_elbow"]] = glob[:, J["left_wrist"]] = axis_angle_to_matrix(-flex)
    glob[:, J["right_elbow"]] = glob[:, J["right_wrist"]] = axis_angle_to_matrix(flex)
    x = torch.tensor([1.0, 0, 0], dtype=torch.float64)
    knee = axis_angle_to_matrix(0.7 * (1 + torch.cos(t))[:, None] * x)
    for j in ("left_knee", "right_knee", "left_ankle", "right_ankle"):
        glob[:, J[j]] = knee
    joints = _posed(glob, _straight_limbs())
    return glob @ rig_twist, joints  # driver rotations: anatomical frame times the rig's axes


@pytest.mark.parametrize("off_deg", [60.0, -60.0])
def test_hinges_recover_a_limbs_twist_from_the_motion(off_deg):
    twist = _aa(0.9, 0, 0)  # the rig's local axes, turned 52 degrees about +X
    rot, joints = _hinge_clip(twist)
    # A prior 60 degrees off about each bone (what one pose cannot tell) is set right.
    prior = twist.T.repeat(NUM_JOINTS, 1, 1)
    off = math.radians(off_deg)
    for side in ("left", "right"):
        for j, turn in (("shoulder", (off, 0, 0)), ("elbow", (off, 0, 0)), ("hip", (0, off, 0)),
                        ("knee", (0, off, 0))):
            prior[J[f"{side}_{j}"]] = twist.T @ _aa(*turn)
    found = hinge_frames(rot, joints, VALID, prior)
    limbs = ("shoulder", "elbow", "hip", "knee")
    assert set(found) == {J[f"{s}_{j}"] for s in ("left", "right") for j in limbs}
    for j, q in found.items():
        # R_smpl = driver rotation @ Q must be the anatomical frame: Q = twist^T.
        assert float(geodesic_angle(q, twist.T)) < 1e-6, _name(j)


def test_hinges_need_the_joint_to_bend():
    glob = EYE.repeat(60, NUM_JOINTS, 1, 1)
    assert hinge_frames(glob, _posed(glob, _straight_limbs()), VALID, EYE.expand(NUM_JOINTS, 3, 3)) == {}


def test_body_frame_takes_left_from_the_hips_and_up_as_given():
    joints = _posed(_aa(0, 0.4, 0).repeat(NUM_JOINTS, 1, 1))
    B = body_frame(joints, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    assert float(geodesic_angle(B, _aa(0, 0.4, 0))) < math.radians(5)  # SMPL's hips are uneven
    assert torch.allclose(B[:, 1], torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))


def test_rotation_median_ignores_outlier_clips():
    gen = torch.Generator().manual_seed(0)
    truth = _aa(0.3, -0.5, 0.2)
    noise = axis_angle_to_matrix(torch.randn(30, 3, generator=gen, dtype=torch.float64) * 0.02)
    wild = axis_angle_to_matrix(torch.randn(8, 3, generator=gen, dtype=torch.float64) * 2.0)
    R = torch.cat([truth @ noise, wild])
    assert float(geodesic_angle(rotation_median(R), truth)) < math.radians(1.5)


def test_a_rig_is_found_by_its_names_and_bone_directions():
    names = ("Hips", "Spine", "Head")
    offsets = torch.tensor([[[0.0, 90, 0], [0, 10, 0], [0, 20, 1]]], dtype=torch.float64).repeat(5, 1, 1)
    offsets[:, 0] += torch.arange(5.0, dtype=torch.float64)[:, None]  # the root moves
    dirs = bone_directions(offsets)
    assert torch.equal(dirs[0], torch.zeros(3, dtype=torch.float64))
    rig = RigFrames("r", "bandai", names, dirs, EYE.repeat(NUM_JOINTS, 1, 1), 10)
    taller = bone_directions(offsets * torch.tensor([1.0, 1.2, 1.2], dtype=torch.float64))
    assert find_rig(list(names), taller, "bandai", (rig,)) is rig  # another performer
    bent = offsets.clone()
    bent[:, 2] = torch.tensor([0.0, 20, 5], dtype=torch.float64)
    assert find_rig(list(names), bone_directions(bent), "bandai", (rig,)) is None
    assert find_rig(list(names), dirs, "accad", (rig,)) is None


def test_arms_down_collars_turn_a_known_collar_posture_back_to_the_identity():
    """Arms hanging, both collars lowered 0.3 rad (17.19 degrees) about the forward axis: the
    turn is that rotation's inverse, a frame with a NaN rotation is not counted, and arms held
    out sideways (a T-pose) leave the collars as they are."""
    from diffcap.body.bone_frames import arms_down_collars

    def turn(rad: float, s: float) -> torch.Tensor:  # about the forward axis, side s
        return axis_angle_to_matrix(torch.tensor([0.0, 0.0, -s * rad]))

    def pose(arm_rad: float):
        local = torch.eye(3).expand(40, 24, 3, 3).clone()
        for side, s in (("left", 1.0), ("right", -1.0)):
            local[:, J[f"{side}_shoulder"]] = turn(arm_rad, s)
            local[:, J[f"{side}_collar"]] = turn(0.3, s)
        return local, forward_kinematics(local, Skeleton.smpl_neutral().offsets)

    local, (glob, joints) = pose(1.5)
    glob[3, J["left_collar"]] = float("nan")
    turns = arms_down_collars(glob, joints, VALID)
    for side in ("left", "right"):
        c = J[f"{side}_collar"]
        torch.testing.assert_close(local[0, c] @ turns[c], torch.eye(3), atol=1e-5, rtol=0)
    _, (glob, joints) = pose(0.0)
    assert arms_down_collars(glob, joints, VALID) == {}
