"""The motion dataset formats: name -> reader, and how a dataset folder is listed and read.

The one registry of the formats (:data:`FORMATS`); preprocessing, training of the translation
net and evaluation all go through :func:`list_sources` and :func:`load_sequences`. Every reader
gives :class:`~diffcap.body.motion.MotionSequence` objects on SMPL-24, world Y up, metres, 60 fps.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from diffcap.body.motion import MotionSequence
from diffcap.body.retarget import register_joint_map
from diffcap.body.smpl import SmplModel
from diffcap.errors import InputError
from diffcap.io.aistpp import load_aistpp
from diffcap.io.amass import load_amass
from diffcap.io.bvh_motion import load_bvh
from diffcap.io.pw3d import load_3dpw
from diffcap.io.totalcapture import load_totalcapture


@dataclass(frozen=True)
class MotionFormat:
    """One dataset format: the file suffix a dataset folder is searched for, and its reader."""

    suffix: str
    read: Callable[[Path, SmplModel | None], list[MotionSequence]]
    """Every motion in one file; the SMPL model (or None: the neutral body) sets each subject's
    skeleton. BVH files ignore it (their skeleton is in the file)."""
    not_motions: tuple[str, ...] = ()
    """File names with the suffix that hold no motion, skipped by :func:`load_motion_files` (AMASS
    keeps each subject's shape alone in ``shape.npz``, next to the motions)."""


def _read_totalcapture(path: Path, model: SmplModel | None) -> list[MotionSequence]:
    motion, imu = load_totalcapture(path, model)
    motion.meta["real_imu"] = imu
    return [motion]


#: Every format by name (the ``--format`` choices), in the order the command line lists them.
REGISTRY: dict[str, MotionFormat] = {
    "bvh": MotionFormat(".bvh", lambda path, model: [load_bvh(path)]),
    "amass": MotionFormat(".npz", lambda path, model: [load_amass(path, model)], ("shape.npz",)),
    "aistpp": MotionFormat(".pkl", lambda path, model: [load_aistpp(path, model)]),
    "3dpw": MotionFormat(".pkl", load_3dpw),
    "totalcapture": MotionFormat(".pkl", _read_totalcapture),
}
FORMATS: tuple[str, ...] = tuple(REGISTRY)


def motion_format(name: str) -> MotionFormat:
    """The registry entry of ``name``; an unknown name raises ValueError listing the known ones."""
    if name not in REGISTRY:
        raise ValueError(f"unknown motion format {name!r}; expected one of {sorted(REGISTRY)}")
    return REGISTRY[name]


def list_sources(data: str | Path, fmt: str) -> list[Path]:
    """``data`` itself when it is a file, else every file with the format's suffix below it
    (recursively, sorted)."""
    suffix = motion_format(fmt).suffix
    root = Path(data)
    if root.is_file():
        return [root]
    if not root.is_dir():
        raise InputError(root, "no such file or directory")
    return sorted(p for p in root.rglob("*") if p.suffix.lower() == suffix and p.is_file())


def load_joint_map(path: str | Path | None) -> str | None:
    """Register a user's JSON joint map (SMPL joint -> source joint) and return its name; read
    once per path, not once per source file."""
    return None if path is None else _load_joint_map(str(path))


@functools.lru_cache(maxsize=16)
def _load_joint_map(path: str) -> str:
    try:
        mapping = json.loads(Path(path).read_text())
        register_joint_map(f"user:{path}", mapping)
    except (OSError, json.JSONDecodeError, ValueError, AttributeError) as e:
        raise InputError(path, f"bad joint map: {e}") from None
    return f"user:{path}"


def load_sequences(
    path: Path,
    fmt: str,
    smpl: SmplModel | str | Path | None = None,
    joint_map: str | None = None,
    twist_reference: str | None = None,
) -> Iterator[tuple[str, MotionSequence]]:
    """Yield (output stem, motion) for each motion in one source file: ``<stem>``, or
    ``<stem>_<n>`` when the file holds several (3DPW, one per person). ``joint_map`` (a JSON
    file) and ``twist_reference`` are BVH retargeting options (see
    :func:`~diffcap.io.bvh_motion.load_bvh`)."""
    if fmt == "bvh":  # the retargeting options are BVH's alone
        seqs = [load_bvh(path, joint_map=load_joint_map(joint_map), twist_reference=twist_reference)]
    else:
        seqs = [seq for _, seq in load_motion_files(path, fmt, smpl_model=smpl)]
    for n, seq in enumerate(seqs):
        yield (path.stem if len(seqs) == 1 else f"{path.stem}_{n}"), seq


def load_motion_files(
    path: str | Path, format: str, smpl_model: SmplModel | str | Path | None = None
) -> Iterator[tuple[Path, MotionSequence]]:
    """Every motion in a file, or in a directory searched recursively, as ``(file, motion)``.

    ``format`` is one of :data:`FORMATS` (any case). ``smpl_model`` (a model or the path of the
    user's SMPL file) gives each subject its own skeleton; 3DPW files yield one motion per
    person; TotalCapture motions carry their real IMU streams in ``meta["real_imu"]``.
    """
    fmt = format.lower()
    spec = motion_format(fmt)
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file or directory")
    model = SmplModel.load(smpl_model) if isinstance(smpl_model, (str, Path)) else smpl_model
    files = [f for f in list_sources(path, fmt) if f.name not in spec.not_motions]
    if not files:
        raise InputError(path, f"no {spec.suffix} files for format {fmt!r}")
    for f in files:
        for motion in spec.read(f, model):
            yield f, motion
