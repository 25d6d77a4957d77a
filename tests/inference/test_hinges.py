import math

import pytest
import torch
from tests.inference.streamed import streamed_and_offline

from diffcap.body.skeleton import Skeleton, forward_kinematics
from diffcap.data.procedural import procedural_walk
from diffcap.data.synthesize import synthesize_recording
from diffcap.geometry import axis_angle_to_matrix
from diffcap.indices import JOINT_INDEX as J
from diffcap.inference.hinges import ELBOW_HINGES, hold_elbow_hinges, sideways_bend_deg
from diffcap.inference.pipeline import CaptureConfig, Pipeline

ARM = {J[f"{s}_{b}"] for s in ("left", "right") for b in ("shoulder", "elbow")}


def rot(axis, deg):
    a = torch.tensor(axis, dtype=torch.float64)
    return axis_angle_to_matrix(a / a.norm() * math.radians(deg))


def random_pose(n, seed):
    g = torch.Generator().manual_seed(seed)
    return axis_angle_to_matrix(torch.randn(n, 24, 3, generator=g, dtype=torch.float64) * 0.6)


def test_the_tables_are_the_t_pose_elbows():
    # Left arm along +X, flexing forward about -Y; the right arm mirrored (T-pose frames: facing
    # +Z, left +X, Y up).
    assert ELBOW_HINGES == {J["left_elbow"]: (J["left_shoulder"], (0.0, -1.0, 0.0), (1.0, 0.0, 0.0)),
                            J["right_elbow"]: (J["right_shoulder"], (0.0, 1.0, 0.0), (-1.0, 0.0, 0.0))}


def test_a_sideways_bend_goes_to_the_upper_arm_and_a_hinge_pose_is_kept():
    local = torch.eye(3, dtype=torch.float64).repeat(1, 24, 1, 1)
    # Left elbow flexed 60 degrees and the forearm tilted 10 degrees up out of the hinge plane.
    local[0, J["left_elbow"]] = rot((0, -1, 0), 60) @ rot((0, 0, 1), 10)
    held = hold_elbow_hinges(local)
    assert sideways_bend_deg(local)[0, 0] == pytest.approx(-10.0, abs=1e-9)  # up, against the -Y axis
    assert sideways_bend_deg(held)[0, 0] == pytest.approx(0.0, abs=1e-9)
    # The forearm's world orientation is the same.
    glob_before, _ = forward_kinematics(local, Skeleton.smpl_neutral().offsets.double())
    glob_after, _ = forward_kinematics(held, Skeleton.smpl_neutral().offsets.double())
    torch.testing.assert_close(glob_after[0, J["left_elbow"]], glob_before[0, J["left_elbow"]])
    # The upper arm took the smallest turn that does it: the 10 degrees.
    turn = glob_before[0, J["left_shoulder"]].T @ glob_after[0, J["left_shoulder"]]
    assert math.degrees(math.acos((turn.trace() - 1) / 2)) == pytest.approx(10.0, abs=1e-6)
    # Flexion and the forearm's roll about its own length are what a hinge does: left as they are.
    local[0, J["left_elbow"]] = rot((0, -1, 0), 75) @ rot((1, 0, 0), 40)
    local[0, J["right_elbow"]] = rot((0, 1, 0), 30) @ rot((-1, 0, 0), -25)
    torch.testing.assert_close(hold_elbow_hinges(local), local, atol=1e-12, rtol=0)


def test_only_the_elbows_move_and_everything_below_keeps_its_world_orientation():
    local = random_pose(50, seed=4)
    held = hold_elbow_hinges(local)
    others = [j for j in range(24) if j not in ARM]
    torch.testing.assert_close(held[:, others], local[:, others], atol=0, rtol=0)
    offsets = Skeleton.smpl_neutral().offsets.double()
    (g0, p0), (g1, p1) = forward_kinematics(local, offsets), forward_kinematics(held, offsets)
    not_upper_arms = [j for j in range(24) if j not in (J["left_shoulder"], J["right_shoulder"])]
    torch.testing.assert_close(g1[:, not_upper_arms], g0[:, not_upper_arms], atol=1e-12, rtol=0)
    # Positions: the shoulders stay, each elbow moves, and its wrist and hand move with it (metres).
    for side in ("left", "right"):
        shoulder = J[f"{side}_shoulder"]
        torch.testing.assert_close(p1[:, shoulder], p0[:, shoulder], atol=1e-12, rtol=0)
        shift = p1[:, J[f"{side}_elbow"]] - p0[:, J[f"{side}_elbow"]]
        assert shift.norm(dim=-1).max() > 0.01
        for below in ("wrist", "hand"):
            torch.testing.assert_close(p1[:, J[f"{side}_{below}"]] - p0[:, J[f"{side}_{below}"]], shift,
                                       atol=1e-12, rtol=0)
    assert sideways_bend_deg(local).abs().mean() > 10
    assert sideways_bend_deg(held).abs().max() < 1e-6
    torch.testing.assert_close(hold_elbow_hinges(held), held, atol=1e-12, rtol=0)  # idempotent
    # Any batch shape, float32 too.
    batched = hold_elbow_hinges(local.float().reshape(5, 10, 24, 3, 3))
    torch.testing.assert_close(batched.reshape(50, 24, 3, 3), held.float(), atol=1e-5, rtol=0)


def test_captures_hold_the_elbows_unless_asked_not_to(model):
    rec = synthesize_recording(procedural_walk(seconds=2.0, seed=1), "clean", seed=2)
    on = Pipeline(model, CaptureConfig(body="recording"))  # the default since session 30
    off = Pipeline(model, CaptureConfig(body="recording", hinges=False))
    held, free = on.capture(rec), off.capture(rec)
    assert on.applied()["hinges"] is True and off.applied()["hinges"] is False
    assert sideways_bend_deg(held.local_rot).abs().max() < 1e-4
    assert sideways_bend_deg(free.local_rot).abs().mean() > 1  # an untrained model bends sideways
    torch.testing.assert_close(held.local_rot, hold_elbow_hinges(free.local_rot), atol=1e-6, rtol=0)
    _, joints = forward_kinematics(held.local_rot, held.offsets)
    torch.testing.assert_close(held.joints, joints + held.trans[:, None], atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="hinges must be True or False"):
        CaptureConfig(hinges="yes")


@pytest.mark.parametrize("smooth", [0, 2])
def test_a_stream_holds_the_elbows_as_offline_capture_does(model, smooth):
    rec = synthesize_recording(procedural_walk(seconds=157 / 60, seed=1), "occluded", seed=2)
    streamed, joints, offline = streamed_and_offline(model, rec, body="recording", hinges=True, stride=10,
                                                     smooth=smooth)
    torch.testing.assert_close(streamed, offline.local_rot, atol=1e-4, rtol=0)
    torch.testing.assert_close(joints, offline.joints, atol=1e-4, rtol=0)
    assert sideways_bend_deg(streamed).abs().max() < 1e-3


def test_the_sideways_bend_of_known_turns_and_knees_held_for_measuring():
    from diffcap.inference.hinges import KNEE_HINGES

    local = torch.eye(3).repeat(2, 24, 1, 1)
    # Left knee flexed 50 degrees (about +X) with the shin swung 7 degrees outwards (about Z).
    local[:, J["left_knee"]] = rot((1, 0, 0), 50).float() @ rot((0, 0, 1), 7).float()
    local[:, J["right_elbow"]] = rot((0, 0, 1), -12).float()  # the right forearm tilted 12 degrees
    knees, elbows = sideways_bend_deg(local, KNEE_HINGES), sideways_bend_deg(local)  # (2, left / right)
    assert knees[:, 0].abs().tolist() == pytest.approx([7.0, 7.0], abs=1e-4)
    assert elbows[:, 1].abs().tolist() == pytest.approx([12.0, 12.0], abs=1e-4)
    held = hold_elbow_hinges(local, KNEE_HINGES)
    assert sideways_bend_deg(held, KNEE_HINGES).abs().max() < 1e-4
    torch.testing.assert_close(held[:, J["right_elbow"]], local[:, J["right_elbow"]])  # knees only
