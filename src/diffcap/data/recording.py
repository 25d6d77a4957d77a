"""The Recording: DiffCap's one capture input format (``.npz``, format version 1).

Real and synthetic recordings share it. 60 fps; world frame Y up, metres, gravity -Y. See
``docs/recording-format.md`` for the key table (a stable interface: a change bumps the version).
Loading validates every key and raises one :class:`~diffcap.errors.InputError` naming the file,
the key and the problem; saving is atomic (a temp file renamed into place).
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from diffcap.atomic import save_npz_atomic
from diffcap.errors import InputError
from diffcap.indices import FPS, IMU_NAMES, NUM_IMUS, NUM_KPTS

FORMAT = "diffcap-recording"
VERSION = 1


#: Magnitudes beyond which a value is a unit or export error, not a motion: (key, limit, unit);
#: kp2d's limit is in image sizes. Sensors saturate near 16 g; people move within kilometres.
LIMITS: tuple[tuple[str, float, str], ...] = (
    ("imu_acc", 2000.0, "m/s^2"),
    ("kp2d", 100.0, "image sizes (pixels)"),
    ("cam_t", 1e4, "m"),
    ("gt_trans", 1e4, "m"),
    ("gt_joints", 1e4, "m"),
    ("rest_offsets", 10.0, "m"),
)


def _check_rotations(where, key: str, R: np.ndarray) -> None:
    """InputError unless every matrix of ``R`` (..., 3, 3) is a proper rotation (det +1)."""
    R = R.astype(np.float64)
    err = np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max()
    if err > 1e-2:
        raise InputError(where, f"key '{key}' holds non-rotation matrices (|R R^T - I| = {err:.3g})")
    det = np.linalg.det(R)
    if (det < 0).any():
        raise InputError(where, f"key '{key}' holds a reflection (determinant {det.min():.3g}), "
                         "not a rotation")


@dataclass
class Recording:
    """Sensor streams of one take (N frames at ``fps``), optionally with ground truth.

    imu_ori: (N, 6, 3, 3) calibrated bone orientation of each sensor's segment, world frame.
    imu_acc: (N, 6, 3) free acceleration (gravity removed), world frame, m/s².
    imu_valid: (N, 6) False where a sensor dropped out (its values are then ignored, may be NaN).
    kp2d: (N, 33, 3) MediaPipe Pose order: pixel x, pixel y, confidence in [0, 1].
    K: (3, 3) intrinsics (pixels); image_size: [width, height] pixels.
    cam_R, cam_t: world -> camera extrinsics, X_cam = cam_R @ X_world + cam_t (metres).
    gt_*: optional ground truth (SMPL-24 local rotations, world pelvis position, world joints).
    """

    imu_ori: np.ndarray
    imu_acc: np.ndarray
    imu_valid: np.ndarray
    kp2d: np.ndarray
    K: np.ndarray
    image_size: np.ndarray
    cam_R: np.ndarray
    cam_t: np.ndarray
    fps: float = FPS
    gt_local_rot: np.ndarray | None = None
    gt_trans: np.ndarray | None = None
    gt_joints: np.ndarray | None = None
    rest_offsets: np.ndarray | None = None
    joint_valid: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.imu_ori.shape[0])

    @property
    def has_ground_truth(self) -> bool:
        return self.gt_local_rot is not None and self.gt_trans is not None

    def without_truth(self) -> Recording:
        """This take as a user's would be: no skeleton (``rest_offsets``) and no ground truth
        (``gt_*``, ``joint_valid``); what a capture with ``--body estimate`` is tested on."""
        return replace(self, rest_offsets=None, gt_local_rot=None, gt_trans=None, gt_joints=None,
                       joint_valid=None)

    def validate(self, where: str | Path = "<recording>") -> Recording:
        """Check shapes, dtypes, finiteness and ranges; raise :class:`InputError` on the first problem."""
        n = self.num_frames
        if n == 0:
            raise InputError(where, "recording has no frames")
        expect = {  # imu_valid first: the NaN checks of imu_ori / imu_acc use it
            "imu_valid": (n, NUM_IMUS),
            "imu_ori": (n, NUM_IMUS, 3, 3),
            "imu_acc": (n, NUM_IMUS, 3),
            "kp2d": (n, NUM_KPTS, 3),
            "K": (3, 3),
            "image_size": (2,),
            "cam_R": (3, 3),
            "cam_t": (3,),
            "gt_local_rot": (n, 24, 3, 3),
            "gt_trans": (n, 3),
            "gt_joints": (n, 24, 3),
            "rest_offsets": (24, 3),
            "joint_valid": (24,),
        }
        for key, shape in expect.items():
            v = getattr(self, key)
            if v is None:
                continue
            if tuple(v.shape) != shape:
                raise InputError(where, f"key '{key}' has shape {tuple(v.shape)}, expected {shape}")
            if key in ("imu_valid", "joint_valid"):
                if v.dtype != np.bool_:
                    raise InputError(where, f"key '{key}' must be bool, got {v.dtype}")
                continue
            if not np.issubdtype(v.dtype, np.number) or np.issubdtype(v.dtype, np.complexfloating):
                raise InputError(where, f"key '{key}' must be real numbers, got {v.dtype}")
            if key in ("imu_ori", "imu_acc"):
                bad = ~np.isfinite(v).reshape(n, NUM_IMUS, -1).all(-1) & self.imu_valid
                if bad.any():
                    f, s = np.argwhere(bad)[0]
                    raise InputError(
                        where, f"key '{key}' has NaN/inf at frame {f}, sensor {s} "
                        f"({IMU_NAMES[s]}) where imu_valid is True"
                    )
            elif not np.isfinite(v).all():
                idx = np.argwhere(~np.isfinite(v))[0].tolist()
                raise InputError(where, f"key '{key}' has NaN/inf at index {idx}")
        conf = self.kp2d[..., 2]
        if (conf < 0).any() or (conf > 1).any():
            raise InputError(where, "key 'kp2d' confidence (channel 2) outside [0, 1]")
        if not (self.fps > 0 and np.isfinite(self.fps)):
            raise InputError(where, f"key 'fps' must be positive, got {self.fps}")
        if (self.image_size <= 0).any():
            raise InputError(where, f"key 'image_size' must be positive, got {self.image_size}")
        ori = np.nan_to_num(self.imu_ori[self.imu_valid])
        if ori.size:
            _check_rotations(where, "imu_ori", ori)
        _check_rotations(where, "cam_R", self.cam_R[None])
        K = self.K.astype(np.float64)
        if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1]) and K[1, 0] == 0):
            raise InputError(where, "key 'K' must be intrinsics [[fx, s, cx], [0, fy, cy], [0, 0, 1]] "
                             f"with fx, fy > 0, got {K.tolist()}")
        for key, limit, unit in LIMITS:
            v = getattr(self, key)
            if v is None:
                continue
            v = np.abs(np.nan_to_num(v[..., :2] if key == "kp2d" else v, nan=0.0))
            lim = limit * float(max(self.image_size)) if key == "kp2d" else limit
            if v.size and v.max() > lim:
                idx = np.unravel_index(int(v.argmax()), v.shape)
                raise InputError(where, f"key '{key}' has {v.max():.3g} at index {list(map(int, idx))}, "
                                 f"beyond the plausible {lim:g} {unit}")
        return self

    # -- file I/O ---------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Validate, then write atomically (never leaves a half-written file at ``path``)."""
        path = Path(path)
        self.validate(path)
        arrays: dict[str, np.ndarray] = {
            "format": np.array(FORMAT),
            "version": np.array(VERSION),
            "fps": np.array(self.fps, dtype=np.float32),
            "meta": np.array(json.dumps(self.meta)),
        }
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("fps", "meta") or v is None:
                continue
            if f.name in ("imu_valid", "joint_valid"):
                arrays[f.name] = v.astype(bool)
            elif f.name == "image_size":
                arrays[f.name] = v.astype(np.int64)
            else:
                arrays[f.name] = v.astype(np.float32)
        return save_npz_atomic(path, arrays)

    @staticmethod
    def load(path: str | Path) -> Recording:
        path = Path(path)
        try:
            z = np.load(path, allow_pickle=False)
            if not isinstance(z, np.lib.npyio.NpzFile):  # a bare .npy array under an .npz name
                raise ValueError(f"holds a single {type(z).__name__}, not an archive of named arrays")
            with z:
                data = {k: z[k] for k in z.files}
        except FileNotFoundError:
            raise InputError(path, "file not found") from None
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
            raise InputError(path, f"not a readable .npz file ({e})") from None
        except MemoryError:
            raise InputError(path, "an array's header claims more data than fits in memory") from None
        if str(data.get("format", "")) != FORMAT:
            raise InputError(path, f"key 'format' must be {FORMAT!r}, got {data.get('format')!r}")
        try:
            version = int(data.get("version", -1))
        except (TypeError, ValueError):
            raise InputError(path, f"key 'version' must be an integer, got {data['version']!r}") from None
        if version != VERSION:
            raise InputError(path, f"Recording version {version} is not supported (this is {VERSION})")
        required = ("imu_ori", "imu_acc", "imu_valid", "kp2d", "K", "image_size", "cam_R", "cam_t")
        for key in required:
            if key not in data:
                raise InputError(path, f"missing key '{key}'")
        try:
            meta = json.loads(str(data["meta"])) if "meta" in data else {}
        except (json.JSONDecodeError, RecursionError) as e:
            raise InputError(path, f"key 'meta' is not JSON ({type(e).__name__}: {e})"[:300]) from None
        if not isinstance(meta, dict):
            raise InputError(path, f"key 'meta' must be a JSON object, got a JSON {type(meta).__name__}")
        kw = {f.name: data[f.name] for f in fields(Recording)
              if f.name in data and f.name not in ("fps", "meta")}
        try:
            fps = float(data["fps"]) if "fps" in data else FPS
        except (TypeError, ValueError):
            raise InputError(path, f"key 'fps' must be a number, got {data['fps']!r}") from None
        return Recording(fps=fps, meta=meta, **kw).validate(path)
