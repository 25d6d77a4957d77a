"""``diffcap replay``: a Recording streamed to a live server as if its sensors were live.

Per frame ``t`` one ``imu`` message (all six sensors) and one ``kp`` message, both stamped
``t / fps`` seconds, paced in real time (``speed`` 1), faster (``speed`` > 1) or as fast as the
server takes them (``speed`` None: TCP back-pressure paces it, nothing is dropped). The poses
come back on the same connection (``subscribe: true``) and are saved in the capture format.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from diffcap.data.features import VIRTUAL_CAM_R, has_camera
from diffcap.data.recording import Recording
from diffcap.errors import InputError
from diffcap.inference.offline import Capture
from diffcap.io.export import save_capture
from diffcap.live.protocol import (
    FPS,
    MAX_LINE,
    Pose,
    encode,
    hello_msg,
    imu_msg,
    kp_msg,
    parse_pose,
)

log = logging.getLogger("diffcap.live")


class ReplayError(RuntimeError):
    """The server refused the stream or went away."""


@dataclass
class ReplayResult:
    poses: list[Pose]
    """Received poses, in frame order."""
    server: dict
    """The server's hello (stride, latency_frames, model, ...)."""
    frames_sent: int
    errors: list[dict] = field(default_factory=list)
    """Non-fatal ``error`` messages the server sent back."""
    latency_s: list[float] = field(default_factory=list)
    """Per pose: wall time from sending its frame to receiving its pose, seconds."""

    @property
    def missing(self) -> list[int]:
        got = {p.frame for p in self.poses}
        return [k for k in range(self.frames_sent) if k not in got]

    def summary(self) -> str:
        """Poses back, the server's stride and the latency, in one line."""
        lat = self.latency_s
        return (f"{len(self.poses)}/{self.frames_sent} poses back, server stride {self.server.get('stride')}"
                + (f", latency mean {np.mean(lat):.3f} s, max {np.max(lat):.3f} s" if lat else ""))


def parse_address(spec: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:PORT`` for IPv6) -> (host, port)."""
    host, sep, port = spec.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"expected HOST:PORT, got {spec!r}")
    return host.strip("[]"), int(port)


def source_hello(rec: Recording, use_camera: bool = True, name: str = "") -> dict:
    """The ``hello`` of a source streaming ``rec`` (camera-less recordings: the virtual camera)."""
    cam_R = rec.cam_R if has_camera(rec) else VIRTUAL_CAM_R.numpy()
    msg = hello_msg("source", subscribe=True, joints=True, use_camera=use_camera, fps=FPS,
                    K=np.asarray(rec.K, np.float64).tolist(), image_size=[int(v) for v in rec.image_size],
                    cam_R=np.asarray(cam_R, np.float64).tolist(), name=name)
    if has_camera(rec):
        msg["cam_t"] = np.asarray(rec.cam_t, np.float64).tolist()
    if rec.rest_offsets is not None:
        msg["rest_offsets"] = np.asarray(rec.rest_offsets, np.float64).tolist()
    return msg


async def replay(rec: Recording, host: str, port: int, speed: float | None = 1.0, use_camera: bool = True,
                 name: str = "", timeout_s: float = 60.0) -> ReplayResult:
    """Stream ``rec`` to the server at ``host:port`` and collect its poses (see module doc)."""
    if rec.fps != FPS:
        raise ValueError(f"the live clock runs at {FPS:g} fps; this recording is {rec.fps:g} fps")
    if speed is not None and not speed > 0:
        raise ValueError(f"speed must be positive (or None: as fast as possible), got {speed}")
    reader, writer = await asyncio.open_connection(host, port, limit=2 * MAX_LINE)
    try:
        writer.write(encode(source_hello(rec, use_camera, name)))
        server = await asyncio.wait_for(_expect_hello(reader), timeout_s)
        result = ReplayResult(poses=[], server=server, frames_sent=rec.num_frames)
        sent_at: dict[int, float] = {}
        receiving = asyncio.create_task(_receive(reader, result, sent_at))
        start = time.perf_counter()
        for t in range(rec.num_frames):
            if speed is not None and (wait := start + t / (FPS * speed) - time.perf_counter()) > 0:
                await asyncio.sleep(wait)
            if receiving.done():  # the server ended the stream early: raise its reason
                await receiving
                break
            ts = t / FPS
            sent_at[t] = time.perf_counter()
            writer.write(encode(imu_msg(ts, rec.imu_ori[t], rec.imu_acc[t], rec.imu_valid[t])))
            writer.write(encode(kp_msg(ts, rec.kp2d[t])))
            await writer.drain()
        writer.write(encode({"type": "bye"}))
        await writer.drain()
        await asyncio.wait_for(receiving, timeout_s)
    finally:
        writer.close()
        try:
            await writer.wait_closed()
        except (ConnectionError, OSError):
            pass
    result.poses.sort(key=lambda p: p.frame)
    return result


async def _lines(reader: asyncio.StreamReader) -> AsyncIterator[dict]:
    while line := await reader.readline():
        if line.strip():
            yield json.loads(line)


async def _expect_hello(reader: asyncio.StreamReader) -> dict:
    async for msg in _lines(reader):
        if msg.get("type") == "hello":
            return msg
        if msg.get("type") == "error":
            raise ReplayError(f"server refused the stream: {msg.get('field')}: {msg.get('problem')}")
    raise ReplayError("server closed the connection before its hello")


async def _receive(reader: asyncio.StreamReader, result: ReplayResult, sent_at: dict[int, float]) -> None:
    async for msg in _lines(reader):
        kind = msg.get("type")
        if kind == "pose":
            pose = parse_pose(msg)
            result.poses.append(pose)
            if pose.frame in sent_at:
                result.latency_s.append(time.perf_counter() - sent_at[pose.frame])
        elif kind == "error":
            if msg.get("fatal"):
                raise ReplayError(f"server: {msg.get('field')}: {msg.get('problem')}")
            result.errors.append(msg)
            log.warning("server: %s: %s", msg.get("field"), msg.get("problem"))
        elif kind == "bye":
            return
    raise ReplayError(f"server closed the connection after {len(result.poses)} poses, before its bye")


def to_capture(poses: list[Pose], fps: float = FPS) -> tuple[Capture, np.ndarray]:
    """Received poses -> a :class:`Capture` and their timestamps (seconds), for ``save_capture``."""
    if not poses:
        raise ValueError("no poses received")
    local = torch.stack([p.local_rot for p in poses])
    trans = torch.stack([p.trans for p in poses])
    if any(p.joints is None for p in poses):
        raise ValueError("poses without joints: subscribe with 'joints': true")
    joints = torch.stack([p.joints for p in poses])  # type: ignore[misc]
    # The JDM estimate is not part of the pose stream; the capture format does not store it.
    cap = Capture(local_rot=local, joints=joints, trans=trans, jdm_joints=torch.zeros_like(joints), fps=fps)
    return cap, np.array([p.timestamp for p in poses], dtype=np.float64)


@dataclass(frozen=True)
class ReplayConfig:
    """``diffcap replay``: a Recording streamed to a live server as simulated sensors."""

    recording: str
    """A Recording .npz."""
    server: str = "127.0.0.1:8765"
    """HOST:PORT of diffcap serve."""
    speed: str = "1"
    """1 = real time, 2 = twice as fast, max = as fast as served."""
    method: Literal["diffcap", "diffcap-no-camera"] = "diffcap"
    """diffcap-no-camera: the server ignores the keypoints (IMU only)."""
    out: str | None = None
    """Save the poses (.npz, diffcap-capture format)."""


def replay_file(cfg: ReplayConfig) -> ReplayResult:
    """Replay ``cfg.recording`` to ``cfg.server`` (summarised); the poses saved to ``cfg.out`` if given."""
    try:
        host, port = parse_address(cfg.server)
        speed = None if cfg.speed == "max" else float(cfg.speed)
        if speed is not None and not speed > 0:
            raise ValueError(f"--speed must be positive or 'max', got {cfg.speed}")
    except ValueError as e:
        raise InputError("--server/--speed", str(e)) from None
    rec = Recording.load(cfg.recording)
    try:
        res = asyncio.run(replay(rec, host, port, speed=speed, use_camera=cfg.method == "diffcap",
                                 name=Path(cfg.recording).stem))
    except (OSError, ValueError, ReplayError, asyncio.TimeoutError) as e:
        raise InputError(cfg.server, f"replay failed: {e or type(e).__name__}") from None
    print(res.summary())
    if cfg.out and res.poses:
        cap, ts = to_capture(res.poses)
        meta = {"model": res.server.get("model", ""), "method": cfg.method, "mode": "live-replay",
                "stride": res.server.get("stride"), "server": cfg.server, "speed": cfg.speed,
                "source": cfg.recording, "missing_frames": res.missing}
        save_capture(cap, cfg.out, meta, timestamp=ts)
        print(f"wrote {cfg.out}")
    return res
