"""AMASS ``.npz`` (SMPL / SMPL-H parameters, Z up) -> :class:`MotionSequence` (Y up, 60 fps).

Assumed layout (AMASS "SMPL+H G" release): ``poses`` (N, 156) or (N, 72) local axis-angles in
radians, ``trans`` (N, 3) the SMPL translation in metres, ``betas`` (16,) or (10,),
``mocap_framerate`` (``mocap_frame_rate`` in newer files), optional ``gender``. The world is
Z up; :data:`AMASS_TO_Y_UP` takes it to ours (the root orientation and the pelvis position
both turn with it).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from diffcap.body.motion import MotionSequence
from diffcap.body.smpl import SmplModel
from diffcap.errors import InputError
from diffcap.io.smpl_datasets import body_pose_24, get_array, read_npz, smpl_motion

#: AMASS world (Z up) to ours (Y up): x stays, AMASS +Z becomes +Y, AMASS +Y becomes -Z.
AMASS_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def load_amass(path: str | Path, smpl_model: SmplModel | None = None) -> MotionSequence:
    """Read one AMASS motion; without ``smpl_model`` the neutral skeleton is used (meta says so)."""
    path = Path(path)
    data = read_npz(path)
    poses = get_array(data, "poses", path, (None, None))
    trans = get_array(data, "trans", path, (None, 3))
    betas = get_array(data, "betas", path, (None,))
    fps = float(get_array(data, ("mocap_framerate", "mocap_frame_rate"), path).reshape(-1)[0])
    if fps <= 0:
        raise InputError(path, f"mocap_framerate is {fps}")
    gender = np.asarray(data["gender"]).item() if "gender" in data else "unknown"
    gender = gender.decode("latin1") if isinstance(gender, bytes) else str(gender)
    return smpl_motion(
        body_pose_24(poses, path),
        trans,
        betas=betas,
        fps=fps,
        name=path.stem,
        where=path,
        model=smpl_model,
        world_rot=AMASS_TO_Y_UP,
        meta={"source": "amass", "file": str(path), "gender": gender},
    )
