"""TotalCapture as processed by DIP (``TotalCapture_60FPS_Original/<s1_acting1>.pkl``).

Assumed layout (Python 2 pickle, latin1, 60 fps, world Y up, gravity -Y):
- ``ori`` (N, 6, 3, 3) rotation matrices, or (N, 6, 4) quaternions taken as w, x, y, z: the
  *calibrated* bone orientations of the six Xsens sensors in the world (comparable to SMPL
  global rotations of :data:`~diffcap.indices.IMU_JOINTS`);
- ``acc`` (N, 6, 3): free acceleration (gravity removed), world frame, m/s²;
- ``gt`` (or ``pose``) (N, 72): SMPL local axis-angles fitted to the Vicon capture;
- ``tran`` (or ``trans``) (N, 3), optional: the *pelvis* position in metres. DIP's files have
  none (TransPose and RobustCap take it from the Vicon ``gt_skel_gbl_pos.txt`` "Hips" column,
  inches); without it the motion stays at the origin and ``meta["trans_missing"]`` is set.
- Sensor order is DIP's [left lower leg, right lower leg, left forearm, right forearm, head,
  pelvis]; it is permuted to the lab order [left forearm, right forearm, left lower leg,
  right lower leg, head, pelvis] (``imu_order="dip"``, the TransPose/RobustCap permutation).
No betas: the subjects' shapes are not in the files, so the mean shape is used.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

from diffcap.body.motion import MotionSequence
from diffcap.body.smpl import SmplModel
from diffcap.errors import InputError
from diffcap.geometry import quat_to_matrix
from diffcap.io.smpl_datasets import body_pose_24, get_array, read_pickle, smpl_motion

TOTALCAPTURE_FPS = 60.0
#: ``lab[i] = dip[DIP_TO_LAB[i]]``.
DIP_TO_LAB: tuple[int, ...] = (2, 3, 0, 1, 4, 5)
#: 180 degrees about +Y; RobustCap applies it to pose, ``ori`` and ``acc`` so that the world
#: matches the TotalCapture camera calibration.
YAW_180 = np.diag([-1.0, 1.0, -1.0])


@dataclass(frozen=True)
class ImuStreams:
    """Measured IMU data, lab order [left forearm, right forearm, left lower leg, right lower
    leg, head, pelvis], world frame (Y up), synchronous with the motion's frames."""

    #: Bone orientations (sensor-to-bone calibration already applied), bone -> world.
    ori: Float[Tensor, "time imus 3 3"]
    #: Free acceleration (no gravity), world frame, m/s².
    acc: Float[Tensor, "time imus 3"]
    fps: float = TOTALCAPTURE_FPS


def load_totalcapture(
    path: str | Path,
    smpl_model: SmplModel | None = None,
    *,
    imu_order: Literal["dip", "lab"] = "dip",
    yaw_180: bool = False,
) -> tuple[MotionSequence, ImuStreams]:
    """Read one DIP-processed TotalCapture sequence: the SMPL motion and its real IMU streams.

    Frame counts of pose, IMUs and translation are cut to the shortest (they differ by a few
    frames in DIP's files). ``yaw_180`` turns everything into RobustCap's camera-aligned world.
    """
    path = Path(path)
    data = read_pickle(path)
    ori = get_array(data, "ori", path, finite=False)
    if ori.shape[1:] not in ((6, 3, 3), (6, 4)):
        raise InputError(path, f"key 'ori' has shape {ori.shape}, expected (N, 6, 3, 3) or (N, 6, 4)")
    quat = ori.ndim == 3
    acc = get_array(data, "acc", path, (None, 6, 3), finite=False)
    poses = body_pose_24(get_array(data, ("gt", "pose"), path, (None, None)), path, "gt")
    has_tran = "tran" in data or "trans" in data
    tran = get_array(data, ("tran", "trans"), path, (None, 3)) if has_tran else None
    n = min(len(ori), len(acc), len(poses), len(tran) if tran is not None else len(poses))
    ori_m = quat_to_matrix(torch.as_tensor(ori[:n])) if quat else torch.as_tensor(ori[:n])
    acc_t = torch.as_tensor(acc[:n])
    if imu_order == "dip":
        ori_m, acc_t = ori_m[:, list(DIP_TO_LAB)], acc_t[:, list(DIP_TO_LAB)]
    elif imu_order != "lab":
        raise ValueError(f"imu_order must be 'dip' or 'lab', got {imu_order!r}")
    world = None
    if yaw_180:
        world = YAW_180
        Y = torch.as_tensor(YAW_180)
        ori_m, acc_t = Y @ ori_m, acc_t @ Y.T
    finite = torch.isfinite(acc_t).flatten(1).all(1) & torch.isfinite(ori_m).flatten(1).all(1)
    motion = smpl_motion(
        poses[:n],
        tran[:n] if tran is not None else np.zeros((n, 3)),
        betas=np.zeros(10),
        fps=TOTALCAPTURE_FPS,
        name=path.stem,
        where=path,
        model=smpl_model,
        world_rot=world,
        trans_is_pelvis=True,
        meta={
            "source": "totalcapture",
            "file": str(path),
            "trans_missing": tran is None,
            "frames_in_file": {"ori": len(ori), "acc": len(acc), "pose": len(poses)},
            "imu_nonfinite_frames": int((~finite).sum()),
        },
    )
    return motion, ImuStreams(ori=ori_m.float(), acc=acc_t.float())
