"""Raw IMU readings as plain text lines: the one format for CSV files and UDP datagrams.

One reading of one sensor per line, nine comma-separated fields (``docs/imu-input.md``)::

    timestamp_s, sensor, qw, qx, qy, qz, ax, ay, az

- ``timestamp_s``: seconds, the sensor receiver's clock (any origin, increasing per sensor).
- ``sensor``: 0..5 in the lab's order or its name: ``left_forearm, right_forearm,
  left_lower_leg, right_lower_leg, head, pelvis``.
- ``q``: the RAW orientation R_IS of the sensor case in the IMU inertial frame, a unit
  quaternion, w first (``quat_order="xyzw"`` reads x, y, z, w instead). Not yet calibrated:
  :mod:`diffcap.intake.calibration` turns it into a bone orientation in the project world.
- ``a``: the raw acceleration as the device gives it; its unit, kind (free or specific force),
  frame and sign are an :class:`~diffcap.intake.calibration.AccelerationFormat` (``ACC_FORMATS``).

Lines starting with ``#`` and a header line starting with ``timestamp`` are skipped; a UDP
datagram may carry several lines. A bad line raises :class:`ImuLineError` naming the line and
the field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from jaxtyping import Bool, Float

from diffcap.errors import InputError
from diffcap.intake.calibration import AccelerationFormat

SENSOR_NAMES = ("left_forearm", "right_forearm", "left_lower_leg", "right_lower_leg", "head", "pelvis")
NUM_FIELDS = 9
#: Component order of the quaternions in a raw line (``record-imu`` writes w first).
QuatOrder = Literal["wxyz", "xyzw"]
#: Named device conventions for ``--acc-format``.
ACC_FORMATS: dict[str, AccelerationFormat] = {
    # free acceleration (gravity removed) in the IMU inertial frame, m/s^2 (Xsens / Movella "free acc")
    "free": AccelerationFormat(),
    "free-g": AccelerationFormat(unit="g"),
    # free acceleration in the sensor's own frame (Android TYPE_LINEAR_ACCELERATION, BNO055 LIA)
    "free-sensor": AccelerationFormat(frame="sensor"),
    "free-sensor-g": AccelerationFormat(unit="g", frame="sensor"),  # iOS CoreMotion userAcceleration
    "noitom": AccelerationFormat.noitom(),  # free, inertial frame, in g, negated
    # a raw accelerometer: specific force (+1 g up at rest) in the sensor frame
    "accelerometer": AccelerationFormat.accelerometer("m/s^2"),
    "accelerometer-g": AccelerationFormat.accelerometer("g"),
}
MAX_SPAN_S = 6 * 3600.0
"""Longest take accepted on one grid (a stray timestamp would otherwise allocate it all)."""
QUAT_NORM_TOL = 0.05
"""Largest accepted | |q| - 1 |: further off is a wrong field order or a corrupt packet."""


class ImuLineError(ValueError):
    def __init__(self, where: str, problem: str):
        self.where, self.problem = where, problem
        super().__init__(f"{where}: {problem}")


@dataclass(frozen=True)
class RawReading:
    """One sensor's raw reading: time (s), sensor index, unit quaternion w, x, y, z, acceleration."""

    t: float
    sensor: int
    quat_wxyz: tuple[float, float, float, float]
    acc: tuple[float, float, float]


def _sensor(field: str, where: str) -> int:
    f = field.strip().lower()
    if f in SENSOR_NAMES:
        return SENSOR_NAMES.index(f)
    try:
        i = int(f)
    except ValueError:
        raise ImuLineError(
            where, f"sensor: {field.strip()!r} is neither 0..5 nor one of {', '.join(SENSOR_NAMES)}"
        ) from None
    if not 0 <= i < len(SENSOR_NAMES):
        raise ImuLineError(where, f"sensor: {i} is out of range 0..5")
    return i


def parse_line(line: str, where: str = "line", quat_order: str = "wxyz") -> RawReading | None:
    """One text line -> a reading (None for a comment, blank or header line)."""
    s = line.strip()
    if not s or s.startswith("#") or s.lower().startswith("timestamp"):
        return None
    fields = s.split(",")
    if len(fields) != NUM_FIELDS:
        raise ImuLineError(
            where,
            f"expected {NUM_FIELDS} comma-separated fields "
            f"(timestamp_s,sensor,qw,qx,qy,qz,ax,ay,az), got {len(fields)}",
        )
    sensor = _sensor(fields[1], where)
    names = (
        "timestamp_s",
        "sensor",
        *(("qw", "qx", "qy", "qz") if quat_order == "wxyz" else ("qx", "qy", "qz", "qw")),
        "ax",
        "ay",
        "az",
    )
    vals = []
    for i in (0, *range(2, NUM_FIELDS)):
        try:
            v = float(fields[i])
        except ValueError:
            raise ImuLineError(where, f"{names[i]}: {fields[i].strip()!r} is not a number") from None
        if not math.isfinite(v):
            raise ImuLineError(where, f"{names[i]}: not finite ({fields[i].strip()})")
        vals.append(v)
    t, q, acc = vals[0], vals[1:5], vals[5:8]
    if quat_order == "xyzw":
        q = [q[3], q[0], q[1], q[2]]
    elif quat_order != "wxyz":
        raise ValueError(f"quat_order must be 'wxyz' or 'xyzw', got {quat_order!r}")
    n = math.sqrt(sum(v * v for v in q))
    if abs(n - 1.0) > QUAT_NORM_TOL:
        raise ImuLineError(where, f"quaternion norm {n:.3f} is not 1 (fields out of order? corrupt line?)")
    return RawReading(t=t, sensor=sensor, quat_wxyz=tuple(v / n for v in q), acc=tuple(acc))


@dataclass
class RawImuStream:
    """Raw readings of the six sensors on a common frame grid (nearest reading within a gap limit).

    ``quat_wxyz`` (N, 6, 4) raw R_IS, ``acc`` (N, 6, 3) raw acceleration (device format),
    ``valid`` (N, 6); ``times`` (N,) seconds of the receiver clock.
    """

    times: Float[np.ndarray, " frames"]
    quat_wxyz: Float[np.ndarray, "frames 6 4"]
    acc: Float[np.ndarray, "frames 6 3"]
    valid: Bool[np.ndarray, "frames 6"]


def readings_to_grid(
    readings: list[RawReading], fps: float = 60.0, max_gap_s: float | None = None, source: str = "imu"
) -> RawImuStream:
    """Put per-sensor readings (any rates, any interleaving) on a ``fps`` grid from the first to
    the last reading: each frame takes every sensor's nearest reading in time, if one is within
    ``max_gap_s`` (default 1.5 frames: a single missing reading is filled by its neighbour);
    otherwise that sensor is invalid in that frame (a dropout the model is trained for)."""
    max_gap_s = 1.5 / fps if max_gap_s is None else max_gap_s
    if not readings:
        raise InputError(source, "no IMU reading")
    t = np.array([r.t for r in readings])
    s = np.array([r.sensor for r in readings])
    q = np.array([r.quat_wxyz for r in readings], dtype=np.float64)
    a = np.array([r.acc for r in readings], dtype=np.float64)
    t0, t1 = float(t.min()), float(t.max())
    if t1 - t0 > MAX_SPAN_S:
        raise InputError(source, f"timestamps span {t1 - t0:.3g} s (more than {MAX_SPAN_S:.0f} s): "
                         "a stray timestamp, or seconds mixed with milliseconds?")
    grid = t0 + np.arange(int(math.floor((t1 - t0) * fps + 0.01)) + 1) / fps
    n = len(grid)
    quat, acc = np.zeros((n, 6, 4)), np.zeros((n, 6, 3))
    quat[..., 0] = 1.0
    valid = np.zeros((n, 6), dtype=bool)
    for i in range(6):
        m = s == i
        if not m.any():
            continue
        order = np.argsort(t[m], kind="stable")
        ti, qi, ai = t[m][order], q[m][order], a[m][order]
        k = np.clip(np.searchsorted(ti, grid), 1, max(len(ti) - 1, 1))
        if len(ti) > 1:  # the nearer of the two readings around each grid time
            k = np.where(np.abs(grid - ti[k - 1]) <= np.abs(ti[k] - grid), k - 1, k)
        else:
            k = np.zeros_like(k)
        ok = np.abs(grid - ti[k]) <= max_gap_s
        kk = k
        quat[ok, i], acc[ok, i], valid[ok, i] = qi[kk[ok]], ai[kk[ok]], True
    return RawImuStream(
        times=grid, quat_wxyz=quat.astype(np.float32), acc=acc.astype(np.float32), valid=valid
    )


def read_imu_csv(
    path: str | Path, fps: float = 60.0, quat_order: str = "wxyz", max_gap_s: float | None = None
) -> RawImuStream:
    """A raw IMU CSV file -> :class:`RawImuStream`; a bad line is an :class:`InputError`
    naming the file and line."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, f"cannot read IMU CSV ({e})") from None
    readings = []
    for no, line in enumerate(text.splitlines(), 1):
        try:
            r = parse_line(line, f"line {no}", quat_order)
        except ImuLineError as e:
            raise InputError(path, str(e)) from None
        if r is not None:
            readings.append(r)
    return readings_to_grid(readings, fps=fps, max_gap_s=max_gap_s, source=str(path))


def format_line(t: float, sensor: int, quat_wxyz, acc) -> str:
    """The inverse of :func:`parse_line` (w-first quaternion), e.g. for a device bridge."""
    vals = [*map(float, quat_wxyz), *map(float, acc)]
    return f"{t:.6f},{sensor}," + ",".join(f"{v:.7g}" for v in vals)
