"""``diffcap source`` / ``diffcap record-imu``: real sensors into ``diffcap serve``.

The IMU side listens for raw lines (:mod:`diffcap.intake.imu_csv`) on a UDP port, as vendor
bridges send them; each reading is calibrated (``diffcap calibrate``) into a bone orientation
and a free acceleration in the project world and forwarded as a one-sensor ``imu`` message
(protocol v1). The camera side runs MediaPipe Pose on a webcam or video in a thread and
forwards ``kp`` messages. Clock: every reading and every camera frame is stamped with this
machine's wall clock (``time.time()``) when it arrives, so both share one clock; the
calibration's video-minus-IMU offset (``--jump``), if any, is taken off the camera's stamps.

Bad datagrams never stop the bridge: each is dropped with a logged reason (rate-limited) and
counted; the counts are printed at the end.
"""

from __future__ import annotations

import asyncio
import logging
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from diffcap.errors import InputError
from diffcap.geometry import quat_to_matrix
from diffcap.indices import FPS
from diffcap.intake.calibration import ImuCalibration, free_acceleration_world
from diffcap.intake.detect import parse_intrinsics
from diffcap.intake.imu_csv import ImuLineError, QuatOrder, RawReading, format_line, parse_line
from diffcap.intake.rig import load_calibration
from diffcap.live.protocol import MAX_LINE, encode, hello_msg, kp_msg
from diffcap.live.replay import parse_address

log = logging.getLogger("diffcap.source")
MAX_DATAGRAM = 65507


@dataclass
class BridgeStats:
    readings: int = 0
    frames: int = 0
    poses: int = 0
    rejected: Counter = field(default_factory=Counter)

    def summary(self) -> str:
        bad = ", ".join(f"{k}: {v}" for k, v in self.rejected.most_common()) or "none"
        return (
            f"{self.readings} IMU readings, {self.frames} camera frames, {self.poses} poses back; "
            f"rejected: {bad}"
        )


def calibrated_reading(r: RawReading, calib: ImuCalibration) -> tuple[np.ndarray, np.ndarray]:
    """One raw reading -> (bone orientation (3, 3), free acceleration (3,) m/s²), world frame."""
    R_IS = quat_to_matrix(torch.tensor(r.quat_wxyz, dtype=torch.float64)).float()
    bone = calib.R_WI @ R_IS @ calib.R_SB[r.sensor]
    acc = (
        free_acceleration_world(
            torch.tensor(r.acc)[None, None], R_IS[None, None], calib.R_WI, calib.acc_format
        )[0, 0]
        - calib.acc_bias[r.sensor]
    )
    return bone.numpy().astype(np.float64), acc.numpy().astype(np.float64)


class _UdpLines(asyncio.DatagramProtocol):
    """Parses each datagram into readings; bad lines are counted and dropped."""

    def __init__(self, on_reading, stats: BridgeStats, quat_order: str):
        self.on_reading, self.stats, self.quat_order = on_reading, stats, quat_order
        self._last_log = 0.0

    def datagram_received(self, data: bytes, addr) -> None:
        now = time.time()
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError:
            return self._reject("not UTF-8", addr)
        for line in text.splitlines():
            try:
                r = parse_line(line, "datagram", self.quat_order)
            except ImuLineError as e:
                self._reject(e.problem.split(":")[0], addr, str(e))
                continue
            if r is not None:
                self.stats.readings += 1
                self.on_reading(now, r)

    def _reject(self, why: str, addr, detail: str = "") -> None:
        self.stats.rejected[why] += 1
        if time.monotonic() - self._last_log > 1.0:  # at most one log line a second
            self._last_log = time.monotonic()
            log.warning("dropped a reading from %s: %s", addr, detail or why)


async def record_imu(
    port: int,
    out: str | Path,
    seconds: float,
    host: str = "127.0.0.1",
    quat_order: str = "wxyz",
    arrival_clock: bool = True,
) -> BridgeStats:
    """Write every valid reading received on ``host:port`` for ``seconds`` to a raw CSV
    (w-first quaternions), stamped on arrival (or with the sender's stamp)."""
    stats = BridgeStats()
    rows: list[str] = []

    def keep(now: float, r: RawReading) -> None:
        rows.append(format_line(now if arrival_clock else r.t, r.sensor, r.quat_wxyz, r.acc))

    loop = asyncio.get_running_loop()
    transport, _ = await loop.create_datagram_endpoint(
        lambda: _UdpLines(keep, stats, quat_order), local_addr=(host, port)
    )
    try:
        await asyncio.sleep(seconds)
    finally:
        transport.close()
    out = Path(out)
    tmp = out.with_name(out.name + ".part")
    tmp.write_text("timestamp_s,sensor,qw,qx,qy,qz,ax,ay,az\n" + "\n".join(rows) + "\n")
    tmp.replace(out)
    return stats


def _camera_thread(
    cap, loop, queue: asyncio.Queue, stop: threading.Event, stats: BridgeStats, pace: bool
) -> None:
    """Detect keypoints on every frame of an opened cv2 capture; ``pace``: a video file is
    played at its own rate (a camera delivers frames in real time by itself)."""
    from diffcap.intake.detect import PoseDetector, frames

    def put(item) -> None:
        if not loop.is_closed():
            loop.call_soon_threadsafe(_put_latest, queue, item)

    t0 = None
    try:
        with PoseDetector() as det:
            for t_file, rgb in frames(cap):
                if stop.is_set():
                    return
                if pace:
                    t0 = time.monotonic() - t_file if t0 is None else t0
                    time.sleep(max(0.0, t0 + t_file - time.monotonic()))
                t = time.time()
                kp = det(rgb)
                stats.frames += 1
                put((t, kp))
    except Exception as e:  # a camera unplugged mid-stream: the bridge goes on IMU-only
        log.warning("camera stopped: %s", e)
    finally:
        cap.release()
        put(None)


def _put_latest(queue: asyncio.Queue, item) -> None:
    """Bounded: when the sender falls behind, the oldest camera frame goes."""
    if queue.full():
        queue.get_nowait()
    queue.put_nowait(item)


async def run_source(
    server: tuple[str, int],
    imu_port: int,
    calib: ImuCalibration,
    quat_order: str = "wxyz",
    video: str | int | None = None,
    K: np.ndarray | None = None,
    seconds: float | None = None,
    imu_host: str = "127.0.0.1",
    name: str = "live",
    stats: BridgeStats | None = None,
) -> BridgeStats:
    """Bridge UDP IMU readings (and a camera or video) to the server until ``seconds`` pass,
    the video ends, or the task is cancelled (Ctrl-C). ``stats`` (optional) is filled in
    place, so a caller still has the counts after an interruption."""
    from diffcap.intake.detect import default_intrinsics, open_video

    use_camera = video is not None
    if use_camera and calib.R_CW is None:
        raise ValueError("a camera needs the IMU-camera rotation: calibrate with --camera-align")
    stats = stats if stats is not None else BridgeStats()
    cap, size = None, (640, 480)
    if use_camera:
        import cv2

        cap = open_video(video)  # InputError now, before anything is connected
        size = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
    K = default_intrinsics(*size) if K is None else K
    loop = asyncio.get_running_loop()
    stop = threading.Event()
    transport = writer = back = None
    try:
        reader, writer = await asyncio.open_connection(*server, limit=2 * MAX_LINE)
        cam_R = calib.R_CW.numpy() if calib.R_CW is not None else np.eye(3)
        writer.write(
            encode(
                hello_msg(
                    "source",
                    subscribe=True,
                    joints=False,
                    use_camera=use_camera,
                    fps=FPS,
                    K=np.asarray(K, np.float64).tolist(),
                    image_size=list(size),
                    cam_R=np.asarray(cam_R, np.float64).tolist(),
                    name=name,
                )
            )
        )
        offset = calib.time_offset_s or 0.0

        def forward(now: float, r: RawReading) -> None:
            bone, acc = calibrated_reading(r, calib)
            if not (np.isfinite(bone).all() and np.isfinite(acc).all()):
                stats.rejected["not finite after calibration"] += 1
                return
            writer.write(
                encode(
                    {
                        "type": "imu",
                        "timestamp": now,
                        "sensor": r.sensor,
                        "ori": bone.tolist(),
                        "acc": acc.tolist(),
                        "valid": True,
                    }
                )
            )

        async def replies() -> None:
            try:
                while line := await reader.readline():
                    if b'"type": "pose"' in line or b'"type":"pose"' in line:
                        stats.poses += 1
                    elif b'"error"' in line:
                        log.warning("server: %s", line.decode(errors="replace").strip()[:200])
            except (ValueError, ConnectionError) as e:  # an over-long line, a reset
                log.warning("server connection: %s", e)

        transport, _ = await loop.create_datagram_endpoint(
            lambda: _UdpLines(forward, stats, quat_order), local_addr=(imu_host, imu_port)
        )
        queue: asyncio.Queue = asyncio.Queue(maxsize=4)
        if cap is not None:
            threading.Thread(
                target=_camera_thread,
                args=(cap, loop, queue, stop, stats, isinstance(video, str)),
                daemon=True,
            ).start()
            cap = None  # the thread owns (and releases) it now
        back = asyncio.create_task(replies())
        t_end = None if seconds is None else time.monotonic() + seconds
        while t_end is None or time.monotonic() < t_end:
            if use_camera:
                try:
                    item = await asyncio.wait_for(queue.get(), 0.05)
                except asyncio.TimeoutError:
                    item = ...
                if item is None:
                    break  # the video ended (or the camera stopped)
                if item is not ...:
                    t, kp = item
                    writer.write(encode(kp_msg(t - offset, kp)))
            else:
                await asyncio.sleep(0.05)
            await writer.drain()
            if back.done():
                break
    finally:
        stop.set()
        if cap is not None:
            cap.release()
        if transport is not None:
            transport.close()
        if writer is not None:
            try:
                writer.write(encode({"type": "bye"}))
                await writer.drain()
                if back is not None:
                    await asyncio.wait_for(back, 5.0)
            except (asyncio.TimeoutError, ConnectionError, OSError):
                pass
            writer.close()
    return stats


@dataclass(frozen=True)
class RecordImuConfig:
    """``diffcap record-imu``: raw IMU lines arriving over UDP, saved to a CSV (calibration takes)."""

    udp: int
    """UDP port the IMU bridge sends to."""
    seconds: float
    """How long to record."""
    out: str
    """Raw CSV to write (w-first quaternions)."""
    host: str = "127.0.0.1"
    """Address to listen on."""
    quat_order: QuatOrder = "wxyz"
    """Of the incoming lines."""
    sender_clock: bool = False
    """Keep the sender's timestamps, not the arrival times."""


def record_imu_take(cfg: RecordImuConfig) -> BridgeStats:
    """:func:`record_imu` with the settings of ``cfg``, announced on stderr and summarised."""
    print(f"recording raw IMU lines from udp {cfg.host}:{cfg.udp} for {cfg.seconds:g} s ...", file=sys.stderr)
    stats = asyncio.run(record_imu(cfg.udp, cfg.out, cfg.seconds, host=cfg.host, quat_order=cfg.quat_order,
                                   arrival_clock=not cfg.sender_clock))
    print(f"wrote {cfg.out}: {stats.summary()}")
    return stats


@dataclass(frozen=True)
class SourceConfig:
    """``diffcap source``: calibrated UDP IMUs (and a webcam or video) into ``diffcap serve``."""

    imu_udp: int
    """UDP port the IMU bridge sends raw lines to."""
    calibration: str
    """Calibration JSON of diffcap calibrate."""
    server: str = "127.0.0.1:8765"
    """HOST:PORT of diffcap serve."""
    imu_host: str = "127.0.0.1"
    """Address to listen on for IMU lines."""
    quat_order: QuatOrder = "wxyz"
    """Of the incoming UDP lines."""
    camera: int | None = None
    """Webcam index for keypoints (omit: IMU only)."""
    video: str | None = None
    """Or a video file played as the camera."""
    intrinsics: str | None = None
    """fx,fy,cx,cy pixels (default: a webcam-like guess)."""
    seconds: float | None = None
    """Stop after this long (default: Ctrl-C)."""

    def __post_init__(self) -> None:
        if self.camera is not None and self.video is not None:
            raise ValueError("give --camera or --video, not both")


def bridge(cfg: SourceConfig) -> BridgeStats:
    """Run the live source of ``cfg`` until it ends (Ctrl-C, ``seconds``, end of the video); the
    counts are printed."""
    calib, _ = load_calibration(cfg.calibration)
    try:
        server = parse_address(cfg.server)
    except ValueError as e:
        raise InputError("--server", str(e)) from None
    video = cfg.video if cfg.video is not None else cfg.camera
    K = parse_intrinsics(cfg.intrinsics) if cfg.intrinsics else None
    stats = BridgeStats()
    try:
        asyncio.run(run_source(server, cfg.imu_udp, calib, quat_order=cfg.quat_order, video=video, K=K,
                               seconds=cfg.seconds, imu_host=cfg.imu_host, stats=stats))
    except KeyboardInterrupt:
        pass
    except (ConnectionError, OSError, ValueError) as e:
        raise InputError(cfg.server, f"source stopped: {e}") from None
    print(stats.summary())
    return stats
