"""Plausibility checks for captures without ground truth, on known poses."""

import math

import torch

from diffcap.eval.plausibility import plausibility
from diffcap.geometry import axis_rotation


def _pose(n=10):
    local = torch.eye(3).repeat(n, 24, 1, 1)
    return local, torch.zeros(n, 24, 3), torch.zeros(n, 3)


def test_rest_pose_is_within_limits_and_finite():
    p = plausibility(*_pose(), fps=60.0)
    assert p["finite"] and p["within_limits_pct"] == 100.0 and p["violations_pct_by_joint"] == {}


def test_an_overbent_elbow_and_a_nan_are_reported():
    local, joints, trans = _pose()
    local[:5, 18] = axis_rotation("Y", torch.tensor(math.radians(175.0)))  # left elbow, 5 of 10 frames
    p = plausibility(local, joints, trans, fps=60.0)
    assert p["violations_pct_by_joint"] == {"left_elbow": 50.0}
    assert abs(p["max_angle_deg"]["left_elbow"] - 175.0) < 0.1
    assert p["within_limits_pct"] < 100.0
    joints[3, 4, 1] = float("nan")
    assert not plausibility(local, joints, trans, fps=60.0)["finite"]
