"""Synthesis of a Recording: ``oracle`` is the paper's (and our first model's) protocol bit for
bit; every other condition stores the camera as a calibration leaves it."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from diffcap.data.procedural import procedural_walk
from diffcap.data.synthesize import synthesize_recording
from diffcap.geometry import matrix_to_axis_angle
from diffcap.sensors.camera import Camera

# kp2d, K, cam_R, cam_t of synthesize_recording(procedural_walk(3.0, seed=1), "clean", seed=2)
# before the detector model (commit 3d4bc6c; tools/old_clean_fixture.py): what "oracle" must
# reproduce. Bit for bit on one CPU (checked on two); the bits differ between CPUs, so 1e-3 px.
OLD_CLEAN = Path(__file__).parents[1] / "fixtures" / "old_clean_3d4bc6c.npz"


def _matches_old_clean(rec) -> bool:
    with np.load(OLD_CLEAN) as old:
        return (np.allclose(rec.kp2d, old["walk_kp2d"], rtol=0, atol=1e-3)
                and all(np.allclose(getattr(rec, k), old[f"walk_{k}"], rtol=1e-6, atol=1e-7)
                        for k in ("K", "cam_R", "cam_t")))


@pytest.fixture(scope="module")
def walk():
    return procedural_walk(3.0, seed=1)


def test_oracle_is_the_old_clean_bit_for_bit(walk):
    rec = synthesize_recording(walk, "oracle", seed=2)
    assert _matches_old_clean(rec)
    assert rec.meta["detector"] == {"model": "oracle"}
    assert not _matches_old_clean(synthesize_recording(walk, "clean", seed=2))


def test_clean_stores_the_camera_as_a_calibration_leaves_it(walk):
    oracle = synthesize_recording(walk, "oracle", seed=2)  # the exact camera
    clean = synthesize_recording(walk, "clean", seed=2)  # the same camera, calibrated
    det = clean.meta["detector"]
    assert det["model"] == "mediapipe-studio" and 1.0 <= abs(det["clock_offset_frames"]) <= 3.0
    true, stored = Camera.from_dict(oracle.__dict__), Camera.from_dict(clean.__dict__)
    assert stored.K[0, 0] / true.K[0, 0] == pytest.approx(det["focal_scale"], abs=1e-4)
    assert stored.K[1, 1] / true.K[1, 1] == pytest.approx(det["focal_scale"], abs=1e-4)
    assert torch.equal(stored.K[:2, 2], true.K[:2, 2])
    assert torch.allclose(stored.center, true.center, atol=1e-4)  # the position is right
    angle = math.degrees(float(matrix_to_axis_angle((stored.R @ true.R.T).double()).norm()))
    assert angle == pytest.approx(det["rotation_error_deg"], abs=0.01) and angle <= 2.0 + 1e-3
    assert abs(det["focal_scale"] - 1) <= 0.03
    # The IMUs and the truth are the same capture.
    assert np.array_equal(clean.imu_acc, oracle.imu_acc) and np.array_equal(clean.gt_joints, oracle.gt_joints)


def test_same_seed_same_keypoints_for_every_condition(walk):
    for condition in ("clean", "occluded", "wrong-person", "swap-legs:0.5"):
        a = synthesize_recording(walk, condition, seed=7)
        b = synthesize_recording(walk, condition, seed=7)
        assert np.array_equal(a.kp2d, b.kp2d) and np.array_equal(a.cam_R, b.cam_R), condition
        assert a.meta == b.meta
