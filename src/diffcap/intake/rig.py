"""From raw sensor files to calibrated data: ``diffcap calibrate`` and ``diffcap import-imu --raw``.

A user's rig is six IMUs streaming raw lines (:mod:`diffcap.intake.imu_csv`) and, optionally, a
camera whose keypoints ``diffcap detect`` wrote. Calibration (``docs/calibration.md``) needs three
or four short takes recorded as raw CSV: one sensor held along the body axes (``--align``), the
subject standing still in a T- or A-pose (``--pose``), optionally the same sensor held along the
camera axes (``--camera-align``) and a jump in view (``--jump`` with its keypoints).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from diffcap.data.recording import Recording
from diffcap.errors import InputError
from diffcap.geometry import geodesic_angle
from diffcap.intake.calibration import (
    ImuCalibration,
    a_pose_bone_rotations,
    apply_calibration,
    imu_to_camera_rotation,
    imu_world_to_body_world,
    sensor_to_bone_offsets,
    time_offset_from_jump,
)
from diffcap.intake.detect import KeypointTrack
from diffcap.intake.imu_csv import ACC_FORMATS, QuatOrder, RawImuStream, read_imu_csv
from diffcap.intake.imu_import import check_free_acceleration, import_imu

PELVIS = 5
HIPS = (23, 24)  # MediaPipe left / right hip


def _held_sensor(stream: RawImuStream, sensor: int | None, source: str) -> torch.Tensor:
    """Raw quaternions of the one sensor held in an alignment take."""
    present = [i for i in range(6) if stream.valid[:, i].any()]
    if sensor is None:
        if len(present) != 1:
            raise InputError(source, f"sensors {present} report: say which one was held (--align-sensor)")
        sensor = present[0]
    if sensor not in present:
        raise InputError(source, f"sensor {sensor} has no reading in this take")
    q = torch.from_numpy(stream.quat_wxyz[stream.valid[:, sensor], sensor]).double()
    return q


def calibrate(
    align: str | Path,
    pose: str | Path,
    acc_format: str = "free",
    quat_order: str = "wxyz",
    pose_kind: str = "t",
    heading_deg: float = 0.0,
    align_sensor: int | None = None,
    camera_align: str | Path | None = None,
    jump: str | Path | None = None,
    jump_keypoints: str | Path | None = None,
    fps: float = 60.0,
) -> ImuCalibration:
    """An :class:`ImuCalibration` from the raw calibration takes (see the module docstring)."""
    if acc_format not in ACC_FORMATS:
        raise InputError("--acc-format", f"unknown {acc_format!r}; one of {', '.join(ACC_FORMATS)}")
    fmt = ACC_FORMATS[acc_format]
    a = read_imu_csv(align, fps, quat_order)
    R_WI = imu_world_to_body_world(_held_sensor(a, align_sensor, str(align)))
    p = read_imu_csv(pose, fps, quat_order)
    missing = [i for i in range(6) if not p.valid[:, i].any()]
    if missing:
        raise InputError(pose, f"sensors {missing} have no reading in the calibration pose")
    expected = {"t": None, "a": a_pose_bone_rotations()}.get(pose_kind.lower(), "bad")
    if isinstance(expected, str):
        raise InputError("--pose-kind", f"expected t or a, got {pose_kind!r}")
    ori = torch.from_numpy(np.where(p.valid[..., None], p.quat_wxyz, np.nan)).double()
    acc = torch.from_numpy(np.where(p.valid[..., None], p.acc, np.nan)).float()
    calib = sensor_to_bone_offsets(
        ori, acc, R_WI.float(), fmt, expected_bone_rot=expected, heading=math.radians(heading_deg)
    )
    R_CW = offset = None
    if camera_align is not None:
        c = read_imu_csv(camera_align, fps, quat_order)
        R_CW = imu_to_camera_rotation(_held_sensor(c, align_sensor, str(camera_align)), calib.R_WI)
    if jump is not None:
        if jump_keypoints is None:
            raise InputError(
                "--jump", "a jump take needs its keypoints too (--jump-keypoints, from diffcap detect)"
            )
        j = read_imu_csv(jump, fps, quat_order)
        kp = KeypointTrack.load(jump_keypoints)
        _, acc_w = apply_calibration(torch.from_numpy(j.quat_wxyz), torch.from_numpy(j.acc), calib)
        up = acc_w[:, PELVIS, 1].masked_fill(~torch.from_numpy(j.valid[:, PELVIS]), math.nan)
        hip = kp.kp2d[:, HIPS, 1].mean(1)
        ok = kp.kp2d[:, HIPS, 2].min(1) > 0.3
        if ok.sum() < 10:
            raise InputError(jump_keypoints, "the hips are seen in fewer than 10 frames of the jump video")
        # The hip's image height on a regular grid at the video rate, on the IMU take's
        # timeline (its first reading = 0) using the frames' own timestamps: webcam frames come
        # unevenly, and the two takes rarely start together.
        grid = float(j.times[0]) + np.arange(int((kp.timestamps[-1] - j.times[0]) * kp.fps) + 1) / kp.fps
        if len(grid) < 10:
            raise InputError(jump_keypoints, "the jump video ends before the IMU take starts (clocks?)")
        hip_grid = np.interp(grid, kp.timestamps[ok], hip[ok], left=np.nan, right=np.nan)
        near = np.abs(grid[:, None] - kp.timestamps[ok][None, :]).min(1) <= 1.5 / kp.fps
        hip_grid = np.where(near, hip_grid, np.nan)
        offset = time_offset_from_jump(up, torch.from_numpy(hip_grid), fps, kp.fps, max_offset_s=2.0)
    return dataclasses.replace(calib, R_CW=R_CW, time_offset_s=offset)


def save_calibration(calib: ImuCalibration, path: str | Path, **extra) -> Path:
    path = Path(path)
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(
        json.dumps({"format": "diffcap-calibration", "version": 1, **calib.to_dict(), **extra}, indent=2)
    )
    tmp.replace(path)
    return path


def load_calibration(path: str | Path) -> tuple[ImuCalibration, dict]:
    """The calibration and the extra keys saved with it (``quat_order``)."""
    path = Path(path)
    try:
        d = json.loads(Path(path).read_text())
        if d.get("format") != "diffcap-calibration":
            raise InputError(path, "not a diffcap-calibration file (written by diffcap calibrate)")
        return ImuCalibration.from_dict(d), d
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise InputError(path, f"cannot read calibration ({type(e).__name__}: {e})") from None


def keypoints_on_grid(
    kp: KeypointTrack, times_video: np.ndarray, max_gap_s: float | None = None
) -> np.ndarray:
    """(N, 33, 3) keypoints at the given video-clock times: the nearest video frame within half a
    frame (``max_gap_s``), confidence 0 where the video has no frame that close."""
    gap = 0.5 / kp.fps + 1e-6 if max_gap_s is None else max_gap_s
    k = np.clip(np.searchsorted(kp.timestamps, times_video), 1, len(kp.timestamps) - 1)
    prev, nxt = kp.timestamps[k - 1], kp.timestamps[k]
    k = np.where(np.abs(times_video - prev) <= np.abs(nxt - times_video), k - 1, k)
    out = kp.kp2d[k].astype(np.float32).copy()
    far = np.abs(kp.timestamps[k] - times_video) > gap
    out[far] = 0.0
    return out


def recording_from_raw(
    raw_csv: str | Path, calibration: str | Path, keypoints: str | Path | None = None, fps: float = 60.0,
    quat_order: str = "wxyz",
) -> Recording:
    """A Recording from a raw IMU take (quaternions in ``quat_order``; ``record-imu`` writes
    w first), its calibration and (optionally) the video's keypoints on the same clock."""
    calib, _ = load_calibration(calibration)
    raw = read_imu_csv(raw_csv, fps, quat_order)
    ori, acc = apply_calibration(torch.from_numpy(raw.quat_wxyz), torch.from_numpy(raw.acc), calib)
    n = len(raw.times)
    valid = raw.valid & np.isfinite(ori.numpy()).reshape(n, 6, -1).all(-1)
    meta: dict = {"source": str(raw_csv), "calibration": str(calibration), "camera": None}
    kp2d, K, size = np.zeros((n, 33, 3), np.float32), np.eye(3, dtype=np.float32), np.array([640, 480])
    cam_R = np.eye(3, dtype=np.float32)
    if keypoints is not None:
        if calib.R_CW is None:
            raise InputError(
                calibration, "keypoints need the IMU-camera rotation: calibrate with --camera-align"
            )
        track = KeypointTrack.load(keypoints)
        offset = calib.time_offset_s or 0.0
        kp2d = keypoints_on_grid(track, raw.times + offset)
        if not (kp2d[..., 2] > 0).any():
            raise InputError(keypoints, f"no video frame overlaps the IMU take in time (video "
                             f"{track.timestamps[0]:.3f}-{track.timestamps[-1]:.3f} s, IMU + offset "
                             f"{raw.times[0] + offset:.3f}-{raw.times[-1] + offset:.3f} s): record both "
                             "with diffcap record-imu / detect --camera (one clock)")
        K, size, cam_R = track.K, np.array(track.image_size), calib.R_CW.numpy()
        meta.update(camera="calibrated", keypoints=str(keypoints), time_offset_s=offset)
    rec = Recording(
        imu_ori=np.where(valid[..., None, None], ori.numpy(), np.nan).astype(np.float32),
        imu_acc=np.where(valid[..., None], acc.numpy(), np.nan).astype(np.float32),
        imu_valid=valid,
        kp2d=kp2d,
        K=np.asarray(K, np.float32),
        image_size=size,
        cam_R=np.asarray(cam_R, np.float32),
        cam_t=np.zeros(3, np.float32),
        fps=fps,
        meta=meta,
    )
    rec.validate(raw_csv)
    check_free_acceleration(rec.imu_acc, rec.imu_valid, str(raw_csv))
    return rec


@dataclass(frozen=True)
class CalibrateConfig:
    """``diffcap calibrate``: the raw calibration takes (docs/calibration.md) and the output."""

    align: str
    """Raw CSV: one sensor held along the body axes."""
    pose: str
    """Raw CSV: six sensors on, standing still in the pose."""
    out: str
    """Calibration JSON to write."""
    pose_kind: Literal["t", "a"] = "t"
    """T-pose or A-pose (arms 70 deg down)."""
    heading: float = 0.0
    """Direction faced in the pose, degrees about up."""
    align_sensor: int | None = None
    """Index of the held sensor (default: the one that moved)."""
    camera_align: str | None = None
    """Raw CSV: the sensor held along the camera axes (camera rotation)."""
    jump: str | None = None
    """Raw CSV of a jump in view (video - IMU clock offset)."""
    jump_keypoints: str | None = None
    """diffcap detect output of the jump's video."""
    acc_format: str = "free"
    """Acceleration convention of the sensors: see docs/imu-input.md (free, noitom, ...)."""
    quat_order: QuatOrder = "wxyz"
    """Of the calibration CSVs (record-imu writes wxyz)."""
    fps: float = 60.0
    """Rate of the grid the takes are resampled to, frames per second."""


def calibrate_takes(cfg: CalibrateConfig) -> ImuCalibration:
    """:func:`calibrate` on the takes of ``cfg``, saved to ``cfg.out`` (and what it found printed)."""
    calib = calibrate(cfg.align, cfg.pose, acc_format=cfg.acc_format, quat_order=cfg.quat_order,
                      pose_kind=cfg.pose_kind, heading_deg=cfg.heading, align_sensor=cfg.align_sensor,
                      camera_align=cfg.camera_align, jump=cfg.jump, jump_keypoints=cfg.jump_keypoints,
                      fps=cfg.fps)
    save_calibration(calib, cfg.out, acc_format_name=cfg.acc_format)
    print(f"wrote {cfg.out}: {calibration_summary(calib)}")
    return calib


def calibration_summary(calib: ImuCalibration) -> str:
    """What a calibration found, in one line for a person to read."""
    tilt = float(torch.rad2deg(geodesic_angle(calib.R_WI, torch.eye(3))))
    return (f"IMU world -> world {tilt:.1f} deg; acceleration bias (m/s^2) "
            + " ".join(f"{float(b.norm()):.2f}" for b in calib.acc_bias)
            + ("; camera calibrated" if calib.R_CW is not None else "; no camera")
            + ("" if calib.time_offset_s is None
               else f"; video - IMU clock {calib.time_offset_s * 1000:.1f} ms"))


@dataclass(frozen=True)
class ImportImuConfig:
    """``diffcap import-imu``: calibrated IMU streams, or a raw take with its calibration."""

    out: str
    """Output Recording .npz."""
    ori: str | None = None
    """(N, 6, 3, 3) calibrated bone orientations, world (Y up), torch .pt or .npy."""
    acc: str | None = None
    """(N, 6, 3) FREE accelerations, world frame, torch .pt or .npy."""
    raw: str | None = None
    """Or: a raw IMU CSV (docs/imu-input.md), with --calibration."""
    calibration: str | None = None
    """Calibration JSON of diffcap calibrate (for --raw)."""
    keypoints: str | None = None
    """diffcap detect output of the same take (--raw)."""
    quat_order: QuatOrder = "wxyz"
    """Of the --raw file (record-imu writes wxyz)."""
    acc_unit: Literal["m/s2", "g"] = "m/s2"
    """Unit of --acc."""
    fps: float = 60.0
    """Frame rate of --ori/--acc, or of the grid a --raw take is resampled to."""


def import_recording(cfg: ImportImuConfig) -> Recording:
    """The Recording of ``cfg``'s streams, saved to ``cfg.out`` (and summarised)."""
    if cfg.raw:
        if cfg.ori or cfg.acc or not cfg.calibration:
            raise InputError("import-imu", "--raw takes --calibration (and --keypoints), not --ori/--acc")
        rec = recording_from_raw(cfg.raw, cfg.calibration, keypoints=cfg.keypoints, fps=cfg.fps,
                                 quat_order=cfg.quat_order)
    else:
        if not (cfg.ori and cfg.acc):
            raise InputError("import-imu", "give --ori and --acc (calibrated), or --raw with --calibration")
        if cfg.keypoints:
            raise InputError("--keypoints", "keypoints need a calibrated camera: --raw and --calibration")
        rec = import_imu(cfg.ori, cfg.acc, fps=cfg.fps, acc_unit=cfg.acc_unit)
    rec.save(cfg.out)
    print(f"{cfg.out}: {recording_summary(rec)}")
    return rec


def recording_summary(rec: Recording) -> str:
    """Frames, rate, valid sensor readings and camera of an imported Recording, in one line."""
    cam = "no camera" if rec.meta.get("camera") is None else f"keypoints from {rec.meta['keypoints']}"
    return (f"{rec.num_frames} frames at {rec.fps:g} fps, sensors valid {rec.imu_valid.mean() * 100:.1f} %, "
            f"{cam}")
