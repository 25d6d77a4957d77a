"""The size from the gait (diffcap.inference.gait_size): on a generated walk with joint-exact
keypoints the cue gives the body's size (metres: the skeleton scaled by 1.15 comes out 1.15
times the shape it was solved with), whatever the video's clock offset; without a gait there is
no cue; the body estimate fuses it only when asked."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from diffcap.body.skeleton import Skeleton
from diffcap.data.procedural import procedural_walk
from diffcap.data.synthesize import synthesize_recording
from diffcap.indices import PELVIS_IMU
from diffcap.inference.body_estimate import BodyEstimateConfig, BodyEstimator
from diffcap.inference.gait_size import LIMB_JOINTS, LIMB_LANDMARKS, bandpass, gait_scale, shifted
from diffcap.sensors.imu import ImuSites


@pytest.fixture(scope="module")
def walks():
    """A 12 s generated walk on its skeleton scaled by 1 and 1.15, joint-exact keypoints."""
    seq = procedural_walk(seconds=12.0, seed=0, gestures=False)
    out = {}
    for s in (1.0, 1.15):
        bigger = replace(seq.skeleton, offsets=seq.skeleton.offsets * s)
        sq = replace(seq, skeleton=bigger, trans=seq.trans * s)
        out[s] = synthesize_recording(sq, "oracle", seed=0)
    return out


def _cue(rec, scale, late=0.0):
    shape = (rec.gt_joints - rec.gt_joints[:, :1]) / scale  # the body at unit size
    site = ImuSites.from_offsets(torch.from_numpy(rec.rest_offsets).double()).offsets[PELVIS_IMU].numpy()
    kp = shifted(rec.kp2d.astype(np.float64), -late)  # the video ``late`` frames behind the IMUs
    return gait_scale(shape[:, LIMB_JOINTS], kp[:, LIMB_LANDMARKS], rec.K, rec.cam_R,
                      rec.imu_acc[:, PELVIS_IMU], rec.imu_ori[:, PELVIS_IMU], site, rec.fps)


@pytest.mark.parametrize("scale", [1.0, 1.15])
def test_the_gait_gives_the_size_in_metres_whatever_the_clock(walks, scale):
    on_time, late = _cue(walks[scale], scale), _cue(walks[scale], scale, late=2.0)
    for cue in (on_time, late):
        assert cue is not None and cue.scale == pytest.approx(scale, rel=0.01)
        assert cue.band_rms > 1.0 and cue.corr > 0.5  # a gait: the pelvis bobs, both sides agree
    assert late.clock_frames - on_time.clock_frames == pytest.approx(2.0)  # the offset is found


def test_no_gait_no_cue(walks):
    rec = walks[1.0]
    still = replace(rec, imu_acc=np.zeros_like(rec.imu_acc), imu_ori=np.broadcast_to(
        np.eye(3, dtype=rec.imu_ori.dtype), rec.imu_ori.shape).copy())
    cue = _cue(still, 1.0)
    assert cue is None or cue.band_rms < 1e-6  # nothing in the band: the estimate ignores it
    assert _cue(replace(rec, kp2d=rec.kp2d[:140], gt_joints=rec.gt_joints[:140],
                        imu_acc=rec.imu_acc[:140], imu_ori=rec.imu_ori[:140]), 1.0) is None  # too short


def test_the_estimate_fuses_the_gait_only_when_asked(walks):
    """Fed the true shape at unit size (its root frame the world's here), the estimate's gait cue
    is the true body's size (bone total over the neutral body's); with ``gait`` off there is none."""
    rec = walks[1.15]
    shape = (rec.gt_joints - rec.gt_joints[:, :1]) / 1.15
    neutral = Skeleton.smpl_neutral().offsets.norm(dim=-1)[1:22].sum()
    true = float(torch.from_numpy(rec.rest_offsets).norm(dim=-1)[1:22].sum() / neutral)
    est = {}
    for gait in (False, True):
        body = BodyEstimator(rec.K, rec.cam_R, rec.cam_t, BodyEstimateConfig(gait=gait), fps=rec.fps)
        body.update(torch.from_numpy(shape[:, 1:]).float(), torch.eye(3).expand(len(shape), 3, 3), rec.kp2d,
                    pelvis_imu=(rec.imu_ori[:, PELVIS_IMU], rec.imu_acc[:, PELVIS_IMU]))
        est[gait] = body.estimate()
    assert est[False].gait_size is None and est[True].gait_size == pytest.approx(true, rel=0.03)
    assert abs(est[True].size - true) <= abs(est[False].size - true) + 0.005


def test_the_band_keeps_the_gait_and_drops_the_rest():
    fps, t = 60.0, np.arange(600) / 60.0
    x = np.sin(2 * np.pi * 2.0 * t) + np.sin(2 * np.pi * 0.2 * t) + np.sin(2 * np.pi * 12.0 * t)
    y = bandpass(x, fps, 1.0, 4.0)
    core = slice(60, -60)
    assert np.allclose(y[core], np.sin(2 * np.pi * 2.0 * t)[core], atol=0.05)
