"""The feet turned onto their heel and toe keypoints (diffcap.inference.feet): on joint-exact
(`oracle`) keypoints of a generated walk, a foot turned 20 degrees off comes back, gated feet
stay as they are, and the prior holds a foot the camera says nothing about."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from diffcap.body.skeleton import forward_kinematics
from diffcap.data.procedural import procedural_walk
from diffcap.data.synthesize import synthesize_recording
from diffcap.geometry import axis_angle_to_matrix
from diffcap.geometry.rotations import geodesic_angle
from diffcap.indices import MEDIAPIPE_INDEX
from diffcap.inference.feet import FEET, fit_feet
from diffcap.inference.refine import RefineConfig, refine_pose
from diffcap.sensors.keypoint_geometry import keypoints_z1

ANKLES = [f[0] for f in FEET]


@pytest.fixture(scope="module")
def rec():
    return synthesize_recording(procedural_walk(seconds=1.0, seed=5), "oracle", seed=3)


def _inputs(rec):
    truth = torch.from_numpy(rec.gt_local_rot).float()
    kp = keypoints_z1(rec.kp2d, np.linalg.inv(rec.K))
    return truth, torch.from_numpy(rec.rest_offsets).float(), torch.from_numpy(rec.cam_R).float(), kp


def _turned_feet(local: torch.Tensor, deg: float, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    aa = torch.randn(local.shape[0], 2, 3, generator=g)
    aa = aa / aa.norm(dim=-1, keepdim=True) * np.deg2rad(deg)
    out = local.clone()
    out[:, ANKLES] = local[:, ANKLES] @ axis_angle_to_matrix(aa)
    return out


def _foot_deg(local: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """(frames, 2) each ankle's local rotation error, degrees."""
    return torch.rad2deg(geodesic_angle(local[:, ANKLES], truth[:, ANKLES]))


def test_a_turned_foot_comes_back_onto_its_heel_and_toe(rec):
    truth, offsets, R, kp = _inputs(rec)
    start = _turned_feet(truth, 20.0)
    out = fit_feet(start, offsets, R, kp, prior=1e-4, kernel_m=0.05, gate_m=0.15, min_conf=0.5, iters=8)
    before, after = _foot_deg(start, truth), _foot_deg(out, truth)
    assert float(before.mean()) == pytest.approx(20.0, abs=1e-3)
    # two points a foot, seen from one camera: their depth is unknown, so a few degrees of a
    # foot seen nearly end-on stay (the keypoints' 1-4 mm of noise alone leave 2-4 degrees)
    assert float(after.median()) < 4.0 and float(after.mean()) < 0.4 * 20.0, (after.median(), after.mean())
    others = [j for j in range(24) if j not in ANKLES]
    assert torch.equal(out[:, others], start[:, others])  # nothing but the ankles moves
    eye = torch.eye(3).expand_as(out)
    assert torch.allclose(out @ out.transpose(-1, -2), eye, atol=1e-4)
    # the foot joints (toe bases) land where the truth's are, the ankles do not move at all
    J = lambda loc: forward_kinematics(loc, offsets)[1]  # noqa: E731
    assert torch.allclose(J(out)[:, [7, 8]], J(start)[:, [7, 8]], atol=1e-6)
    assert float((J(out) - J(truth))[:, [10, 11]].norm(dim=-1).mean()) < 0.25 * float(
        (J(start) - J(truth))[:, [10, 11]].norm(dim=-1).mean())


def test_gated_feet_stay_as_the_diffusion_had_them(rec):
    """Each gate on its own: a toe not confident leaves its foot and fits the other; an ankle
    keypoint some 30 cm from the pose's ankle (0.06 on the Z = 1 plane at about 4 m) likewise."""
    truth, offsets, R, kp = _inputs(rec)
    start = _turned_feet(truth, 20.0)
    fit = lambda points: fit_feet(start, offsets, R, points, prior=1e-4, kernel_m=0.05,  # noqa: E731
                                  gate_m=0.15, min_conf=0.5, iters=8)
    free = fit(kp)
    for side, name, change in ((1, "right_foot_index", (2, 0.2)), (0, "left_ankle", (0, None))):
        points = kp.clone()
        col, value = change
        if value is None:
            points[:, MEDIAPIPE_INDEX[name], col] += 0.06
        else:
            points[:, MEDIAPIPE_INDEX[name], col] = value
        out = fit(points)
        gated, other = ANKLES[side], ANKLES[1 - side]
        assert torch.equal(out[:, gated], start[:, gated]), name
        # the other foot still fitted as before (the root's solve is robust to the one far point)
        assert float(geodesic_angle(out[:, other], free[:, other]).max()) < np.deg2rad(1.0), name
        assert float(_foot_deg(out, truth)[:, 1 - side].mean()) < 0.4 * 20.0, name


def test_the_prior_holds_a_foot_the_camera_barely_moves(rec):
    truth, offsets, R, kp = _inputs(rec)
    start = _turned_feet(truth, 20.0)
    firm = fit_feet(start, offsets, R, kp, prior=10.0, kernel_m=0.05, gate_m=0.15, min_conf=0.5, iters=8)
    assert float(geodesic_angle(firm[:, ANKLES], start[:, ANKLES]).max()) < np.deg2rad(0.5)


def test_the_refinement_fits_the_feet_only_when_asked(rec):
    truth, offsets, R, kp = _inputs(rec)
    start = _turned_feet(truth, 20.0)
    cfg = RefineConfig(iters=3)
    plain = refine_pose(start, offsets, R, kp, config=cfg)
    assert torch.equal(plain[:, ANKLES], start[:, ANKLES])
    feet = refine_pose(start, offsets, R, kp, config=replace(cfg, feet=True, feet_prior=1e-6))
    others = [j for j in range(24) if j not in ANKLES]
    assert torch.equal(feet[:, others], plain[:, others])
    assert float(_foot_deg(feet, truth).mean()) < 0.5 * float(_foot_deg(plain, truth).mean())
    with pytest.raises(ValueError, match="feet_prior"):
        RefineConfig(feet_prior=0.0)
    with pytest.raises(ValueError, match="feet must be true or false"):
        RefineConfig(feet="false")
