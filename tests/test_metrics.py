"""The pose metrics on known cases: MPJPE per joint, in mm, pelvis-aligned."""

from __future__ import annotations

import pytest
import torch

from diffcap.body.skeleton import EVAL_JOINTS
from diffcap.eval.metrics import joint_mpjpe_mm, mpjpe_mm, pose_metrics
from diffcap.indices import JOINT_INDEX, NUM_JOINTS


def test_one_joint_off_by_a_known_distance_is_the_only_joint_in_error():
    gen = torch.Generator().manual_seed(0)
    gt = torch.randn((5, NUM_JOINTS, 3), generator=gen)  # metres
    pred = gt + torch.tensor([0.3, -0.2, 0.1])  # a global shift: removed by the pelvis alignment
    knee = JOINT_INDEX["left_knee"]
    pred[:, knee] += torch.tensor([0.0, 0.010, 0.0])  # the left knee 10 mm up in every frame
    per_joint = joint_mpjpe_mm(pred, gt)
    assert len(per_joint) == len(EVAL_JOINTS) and "left_hand" not in per_joint
    name = "left_knee"
    assert per_joint[name] == pytest.approx(10.0, abs=1e-3)
    assert sum(v for n, v in per_joint.items() if n != name) == pytest.approx(0.0, abs=0.01)  # float32
    # the joints' mean is the MPJPE
    assert sum(per_joint.values()) / len(per_joint) == pytest.approx(float(mpjpe_mm(pred, gt).mean()))


def test_pose_metrics_reports_the_error_per_joint():
    rot = torch.eye(3).expand(3, NUM_JOINTS, 3, 3).clone()
    bent = rot.clone()
    c, s = torch.cos(torch.tensor(0.5)), torch.sin(torch.tensor(0.5))
    knee = JOINT_INDEX["left_knee"]  # its child (the ankle) moves, the knee itself does not
    bent[:, knee] = torch.tensor([[1.0, 0, 0], [0, c, -s], [0, s, c]])
    offsets = torch.zeros(NUM_JOINTS, 3)
    offsets[1:, 1] = -0.1  # every bone 10 cm, straight down
    m = pose_metrics(bent, rot, offsets, fps=60.0)
    per_joint = m["joint_mpjpe_mm"]
    assert per_joint["left_knee"] == pytest.approx(0.0, abs=1e-4)
    chord_mm = 1000 * 2 * 0.1 * float(torch.sin(torch.tensor(0.25)))  # a 10 cm bone turned 0.5 rad
    assert per_joint["left_ankle"] == pytest.approx(chord_mm, rel=1e-4)
    assert sum(per_joint.values()) / len(per_joint) == pytest.approx(m["mpjpe_mm"], rel=1e-5)


def test_own_skeleton_metrics_see_the_built_skeletons_size_and_directions():
    """The capture's own joints: a skeleton 10 % too large is off by 10 % of each joint's
    distance from the pelvis (the protocol, on the true bones, would say 0); the similarity
    Procrustes of own_pa_mpjpe_mm takes the size out; a bone pointed 0.5 rad elsewhere on the
    built skeleton is its chord off."""
    from diffcap.body.skeleton import Skeleton, forward_kinematics
    from diffcap.eval.metrics import own_skeleton_metrics

    gen = torch.Generator().manual_seed(3)
    axis = torch.nn.functional.normalize(torch.randn(4, NUM_JOINTS, 3, generator=gen), dim=-1)
    local = torch.linalg.matrix_exp(torch.linalg.cross(  # random turns of up to 0.4 rad, world frame
        torch.eye(3).expand(4, NUM_JOINTS, 3, 3), (0.4 * axis)[..., None, :].expand(4, NUM_JOINTS, 3, 3)))
    trans = torch.tensor([0.5, 1.0, 2.0])  # metres: removed by the pelvis alignment
    true = Skeleton.smpl_neutral().offsets
    _, gt = forward_kinematics(local, true, trans.expand(4, 3))
    _, big = forward_kinematics(local, 1.1 * true, trans.expand(4, 3))
    m = own_skeleton_metrics(big, gt)
    expected = 100 * float((gt - gt[:, :1])[:, list(EVAL_JOINTS)].norm(dim=-1).mean())  # 10 % of it, mm
    assert m["own_mpjpe_mm"] == pytest.approx(expected, rel=1e-4)
    assert m["own_pa_mpjpe_mm"] == pytest.approx(0.0, abs=1e-3)
    same = own_skeleton_metrics(gt, gt)
    assert same["own_mpjpe_mm"] == pytest.approx(0.0, abs=1e-4)
    assert same["own_pa_mpjpe_mm"] == pytest.approx(0.0, abs=1e-4)
    # the left wrist's offset (the forearm) turned 0.5 rad about its parent's Z: only the wrist
    # and its children move, the wrist by the chord of its bone
    turned = true.clone()
    w = JOINT_INDEX["left_wrist"]
    c, s = float(torch.cos(torch.tensor(0.5))), float(torch.sin(torch.tensor(0.5)))
    turned[w] = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ true[w]
    _, bent = forward_kinematics(local, turned, trans.expand(4, 3))
    chord_mm = 1000 * 2 * float(true[w].norm()) * float(torch.sin(torch.tensor(0.25)))
    moved = [j for j in EVAL_JOINTS if j in (w, JOINT_INDEX["left_hand"])]
    assert moved == [w]  # the hand end is not scored
    one_of_22 = chord_mm / len(EVAL_JOINTS)
    turned_m = own_skeleton_metrics(bent, gt)
    assert turned_m["own_mpjpe_mm"] == pytest.approx(one_of_22, rel=1e-3)
    assert turned_m["own_joint_mpjpe_mm"]["left_wrist"] == pytest.approx(chord_mm, rel=1e-3)
    assert sum(turned_m["own_joint_mpjpe_mm"].values()) == pytest.approx(chord_mm, rel=1e-3)  # no other joint
