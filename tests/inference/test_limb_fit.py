"""The static arm fit (diffcap.inference.limb_fit): known cases in metres / radians, world and
camera frames as the module names them."""

import numpy as np
import pytest
import torch

from diffcap.body.skeleton import forward_kinematics
from diffcap.data.procedural import procedural_walk
from diffcap.data.synthesize import synthesize_recording
from diffcap.geometry import axis_angle_to_matrix
from diffcap.inference.limb_fit import ARM_CHAINS, LEG_CHAINS, LimbFit
from diffcap.inference.refine import RefineConfig
from diffcap.sensors.keypoint_geometry import keypoints_z1

CFG = RefineConfig(limb_fit=True)
ARM_JOINTS = [c for _, c, _ in ARM_CHAINS] + [d for _, _, d in ARM_CHAINS]  # elbows, wrists


@pytest.fixture(scope="module")
def rec():
    # Keypoints on the skeleton's own joints (the paper's synthesis): the fit's known case.
    return synthesize_recording(procedural_walk(seconds=3.0, seed=5), "oracle", seed=3)


def _inputs(rec):
    truth = torch.from_numpy(rec.gt_local_rot).float()  # root = the pelvis in the world
    offsets = torch.from_numpy(rec.rest_offsets).float()  # metres, parent frames
    kp = keypoints_z1(rec.kp2d, np.linalg.inv(rec.K))  # camera Z = 1 plane + confidence
    return truth, offsets, torch.from_numpy(rec.cam_R).float(), kp


def _turned_arms(local: torch.Tensor, deg: float) -> torch.Tensor:
    """``local`` with each upper arm turned by a constant rotation (a different axis per arm,
    both across the bone) and each elbow turned back, so the forearms keep their orientation."""
    out = local.clone()
    for axis, (j, c, _) in zip(([0.0, 0.6, 0.8], [0.0, -0.8, 0.6]), ARM_CHAINS, strict=True):
        R = axis_angle_to_matrix(torch.tensor(axis) * np.deg2rad(deg))
        out[:, j] = local[:, j] @ R
        out[:, c] = R.T @ local[:, c]
    return out


def _arm_err_m(local, truth, offsets, truth_offsets=None) -> float:
    """Mean elbow + wrist position error (metres, pelvis at the origin, world orientation)."""
    a = forward_kinematics(local, offsets)[1][:, ARM_JOINTS]
    b = forward_kinematics(truth, offsets if truth_offsets is None else truth_offsets)[1][:, ARM_JOINTS]
    return float((a - b).norm(dim=-1).mean())


def test_a_static_upper_arm_offset_is_recovered_from_the_keypoints(rec):
    truth, offsets, R, kp = _inputs(rec)
    start = _turned_arms(truth, 15.0)
    fit = LimbFit(CFG)
    fit.update(start, offsets, R, kp)
    out, fit_offsets = fit.apply(start, offsets)
    before, after = _arm_err_m(start, truth, offsets), _arm_err_m(out, truth, offsets)
    assert before > 0.05 and after < 0.15 * before, (before, after)
    # The lengths stay those of the body when the keypoints agree with them (within 1 cm).
    lengths = fit.estimate(offsets)[:, 3:5]
    true_len = torch.stack([offsets[[c, d]].norm(dim=-1) for _, c, d in ARM_CHAINS])
    assert (lengths - true_len).abs().max() < 0.01, (lengths, true_len)
    # The forearms (measured by their IMUs) keep their world orientation; nothing else moves.
    g_start, g_out = forward_kinematics(start, offsets)[0], forward_kinematics(out, offsets)[0]
    for _, c, _ in ARM_CHAINS:
        assert torch.allclose(g_out[:, c], g_start[:, c], atol=1e-5)
    turned = [j for j, _, _ in ARM_CHAINS] + [c for _, c, _ in ARM_CHAINS]
    still = [k for k in range(24) if k not in turned]
    assert torch.equal(out[:, still], start[:, still])
    fitted = turned + [d for _, _, d in ARM_CHAINS]  # the shoulder's shift, the two lengths
    assert torch.equal(fit_offsets[[k for k in range(24) if k not in fitted]],
                       offsets[[k for k in range(24) if k not in fitted]])


def test_arm_lengths_too_long_by_10_percent_are_fitted_back(rec):
    truth, offsets, R, kp = _inputs(rec)
    long = offsets.clone()
    for _, c, d in ARM_CHAINS:
        long[[c, d]] *= 1.10
    fit = LimbFit(CFG)
    fit.update(truth, long, R, kp)
    _, fit_offsets = fit.apply(truth, long)
    for _, c, d in ARM_CHAINS:
        for k in (c, d):
            assert abs(float(fit_offsets[k].norm() - offsets[k].norm())) < 0.01, k
    assert _arm_err_m(truth, truth, fit_offsets, offsets) < 0.4 * _arm_err_m(truth, truth, long, offsets)


def test_the_estimate_is_the_same_fed_in_chunks_as_at_once(rec):
    # A stream adds each window's frames; offline capture adds them all: the normal equations add up.
    truth, offsets, R, kp = _inputs(rec)
    start = _turned_arms(truth, 10.0)
    whole, parts = LimbFit(CFG), LimbFit(CFG)
    whole.update(start, offsets, R, kp)
    for s in range(0, len(start), 10):
        parts.update(start[s : s + 10], offsets, R, kp[s : s + 10])
    xw, xp = whole.estimate(offsets), parts.estimate(offsets)
    assert torch.allclose(xw[:, :3], xp[:, :3], atol=np.deg2rad(1.0))  # radians
    assert torch.allclose(xw[:, 3:], xp[:, 3:], atol=0.005)  # metres


def test_a_wrong_person_stretch_still_leaves_most_of_the_offset_corrected(rec):
    truth, offsets, R, kp = _inputs(rec)
    start = _turned_arms(truth, 15.0)
    bad = kp.clone()
    n = len(bad)
    # A fifth of the frames: someone else (another moment's pose) half a metre to the side.
    bad[: n // 5, :, :2] = kp[n // 2 : n // 2 + n // 5, :, :2] + torch.tensor([0.12, 0.0])
    fit = LimbFit(CFG)
    fit.update(start, offsets, R, bad)
    out, _ = fit.apply(start, offsets)
    before, after = _arm_err_m(start, truth, offsets), _arm_err_m(out, truth, offsets)
    assert after < 0.5 * before, (before, after)


def test_without_confident_keypoints_nothing_changes(rec):
    truth, offsets, R, kp = _inputs(rec)
    none = kp.clone()
    none[..., 2] = 0.1  # below min_conf
    fit = LimbFit(CFG)
    fit.update(truth, offsets, R, none)
    out, offs = fit.apply(truth, offsets)
    assert torch.equal(out, truth) and torch.equal(offs, offsets)
    assert fit.frames.tolist() == [0, 0]


def test_the_refine_config_validates_the_fit_weights():
    with pytest.raises(ValueError, match="limb_kernel_m"):
        RefineConfig(limb_kernel_m=0.0)
    with pytest.raises(ValueError, match="limb_prior"):
        RefineConfig(limb_prior=-1.0)


def test_a_static_thigh_offset_is_recovered_with_the_legs_on(rec):
    # limb_fit_legs: each thigh turned by a constant 10 degrees (the shin keeps its IMU-measured
    # orientation), exact keypoints: the knees and ankles come back by more than 40 % (the legs'
    # priors grow with the frames, limb_corr_frames, so the fit holds back by design), each
    # thigh turned back about the axis it was turned by.
    truth, offsets, R, kp = _inputs(rec)
    legs = [c for _, c, _ in LEG_CHAINS] + [d for _, _, d in LEG_CHAINS]  # knees, ankles
    start = truth.clone()
    for axis, (j, c, _) in zip(([0.8, 0.0, 0.6], [0.6, 0.0, -0.8]), LEG_CHAINS, strict=True):
        Rm = axis_angle_to_matrix(torch.tensor(axis) * np.deg2rad(10.0))
        start[:, j] = truth[:, j] @ Rm
        start[:, c] = Rm.T @ truth[:, c]
    fit = LimbFit(RefineConfig(limb_fit=True, limb_fit_legs=True))
    fit.update(start, offsets, R, kp)
    out, _ = fit.apply(start, offsets)

    def err(local):  # metres, pelvis at the origin
        return float((forward_kinematics(local, offsets)[1][:, legs]
                      - forward_kinematics(truth, offsets)[1][:, legs]).norm(dim=-1).mean())

    assert err(start) > 0.05 and err(out) < 0.6 * err(start), (err(start), err(out))
    psi = fit.estimate(offsets)[len(ARM_CHAINS):, :3]  # radians, the thighs' own frames
    for p, axis in zip(psi, ([0.8, 0.0, 0.6], [0.6, 0.0, -0.8]), strict=True):
        # Flexion (about the thigh's X) moves the knee in the image and comes back within 25 %;
        # the sideways part is held back more (its knee moves partly in depth): right sign only.
        want = -torch.tensor(axis) * np.deg2rad(10.0)
        assert abs(float(p[0] - want[0])) < 0.25 * abs(float(want[0])) and float(p[2] * want[2]) > 0, p
    g_start, g_out = forward_kinematics(start, offsets)[0], forward_kinematics(out, offsets)[0]
    for _, c, _ in LEG_CHAINS:  # the shins keep their world orientation
        assert torch.allclose(g_out[:, c], g_start[:, c], atol=1e-5)
    # Without the legs on, the fit has the two arms only and leaves the legs alone.
    arms = LimbFit(CFG)
    arms.update(start, offsets, R, kp)
    untouched = arms.apply(start, offsets)[0][:, [1, 2, 4, 5]]
    assert len(arms.chains) == 2 and torch.equal(untouched, start[:, [1, 2, 4, 5]])


def test_a_static_torso_lean_is_recovered_with_the_torso_on(rec):
    # limb_fit_torso: the upper body turned 8 degrees about spine1 (a lean forward and to one
    # side, in the pelvis frame), every orientation above spine3 kept, exact keypoints: the
    # shoulders come back by more than 45 % (the torso's prior grows with the frames, as the
    # legs'), about the axis they were turned by; the pelvis, the legs and every orientation
    # from the neck and the collars up stay as they were.
    from diffcap.inference.limb_fit import _leaned

    truth, offsets, R, kp = _inputs(rec)
    lean = torch.tensor([0.8, 0.0, 0.6]) * np.deg2rad(8.0)  # radians, pelvis frame
    start = _leaned(truth, lean)
    g_truth, g_start = forward_kinematics(truth, offsets)[0], forward_kinematics(start, offsets)[0]
    above = [12, 13, 14, 15, 16, 17, 18, 19, 20, 21]
    assert torch.allclose(g_start[:, above], g_truth[:, above], atol=1e-5)
    assert torch.equal(start[:, [0, 1, 2, 4, 5]], truth[:, [0, 1, 2, 4, 5]])
    fit = LimbFit(RefineConfig(limb_fit=True, limb_fit_torso=True))
    fit.update(start, offsets, R, kp)
    out, _ = fit.apply(start, offsets)
    shoulders = [16, 17]

    def err(local):  # metres, pelvis at the origin
        return float((forward_kinematics(local, offsets)[1][:, shoulders]
                      - forward_kinematics(truth, offsets)[1][:, shoulders]).norm(dim=-1).mean())

    assert err(start) > 0.04 and err(out) < 0.55 * err(start), (err(start), err(out))
    assert float(torch.nn.functional.cosine_similarity(fit.torso_estimate(), -lean, dim=0)) > 0.9
    # Off (RefineConfig's default): no lean, even after seeing the leaned frames, and the
    # spine, neck and collars leave apply() as they came.
    off = LimbFit(CFG)
    assert torch.equal(off.torso_estimate(), torch.zeros(3))
    off.update(start, offsets, R, kp)
    assert torch.equal(off.torso_estimate(), torch.zeros(3))
    spine = [3, 6, 9, 12, 13, 14]
    assert torch.equal(off.apply(start, offsets)[0][:, spine], start[:, spine])
