"""The live wire protocol, version 1: newline-delimited JSON over TCP (``docs/live-protocol.md``).

One UTF-8 JSON object per line, at most :data:`MAX_LINE` bytes; JSON escapes newlines inside
strings, so the framing is safe for any payload. Every object has a ``"type"``. Fields a
receiver does not know are ignored (later minor additions stay compatible); a changed meaning
bumps :data:`VERSION`. Conventions, the same as the Recording (``docs/recording-format.md``):
world frame Y up, metres, seconds; a 3×3 matrix is a list of its three rows; quaternions are
w, x, y, z; IMU order [left forearm, right forearm, left lower leg, right lower leg, head, pelvis];
keypoints in MediaPipe Pose order as (x pixels, y pixels, confidence in [0, 1]).

Parsing raises :class:`ProtocolError` naming the field and the problem; the server turns it
into one ``error`` reply and keeps the connection (``fatal`` errors close it).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from jaxtyping import Bool, Float

from diffcap.geometry import matrix_to_quat, quat_to_matrix
from diffcap.indices import FPS, NUM_IMUS, NUM_JOINTS, NUM_KPTS

VERSION = 1
MAX_LINE = 1 << 20
"""Longest accepted message in bytes, newline excluded."""
ROLES = ("source", "subscriber")
ROT_TOL = 1e-2
"""Largest |R Rᵀ − I| entry accepted for an orientation or camera rotation."""
MAX_ABS = 1e7
"""Largest accepted magnitude of any other number (pixels, m/s², metres, matrix entries)."""
MAX_TIMESTAMP = 1e10
"""Largest accepted |timestamp| in seconds (about 317 years)."""
DECIMALS = 6
"""Decimals of the floats in ``pose`` messages (1e-6 of a quaternion unit, a micrometre)."""


class ProtocolError(ValueError):
    """A malformed message: ``field`` is a dotted path into it (``sensors[2].ori``)."""

    def __init__(self, field: str, problem: str, fatal: bool = False):
        self.field, self.problem, self.fatal = field, problem, fatal
        super().__init__(f"{field}: {problem}")


@dataclass(frozen=True)
class Hello:
    """First message of every client connection."""

    role: str
    """"source" (sends imu / kp) or "subscriber" (receives pose)."""
    subscribe: bool = False
    """Source only: also receive the poses of this source on the same connection."""
    joints: bool = True
    """Include the 24 world joint positions in ``pose`` messages sent to this client."""
    use_camera: bool = True
    """Source only: False runs IMU-only (keypoint condition dropped, ``diffcap-no-camera``)."""
    K: Float[np.ndarray, "3 3"] | None = None
    """Camera intrinsics (pixels); required for a source with ``use_camera``."""
    image_size: tuple[int, int] | None = None
    """[width, height] pixels."""
    cam_R: Float[np.ndarray, "3 3"] | None = None
    """World -> camera rotation of the IMU-camera calibration: X_cam = cam_R · X_world + t."""
    cam_t: Float[np.ndarray, " 3"] | None = None
    """That ``t`` in metres, if known (root translation then in the world's origin; else the
    camera is taken to sit at the world origin)."""
    rest_offsets: Float[np.ndarray, "24 3"] | None = None
    """Subject's SMPL-24 rest bone offsets, metres (default: the neutral body)."""
    name: str = ""


@dataclass(frozen=True)
class ImuSample:
    """Some or all of the six sensors at one time (seconds, the source's clock)."""

    timestamp: float
    sensors: tuple[int, ...]
    ori: Float[np.ndarray, "imus 3 3"]
    """World bone orientations (identity where not valid)."""
    acc: Float[np.ndarray, "imus 3"]
    """Free acceleration (gravity removed), world frame, m/s² (zero where not valid)."""
    valid: Bool[np.ndarray, " imus"]


@dataclass(frozen=True)
class KpSample:
    """One camera frame's keypoints at ``timestamp`` seconds (the IMUs' clock)."""

    timestamp: float
    kp: Float[np.ndarray, "kpts 3"]


@dataclass(frozen=True)
class Bye:
    """End of this client's stream; the server flushes the last poses, then says bye."""


Message = Hello | ImuSample | KpSample | Bye


@dataclass(frozen=True)
class Pose:
    """A decoded ``pose`` message (client side)."""

    source: int
    frame: int
    timestamp: float
    local_rot: Float[torch.Tensor, "24 3 3"]
    trans: Float[torch.Tensor, " 3"]
    joints: Float[torch.Tensor, "24 3"] | None
    confidence: float


# -- parsing ---------------------------------------------------------------------------------


def _numbers(x: Any, shape: tuple[int, ...], field: str, nullable: bool = False) -> np.ndarray:
    """Nested JSON lists of numbers of exactly ``shape`` as float64 (null -> NaN if allowed)."""

    def walk(v: Any, depth: int, path: str) -> None:
        if depth == len(shape):
            if v is None and nullable:
                return
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ProtocolError(path, f"expected a number, got {json.dumps(v)[:40]}")
            if abs(v) > MAX_ABS:  # NaN passes here and is judged by the field's own rule
                raise ProtocolError(path, f"{v:.3g} is out of range (|x| <= {MAX_ABS:.0e})")
            return
        if not isinstance(v, list):
            raise ProtocolError(path, f"expected a list of {shape[depth]}, got {type(v).__name__}")
        if len(v) != shape[depth]:
            raise ProtocolError(path, f"expected {shape[depth]} entries, got {len(v)}")
        for i, e in enumerate(v):
            walk(e, depth + 1, f"{path}[{i}]")

    walk(x, 0, field)
    return np.array(x, dtype=np.float64).reshape(shape)


def _finite(a: np.ndarray, field: str, why: str = "") -> None:
    if not np.isfinite(a).all():
        idx = np.argwhere(~np.isfinite(a))[0].tolist()
        raise ProtocolError(field, f"NaN/inf at index {idx}{why}")


def _rotation(x: Any, field: str) -> np.ndarray:
    R = _numbers(x, (3, 3), field)
    _finite(R, field)
    err = np.abs(R @ R.T - np.eye(3)).max()
    if err > ROT_TOL or np.linalg.det(R) <= 0:
        raise ProtocolError(field, f"not a rotation matrix (|R R^T - I| = {err:.3g}, "
                            f"det = {np.linalg.det(R):.3g}); rows of a 3x3 expected")
    return R


def _bool(d: dict, key: str, default: bool, where: str = "") -> bool:
    v = d.get(key, default)
    if not isinstance(v, bool):
        raise ProtocolError(where + key, f"expected true or false, got {json.dumps(v)[:40]}")
    return v


def _timestamp(d: dict) -> float:
    t = d.get("timestamp")
    if isinstance(t, bool) or not isinstance(t, (int, float)):
        raise ProtocolError("timestamp", "required: seconds as a number")
    if not math.isfinite(t):
        raise ProtocolError("timestamp", "must be finite")
    if abs(t) > MAX_TIMESTAMP:
        # Beyond this a frame period (1/60 s) is lost in the float's rounding: the frame clock
        # would stand still. Unix time (1.8e9 s) fits; so does any session clock.
        raise ProtocolError("timestamp", f"|{t:.3g}| s is out of range (at most {MAX_TIMESTAMP:.0e} s)")
    return float(t)


def parse_hello(d: dict) -> Hello:
    if "version" not in d:
        raise ProtocolError("version", f"required; this server speaks version {VERSION}", fatal=True)
    if d["version"] != VERSION:
        raise ProtocolError("version", f"unsupported version {json.dumps(d['version'])[:20]}; "
                            f"this server speaks version {VERSION}", fatal=True)
    role = d.get("role")
    if role not in ROLES:
        raise ProtocolError("role", f"expected one of {list(ROLES)}, got {json.dumps(role)[:40]}")
    joints = _bool(d, "joints", True)
    name = d.get("name", "")
    if not isinstance(name, str):
        raise ProtocolError("name", "expected a string")
    if role == "subscriber":
        return Hello(role=role, joints=joints, name=name)
    fps = d.get("fps", FPS)
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or fps != FPS:
        raise ProtocolError("fps", f"the frame clock runs at {FPS:g} fps (the model's rate), "
                            f"got {json.dumps(fps)[:20]}")
    use_camera = _bool(d, "use_camera", True)
    K = cam_R = size = None
    if use_camera or d.get("K") is not None:
        K = _numbers(d.get("K"), (3, 3), "K")
        _finite(K, "K")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ProtocolError("K", "focal lengths K[0][0], K[1][1] must be positive pixels")
    if use_camera or d.get("cam_R") is not None:
        cam_R = _rotation(d.get("cam_R"), "cam_R")
    if use_camera or d.get("image_size") is not None:
        s = _numbers(d.get("image_size"), (2,), "image_size")
        if not (np.isfinite(s).all() and (s > 0).all() and (s == np.round(s)).all()):
            raise ProtocolError("image_size", f"expected [width, height] positive pixels, got {s.tolist()}")
        size = (int(s[0]), int(s[1]))
    cam_t = None
    if d.get("cam_t") is not None:
        cam_t = _numbers(d["cam_t"], (3,), "cam_t")
        _finite(cam_t, "cam_t")
    offsets = None
    if d.get("rest_offsets") is not None:
        offsets = _numbers(d["rest_offsets"], (NUM_JOINTS, 3), "rest_offsets")
        _finite(offsets, "rest_offsets")
    return Hello(role=role, subscribe=_bool(d, "subscribe", False), joints=joints,
                 use_camera=use_camera, K=K, image_size=size, cam_R=cam_R, cam_t=cam_t,
                 rest_offsets=offsets, name=name)


def _sensor(d: dict, where: str) -> tuple[np.ndarray, np.ndarray, bool]:
    valid = _bool(d, "valid", True, where)
    if not valid:  # values of a dropped sensor are ignored (null, NaN or stale numbers)
        return np.eye(3), np.zeros(3), False
    ori = _rotation(d.get("ori"), where + "ori")
    acc = _numbers(d.get("acc"), (3,), where + "acc")
    _finite(acc, where + "acc", " where valid is true")
    return ori, acc, True


def parse_imu(d: dict) -> ImuSample:
    t = _timestamp(d)
    if "sensors" in d:
        s = d["sensors"]
        if not isinstance(s, list) or len(s) != NUM_IMUS:
            raise ProtocolError("sensors", f"expected a list of {NUM_IMUS} sensor objects")
        idx = tuple(range(NUM_IMUS))
        items = []
        for i, e in enumerate(s):
            if not isinstance(e, dict):
                raise ProtocolError(f"sensors[{i}]", "expected an object {ori, acc, valid}")
            items.append(_sensor(e, f"sensors[{i}]."))
    elif "sensor" in d:
        i = d["sensor"]
        if isinstance(i, bool) or not isinstance(i, int) or not 0 <= i < NUM_IMUS:
            raise ProtocolError("sensor", f"expected an index 0..{NUM_IMUS - 1}, got {json.dumps(i)[:20]}")
        idx, items = (i,), [_sensor(d, "")]
    else:
        raise ProtocolError("sensors", "give 'sensors' (all six) or 'sensor' (one index)")
    ori, acc, valid = zip(*items, strict=True)
    return ImuSample(timestamp=t, sensors=idx, ori=np.stack(ori).astype(np.float32),
                     acc=np.stack(acc).astype(np.float32), valid=np.array(valid, dtype=bool))


def parse_kp(d: dict) -> KpSample:
    t = _timestamp(d)
    kp = _numbers(d.get("kp"), (NUM_KPTS, 3), "kp", nullable=True)
    conf = kp[:, 2]
    if not np.isfinite(conf).all() or (conf < 0).any() or (conf > 1).any():
        i = int(np.argwhere(~(np.isfinite(conf) & (conf >= 0) & (conf <= 1)))[0, 0])
        raise ProtocolError(f"kp[{i}][2]", f"confidence must be in [0, 1], got {conf[i]}")
    seen = conf > 0
    bad = seen & ~np.isfinite(kp[:, :2]).all(-1)
    if bad.any():
        i = int(np.argwhere(bad)[0, 0])
        raise ProtocolError(f"kp[{i}]", "x, y must be finite pixels where confidence > 0")
    kp[~seen, :2] = np.nan_to_num(kp[~seen, :2])
    return KpSample(timestamp=t, kp=kp.astype(np.float32))


_PARSERS = {"hello": parse_hello, "imu": parse_imu, "kp": parse_kp, "bye": lambda d: Bye()}


def parse(line: bytes | str) -> Message:
    """One received line (without its newline) -> a client message, or :class:`ProtocolError`."""
    try:  # decoded here: json.loads would guess UTF-16/32 from the first bytes
        d = json.loads(line.decode("utf-8") if isinstance(line, bytes) else line)
    except UnicodeDecodeError as e:
        raise ProtocolError("message", f"not UTF-8 ({e.reason} at byte {e.start})") from None
    except json.JSONDecodeError as e:
        raise ProtocolError("message", f"bad JSON: {e.msg} at column {e.colno}") from None
    except RecursionError:
        raise ProtocolError("message", "bad JSON: nested too deeply") from None
    except ValueError as e:  # e.g. an integer of more digits than Python converts
        raise ProtocolError("message", f"bad JSON: {e}"[:300]) from None
    if not isinstance(d, dict):
        raise ProtocolError("message", f"expected a JSON object, got {type(d).__name__}")
    kind = d.get("type")
    if not isinstance(kind, str) or kind not in _PARSERS:
        known = sorted(_PARSERS)
        raise ProtocolError("type", f"unknown message type {json.dumps(kind)[:40]}; expected one of {known}")
    try:
        return _PARSERS[kind](d)
    except ProtocolError:
        raise
    except (TypeError, ValueError, KeyError, IndexError, AttributeError, OverflowError) as e:
        # A field of a type no check above foresaw: still the client's error, never the server's.
        raise ProtocolError("message", f"malformed {kind} message ({type(e).__name__}: {e})"[:300]) from None


# -- encoding --------------------------------------------------------------------------------


def encode(msg: dict) -> bytes:
    """A message dict -> one line of strict JSON (no NaN), newline included."""
    return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode() + b"\n"


def _floats(a: np.ndarray | torch.Tensor) -> list:
    """Rounded nested floats; non-finite values (a broken model) become null, not invalid JSON."""
    a = np.round(np.asarray(a, dtype=np.float64), DECIMALS)
    return a.tolist() if np.isfinite(a).all() else _nulls(a.tolist())


def _nulls(x: Any) -> Any:
    if isinstance(x, list):
        return [_nulls(e) for e in x]
    return None if not math.isfinite(x) else x


def error_msg(field: str, problem: str, fatal: bool = False) -> dict:
    return {"type": "error", "field": field, "problem": problem, "fatal": fatal}


def hello_msg(role: str, **info: Any) -> dict:
    return {"type": "hello", "version": VERSION, "role": role, **info}


def bye_msg(**stats: Any) -> dict:
    return {"type": "bye", **stats}


def imu_msg(timestamp: float, ori: np.ndarray, acc: np.ndarray, valid: np.ndarray) -> dict:
    """All six sensors: ``ori`` (6,3,3) world bone rotations, ``acc`` (6,3) m/s², ``valid`` (6,)."""
    ori, acc = np.asarray(ori, np.float64), np.asarray(acc, np.float64)
    sensors = [{"ori": ori[i].tolist(), "acc": acc[i].tolist(), "valid": True} if valid[i]
               else {"ori": None, "acc": None, "valid": False} for i in range(NUM_IMUS)]
    return {"type": "imu", "timestamp": float(timestamp), "sensors": sensors}


def kp_msg(timestamp: float, kp2d: np.ndarray) -> dict:
    """``kp2d`` (33, 3): x, y pixels, confidence."""
    kp = np.asarray(kp2d, np.float64)
    kp = np.where(np.isfinite(kp), kp, 0.0)
    return {"type": "kp", "timestamp": float(timestamp), "kp": kp.tolist()}


def pose_msg(source: int, frame: int, timestamp: float, local_rot: torch.Tensor, trans: torch.Tensor,
             joints: torch.Tensor | None, confidence: float) -> dict:
    """``local_rot`` (24,3,3) SMPL-24 local rotations -> 24 quaternions w,x,y,z (root: world)."""
    msg = {"type": "pose", "source": source, "frame": frame, "timestamp": round(timestamp, 9),
           "local_rot": _floats(matrix_to_quat(local_rot.double())),
           "trans": _floats(trans), "confidence": round(float(confidence), DECIMALS)}
    if joints is not None:
        msg["joints"] = _floats(joints)
    return msg


def parse_pose(d: dict) -> Pose:
    """A received ``pose`` object -> :class:`Pose` (rotation matrices from the quaternions)."""
    q = _numbers(d.get("local_rot"), (NUM_JOINTS, 4), "local_rot", nullable=True)
    trans = _numbers(d.get("trans"), (3,), "trans", nullable=True)
    joints = d.get("joints")
    return Pose(source=int(d.get("source", 0)), frame=int(d["frame"]), timestamp=float(d["timestamp"]),
                local_rot=quat_to_matrix(torch.from_numpy(q)).float(), trans=torch.from_numpy(trans).float(),
                joints=None if joints is None else torch.from_numpy(
                    _numbers(joints, (NUM_JOINTS, 3), "joints", nullable=True)).float(),
                confidence=float(d.get("confidence", 0.0)))


class LineFramer:
    """Splits a byte stream into lines; an over-long line gives one error and is skipped whole."""

    def __init__(self, max_line: int = MAX_LINE):
        self.max_line = max_line
        self.buf = bytearray()
        self.skipping = False

    def feed(self, data: bytes) -> list[bytes | ProtocolError]:
        """Complete lines (without ``\\n`` / ``\\r\\n``; blank ones dropped) and framing errors."""
        out: list[bytes | ProtocolError] = []
        self.buf += data
        while (i := self.buf.find(b"\n")) >= 0:
            line = bytes(self.buf[:i]).rstrip(b"\r")
            del self.buf[: i + 1]
            if self.skipping:  # the tail of an over-long line
                self.skipping = False
            elif len(line) > self.max_line:
                out.append(self._too_long())
            elif line.strip():
                out.append(line)
        if len(self.buf) > self.max_line:
            if not self.skipping:
                out.append(self._too_long())
            self.skipping = True
            self.buf.clear()
        return out

    def _too_long(self) -> ProtocolError:
        return ProtocolError("message", f"line longer than {self.max_line} bytes (skipped)")
