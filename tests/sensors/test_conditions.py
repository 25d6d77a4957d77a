"""Capture conditions on a 20 s procedural walk seen by a fixed camera (the detector model's
statistics: tests/sensors/test_detector.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from diffcap.sensors.camera import Camera, intrinsics, look_at_rotation
from diffcap.sensors.conditions import (
    CONDITION_NAMES,
    condition_stats,
    get_condition,
    synthesize_keypoints,
)
from diffcap.sensors.keypoints import FACE_LANDMARKS, LIMB_LANDMARKS, landmarks_from_body

SIZE = (1920, 1080)


@pytest.fixture(scope="module")
def landmarks(walk):
    return landmarks_from_body(*walk.fk())


def _kp(landmarks, camera, condition, seed=0):
    return synthesize_keypoints(landmarks, camera, condition, torch.Generator().manual_seed(seed))


def _longest_run(mask: torch.Tensor) -> int:
    best = run = 0
    for m in mask.tolist():
        run = run + 1 if m else 0
        best = max(best, run)
    return best


@pytest.mark.parametrize("condition", CONDITION_NAMES)
def test_shared_rules(landmarks, camera, condition):
    kp = _kp(landmarks, camera, condition)
    assert kp.shape == (len(landmarks), 33, 3) and kp.dtype == torch.float32
    conf = kp[..., 2]
    assert (conf >= 0).all() and (conf <= 1).all()
    assert torch.equal(kp[..., :2][conf == 0], torch.zeros(int((conf == 0).sum()), 2))
    assert condition_stats(kp, SIZE)["outside_image"] == 0.0
    assert torch.equal(kp, _kp(landmarks, camera, condition))  # deterministic
    assert not torch.equal(kp, _kp(landmarks, camera, condition, seed=1))


@pytest.mark.parametrize("condition", ["oracle", "clean"])
def test_in_view_conditions_are_confident(landmarks, camera, condition):
    kp = _kp(landmarks, camera, condition)
    stats = condition_stats(kp, SIZE)
    assert stats["limb_hidden"] == 0.0 and stats["out_of_view"] == 0.0
    limbs = kp[:, list(LIMB_LANDMARKS), 2]
    face = kp[:, list(FACE_LANDMARKS), 2]
    assert limbs.min() >= 0.85 and face.min() >= 0.75 and face.max() <= 0.95
    assert face.mean() < limbs.mean()
    # Confidences wander slowly rather than flicker.
    assert (conf_step := (kp[1:, :, 2] - kp[:-1, :, 2]).abs().max()) < 0.05, conf_step


def test_oracle_is_joint_exact_and_clean_is_not(landmarks, camera):
    true_uv, _ = camera.project(landmarks)
    err = (_kp(landmarks, camera, "oracle")[..., :2] - true_uv).norm(dim=-1)
    # N(0, 0.003 (1 - c)) on Z=1 is under a pixel of std at f = 1200 px.
    assert err.mean() < 1.0 and err.max() < 6.0
    # The detector model: a few cm at ~8 m, several pixels (docs/detector.md).
    clean = (_kp(landmarks, camera, "clean")[..., :2] - true_uv).norm(dim=-1)
    assert 3.0 < float(clean.median()) < 15.0


def test_oracle_keypoints_are_the_old_clean_ones_bit_for_bit():
    """``oracle`` is exactly what ``clean`` was before the detector model (commit 3d4bc6c)."""
    t = torch.arange(240, dtype=torch.float32)[:, None] / 60
    k = torch.arange(33, dtype=torch.float32)[None]
    lm = torch.stack([0.3 * torch.sin(0.7 * k + 2 * t) + 0.02 * k - 0.3, 0.05 * k * torch.cos(t),
                      0.1 * torch.cos(k + t)], -1)
    eye = torch.tensor([0.0, 1.0, 5.0])
    R = look_at_rotation(eye, torch.tensor([0.0, 0.5, 0.0]))
    cam = Camera(intrinsics(1300.0, *SIZE), R, -(R @ eye), *SIZE)
    kp = synthesize_keypoints(lm, cam, "oracle", torch.Generator().manual_seed(7))
    # tools/old_clean_fixture.py; bit for bit on one CPU, but the bits differ between CPUs
    with np.load(Path(__file__).parents[1] / "fixtures" / "old_clean_3d4bc6c.npz") as old:
        assert np.allclose(kp.numpy(), old["synthetic_kp"], rtol=0, atol=1e-3)
        clean = synthesize_keypoints(lm, cam, "clean", torch.Generator().manual_seed(7))
        assert not np.allclose(clean.numpy(), old["synthetic_kp"], rtol=0, atol=1e-3)


def test_noisy_adds_gaussian_noise_on_the_z1_plane(landmarks, camera):
    clean = _kp(landmarks, camera, "clean")
    for spec, sigma in (("noisy", 0.05), ("noisy:0.01", 0.01)):
        noisy = _kp(landmarks, camera, spec)
        both = (clean[..., 2] > 0) & (noisy[..., 2] > 0)
        diff = camera.pixels_to_z1(noisy[..., :2]) - camera.pixels_to_z1(clean[..., :2])
        std = float(diff[both].std())
        assert abs(std - sigma) < 0.1 * sigma, (spec, std)
        assert torch.equal(noisy[..., 2][both], clean[..., 2][both])  # same confidences
    assert get_condition("noisy:0.2").noise_sigma == 0.2
    for bad in ("foggy", "noisy:x", "clean:0.1", "noisy:-1", "oracle:1"):
        with pytest.raises(ValueError):
            get_condition(bad)


def test_occluded_hides_limbs_for_stretches(landmarks, camera):
    for seed in range(4):
        kp = _kp(landmarks, camera, "occluded", seed)
        stats = condition_stats(kp, SIZE)
        assert 0.2 <= stats["limb_hidden"] <= 0.6, stats
        assert stats["out_of_view"] == 0.0
        hidden_frames = (kp[:, list(LIMB_LANDMARKS), 2] < 0.5).any(-1)
        assert _longest_run(hidden_frames) >= 60  # occluders stay for seconds, not frames
        low = (kp[..., 2] < 0.5) & (kp[..., 2] > 0)
        assert kp[..., 2][low].max() <= 0.4
        # Occluded is clean (the same detector draws) with guessed, wrong positions where hidden.
        clean = _kp(landmarks, camera, "clean", seed)
        seen = kp[..., 2] >= 0.5
        assert torch.equal(kp[seen], clean[seen])
        assert (kp[..., :2] - clean[..., :2]).norm(dim=-1)[low].mean() > 20.0


def test_out_of_view_removes_the_subject_for_stretches(landmarks, camera):
    for seed in range(4):
        kp = _kp(landmarks, camera, "out-of-view", seed)
        stats = condition_stats(kp, SIZE)
        assert stats["out_of_view"] >= 0.3, stats
        missed = (kp[..., 2] == 0).all(-1)
        assert torch.equal(kp[missed], torch.zeros(int(missed.sum()), 33, 3))
        assert _longest_run(missed) >= 60
        assert stats["no_detection"] >= 0.25
        # Partially visible frames exist too (the edge sweeps over the body).
        partial = ((kp[..., 2] > 0).sum(-1) > 0) & ((kp[..., 2] == 0).sum(-1) > 0)
        assert partial.any()


def test_points_behind_the_camera_get_zero_confidence(landmarks):
    eye = torch.tensor([0.0, 1.0, 0.0])  # in the middle of the walking circle
    R = look_at_rotation(eye, torch.tensor([5.0, 1.0, 0.0]))
    cam = Camera(intrinsics(1200.0, *SIZE), R, -(R @ eye), *SIZE)
    kp = _kp(landmarks, cam, "clean")
    behind = cam.to_camera(landmarks)[..., 2] <= 0
    assert behind.any()
    assert (kp[..., 2][behind] == 0).all()
    assert (kp[..., 2] > 0).any()
