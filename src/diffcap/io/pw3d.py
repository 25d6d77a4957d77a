"""3DPW sequence files (``sequenceFiles/<split>/<sequence>.pkl``) -> one motion per person.

Assumed layout (3DPW v1, Python 2 pickle, latin1): ``poses`` and ``trans`` lists with one
(N, 72) / (N, 3) array per person (SMPL axis-angles, SMPL translation in metres), ``betas`` one
(10,) per person, ``genders``, ``cam_intrinsics`` (3, 3) pixels, ``cam_poses`` (N, 4, 4) world ->
camera, ``campose_valid`` one (N,) per person; all at 30 fps. When present, ``poses_60Hz`` /
``trans_60Hz`` (the dataset's own 60 Hz fits) are used instead of interpolating 30 -> 60 by
slerp. The world frame is taken to be Y up (``meta["mean_body_up"]`` lets a caller check).
The camera data go into ``meta`` as plain lists, one entry per 60 fps motion frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from diffcap.body.motion import MotionSequence
from diffcap.body.smpl import SmplModel
from diffcap.errors import InputError
from diffcap.geometry import matrix_slerp
from diffcap.indices import FPS
from diffcap.io.smpl_datasets import body_pose_24, get_array, read_pickle, smpl_motion

PW3D_FPS = 30.0


def _per_person(data: dict[str, Any], key: str, where: Path) -> Sequence[Any]:
    if key not in data:
        raise InputError(where, f"missing key '{key}'")
    value = data[key]
    if isinstance(value, np.ndarray) and value.dtype != object:
        return list(value)  # a stacked (people, ...) array
    if not isinstance(value, (list, tuple, np.ndarray)):
        raise InputError(where, f"key '{key}' should hold one entry per person")
    return list(value)


def _resample_cameras(cam_poses: np.ndarray, n: int, src_fps: float) -> np.ndarray:
    """World -> camera transforms at frame times ``i / 60`` s: slerp rotations, lerp positions."""
    t = np.minimum(np.arange(n) * (src_fps / FPS), len(cam_poses) - 1)
    i0 = np.floor(t).astype(int)
    i1 = np.minimum(i0 + 1, len(cam_poses) - 1)
    w = torch.as_tensor(t - i0)
    T = torch.as_tensor(cam_poses, dtype=torch.float64)
    out = torch.zeros(n, 4, 4, dtype=torch.float64)
    out[:, :3, :3] = matrix_slerp(T[i0, :3, :3], T[i1, :3, :3], w)
    out[:, :3, 3] = T[i0, :3, 3] * (1 - w[:, None]) + T[i1, :3, 3] * w[:, None]
    out[:, 3, 3] = 1
    return out.numpy()


def load_3dpw(path: str | Path, smpl_model: SmplModel | None = None) -> list[MotionSequence]:
    """Every person of a 3DPW sequence file, named ``<stem>_<person>``, world Y up, 60 fps."""
    path = Path(path)
    data = dict(read_pickle(path))
    hi_rate = "poses_60Hz" in data and "trans_60Hz" in data
    pose_key, trans_key = ("poses_60Hz", "trans_60Hz") if hi_rate else ("poses", "trans")
    poses = _per_person(data, pose_key, path)
    trans = _per_person(data, trans_key, path)
    betas = _per_person(data, "betas", path)
    if not len(poses) == len(trans) == len(betas):
        raise InputError(path, f"{len(poses)} poses, {len(trans)} trans, {len(betas)} betas")
    K = get_array(data, "cam_intrinsics", path, (3, 3))
    cam_poses = get_array(data, "cam_poses", path, (None, 4, 4))
    genders = list(data.get("genders", ["unknown"] * len(poses)))
    valid = list(data.get("campose_valid", [np.ones(len(cam_poses), bool)] * len(poses)))
    motions = []
    for p in range(len(poses)):
        where = f"{path} (person {p})"
        gender = str(genders[p]) if p < len(genders) else "unknown"
        one = {"poses": poses[p], "trans": trans[p], "betas": betas[p]}
        motion = smpl_motion(
            body_pose_24(get_array(one, "poses", where, (None, None)), where),
            get_array(one, "trans", where, (None, 3)),
            betas=get_array(one, "betas", where, (None,)),
            fps=FPS if hi_rate else PW3D_FPS,
            name=f"{path.stem}_{p}",
            where=where,
            model=smpl_model,
            meta={"source": "3dpw", "file": str(path), "person": p, "gender": gender},
        )
        n = len(motion)
        ok = np.asarray(valid[p] if p < len(valid) else valid[0], dtype=bool).reshape(-1)
        motion.meta |= {
            "pose_rate_source": "poses_60Hz" if hi_rate else "30 fps poses, slerp to 60",
            "cam_intrinsics": K.tolist(),
            "cam_poses": _resample_cameras(cam_poses, n, PW3D_FPS).tolist(),
            "campose_valid": ok[np.minimum(np.arange(n) // 2, len(ok) - 1)].tolist(),
        }
        motions.append(motion)
    return motions
