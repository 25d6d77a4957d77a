"""Recording -> the model's per-frame inputs and targets (the one place both training and
inference turn sensor data into network features, so they cannot disagree).

Inputs: ``imu`` (N, 72) root-normalised IMU (as in DiffCap, Pan, Yi et al., which takes it from
RobustCap; :func:`~diffcap.sensors.normalize.normalize_imu`) with the sensors first rotated into
the CAMERA frame, as RobustCap and DiffCap do after IMU-camera calibration: the pelvis
orientation then says how the body faces the camera, which is what lets the network read 3D
from the 2D keypoints (the five relative orientations and the root-frame accelerations do not
depend on the frame). Without a camera a level virtual camera stands in.
``kp`` (N, 33, 3) normalised keypoints (Z = 1 plane, bbox-scaled, left-hip relative, confidence).
Targets: ``joints_root`` (N, 23, 3) joints 1..23 minus the pelvis, in the pelvis frame, metres;
``rot6d_root`` (N, 24, 6) global joint rotations in the pelvis frame (the pelvis is identity).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from diffcap.body.skeleton import forward_kinematics
from diffcap.data.recording import Recording
from diffcap.geometry import matrix_to_6d
from diffcap.indices import PELVIS_IMU
from diffcap.sensors.normalize import normalize_imu, normalize_keypoints


@dataclass
class Features:
    imu: torch.Tensor  # (N, 72)
    kp: torch.Tensor  # (N, 33, 3)
    root_ori: torch.Tensor  # (N, 3, 3) pelvis IMU orientation, world
    joints_root: torch.Tensor | None = None  # (N, 23, 3) metres, pelvis frame
    rot6d_root: torch.Tensor | None = None  # (N, 24, 6)


#: World -> camera rotation of a level camera looking along world -Z (x right, y down): the frame
#: IMU features are expressed in when there is no camera (or the camera is to be ignored).
VIRTUAL_CAM_R = torch.tensor([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


def has_camera(rec: Recording) -> bool:
    """False for camera-less recordings (``meta["camera"]`` is None, e.g. ``diffcap import-imu``)."""
    return rec.meta.get("camera", "present") is not None


def imu_features(
    imu_ori: torch.Tensor, imu_acc: torch.Tensor, imu_valid: torch.Tensor, cam_R: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(…, 72) camera-frame root-normalised IMU features and the world pelvis orientation (…, 3, 3).

    ``imu_ori`` (…, 6, 3, 3) world bone orientations, ``imu_acc`` (…, 6, 3) world free
    accelerations (m/s²); NaN / invalid sensors become zeros. ``cam_R``: world -> camera.
    """
    ori = torch.nan_to_num(imu_ori.float())
    acc = torch.nan_to_num(imu_acc.float())
    ori = torch.where(imu_valid[..., None, None], ori, torch.zeros_like(ori))
    acc = torch.where(imu_valid[..., None], acc, torch.zeros_like(acc))
    R = cam_R.float()
    imu = normalize_imu(R @ ori, acc @ R.T, valid=imu_valid)
    return imu, ori[..., PELVIS_IMU, :, :]


def fill_root_gaps(root: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """(N, 3, 3) pelvis orientations with dropped frames held from the nearest earlier valid one
    (the first valid one at the start; identity if the pelvis sensor never reported)."""
    if bool(valid.all()):
        return root
    if not bool(valid.any()):
        return torch.eye(3).expand_as(root).clone()
    idx = torch.arange(len(valid))
    last = torch.cummax(torch.where(valid, idx, torch.full_like(idx, -1)), 0).values
    last = torch.where(last < 0, idx[valid][0], last)
    return root[last]


def sensor_features(rec: Recording, use_camera_frame: bool = True) -> Features:
    """Model inputs of a Recording; ``use_camera_frame=False`` ignores the camera entirely."""
    cam_R = torch.from_numpy(rec.cam_R) if use_camera_frame and has_camera(rec) else VIRTUAL_CAM_R
    imu, root = imu_features(torch.from_numpy(rec.imu_ori), torch.from_numpy(rec.imu_acc),
                             torch.from_numpy(rec.imu_valid), cam_R)
    kp = normalize_keypoints(torch.from_numpy(rec.kp2d).float(), torch.from_numpy(rec.K).float())
    root = fill_root_gaps(root, torch.from_numpy(rec.imu_valid[:, PELVIS_IMU]))
    return Features(imu=imu, kp=kp, root_ori=root)


def target_features(local_rot: torch.Tensor, offsets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Root-frame joints (N, 23, 3) and root-frame 6D global rotations (N, 24, 6) of a pose."""
    root_local = local_rot.clone()
    root_local[:, 0] = torch.eye(3)
    glob, joints = forward_kinematics(root_local, offsets)
    return joints[:, 1:], matrix_to_6d(glob)


def recording_features(rec: Recording) -> Features:
    f = sensor_features(rec)
    if rec.gt_local_rot is not None and rec.rest_offsets is not None:
        f.joints_root, f.rot6d_root = target_features(
            torch.from_numpy(rec.gt_local_rot).float(), torch.from_numpy(rec.rest_offsets).float()
        )
    return f
