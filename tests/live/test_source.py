"""The real-sensor path without hardware: raw IMU lines over UDP -> ``diffcap source`` ->
``diffcap serve`` -> poses; and ``diffcap record-imu`` writing a calibration take."""

from __future__ import annotations

import asyncio
import socket
import threading
import time

import numpy as np
import torch
from live_helpers import server_thread

from diffcap.data.recording import Recording
from diffcap.geometry import matrix_to_quat
from diffcap.intake.calibration import ImuCalibration
from diffcap.intake.imu_csv import format_line, parse_line, read_imu_csv
from diffcap.live.source import calibrated_reading, record_imu, run_source


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _identity_calibration() -> ImuCalibration:
    return ImuCalibration(R_WI=torch.eye(3), R_SB=torch.eye(3).repeat(6, 1, 1), acc_bias=torch.zeros(6, 3))


BAD_DATAGRAMS = [b"garbage", b"\xff\xfe\xfd", b"0.1,9,1,0,0,0,0,0,0", b"0.1,0,1,0,0,0,nan,0,0",
                 b"0.1,0,3,0,0,0,0,0,0", b"1,2,3"]


def _send(rec: Recording, port: int, frames: int, start: threading.Event, bad: bool = True) -> None:
    """A vendor bridge: six raw lines per datagram at 60 Hz, with malformed datagrams mixed in."""
    q = matrix_to_quat(torch.from_numpy(rec.imu_ori).double()).numpy()
    start.wait(10)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        t0 = time.perf_counter()
        for f in range(frames):
            lines = [format_line(f / 60, i, q[f, i], rec.imu_acc[f, i]) for i in range(6)]
            s.sendto("\n".join(lines).encode(), ("127.0.0.1", port))
            if bad and f % 20 == 5:
                s.sendto(BAD_DATAGRAMS[(f // 20) % len(BAD_DATAGRAMS)], ("127.0.0.1", port))
            time.sleep(max(0.0, t0 + (f + 1) / 60 - time.perf_counter()))


def test_calibrated_reading_applies_mounting_and_bias():
    R_SB = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    calib = ImuCalibration(R_WI=torch.eye(3), R_SB=R_SB.repeat(6, 1, 1), acc_bias=torch.full((6, 3), 0.5))
    r = parse_line("0,pelvis,1,0,0,0,1,2,3")
    bone, acc = calibrated_reading(r, calib)
    assert np.allclose(bone, R_SB.numpy()) and np.allclose(acc, [0.5, 1.5, 2.5])


def test_udp_imu_source_streams_poses_and_survives_bad_datagrams(model, rec_path):
    rec = Recording.load(rec_path)
    port, frames = _free_udp_port(), 90
    start = threading.Event()
    with server_thread(model) as server:
        sender = threading.Thread(target=_send, args=(rec, port, frames, start), daemon=True)
        sender.start()

        async def run():
            task = asyncio.create_task(run_source(("127.0.0.1", server.port), port, _identity_calibration(),
                                                  seconds=frames / 60 + 0.8))
            await asyncio.sleep(0.3)  # the UDP socket is bound
            start.set()
            return await task

        stats = asyncio.run(run())
        sender.join(10)
    assert stats.readings == 6 * frames  # every good line arrived and was forwarded
    assert sum(stats.rejected.values()) >= 4, stats.rejected  # bad ones counted, none crashed it
    assert stats.poses >= frames - 20, stats.summary()  # poses came back for the stream


def test_record_imu_writes_a_readable_raw_take(rec_path, tmp_path):
    rec = Recording.load(rec_path)
    port, frames = _free_udp_port(), 30
    start = threading.Event()
    sender = threading.Thread(target=_send, args=(rec, port, frames, start, False), daemon=True)
    sender.start()
    out = tmp_path / "take.csv"

    async def run():
        task = asyncio.create_task(record_imu(port, out, seconds=frames / 60 + 0.6, arrival_clock=False))
        await asyncio.sleep(0.2)
        start.set()
        return await task

    stats = asyncio.run(run())
    assert stats.readings == 6 * frames
    raw = read_imu_csv(out)
    assert raw.valid.all() and len(raw.times) == frames
    q = matrix_to_quat(torch.from_numpy(rec.imu_ori[:frames]).double()).numpy()
    same = np.abs(np.abs((raw.quat_wxyz * q).sum(-1)) - 1) < 1e-5  # q and -q are one rotation
    assert same.all()


def test_source_with_a_video_as_the_camera_sends_keypoints_too(model, rec_path, tmp_path):
    """The camera side: MediaPipe on a video file (a real photo of a person), paced at its rate."""
    import pytest

    pytest.importorskip("mediapipe")
    cv2 = pytest.importorskip("cv2")
    import matplotlib.cbook as cbook
    from PIL import Image

    img = np.asarray(Image.open(cbook.get_sample_data("grace_hopper.jpg")).convert("RGB"))
    video = tmp_path / "cam.avi"
    vw = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30, (img.shape[1], img.shape[0]))
    for _ in range(120):  # 4 s: longer than the IMU stream, which ends the run here
        vw.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    vw.release()
    rec = Recording.load(rec_path)
    calib = ImuCalibration(R_WI=torch.eye(3), R_SB=torch.eye(3).repeat(6, 1, 1), acc_bias=torch.zeros(6, 3),
                           R_CW=torch.from_numpy(rec.cam_R).float())
    port, frames = _free_udp_port(), 90
    start = threading.Event()
    with server_thread(model) as server:
        threading.Thread(target=_send, args=(rec, port, frames, start, False), daemon=True).start()

        async def run():
            task = asyncio.create_task(run_source(("127.0.0.1", server.port), port, calib, video=str(video),
                                                  seconds=frames / 60 + 1.0))
            await asyncio.sleep(0.3)
            start.set()
            return await task

        stats = asyncio.run(run())
    assert stats.frames >= 30  # the video played at ~30 fps through the detector
    assert stats.readings == 6 * frames and stats.poses > 0, stats.summary()
