"""Output of a capture: the ``diffcap-capture`` ``.npz``, BVH (SMPL-24 skeleton, opens in
Blender), glTF 2.0 (``.glb`` / ``.gltf``: an animated, skinned SMPL-24 skeleton, with the SMPL
mesh when a model file is given; :mod:`diffcap.io.gltf`) and AMASS-style ``.npz``; every file
written atomically. :func:`write_capture` picks the format by the output's suffix.

Capture npz (format version 1, read back by ``diffcap render`` and user scripts): ``local_rot``
(N, 24, 3, 3), ``trans`` (N, 3) and ``joints`` (N, 24, 3) in world metres, ``timestamp`` (N,)
seconds, ``fps``, ``meta`` (JSON); and, where the capture knows it, ``rest_offsets`` (24, 3): the
skeleton the poses are built on (metres, each joint in its parent's frame; a stream's last:
its earlier frames were built on the estimate of then), with an estimated
body also ``body_fit_offsets`` / ``body_track_offsets`` (the bodies the refinement fitted on and
the translation walked on, where they differ from it): ``--body file:CAPTURE.npz`` reuses them.

BVH: centimetres, Y up, the root with six channels and every joint with ``Zrotation Xrotation
Yrotation``; the rest pose is the subject's T-pose (SMPL convention: facing +Z, left = +X).
AMASS-style npz: ``poses`` (N, 72) axis-angle, ``trans`` (N, 3) pelvis position in metres, in
our Y-up world (``up`` = "y" in the file; AMASS itself is Z up: rotate by [[1,0,0],[0,0,-1],[0,1,0]]
to get there), ``mocap_framerate``.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from diffcap.atomic import save_npz_atomic
from diffcap.body.smpl import SmplModel
from diffcap.errors import InputError
from diffcap.geometry import matrix_to_axis_angle
from diffcap.indices import JOINT_NAMES, NUM_JOINTS, PARENTS
from diffcap.io.bvh import BvhJoint, BvhMotion, write_bvh
from diffcap.io.gltf import GLTF_SUFFIXES, export_gltf

CAPTURE_FORMAT = "diffcap-capture"
CAPTURE_VERSION = 1
#: The outputs :func:`write_capture` writes, by suffix.
CAPTURE_SUFFIXES = (".npz", ".bvh", *GLTF_SUFFIXES)
ROT_CHANNELS = ["Zrotation", "Xrotation", "Yrotation"]


class CaptureLike(Protocol):
    """What :func:`save_capture` reads of a capture (:class:`diffcap.inference.offline.Capture`)."""

    local_rot: torch.Tensor  # (N, 24, 3, 3)
    trans: torch.Tensor  # (N, 3) metres, world
    joints: torch.Tensor  # (N, 24, 3) metres, world
    fps: float


def save_capture(cap: CaptureLike, path: str | Path, meta: dict, timestamp: np.ndarray | None = None) -> Path:
    """Write ``cap`` as a capture npz (see the module docstring); ``timestamp`` defaults to
    frame / fps."""
    path = Path(path)
    n = cap.local_rot.shape[0]
    ts = np.arange(n, dtype=np.float64) / cap.fps if timestamp is None else timestamp
    arrays = {
        "format": np.array(CAPTURE_FORMAT), "version": np.array(CAPTURE_VERSION), "fps": np.array(cap.fps),
        "local_rot": cap.local_rot.numpy().astype(np.float32),
        "trans": cap.trans.numpy().astype(np.float32),
        "joints": (cap.joints).numpy().astype(np.float32),
        "timestamp": ts, "meta": np.array(json.dumps(meta)),
    }  # fmt: skip
    body = getattr(cap, "body", None)  # an estimated body: the three it was built on
    skeletons = {"rest_offsets": getattr(cap, "offsets", None),
                 "body_fit_offsets": getattr(body, "fit_offsets", None),
                 "body_track_offsets": getattr(body, "track_offsets", None)}
    arrays |= {k: v.detach().cpu().numpy().astype(np.float32) for k, v in skeletons.items() if v is not None}
    return save_npz_atomic(path, arrays)


def matrix_to_euler_zxy(R: torch.Tensor) -> torch.Tensor:
    """Degrees (z, x, y) with R = Rz(z) @ Rx(x) @ Ry(y), the inverse of ``euler_to_matrix("ZXY")``."""
    # Rz Rx Ry: R[2,1] = sin(x); R[0,1] = -sin z cos x; R[1,1] = cos z cos x;
    # R[2,0] = -cos x sin y; R[2,2] = cos x cos y.
    x = torch.asin(R[..., 2, 1].clamp(-1.0, 1.0))
    z = torch.atan2(-R[..., 0, 1], R[..., 1, 1])
    y = torch.atan2(-R[..., 2, 0], R[..., 2, 2])
    return torch.rad2deg(torch.stack([z, x, y], dim=-1))


def capture_to_bvh(
    local_rot: torch.Tensor, trans: torch.Tensor, offsets: torch.Tensor, fps: float
) -> BvhMotion:
    """BvhMotion of SMPL-24 local rotations (N, 24, 3, 3), pelvis positions (N, 3) m, offsets (24, 3) m."""
    joints: list[BvhJoint] = []
    kids = {j: [c for c in range(NUM_JOINTS) if PARENTS[c] == j] for j in range(NUM_JOINTS)}
    order: list[int] = []

    def add(j: int, parent_idx: int) -> None:
        ch = (["Xposition", "Yposition", "Zposition"] if j == 0 else []) + ROT_CHANNELS
        off = np.zeros(3) if j == 0 else offsets[j].double().numpy() * 100
        joints.append(BvhJoint(JOINT_NAMES[j], parent_idx, off, ch))
        order.append(j)
        me = len(joints) - 1
        if not kids[j]:  # leaves get an End Site a few cm along their bone
            d = offsets[j].double().numpy() * 100
            tip = d / max(np.linalg.norm(d), 1e-9) * 5.0
            joints.append(BvhJoint(f"{JOINT_NAMES[j]}_End", me, tip, [], True))
        for c in kids[j]:
            add(c, me)

    add(0, -1)
    euler = matrix_to_euler_zxy(local_rot.double())  # (N, 24, 3)
    cols = [trans.double().numpy() * 100]
    cols += [euler[:, j].numpy() for j in order]
    return BvhMotion(joints, 1.0 / fps, np.concatenate(cols, axis=1))


def export_bvh(path: str | Path, local_rot, trans, offsets, fps: float) -> Path:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_bvh(capture_to_bvh(local_rot, trans, offsets, fps), path)
    return Path(path)


def check_output_path(path: str | Path, suffixes: tuple[str, ...]) -> Path:
    """``path`` if a file with one of ``suffixes`` can be written there (checked before any work;
    missing folders are made when it is written), else InputError: another suffix, an existing
    folder, or a file standing where a folder of the path must be."""
    path = Path(path)
    if path.suffix.lower() not in suffixes:
        raise InputError(path, f"output must end in {' or '.join(suffixes)}")
    if path.is_dir():
        raise InputError(path, "is an existing folder, not a file name")
    above = path.parent
    while not above.exists() and above != above.parent:
        above = above.parent
    if not above.is_dir():
        raise InputError(path, f"{str(above)!r} is a file, not a folder")
    return path


def check_capture_path(path: str | Path) -> Path:
    """``path`` if :func:`write_capture` can write it (.npz capture format, .bvh, .glb or .gltf),
    else InputError."""
    return check_output_path(path, CAPTURE_SUFFIXES)


def check_finite(where: str | Path, **arrays) -> None:
    """InputError naming the first array with a NaN or infinite value: nothing is written then."""
    for name, a in arrays.items():
        bad = ~np.isfinite(np.asarray(a, dtype=np.float64))
        if bad.any():
            raise InputError(where, f"the result is not finite ({int(bad.sum())} bad values in {name}); "
                             "nothing was written")


def write_capture(
    path: str | Path, cap: CaptureLike, meta: dict, offsets: torch.Tensor, smpl: SmplModel | None = None
) -> Path:
    """``cap`` as a capture npz with ``meta``, or by the suffix of ``path`` as BVH or glTF
    (``.glb``, ``.gltf``) on the rest ``offsets`` (24, 3) metres the capture was built on; glTF
    also carries ``smpl``'s mesh, skinned, when given (another format: InputError)."""
    path = check_capture_path(path)
    suffix = path.suffix.lower()
    if smpl is not None and suffix not in GLTF_SUFFIXES:
        raise InputError(path, f"an SMPL mesh is written to {' or '.join(GLTF_SUFFIXES)} only")
    check_finite(path, local_rot=cap.local_rot, trans=cap.trans, joints=cap.joints)
    if suffix == ".bvh":
        return export_bvh(path, cap.local_rot, cap.trans, offsets, cap.fps)
    if suffix in GLTF_SUFFIXES:
        return export_gltf(path, cap.local_rot, cap.trans, offsets, cap.fps, smpl=smpl, meta=meta)
    return save_capture(cap, path, meta)


def load_capture(path: str | Path, keys: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
    """The arrays of a capture npz (``keys``: only those of them it holds; None: every one);
    InputError when ``path`` is not one or cannot be read."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["format"]) != CAPTURE_FORMAT:
                raise InputError(path, "not a diffcap-capture file")
            return {k: z[k] for k in z.files if keys is None or k in keys}
    except InputError:
        raise
    except (OSError, KeyError, ValueError, EOFError, MemoryError, zipfile.BadZipFile) as e:
        raise InputError(path, f"cannot read capture ({type(e).__name__}: {e})"[:300]) from None


def export_amass_npz(path: str | Path, local_rot, trans, fps: float, meta: dict | None = None) -> Path:
    """AMASS-style npz (Y-up world, see module docstring), written atomically."""
    path = Path(path)
    poses = matrix_to_axis_angle(local_rot).reshape(-1, 72).numpy().astype(np.float64)
    arrays = {"poses": poses, "trans": np.asarray(trans, dtype=np.float64),
              "mocap_framerate": np.array(fps), "betas": np.zeros(10), "gender": np.array("neutral"),
              "up": np.array("y"), "trans_is_pelvis": np.array(True),
              "meta": np.array(json.dumps(meta or {}))}  # fmt: skip
    return save_npz_atomic(path, arrays, compressed=False)
