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


def test_the_diffusion_doubt_summarises_the_windows_disagreement():
    """Known case: 30 frames alone (NaN), 90 at 10 mm, 120 at 40 mm: median 40, and the 2 s
    running median passes 25 mm once more than half of its frames are the 40 mm ones."""
    import numpy as np

    from diffcap.eval.plausibility import doubt, doubt_summary

    d = np.concatenate([np.full(30, np.nan), np.full(90, 10.0), np.full(120, 40.0)])
    got = doubt(d, frames=120, threshold_mm=25.0)
    assert got["median_mm"] == 40.0 and got["window_frames"] == 120 and got["threshold_mm"] == 25.0
    # Frame t (from 120 on) is unsure when its window of 120 holds more 40s than 10s: t >= 180.
    assert got["unsure_pct"] == round(100 * 60 / 240, 2)
    assert "unsure on 25.0 %" in doubt_summary(got)
    assert doubt(np.full(50, np.nan)) is None and doubt(None) is None
    assert "no overlap" in doubt_summary(None)
