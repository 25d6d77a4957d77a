"""Keypoint refinement (diffcap.inference.refine): known cases in metres / camera frame."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from diffcap.body.skeleton import forward_kinematics
from diffcap.data.procedural import procedural_walk
from diffcap.data.synthesize import synthesize_recording
from diffcap.geometry import axis_angle_to_matrix
from diffcap.inference.refine import FREE_JOINTS, RefineConfig, refine_pose
from diffcap.sensors.keypoint_geometry import keypoints_z1, projection_rows, root_normal_equations, solve_root


@pytest.fixture(scope="module")
def rec():
    return synthesize_recording(procedural_walk(seconds=1.0, seed=5), "clean", seed=3)


def _world_local(rec) -> torch.Tensor:
    return torch.from_numpy(rec.gt_local_rot).float()


def _perturbed(local: torch.Tensor, deg: float, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    out = local.clone()
    aa = torch.randn(local.shape[0], len(FREE_JOINTS), 3, generator=g)
    aa = aa / aa.norm(dim=-1, keepdim=True) * np.deg2rad(deg)
    out[:, list(FREE_JOINTS)] = local[:, list(FREE_JOINTS)] @ axis_angle_to_matrix(aa)
    return out


def _err_m(local: torch.Tensor, truth: torch.Tensor, offsets: torch.Tensor) -> float:
    """Mean joint position error, metres, pelvis at the origin (world orientation)."""
    diff = forward_kinematics(local, offsets)[1] - forward_kinematics(truth, offsets)[1]
    return float(diff.norm(dim=-1).mean())


def _inputs(rec):
    kp = keypoints_z1(rec.kp2d, np.linalg.inv(rec.K))
    return (torch.from_numpy(rec.rest_offsets).float(), torch.from_numpy(rec.cam_R).float(), kp,
            torch.from_numpy(rec.imu_ori).float(), torch.from_numpy(rec.imu_valid))


def test_keypoints_z1_known_pixels():
    K = np.array([[600.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    kp = np.array([[[320.0, 240, 0.9], [920, 240, 0.5], [320, 740, 1.0]]])
    z1 = keypoints_z1(kp, np.linalg.inv(K))
    assert torch.allclose(z1[0], torch.tensor([[0.0, 0, 0.9], [1, 0, 0.5], [0, 1, 1.0]]), atol=1e-6)


def test_solve_root_recovers_a_known_camera_frame_translation():
    g = torch.Generator().manual_seed(1)
    X = torch.randn(4, 12, 3, generator=g) * 0.4  # metres, camera axes, root at the origin
    t = torch.tensor([[0.2, -0.1, 3.5], [-0.5, 0.3, 5.0], [0.0, 0.0, 2.5], [1.0, 0.5, 8.0]])
    P = X + t[:, None]
    uv = P[..., :2] / P[..., 2:]
    got = solve_root(X, uv, torch.ones(4, 12))
    assert torch.allclose(got, t, atol=1e-3)


def test_root_normal_equations_are_the_weighted_sums_of_each_points_rows():
    """The written-out sums equal their definition, M = Σ w AᵀA and rhs = -Σ w Aᵀ A X with
    A = [[1, 0, -u], [0, 1, -v]] each point's rows (float64, batch shapes kept)."""
    g = torch.Generator().manual_seed(2)
    X = torch.randn(2, 3, 12, 3, generator=g, dtype=torch.float64) * 0.4
    uv = torch.randn(2, 3, 12, 2, generator=g, dtype=torch.float64) * 0.3
    w = torch.rand(2, 3, 12, generator=g, dtype=torch.float64)
    A = projection_rows(uv)  # (..., 12, 2, 3)
    M_def = torch.einsum("...p,...pai,...paj->...ij", w, A, A)
    rhs_def = -torch.einsum("...p,...pai,...paj,...pj->...i", w, A, A, X)
    M, rhs = root_normal_equations(X, uv, w)
    assert M.shape == (2, 3, 3, 3) and rhs.shape == (2, 3, 3)
    torch.testing.assert_close(M, M_def, atol=1e-12, rtol=0)
    torch.testing.assert_close(rhs, rhs_def, atol=1e-12, rtol=0)


def test_refinement_recovers_a_perturbed_pose_from_the_keypoints(rec):
    truth = _world_local(rec)
    offsets, R, kp, ori, valid = _inputs(rec)
    start = _perturbed(truth, 15.0)
    before = _err_m(start, truth, offsets)
    out = refine_pose(start, offsets, R, kp, ori, valid, RefineConfig(iters=60))
    after = _err_m(out, truth, offsets)
    assert before > 0.03 and after < 0.5 * before, (before, after)
    # The root orientation (the pelvis IMU's) and the joints off the limb chains never move.
    fixed = [j for j in range(24) if j not in FREE_JOINTS]
    assert torch.equal(out[:, fixed], start[:, fixed])
    # Rotations stay rotations.
    eye = torch.eye(3).expand_as(out)
    assert torch.allclose(out @ out.transpose(-1, -2), eye, atol=1e-4)


def test_frames_without_confident_keypoints_are_returned_unchanged(rec):
    truth = _world_local(rec)
    offsets, R, kp, ori, valid = _inputs(rec)
    start = _perturbed(truth, 15.0)
    kp = kp.clone()
    kp[:20, :, 2] = 0.0  # out of view
    kp[20:30, :, 2] = 0.4  # every point below min_conf 0.5
    out = refine_pose(start, offsets, R, kp, ori, valid)
    assert torch.equal(out[:30], start[:30])
    assert not torch.equal(out[30:], start[30:])
    assert torch.equal(refine_pose(start, offsets, R, kp, ori, valid, RefineConfig(iters=0)), start)


def test_grossly_wrong_keypoints_barely_move_a_correct_pose(rec):
    """The robust kernel: steady detections 30-60 cm off the joints (each landmark shifted by a
    fixed 0.1 on the Z = 1 plane, so the jitter gate does not see them) must not drag a correct
    pose; with a kernel wider than the offsets they would."""
    truth = _world_local(rec)
    offsets, R, kp, ori, valid = _inputs(rec)
    g = torch.Generator().manual_seed(2)
    bad = kp.clone()
    shift = torch.randn(33, 2, generator=g)
    bad[..., :2] += 0.1 * shift / shift.norm(dim=-1, keepdim=True)
    assert _err_m(refine_pose(truth, offsets, R, bad, ori, valid), truth, offsets) < 0.01
    wide = RefineConfig(kernel_m=0.5)
    assert _err_m(refine_pose(truth, offsets, R, bad, ori, valid, wide), truth, offsets) > 0.03


def test_the_adaptive_kernel_is_a_clamped_multiple_of_each_frames_median_residual():
    from diffcap.inference.refine import _adaptive_k2

    cfg = RefineConfig(kernel_m=0.02, kernel_adapt=0.5, kernel_max_m=0.06)
    e = torch.tensor([[0.1] * 12, [0.01] * 12, [1.0] * 12, [0.1] * 6 + [5.0] * 6])  # metres
    w = torch.ones(4, 12)
    w[3, 6:] = 0.0  # the five-metre residuals of frame 3 are keypoints below min_conf
    k = _adaptive_k2(e.square(), w, cfg).sqrt().flatten()
    torch.testing.assert_close(k, torch.tensor([0.05, 0.02, 0.06, 0.05]))  # 0.5 x median, clamped
    shown = torch.tensor([True, True, False, True])  # the camera check failed in frame 2
    torch.testing.assert_close(_adaptive_k2(e.square(), w, cfg, shown).sqrt().flatten(),
                               torch.tensor([0.05, 0.02, 0.02, 0.05]))
    none = _adaptive_k2(e.square(), torch.zeros(4, 12), cfg)  # no confident keypoint: kernel_m
    assert none.sqrt().flatten().tolist() == pytest.approx([0.02] * 4)
    with pytest.raises(ValueError, match="kernel_max_m"):
        RefineConfig(kernel_m=0.05, kernel_adapt=0.5, kernel_max_m=0.03)
    with pytest.raises(ValueError, match="kernel_adapt"):
        RefineConfig(kernel_adapt=-1.0)


def test_the_adaptive_kernel_follows_a_pose_far_off_everywhere_and_not_a_few_wrong_keypoints(rec):
    """A diffusion pose 30 degrees off at every free joint sits 10+ cm from all keypoints (the
    detector model's, drifting and biased): the
    fixed 2 cm kernel takes them for outliers and barely moves it, the adaptive one widens and
    follows them. Three of twelve keypoints grossly wrong on a correct pose leave the frame's
    median, and so its kernel, where it was: the pose stays put (exact keypoints otherwise)."""
    truth = _world_local(rec)
    offsets, R, kp, ori, valid = _inputs(rec)
    fixed = RefineConfig(iters=3, kernel_m=0.02, prior=0.01)
    adapt = replace(fixed, kernel_adapt=0.6, kernel_max_m=0.08)
    start = _perturbed(truth, 30.0, seed=4)
    before = _err_m(start, truth, offsets)
    after_fixed = _err_m(refine_pose(start, offsets, R, kp, ori, valid, fixed), truth, offsets)
    after_adapt = _err_m(refine_pose(start, offsets, R, kp, ori, valid, adapt), truth, offsets)
    assert after_adapt < 0.8 * after_fixed and after_fixed < before, (before, after_fixed, after_adapt)
    from diffcap.indices import LANDMARK_JOINTS

    exact = synthesize_recording(procedural_walk(seconds=1.0, seed=5), "oracle", seed=3)
    truth = _world_local(exact)
    offsets, R, kp, ori, valid = _inputs(exact)
    bad = kp.clone()
    for lm in list(LANDMARK_JOINTS)[:3]:  # both shoulders and an elbow 0.1 off on the Z = 1 plane
        bad[:, lm, 0] += 0.1
    moved = _err_m(refine_pose(truth, offsets, R, bad, ori, valid, adapt), truth, offsets)
    assert moved < 0.005, moved


def test_the_camera_check_passes_the_subjects_limbs_and_not_limbs_drawn_elsewhere():
    """The forearms and lower legs as the keypoints draw them against their IMUs: exact keypoints
    agree in every frame; with each wrist and ankle keypoint turned 90 degrees about its elbow /
    knee in the image no frame does; a frame passes when more than half of its counted limbs,
    and at least two, agree (one of four turned: passes; two of four, or one of two: fails)."""
    from diffcap.inference.refine import _LANDMARKS_T, camera_agrees

    exact = synthesize_recording(procedural_walk(seconds=1.0, seed=5), "oracle", seed=3)
    offsets, R, kp, ori, valid = _inputs(exact)
    uv = kp.index_select(1, _LANDMARKS_T)[..., :2]
    w = torch.ones(uv.shape[:2])
    imu_R, ok = ori[:, :5], valid[:, :5].float()
    assert bool(camera_agrees(uv, w, imu_R, ok, offsets, R, 15.0).all())

    def turned(uv, pairs):
        out = uv.clone()
        for a, b in pairs:  # b turned 90 degrees about a on the image plane
            d = uv[:, b] - uv[:, a]
            out[:, b] = uv[:, a] + torch.stack([-d[:, 1], d[:, 0]], -1)
        return out

    limbs = [(2, 4), (3, 5), (8, 10), (9, 11)]  # elbow -> wrist, knee -> ankle (12-keypoint order)
    assert not bool(camera_agrees(turned(uv, limbs), w, imu_R, ok, offsets, R, 15.0).any())
    assert bool(camera_agrees(turned(uv, limbs[:1]), w, imu_R, ok, offsets, R, 15.0).all())  # 3 of 4
    assert not bool(camera_agrees(turned(uv, limbs[2:]), w, imu_R, ok, offsets, R, 15.0).any())  # 2 of 4
    w_arms = w.clone()
    w_arms[:, 8:] = 0.0  # the legs unseen: two limbs counted, one of them turned
    assert not bool(camera_agrees(turned(uv, limbs[:1]), w_arms, imu_R, ok, offsets, R, 15.0).any())
    assert bool(camera_agrees(uv, w_arms, imu_R, ok, offsets, R, 15.0).all())
    # without two usable limbs there is no evidence: the frame keeps the narrow kernel
    w_legs = w.clone()
    w_legs[:, [2, 3, 4, 5, 9]] = 0.0  # only the left leg's knee and ankle stay
    assert not bool(camera_agrees(uv, w_legs, imu_R, ok, offsets, R, 15.0).any())


def test_the_cauchy_kernel_follows_a_pose_far_off_where_geman_mcclure_stops(rec):
    """The same 30-degree-off pose: under the Cauchy kernel (its pull falls off as k² / r, not
    to nothing) a fixed 2 cm kernel follows the keypoints further than Geman-McClure's; a
    name that is not a kernel is refused."""
    truth = _world_local(rec)
    offsets, R, kp, ori, valid = _inputs(rec)
    gm = RefineConfig(iters=3, kernel_m=0.02, prior=0.01)
    cauchy = replace(gm, kernel_shape="cauchy")
    start = _perturbed(truth, 30.0, seed=4)
    after_gm = _err_m(refine_pose(start, offsets, R, kp, ori, valid, gm), truth, offsets)
    after_cauchy = _err_m(refine_pose(start, offsets, R, kp, ori, valid, cauchy), truth, offsets)
    assert after_cauchy < 0.9 * after_gm, (after_gm, after_cauchy)  # measured: GM 0.104, Cauchy 0.088 m
    pinned = replace(cauchy, kernel_adapt=0.6, kernel_max_m=0.02)  # the adaptive path, its clamp at 2 cm
    torch.testing.assert_close(refine_pose(start, offsets, R, kp, ori, valid, pinned),
                               refine_pose(start, offsets, R, kp, ori, valid, cauchy), rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="kernel_shape"):
        RefineConfig(kernel_shape="huber")
    # Per frame (refine.unsure_mm): the frames above it get the Cauchy kernel, the others
    # Geman-McClure, each as if the whole clip had its kernel (frames are fitted on their own).
    n = start.shape[0]
    doubt = torch.where(torch.arange(n) % 3 == 0, 40.0, 5.0)
    doubt[1] = float("nan")  # not known: the default kernel
    mixed = refine_pose(start, offsets, R, kp, ori, valid, replace(gm, unsure_mm=20.0), unsure_mm=doubt)
    on = doubt > 20.0
    torch.testing.assert_close(mixed[on], refine_pose(start, offsets, R, kp, ori, valid, cauchy)[on],
                               rtol=0, atol=1e-6)
    torch.testing.assert_close(mixed[~on], refine_pose(start, offsets, R, kp, ori, valid, gm)[~on],
                               rtol=0, atol=1e-6)
    # A frame whose knee and ankle keypoints fit the pose better swapped left for right
    # (MediaPipe's best-known failure) keeps Geman-McClure: its legs would pull the pose over.
    swapped = kp.clone()
    for a, b in ((25, 26), (27, 28)):
        swapped[:, [a, b]] = kp[:, [b, a]]
    near = _perturbed(truth, 5.0, seed=4)  # a diffusion pose near the truth
    everywhere = torch.full((n,), 40.0)
    gated = replace(gm, unsure_mm=20.0)

    def frames_equal(x, y):
        return ((x - y).abs().flatten(1).amax(1) < 1e-6)

    kept = refine_pose(near, offsets, R, swapped, ori, valid, gated, unsure_mm=everywhere)
    caught = frames_equal(kept, refine_pose(near, offsets, R, swapped, ori, valid, gm))
    assert caught.float().mean() > 0.7, caught.float().mean()  # measured: 85 % of a walk's frames
    followed = refine_pose(near, offsets, R, swapped, ori, valid, cauchy)
    assert frames_equal(kept[~caught], followed[~caught]).all()
    direct = refine_pose(near, offsets, R, kp, ori, valid, gated, unsure_mm=everywhere)
    assert frames_equal(direct, refine_pose(near, offsets, R, kp, ori, valid, cauchy)).all()  # no false alarm
    with pytest.raises(ValueError, match="unsure_shape"):
        RefineConfig(unsure_shape="huber")
    with pytest.raises(ValueError, match="unsure_frames"):
        RefineConfig(unsure_frames=0)
    with pytest.raises(ValueError, match="unsure_mm"):
        RefineConfig(unsure_mm=-1.0)


def _unsure_split(rec, gated: RefineConfig, unsure_value: float, **over):
    """A 30-degree-off pose refined with ``gated`` and with ``gated`` changed by ``over``, every
    second frame unsure (its disagreement ``unsure_value`` mm, the others' 5): the sure frames
    are checked to come out the same both ways; the unsure frames' errors (m) before and after
    the change, the second capture and the unsure frames' mask."""
    truth = _world_local(rec)
    offsets, R, kp, ori, valid = _inputs(rec)
    start = _perturbed(truth, 30.0, seed=4)
    doubt = torch.where(torch.arange(start.shape[0]) % 2 == 0, unsure_value, 5.0)
    on = doubt > gated.unsure_mm
    plain = refine_pose(start, offsets, R, kp, ori, valid, gated, unsure_mm=doubt)
    changed = refine_pose(start, offsets, R, kp, ori, valid, replace(gated, **over), unsure_mm=doubt)
    torch.testing.assert_close(changed[~on], plain[~on], rtol=0, atol=1e-6)
    errs = tuple(_err_m(x[on], truth[on], offsets) for x in (plain, changed))
    return errs, changed, on, (start, offsets, R, kp, ori, valid, doubt)


def test_the_unsure_prior_frees_only_the_unsure_frames(rec):
    """``unsure_prior_power``: the frames that take the unsure kernel are kept less firmly, the
    more the windows disagree (their fit follows the keypoints further from a pose far off),
    every other frame is refined exactly as without it, and power 0 changes nothing."""
    gated = RefineConfig(iters=3, kernel_m=0.02, prior=0.05, unsure_mm=20.0)
    # 5x the threshold: the prior / 25
    (err_plain, err_loose), loose, on, args = _unsure_split(rec, gated, 100.0, unsure_prior_power=2.0)
    assert err_loose < 0.95 * err_plain, (err_plain, err_loose)  # measured: 0.144 -> 0.060 m (start 0.216)
    *inputs, doubt = args
    fixed = refine_pose(*inputs, replace(gated, prior=0.002), unsure_mm=doubt)
    torch.testing.assert_close(loose[on], fixed[on], rtol=0, atol=1e-5)  # the same as prior 0.05 / 25
    _, same, _, _ = _unsure_split(rec, gated, 100.0, unsure_prior_power=0.0)
    torch.testing.assert_close(same, refine_pose(*inputs, gated, unsure_mm=doubt), rtol=0, atol=0)
    with pytest.raises(ValueError, match="unsure_prior_power"):
        RefineConfig(unsure_prior_power=-1.0)


def test_the_unsure_kernel_floor_widens_only_the_unsure_frames(rec):
    """``unsure_kernel_m``: the unsure (Cauchy) frames' kernel is at least this wide, so a pose far
    off follows its keypoints further there; the sure frames are refined exactly as without it."""
    gated = RefineConfig(iters=3, kernel_m=0.02, prior=0.01, unsure_mm=20.0)
    (err_plain, err_wide), _, _, _ = _unsure_split(rec, gated, 40.0, unsure_kernel_m=0.08)
    assert err_wide < 0.9 * err_plain, (err_plain, err_wide)  # measured: 0.086 -> 0.074 m
    # a second level of doubt: below unsure_kernel_from_mm the unsure frames keep the adaptive scale
    floor = dict(unsure_kernel_m=0.08)
    (_, err_shallow), _, _, _ = _unsure_split(rec, gated, 40.0, **floor, unsure_kernel_from_mm=50.0)
    assert err_shallow == pytest.approx(err_plain, abs=1e-7)
    (_, err_deep), _, _, _ = _unsure_split(rec, gated, 40.0, **floor, unsure_kernel_from_mm=30.0)
    assert err_deep == pytest.approx(err_wide, abs=1e-7)
    with pytest.raises(ValueError, match="unsure_kernel_m"):
        RefineConfig(unsure_kernel_m=-0.01)


def test_config_checks_and_round_trip():
    with pytest.raises(ValueError, match="kernel_m"):
        RefineConfig(kernel_m=0.0)
    with pytest.raises(ValueError, match="iters"):
        RefineConfig(iters=-1)
    with pytest.raises(ValueError, match="min_conf"):
        RefineConfig(min_conf=2.0)
    with pytest.raises(ValueError, match="history"):
        RefineConfig(history=0)
    assert RefineConfig(**RefineConfig(iters=7).to_dict()) == RefineConfig(iters=7)
    with pytest.raises(TypeError):
        RefineConfig(**(RefineConfig().to_dict() | {"bogus": 1}))


def test_keypoint_jitter_reads_the_noise_of_a_track_in_body_units():
    """A landmark moving at constant velocity has no jitter; i.i.d. Gaussian noise of sigma (per
    axis, in units of the body's image size) reads back as sigma; an unconfident track reads 0."""
    from diffcap.sensors.keypoint_geometry import keypoint_jitter

    T = 200
    t = torch.arange(T, dtype=torch.float32)[:, None]
    base = torch.zeros(T, 12, 3)
    base[..., 0] = torch.linspace(-0.1, 0.1, 12) + 0.002 * t  # bbox width 0.2 on the Z = 1 plane
    base[..., 1] = torch.linspace(-0.05, 0.05, 12) - 0.001 * t
    base[..., 2] = 0.9
    assert keypoint_jitter(base, 0.5, 15).abs().max() < 1e-4
    g = torch.Generator().manual_seed(0)
    noisy = base.clone()
    noisy[..., :2] += torch.randn(T, 12, 2, generator=g) * 0.03 * 0.2  # sigma 0.03 of the body's size
    est = keypoint_jitter(noisy, 0.5, 15)[20:]
    assert 0.024 < float(est.median()) < 0.036, float(est.median())
    noisy[..., 2] = 0.3
    assert torch.equal(keypoint_jitter(noisy, 0.5, 15), torch.zeros(T, 12))


def test_jittery_keypoints_do_not_drag_a_correct_pose(rec):
    """Keypoints with frame-to-frame noise (sigma 0.01 on the Z = 1 plane, a few cm at the
    subject): started at the true pose, the fit without the jitter gate is dragged away by them,
    the gated one stays close."""
    truth = _world_local(rec)
    offsets, R, kp, ori, valid = _inputs(rec)
    g = torch.Generator().manual_seed(4)
    shaky = kp.clone()
    shaky[..., :2] += torch.randn(shaky[..., :2].shape, generator=g) * 0.01
    gated = _err_m(refine_pose(truth, offsets, R, shaky, ori, valid), truth, offsets)
    ungated_fit = refine_pose(truth, offsets, R, shaky, ori, valid, RefineConfig(jitter_ref=1e3))
    ungated = _err_m(ungated_fit, truth, offsets)
    assert gated < 0.01 and ungated > 2 * gated, (gated, ungated)


def test_edge_cases_empty_nan_positions_and_a_single_frame(rec):
    truth = _world_local(rec)
    offsets, R, kp, ori, valid = _inputs(rec)
    assert refine_pose(truth[:0], offsets, R, kp[:0], ori[:0], valid[:0]).shape == (0, 24, 3, 3)
    one = refine_pose(_perturbed(truth[:1], 10.0), offsets, R, kp[:1], ori[:1], valid[:1])
    assert torch.isfinite(one).all()
    # A confident score without a position is no detection (not a point at the principal point).
    px = rec.kp2d.copy()
    px[:, :, :2] = np.nan
    z1 = keypoints_z1(px, np.linalg.inv(rec.K))
    assert torch.equal(z1[..., 2], torch.zeros_like(z1[..., 2])) and torch.isfinite(z1).all()
    start = _perturbed(truth, 10.0)
    assert torch.equal(refine_pose(start, offsets, R, z1, ori, valid), start)


def test_drifting_biased_keypoints_never_make_it_worse_where_the_ungated_fit_does():
    """Keypoints of the ``mediapipe-studio`` detector model (a constant bias of 1-2 cm per
    landmark, 2.4 cm of slowly drifting error, calibration error: docs/detector.md) on a 3 s
    walk, the pose started 2 degrees off on every limb joint (16 mm). The fit without its
    kernel and jitter gate follows the detector's errors (55 mm at seed 0), and so, less, did the
    settings chosen on exact keypoints until session 6 (17 mm); the shipped ones improve it."""
    import json

    from diffcap.inference.pipeline import resolve_checkpoint

    rec = synthesize_recording(procedural_walk(seconds=3.0, seed=8), "clean", seed=9)
    assert rec.meta["detector"]["model"] == "mediapipe-studio"
    truth = _world_local(rec)
    offsets, R, kp, ori, valid = _inputs(rec)
    header = json.loads((resolve_checkpoint(None) / "config.json").read_text())
    shipped = RefineConfig(**header["capture"]["refine"])
    ungated = replace(shipped, kernel_m=1.0, kernel_adapt=0.0, kernel_limb_adapt=0.0, jitter_ref=1e3)
    oracle_tuned = RefineConfig(kernel_m=0.02, prior=0.005, jitter_ref=0.005)
    fixed = replace(shipped, kernel_adapt=0.0, kernel_limb_adapt=0.0)  # the settings of sessions 12-20
    for seed in range(3):
        start = _perturbed(truth, 2.0, seed=seed)
        none = _err_m(start, truth, offsets)
        cfgs = (("shipped", shipped), ("ungated", ungated), ("oracle-tuned", oracle_tuned), ("fixed", fixed))
        fit = {name: _err_m(refine_pose(start, offsets, R, kp, ori, valid, cfg), truth, offsets)
               for name, cfg in cfgs}
        assert fit["ungated"] > 2 * none and fit["oracle-tuned"] > none, (seed, none, fit)
        # the shipped kernel widens a little with the detector's drift (session 21; and a limb's
        # own beyond 7 cm, session 32) and gains less here than the fixed 2 cm one, but never
        # makes it worse
        assert fit["shipped"] < 0.95 * none and fit["fixed"] < 0.8 * none, (seed, none, fit)


def test_direct_rotation_conversions_match_roma_at_every_angle():
    """The few-operation conversions the refinement's loop uses agree with roma's, from 0 (and
    sub-1e-7 rad) to exactly 180 degrees, where the log may return either sign of the axis."""
    import math

    from diffcap.geometry import matrix_to_axis_angle
    from diffcap.geometry.rotations import axis_angle_to_matrix_direct, matrix_to_axis_angle_direct

    g = torch.Generator().manual_seed(0)
    axis = torch.nn.functional.normalize(torch.randn(4000, 3, generator=g, dtype=torch.float64), dim=-1)
    near = math.pi - 1e-4
    bands = ((0.0, 1e-7), (1e-7, 1e-3), (1e-3, 1.5), (1.5, 3.1), (3.1, near), (near, math.pi))
    for lo, hi in bands:
        aa = axis * (lo + (hi - lo) * torch.rand(4000, 1, generator=g, dtype=torch.float64))
        truth = axis_angle_to_matrix(aa)  # float64 reference
        R = axis_angle_to_matrix_direct(aa.float())
        assert (R.double() - truth).abs().max() < 2e-6, (lo, hi)
        assert (axis_angle_to_matrix_direct(aa) - truth).abs().max() < 1e-12  # float64 in, float64 out
        back = matrix_to_axis_angle_direct(truth.float())
        assert (axis_angle_to_matrix(back.double()) - truth).abs().max() < 2e-6, (lo, hi)
        if hi < 3.0:  # away from 180 degrees the axis-angle itself is unique
            assert (back.double() - matrix_to_axis_angle(truth)).abs().max() < 2e-6, (lo, hi)
    half_turns = torch.diag_embed(torch.tensor([[1.0, -1, -1], [-1.0, 1, -1], [-1.0, -1, 1]]))
    back = matrix_to_axis_angle_direct(half_turns)
    assert torch.allclose(back.norm(dim=-1), torch.full((3,), math.pi))
    assert torch.allclose(axis_angle_to_matrix_direct(back), half_turns, atol=1e-6)
    assert torch.equal(matrix_to_axis_angle_direct(torch.eye(3).expand(2, 5, 3, 3)), torch.zeros(2, 5, 3))
    assert torch.equal(axis_angle_to_matrix_direct(torch.zeros(7, 3)), torch.eye(3).expand(7, 3, 3))


def test_gated_frames_leave_the_others_as_refining_them_all_does(rec):
    """Each frame is solved on its own: switching the first frames off (no confident keypoints)
    leaves them as given and every frame beyond their reach in the jitter gate (history + 2)
    as refined with all frames on."""
    truth = _world_local(rec)
    offsets, R, kp, ori, valid = _inputs(rec)
    start = _perturbed(truth, 10.0)
    cfg = RefineConfig()
    full = refine_pose(start, offsets, R, kp, ori, valid, cfg)
    off = kp.clone()
    off[:10, :, 2] = 0.0
    part = refine_pose(start, offsets, R, off, ori, valid, cfg)
    assert torch.equal(part[:10], start[:10])
    reach = 10 + cfg.history + 2
    assert (part[reach:] - full[reach:]).abs().max() < 1e-5


def test_a_failed_cholesky_factorisation_falls_back_to_a_general_solve(rec, monkeypatch):
    truth = _world_local(rec)
    offsets, R, kp, ori, valid = _inputs(rec)
    start = _perturbed(truth[:12], 10.0)
    args = (start, offsets, R, kp[:12], ori[:12], valid[:12])
    fast = refine_pose(*args)
    cholesky_ex = torch.linalg.cholesky_ex

    def failing(H, *a, **k):
        L, info = cholesky_ex(H, *a, **k)
        return L, torch.ones_like(info)

    monkeypatch.setattr(torch.linalg, "cholesky_ex", failing)
    slow = refine_pose(*args)
    assert not torch.equal(slow, start) and (slow - fast).abs().max() < 1e-4


def _one_arm_off(truth: torch.Tensor, deg: float) -> torch.Tensor:
    """The truth with the left upper arm turned by ``deg`` about the body's forward axis and the
    forearm keeping its world orientation (as the IMU lock leaves it): the elbow and wrist
    displaced together, the forearm's sensor still right."""
    from diffcap.body.skeleton import local_to_global

    out = truth.clone()
    turn = axis_angle_to_matrix(torch.tensor([0.0, 0.0, float(np.deg2rad(deg))])).expand(len(truth), 3, 3)
    out[:, 16] = truth[:, 16] @ turn
    g_true, g_out = local_to_global(truth), local_to_global(out)
    out[:, 18] = g_out[:, 16].transpose(-1, -2) @ g_true[:, 18]  # the forearm's world orientation kept
    return out


def test_a_limb_the_camera_shows_displaced_with_its_sensor_confirmed_takes_its_own_kernel():
    """One arm 25 degrees off, the rest of the body exact: the frame's median residual is small,
    so the frame's kernel stays narrow and the arm's keypoints (about 6 cm off across the image)
    barely pull; with kernel_limb_adapt the arm takes a scale of its own and comes back across
    the image (its error along the line of sight no camera sees). With its keypoints moved onto
    the other arm's, its forearm's direction no longer agrees: it keeps the frame's kernel."""
    rec = synthesize_recording(procedural_walk(seconds=1.0, seed=5), "oracle", seed=3)
    truth = _world_local(rec)
    offsets, R, kp, ori, valid = _inputs(rec)
    start = _one_arm_off(truth, 25.0)
    cfg = RefineConfig(iters=3, kernel_adapt=0.6, kernel_max_m=0.08, kernel_agree_deg=15.0, imu=0.006,
                       prior=0.01)
    arm = [18, 20]  # left elbow, wrist

    def arm_err_image(local):
        """Mean error of the arm's joints across the image (camera x, y), metres."""
        diff = (forward_kinematics(local, offsets)[1] - forward_kinematics(truth, offsets)[1]) @ R.T
        return float(diff[:, arm, :2].norm(dim=-1).mean())

    plain = refine_pose(start, offsets, R, kp, ori, valid, cfg)
    limb = refine_pose(start, offsets, R, kp, ori, valid, replace(cfg, kernel_limb_adapt=1.0,
                                                                  kernel_limb_max_m=0.15))
    before = arm_err_image(start)
    assert before > 0.05 and arm_err_image(plain) > 0.7 * before
    assert arm_err_image(limb) < 0.25 * arm_err_image(plain), (arm_err_image(plain), arm_err_image(limb))
    # only a displacement beyond kernel_limb_from_m: most frames' arm is beyond 5 cm, none 30 cm
    above = refine_pose(start, offsets, R, kp, ori, valid, replace(cfg, kernel_limb_adapt=1.0,
                        kernel_limb_max_m=0.15, kernel_limb_from_m=0.05))
    assert arm_err_image(limb) < arm_err_image(above) < 0.5 * arm_err_image(plain)
    far = refine_pose(start, offsets, R, kp, ori, valid, replace(cfg, kernel_limb_adapt=1.0,
                      kernel_limb_max_m=0.15, kernel_limb_from_m=0.3))
    assert torch.equal(far, plain)
    with pytest.raises(ValueError, match="kernel_limb_max_m"):
        RefineConfig(kernel_limb_adapt=1.0, kernel_m=0.2, kernel_limb_max_m=0.15)
    # the left arm's elbow and wrist keypoints turned 90 degrees about the shoulder's in the
    # image: its forearm points elsewhere than its sensor says, so no kernel of its own
    from diffcap.indices import MEDIAPIPE_INDEX as M
    wrong = kp.clone()
    sh = kp[:, M["left_shoulder"], :2]
    for name in ("left_elbow", "left_wrist"):
        d = kp[:, M[name], :2] - sh
        wrong[:, M[name], :2] = sh + torch.stack([-d[:, 1], d[:, 0]], -1)
    from diffcap.inference.refine import _LANDMARKS_T, segment_angles

    def agreeing(points):  # (frames, 4): each sensed segment within 15 degrees of its keypoints
        uv = points.index_select(1, _LANDMARKS_T)[..., :2]
        return segment_angles(uv, torch.ones(uv.shape[:2]), ori[:, :5], valid[:, :5], offsets, R) <= 15.0

    assert bool(agreeing(kp)[:, 0].all()) and not bool(agreeing(wrong)[:, 0].any())
    off = replace(cfg, kernel_limb_adapt=1.0, kernel_limb_max_m=0.15)
    assert arm_err_image(refine_pose(start, offsets, R, wrong, ori, valid, off)) == pytest.approx(
        arm_err_image(refine_pose(start, offsets, R, wrong, ori, valid, cfg)), abs=1e-3)


def test_the_limb_scales_rise_only_for_agreeing_limbs_beyond_the_threshold_and_unswapped_legs():
    """_limb_k2 on hand-made residuals (metres at depth), a frame kernel of 2 cm given as a number:
    the left arm (7.5 cm off, agreeing) takes 7.5 cm, the right arm (10 cm, disagreeing) keeps 2
    cm, the left leg (5 cm, below the 7 cm threshold) keeps 2 cm, the right leg (12 cm, capped at
    8 cm) only where the legs are not swapped; the shoulders and hips never change."""
    from diffcap.inference.refine import _SEGMENTS, _limb_k2

    cfg = RefineConfig(kernel_m=0.02, kernel_limb_adapt=1.0, kernel_limb_max_m=0.08, kernel_limb_from_m=0.07)
    e = torch.full((2, 12), 0.01)
    for (_, a, b, _), r in zip(_SEGMENTS, (0.075, 0.10, 0.05, 0.12), strict=True):
        e[:, [a, b]] = r
    limbs = torch.tensor([[True, False, True, True]] * 2)
    swapped = torch.tensor([False, True])
    k = _limb_k2(e.square(), torch.ones(2, 12), 0.02**2, limbs, swapped, cfg).sqrt()[..., 0]
    assert k.shape == (2, 12)
    (_, la, lb, _), (_, ra, rb, _), (_, lla, llb, _), (_, rla, rlb, _) = _SEGMENTS
    assert torch.allclose(k[:, [la, lb]], torch.tensor(0.075))
    assert torch.allclose(k[:, [ra, rb]], torch.tensor(0.02))
    assert torch.allclose(k[:, [lla, llb]], torch.tensor(0.02))
    assert torch.allclose(k[0, [rla, rlb]], torch.tensor(0.08))  # capped
    assert torch.allclose(k[1, [rla, rlb]], torch.tensor(0.02))  # swapped legs keep the frame's
    assert torch.allclose(k[:, [0, 1, 6, 7]], torch.tensor(0.02))  # shoulders, hips
