"""Real IMU streams (no camera) -> a Recording, with the unit and frame checks users trip over.

Input: calibrated bone orientations (N, 6, 3, 3) and FREE accelerations (N, 6, 3) in the world
frame (Y up), in the lab's sensor order [left forearm, right forearm, left lower leg, right lower
leg, head, pelvis], at 60 fps — e.g. TransPose's Noitom recording (``ori.pt`` / ``acc.pt``).
``acc_unit="g"`` multiplies by 9.81. The camera is absent: every keypoint has confidence 0, so
capture runs as ``diffcap-no-camera`` would.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from diffcap.data.recording import Recording
from diffcap.errors import InputError

GRAVITY = 9.81
#: A 640x480 webcam (RobustCap's live demo: fx 623.8, fy 623.1, cx 313.7, cy 236.8); unused without keypoints.
WEBCAM_K = np.array([[623.8, 0, 313.7], [0, 623.1, 236.8], [0, 0, 1]], dtype=np.float32)


def _load_tensor(path: Path) -> np.ndarray:
    try:
        if path.suffix == ".npy":
            return np.load(path, allow_pickle=False)
        return torch.load(path, map_location="cpu", weights_only=True).numpy()
    except Exception as e:  # torch raises many types for a bad file
        raise InputError(path, f"cannot read tensor ({type(e).__name__}: {e})") from None


def recording_from_imu(
    ori: np.ndarray, acc: np.ndarray, fps: float = 60.0, acc_unit: str = "m/s2", source: str = ""
) -> Recording:
    """Build (and validate) a camera-less Recording from bone orientations and free accelerations."""
    if acc_unit not in ("m/s2", "g"):
        raise InputError(source or "imu", f"acc_unit must be 'm/s2' or 'g', got {acc_unit!r}")
    ori = np.asarray(ori, dtype=np.float32)
    acc = np.asarray(acc, dtype=np.float32) * (GRAVITY if acc_unit == "g" else 1.0)
    n = ori.shape[0]
    if ori.shape != (n, 6, 3, 3) or acc.shape != (n, 6, 3):
        raise InputError(source or "imu", f"expected ori (N, 6, 3, 3) and acc (N, 6, 3), got "
                         f"{ori.shape} and {acc.shape}")
    # Non-finite samples are sensor dropouts.
    valid = np.isfinite(ori).reshape(n, 6, -1).all(-1) & np.isfinite(acc).all(-1)
    rec = Recording(
        imu_ori=ori, imu_acc=acc, imu_valid=valid,
        kp2d=np.zeros((n, 33, 3), np.float32), K=WEBCAM_K.copy(), image_size=np.array([640, 480]),
        cam_R=np.eye(3, dtype=np.float32), cam_t=np.zeros(3, np.float32), fps=fps,
        meta={"source": source, "camera": None, "acc_unit_in": acc_unit},
    )  # fmt: skip
    rec.validate(source or "imu")
    check_free_acceleration(acc, valid, source or "imu")
    return rec


def check_free_acceleration(acc: np.ndarray, valid: np.ndarray, source: str) -> None:
    """Free acceleration averages to ~0 over a take; a mean near 9.8 m/s^2 means gravity was
    left in (a raw accelerometer stream, or the wrong sign or unit)."""
    if not valid.any():
        return
    mean_acc = float(np.linalg.norm(np.nanmean(acc[valid], axis=0)))
    if mean_acc > 5.0:
        raise InputError(source, f"mean acceleration {mean_acc:.1f} m/s^2: looks like raw acceleration "
                         "with gravity (or a flipped sign); give FREE acceleration / the right --acc-format")


def import_imu(
    ori_path: str | Path, acc_path: str | Path, fps: float = 60.0, acc_unit: str = "m/s2"
) -> Recording:
    ori, acc = _load_tensor(Path(ori_path)), _load_tensor(Path(acc_path))
    return recording_from_imu(ori, acc, fps, acc_unit, source=f"{ori_path} + {acc_path}")
