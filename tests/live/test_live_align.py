"""The frame clock: streams at their own rates and with drops -> one frame per 1/60 s."""

from __future__ import annotations

import numpy as np
import pytest

from diffcap.live.align import AlignConfig, FrameAligner
from diffcap.live.protocol import ImuSample, KpSample, ProtocolError

DT = 1 / 60


def imu(t: float, value: float = 0.0, sensors=range(6), valid: bool = True) -> ImuSample:
    s = tuple(sensors)
    return ImuSample(timestamp=t, sensors=s, ori=np.tile(np.eye(3, dtype=np.float32), (len(s), 1, 1)),
                     acc=np.full((len(s), 3), value, np.float32), valid=np.full(len(s), valid))


def kp(t: float, conf: float = 0.5) -> KpSample:
    k = np.zeros((33, 3), np.float32)
    k[:, 0], k[:, 2] = t, conf  # x carries the sample's time, to see which one a frame used
    return KpSample(timestamp=t, kp=k)


def test_in_step_streams_give_each_frame_when_its_keypoints_arrive():
    a = FrameAligner()
    for k in range(5):
        assert a.add_imu(imu(10 + k * DT, value=k)) == []  # waiting for the camera
        (f,) = a.add_kp(kp(10 + k * DT))
        assert f.index == k and abs(f.time - (10 + k * DT)) < 1e-9
        assert f.valid.all() and f.acc[0, 0] == k and f.kp[0, 0] == pytest.approx(10 + k * DT)
        assert f.confidence == pytest.approx(0.5)


def test_camera_at_30_fps_and_camera_loss():
    a = FrameAligner()
    frames = []
    for k in range(30):
        frames += a.add_imu(imu(k * DT))
        if k % 2 == 0 and k < 10:  # 30 fps, then the camera is lost
            frames += a.add_kp(kp(k * DT))
    frames += a.finish()
    assert [f.index for f in frames] == list(range(30))
    used = [f.kp[0, 0] if f.confidence > 0 else None for f in frames]
    assert used[1] == pytest.approx(0.0) and used[3] == pytest.approx(2 * DT)  # the latest, not a later one
    # Keypoints are used up to kp_max_age (0.1 s = 6 frames) old, then confidence 0.
    assert used[13] == pytest.approx(8 * DT) and all(u is None for u in used[15:])


def test_a_lost_camera_delays_frames_by_at_most_kp_wait():
    a = FrameAligner(AlignConfig(kp_wait=0.09))
    out = {}
    for k in range(20):
        for f in a.add_imu(imu(k * DT)):
            out[f.index] = k
    assert out and all(k - i == 6 for i, k in out.items())  # 0.09 s: 6 frames later
    assert FrameAligner(use_camera=False).add_imu(imu(0.0))[0].index == 0  # no camera: no wait


def test_per_sensor_messages_and_a_dropped_sensor():
    a = FrameAligner(use_camera=False)
    got = []
    for k in range(6):
        for i in range(6):
            if i == 3 and k >= 2:  # sensor 3 stops after frame 1
                continue
            got += a.add_imu(imu(k * DT, value=i, sensors=[i]))
    got += a.finish()
    assert [f.index for f in got] == list(range(6))
    assert all(f.valid[3] for f in got[:2])
    assert got[2].valid[3]  # a 1-frame-old sample is still fresh (imu_max_age 0.05 s)
    assert not got[5].valid[3] and all(f.valid[[0, 1, 2, 4, 5]].all() for f in got)
    # A reported dropout (valid false) is a dropout too.
    b = FrameAligner(use_camera=False)
    (f,) = b.add_imu(imu(0.0, valid=False))
    assert not f.valid.any() and np.array_equal(f.ori[0], np.eye(3))


def test_late_samples_are_counted_and_ignored_and_jumps_refused():
    a = FrameAligner(use_camera=False)
    for k in range(20):
        a.add_imu(imu(k * DT))
    assert a.add_imu(imu(0.0)) == [] and a.late == 1
    with pytest.raises(ProtocolError) as e:
        a.add_imu(imu(20 * DT + 5.0))
    assert e.value.field == "timestamp" and "reconnect" in e.value.problem
    assert a.add_imu(imu(20 * DT))[0].index == 20  # the stream goes on
