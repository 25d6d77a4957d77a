"""AIST++ motions and cameras.

Motions (``motions/<sequence>.pkl``): ``smpl_poses`` (N, 72) local axis-angles, ``smpl_trans``
(N, 3) the SMPL translation in the dataset's scaled units, ``smpl_scaling`` (1,) the factor that
turns them into metres (``trans / smpl_scaling``), optional ``smpl_loss``; 60 fps, Y up already.
AIST++ fits the mean shape, so betas are zero.

Cameras (``cameras/setting<k>.json``, ``cameras/mapping.txt`` naming each sequence's setting):
a list of nine dicts with ``name``, ``size`` (width, height), ``matrix`` (K, pixels),
``distortions`` (k1, k2, p1, p2, k3), ``rotation`` (Rodrigues, world -> camera) and
``translation`` (world -> camera, the motions' unscaled units: centimetres).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from jaxtyping import Float, Int
from torch import Tensor

from diffcap.body.motion import MotionSequence
from diffcap.body.smpl import SmplModel
from diffcap.errors import InputError
from diffcap.geometry import axis_angle_to_matrix
from diffcap.io.smpl_datasets import body_pose_24, get_array, read_pickle, smpl_motion

AISTPP_FPS = 60.0


def load_aistpp(path: str | Path, smpl_model: SmplModel | None = None) -> MotionSequence:
    """Read one AIST++ motion pickle (world Y up, metres, 60 fps); ``meta`` keeps the scaling."""
    path = Path(path)
    data = read_pickle(path)
    poses = get_array(data, "smpl_poses", path, (None, None))
    scaling = get_array(data, "smpl_scaling", path).reshape(-1)
    if scaling.size != 1 or scaling[0] <= 0:
        raise InputError(path, f"key 'smpl_scaling' should be one positive number, got {scaling}")
    trans = get_array(data, "smpl_trans", path, (None, 3)) / scaling[0]
    meta = {"source": "aistpp", "file": str(path), "smpl_scaling": float(scaling[0])}
    if "smpl_loss" in data:
        meta["smpl_loss"] = float(np.asarray(data["smpl_loss"]).reshape(-1)[0])
    return smpl_motion(
        body_pose_24(poses, path, "smpl_poses"),
        trans,
        betas=np.zeros(10),
        fps=AISTPP_FPS,
        name=path.stem,
        where=path,
        model=smpl_model,
        meta=meta,
    )


@dataclass(frozen=True)
class CameraRig:
    """Calibrated views: ``x_cam = R @ x_world + t`` (metres), pixels ``~ K @ x_cam``."""

    names: tuple[str, ...]
    #: Image width and height, pixels.
    image_size: Int[Tensor, "views 2"]
    K: Float[Tensor, "views 3 3"]
    #: OpenCV distortion (k1, k2, p1, p2, k3); the synthetic pipeline ignores it.
    distortion: Float[Tensor, "views 5"]
    R: Float[Tensor, "views 3 3"]
    t: Float[Tensor, "views 3"]


def load_aistpp_cameras(path: str | Path, world_scale: float = 100.0) -> CameraRig:
    """Read an AIST++ ``setting*.json``; translations are divided by ``world_scale``.

    The default takes them as centimetres. To put the cameras in exactly the frame of
    :func:`load_aistpp`'s motion, pass that motion's ``meta["smpl_scaling"]`` instead, as the
    official RobustCap/DiffCap preprocessing does.
    """
    path = Path(path)
    try:
        views = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputError(path, f"cannot read camera JSON: {e}") from e
    if not isinstance(views, list) or not views:
        raise InputError(path, "expected a non-empty list of camera dicts")
    cols: dict[str, list] = {k: [] for k in ("size", "matrix", "rotation", "translation")}
    dist, names = [], []
    for i, view in enumerate(views):
        missing = [k for k in ("name", *cols) if not isinstance(view, dict) or k not in view]
        if missing:
            raise InputError(path, f"camera {i} lacks {', '.join(repr(k) for k in missing)}")
        names.append(str(view["name"]))
        for k in cols:
            cols[k].append(view[k])
        dist.append((list(view.get("distortions", [])) + [0.0] * 5)[:5])
    try:
        K = torch.tensor(cols["matrix"], dtype=torch.float64).reshape(-1, 3, 3)
        rvec = torch.tensor(cols["rotation"], dtype=torch.float64).reshape(-1, 3)
        t = torch.tensor(cols["translation"], dtype=torch.float64).reshape(-1, 3)
        size = torch.tensor(cols["size"], dtype=torch.long).reshape(-1, 2)
    except (TypeError, ValueError, RuntimeError) as e:
        raise InputError(path, f"malformed camera values: {e}") from e
    return CameraRig(
        names=tuple(names),
        image_size=size,
        K=K.float(),
        distortion=torch.tensor(dist, dtype=torch.float32),
        R=axis_angle_to_matrix(rvec).float(),
        t=(t / world_scale).float(),
    )


def aistpp_camera_file(motion_path: str | Path) -> Path | None:
    """The ``cameras/setting*.json`` of a ``motions/<sequence>.pkl``, found via ``mapping.txt``
    in a sibling ``cameras`` folder; ``None`` when the layout is not the dataset's."""
    motion_path = Path(motion_path)
    cameras = motion_path.parent.parent / "cameras"
    mapping = cameras / "mapping.txt"
    if not mapping.is_file():
        return None
    for line in mapping.read_text().splitlines():
        parts = line.split()
        if len(parts) == 2 and parts[0] == motion_path.stem:
            found = cameras / f"{parts[1]}.json"
            return found if found.is_file() else None
    return None
