"""Sensor streams at their own rates, with drops -> frames on the 60 fps clock of the IMUs.

Frame ``k`` is at ``t0 + k / fps`` on the source's clock, ``t0`` the first IMU timestamp. For
each frame, each sensor and the camera contribute their latest sample up to half a frame after
the frame time; a sensor sample older than ``imu_max_age`` counts as a dropout (``valid`` False)
and keypoints older than ``kp_max_age`` as missing (confidence 0). A frame is final once every
stream has reached it, or once the IMU clock is ``imu_wait`` / ``kp_wait`` past it (a stream
that dropped out does not stall the others longer than that), or at the end of the stream.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field

import numpy as np
from jaxtyping import Bool, Float

from diffcap.indices import FPS, NUM_IMUS, NUM_KPTS
from diffcap.live.protocol import ImuSample, KpSample, ProtocolError


@dataclass(frozen=True)
class AlignConfig:
    fps: float = FPS
    """Frame clock, frames per second."""
    imu_max_age: float = 0.05
    """Seconds: an IMU sample older than this at a frame's time counts as a dropout."""
    imu_wait: float = 1 / 60
    """Seconds past a frame the IMU clock may run before a missing sensor is given up on."""
    kp_max_age: float = 0.1
    """Seconds: keypoints older than this at a frame's time are missing (confidence 0)."""
    kp_wait: float = 0.1
    """Seconds past a frame the IMU clock may run while waiting for its keypoints."""
    max_jump: float = 2.0
    """Seconds: an IMU timestamp further ahead of the stream is refused (reconnect after a pause)."""
    max_samples: int = 1024
    """Most samples kept per stream."""


@dataclass
class Frame:
    """One frame on the clock, ready for :meth:`StreamingEngine.push`."""

    index: int
    time: float
    """Seconds, the source's clock."""
    ori: Float[np.ndarray, "imus 3 3"]
    acc: Float[np.ndarray, "imus 3"]
    valid: Bool[np.ndarray, " imus"]
    kp: Float[np.ndarray, "kpts 3"]

    @property
    def confidence(self) -> float:
        """Mean keypoint confidence of the frame (0 without keypoints)."""
        return float(self.kp[:, 2].mean())


@dataclass
class _Stream:
    """Time-sorted samples of one sensor or of the camera."""

    times: list[float] = field(default_factory=list)
    values: list[tuple] = field(default_factory=list)

    def add(self, t: float, value: tuple, keep: int) -> None:
        i = bisect.bisect_right(self.times, t)
        self.times.insert(i, t)
        self.values.insert(i, value)
        if len(self.times) > keep:
            del self.times[: len(self.times) - keep], self.values[: len(self.values) - keep]

    def latest(self) -> float:
        return self.times[-1] if self.times else -np.inf

    def at(self, t_max: float, t_min: float) -> tuple | None:
        """Latest sample with t_min <= t <= t_max."""
        i = bisect.bisect_right(self.times, t_max) - 1
        return self.values[i] if i >= 0 and self.times[i] >= t_min else None

    def forget_before(self, t: float) -> None:
        i = bisect.bisect_left(self.times, t)
        del self.times[:i], self.values[:i]


class FrameAligner:
    """Feed samples in arrival order; each call returns the frames that became final."""

    def __init__(self, config: AlignConfig | None = None, use_camera: bool = True):
        self.cfg = config or AlignConfig()
        self.use_camera = use_camera
        self.imus = [_Stream() for _ in range(NUM_IMUS)]
        self.cam = _Stream()
        self.t0: float | None = None
        self.clock = -np.inf  # newest IMU timestamp
        self.next = 0  # index of the first frame not yet final
        self.late = 0  # samples that arrived after their frames were final

    def frame_time(self, k: int) -> float:
        return (self.t0 or 0.0) + k / self.cfg.fps

    def _is_late(self, t: float, max_age: float) -> bool:
        late = self.t0 is not None and t < self.frame_time(self.next) - max_age - 0.5 / self.cfg.fps
        self.late += late
        return late

    def add_imu(self, s: ImuSample) -> list[Frame]:
        if self.t0 is None:
            self.t0 = s.timestamp
        elif s.timestamp > self.clock + self.cfg.max_jump:
            raise ProtocolError("timestamp", f"jumps {s.timestamp - self.clock:.3g} s ahead of the stream "
                                f"(more than {self.cfg.max_jump:g} s); reconnect after a pause")
        if self._is_late(s.timestamp, self.cfg.imu_max_age):
            return []
        for j, i in enumerate(s.sensors):
            self.imus[i].add(s.timestamp, (s.ori[j], s.acc[j], bool(s.valid[j])), self.cfg.max_samples)
        self.clock = max(self.clock, s.timestamp)
        return self._ready(final=False)

    def add_kp(self, s: KpSample) -> list[Frame]:
        if self._is_late(s.timestamp, self.cfg.kp_max_age):
            return []
        self.cam.add(s.timestamp, (s.kp,), self.cfg.max_samples)
        return self._ready(final=False)

    def finish(self) -> list[Frame]:
        """End of stream: every frame the IMU clock reached is final."""
        return self._ready(final=True)

    def _ready(self, final: bool) -> list[Frame]:
        out: list[Frame] = []
        if self.t0 is None:
            return out
        h = 0.5 / self.cfg.fps
        while (f := self.frame_time(self.next)) <= self.clock + h:
            imu_done = min(s.latest() for s in self.imus) >= f - h or self.clock >= f + self.cfg.imu_wait
            kp_done = (not self.use_camera or self.cam.latest() >= f - h
                       or self.clock >= f + self.cfg.kp_wait)
            if not (final or (imu_done and kp_done)):
                break
            out.append(self._frame(self.next, f, h))
            self.next += 1
        self._forget()
        return out

    def _frame(self, k: int, f: float, h: float) -> Frame:
        ori = np.tile(np.eye(3, dtype=np.float32), (NUM_IMUS, 1, 1))
        acc = np.zeros((NUM_IMUS, 3), np.float32)
        valid = np.zeros(NUM_IMUS, bool)
        for i, s in enumerate(self.imus):
            v = s.at(f + h, f - self.cfg.imu_max_age)
            if v is not None and v[2]:
                ori[i], acc[i], valid[i] = v
        kp = self.cam.at(f + h, f - self.cfg.kp_max_age)
        return Frame(index=k, time=f, ori=ori, acc=acc, valid=valid,
                     kp=kp[0].copy() if kp is not None else np.zeros((NUM_KPTS, 3), np.float32))

    def _forget(self) -> None:
        f = self.frame_time(self.next) - 0.5 / self.cfg.fps
        for s in self.imus:
            s.forget_before(f - self.cfg.imu_max_age)
        self.cam.forget_before(f - self.cfg.kp_max_age)
