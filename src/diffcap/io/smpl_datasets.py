"""SMPL-parameter datasets -> :class:`MotionSequence` (world Y up, metres, pelvis position, 60 fps).

The readers live in :mod:`~diffcap.io.amass`, :mod:`~diffcap.io.aistpp`, :mod:`~diffcap.io.pw3d`
and :mod:`~diffcap.io.totalcapture`; this module holds what they share (the registry of formats is
:mod:`~diffcap.io.formats`). All of them turn the SMPL *translation* into the *pelvis* position
``trans + J_rest[0]`` (rotated with the world when the source is not Y up), using the subject's
own rest pelvis when an SMPL model file is given, else the neutral template's (recorded in meta).
"""

from __future__ import annotations

import zipfile
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from jaxtyping import Float

from diffcap.body.motion import MotionSequence
from diffcap.body.skeleton import Skeleton
from diffcap.body.smpl import NEUTRAL_REST_PELVIS, SmplModel, restricted_load
from diffcap.errors import InputError
from diffcap.geometry import axis_angle_to_matrix
from diffcap.indices import FPS, NUM_JOINTS


def read_pickle(path: Path) -> Mapping[str, Any]:
    """A dataset pickle (latin1, numpy content only; anything executable is refused)."""
    if not path.is_file():
        raise InputError(path, "file not found")
    with open(path, "rb") as f:
        data = restricted_load(f, path)
    if not isinstance(data, Mapping):
        raise InputError(path, f"expected a dict, found {type(data).__name__}")
    return data


def read_npz(path: Path) -> Mapping[str, Any]:
    """An ``.npz`` archive without pickle support (members are read on access)."""
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile) as e:
        raise InputError(path, f"cannot read as .npz: {e}") from e


def get_array(
    data: Mapping[str, Any],
    keys: str | tuple[str, ...],
    where: str | Path,
    shape: tuple[int | None, ...] | None = None,
    finite: bool = True,
) -> np.ndarray:
    """``data[key]`` for the first of ``keys`` present, as float64, checked against ``shape``
    (``None`` entries match any size) and, with ``finite``, for NaN / inf; a missing key or a
    failed check raises :class:`InputError`."""
    keys = (keys,) if isinstance(keys, str) else keys
    key = next((k for k in keys if k in data), None)
    if key is None:
        raise InputError(where, f"missing key {' or '.join(repr(k) for k in keys)}")
    try:
        a = np.asarray(data[key], dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise InputError(where, f"key '{key}' is not numeric: {e}") from e
    if shape is not None and (
        a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape, strict=True))
    ):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise InputError(where, f"key '{key}' has shape {a.shape}, expected {want}")
    if finite and not np.isfinite(a).all():
        raise InputError(where, f"key '{key}' contains NaN or infinite values")
    return a


def body_pose_24(poses: np.ndarray, where: str | Path, key: str = "poses") -> np.ndarray:
    """SMPL-24 axis-angle (N, 24, 3) from (N, 72), (N, 24, 3) or SMPL-H (N, 156).

    SMPL-H has 52 joints; its first finger joints (22 left index1, 37 right index1) stand in for
    SMPL's hand joints 22 and 23, as the TransPose / RobustCap preprocessing does.
    """
    flat = poses.reshape(len(poses), -1)
    if flat.shape[1] == 3 * NUM_JOINTS:
        return flat.reshape(-1, NUM_JOINTS, 3)
    if flat.shape[1] == 156:
        j = flat.reshape(-1, 52, 3)
        return np.concatenate([j[:, :23], j[:, 37:38]], axis=1)
    raise InputError(where, f"key '{key}' has {flat.shape[1]} values a frame, expected 72 or 156")


def to_target_fps(motion: MotionSequence) -> MotionSequence:
    """60 fps: integer multiples are decimated (120 -> every 2nd frame), 59-61 fps is taken as
    60 as the official preprocessing does (AMASS "59"), anything else is resampled (slerp)."""
    ratio = motion.fps / FPS
    meta = motion.meta | {"source_fps": motion.fps}
    if round(ratio) >= 1 and abs(ratio - round(ratio)) < 1e-3:
        step = round(ratio)
        return replace(
            motion,
            local_rot=motion.local_rot[::step],
            trans=motion.trans[::step],
            fps=FPS,
            meta=meta,
        )
    if abs(motion.fps - FPS) <= 1.0:
        return replace(motion, fps=FPS, meta=meta)
    return replace(motion, meta=meta).resample(FPS)


def smpl_motion(
    pose_aa: Float[np.ndarray, "time 24 3"],
    trans: Float[np.ndarray, "time 3"],
    *,
    betas: Float[np.ndarray, " betas"],
    fps: float,
    name: str,
    where: str | Path,
    model: SmplModel | None,
    world_rot: Float[np.ndarray, "3 3"] | None = None,
    trans_is_pelvis: bool = False,
    meta: dict | None = None,
) -> MotionSequence:
    """One SMPL sequence as a 60 fps :class:`MotionSequence`.

    ``pose_aa`` are local axis-angles (radians) and ``trans`` the SMPL translation (metres) in
    the source world; ``world_rot`` maps the source world to ours (Y up). The pelvis lands at
    ``world_rot (trans + J_rest[0])``: rotating the world turns the body about the origin, not
    about its pelvis. Pass ``trans_is_pelvis`` when the source already gives the pelvis.
    """
    if len(trans) != len(pose_aa):
        raise InputError(where, f"{len(pose_aa)} pose frames but {len(trans)} translations")
    if len(pose_aa) == 0:
        raise InputError(where, "no frames")
    local_rot = axis_angle_to_matrix(torch.as_tensor(pose_aa, dtype=torch.float64))
    pelvis = torch.as_tensor(trans, dtype=torch.float64)
    betas_t = torch.as_tensor(betas, dtype=torch.float32)
    meta = dict(meta or {})
    if model is not None:
        skeleton = model.shape_offsets(betas_t)
        rest_pelvis = model.rest_joints(betas_t)[0].double()
        meta |= {"shape_applied": True, "rest_pelvis_source": "smpl model"}
    else:
        skeleton = Skeleton.smpl_neutral()
        rest_pelvis = torch.tensor(NEUTRAL_REST_PELVIS, dtype=torch.float64)
        meta |= {
            "shape_applied": False,
            "rest_pelvis_source": "assumed: SMPL neutral template, zero betas (no model file)",
        }
    if trans_is_pelvis:
        meta["rest_pelvis_source"] = "unused: the file gives the pelvis position"
    else:
        pelvis = pelvis + rest_pelvis
    if world_rot is not None:
        C = torch.as_tensor(world_rot, dtype=torch.float64)
        local_rot[:, 0] = C @ local_rot[:, 0]
        pelvis = pelvis @ C.T
    up = local_rot[:, 0, :, 1].mean(0)  # the body's rest +Y in the world: a check on the up axis
    meta |= {"rest_pelvis": rest_pelvis.tolist(), "mean_body_up": up.tolist()}
    motion = MotionSequence(
        local_rot=local_rot.float(),
        trans=pelvis.float(),
        skeleton=skeleton,
        fps=float(fps),
        name=name,
        betas=betas_t,
        meta=meta,
    )
    return to_target_fps(motion)
