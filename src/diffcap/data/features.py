"""Recording -> the model's per-frame inputs and targets (the one place both training and
inference turn sensor data into network features, so they cannot disagree).

Inputs: ``imu`` (N, 72) root-normalised IMU (REFERENCE "IMU normalisation"), ``kp`` (N, 33, 3)
normalised keypoints (Z = 1 plane, bbox-scaled, left-hip relative, confidence).
Targets: ``joints_root`` (N, 23, 3) joints 1..23 minus the pelvis, in the pelvis frame, metres;
``rot6d_root`` (N, 24, 6) global joint rotations in the pelvis frame (the pelvis is identity).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from diffcap.body.skeleton import forward_kinematics
from diffcap.data.recording import Recording
from diffcap.geometry import matrix_to_6d
from diffcap.sensors.normalize import normalize_imu, normalize_keypoints

PELVIS_IMU = 5


@dataclass
class Features:
    imu: torch.Tensor  # (N, 72)
    kp: torch.Tensor  # (N, 33, 3)
    root_ori: torch.Tensor  # (N, 3, 3) pelvis IMU orientation, world
    joints_root: torch.Tensor | None = None  # (N, 23, 3) metres, pelvis frame
    rot6d_root: torch.Tensor | None = None  # (N, 24, 6)


def sensor_features(rec: Recording) -> Features:
    ori = torch.from_numpy(np.nan_to_num(rec.imu_ori)).float()
    acc = torch.from_numpy(np.nan_to_num(rec.imu_acc)).float()
    valid = torch.from_numpy(rec.imu_valid)
    ori = torch.where(valid[..., None, None], ori, torch.zeros_like(ori))
    acc = torch.where(valid[..., None], acc, torch.zeros_like(acc))
    imu = normalize_imu(ori, acc)
    kp = normalize_keypoints(torch.from_numpy(rec.kp2d).float(), torch.from_numpy(rec.K).float())
    return Features(imu=imu, kp=kp, root_ori=ori[:, PELVIS_IMU])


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
