"""Bone frames measured per rig, for rigs whose rest configuration is no body pose.

Such a rig (Bandai-Namco, CMU on the iClone rig, ACCAD's male rigs) shows its bones' frames
only in motion. One clip's calibration frame (:func:`diffcap.body.bone_frames.calibration_frame`)
gives them up to that frame's posture: on ACCAD and Bandai-Namco clips the forearm frames of
two clips of one rig differ by 10-20 degrees (median). Every clip of a rig shares its frames,
so ``tools/rig_frames.py`` measures them once over all of a rig's clips (the rotation median of
the clips' calibration estimates) and stores them in ``assets/rig_frames.json``; a clip of a
rig found there gets those frames, the same for every clip of the rig.

A rig is known by its joint names and the directions of its bones in the rest configuration
(lengths differ between performers of one rig; directions are the rig's build).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import torch
from jaxtyping import Float
from torch import Tensor

from diffcap.geometry import matrix_to_quat, quat_to_matrix

TABLE = Path(__file__).resolve().parent.parent / "assets" / "rig_frames.json"
FORMAT = "diffcap-rig-frames-1"
#: Bone directions of a file and a table rig may differ by this much, degrees.
MATCH_DEG = 5.0


@dataclass(frozen=True)
class RigFrames:
    """One rig's measured bone frames."""

    name: str
    joint_map: str
    names: tuple[str, ...]
    """The rig's joint names (namespace stripped), in file order."""
    directions: Float[Tensor, "bones 3"]
    """Unit direction of each joint's offset from its parent (zero for moving and zero-length
    offsets), file axes: see :func:`bone_directions`."""
    frames: Float[Tensor, "joints 3 3"]
    """Each SMPL-24 bone frame in the local frame of the rig joint that drives it."""
    clips: int
    """How many clips the frames were measured on."""


def bone_directions(local_offsets: Float[Tensor, "time bones 3"]) -> Float[Tensor, "bones 3"]:
    """Unit direction of every joint's offset from its parent (the BVH local translations, file
    axes), zero where the offset moves (a root, a joint placed by changing position channels)
    or has no length."""
    mean = local_offsets.mean(0)
    moving = (local_offsets - mean).norm(dim=-1).amax(0) > 1e-4 * mean.norm(dim=-1).clamp_min(1.0)
    n = mean.norm(dim=-1, keepdim=True)
    unit = torch.where(n > 1e-6, mean / n.clamp_min(1e-12), torch.zeros_like(mean))
    return torch.where(moving[:, None], torch.zeros_like(unit), unit)


def rotation_median(R: Float[Tensor, "n 3 3"], iterations: int = 20) -> Float[Tensor, "3 3"]:
    """Geodesic median of rotations (Weiszfeld on unit quaternions): robust to outlier clips."""
    q = matrix_to_quat(R.double())
    # Start from the chordal mean: the principal eigenvector of sum q q^T.
    m = torch.linalg.eigh(q.T @ q).eigenvectors[:, -1]
    for _ in range(iterations):
        q = torch.where((q @ m)[:, None] < 0, -q, q)  # one hemisphere
        angle = 2 * torch.acos((q @ m).abs().clamp(max=1.0))
        w = 1.0 / angle.clamp_min(1e-6)
        m = (w[:, None] * q).sum(0)
        m = m / m.norm()
    return quat_to_matrix(m).to(R.dtype)


def to_json(rigs: list[RigFrames]) -> dict:
    return {
        "format": FORMAT,
        "rigs": [
            {
                "name": r.name, "joint_map": r.joint_map, "clips": r.clips, "names": list(r.names),
                "directions": [[round(float(v), 4) for v in d] for d in r.directions],
                "frames": [[round(float(v), 6) for v in q] for q in matrix_to_quat(r.frames.double())],
            }
            for r in rigs
        ],
    }  # fmt: skip


def from_json(data: dict) -> list[RigFrames]:
    if data.get("format") != FORMAT:
        raise ValueError(f"rig frames table format {data.get('format')!r}, expected {FORMAT!r}")
    return [
        RigFrames(
            name=r["name"], joint_map=r["joint_map"], names=tuple(r["names"]),
            directions=torch.tensor(r["directions"], dtype=torch.float64),
            frames=quat_to_matrix(torch.tensor(r["frames"], dtype=torch.float64)), clips=int(r["clips"]),
        )
        for r in data["rigs"]
    ]  # fmt: skip


@cache
def load_table(path: Path = TABLE) -> tuple[RigFrames, ...]:
    """The stored rigs (none when the table is absent)."""
    if not path.exists():
        return ()
    return tuple(from_json(json.loads(path.read_text())))


def find_rig(
    names: list[str],
    directions: Float[Tensor, "bones 3"],
    joint_map: str,
    table: tuple[RigFrames, ...] | None = None,
) -> RigFrames | None:
    """The table's rig with these joint names, this joint map and bone directions within
    :data:`MATCH_DEG` of these, or None."""
    cos = math.cos(math.radians(MATCH_DEG))
    for rig in load_table() if table is None else table:
        if rig.joint_map != joint_map or rig.names != tuple(names):
            continue
        both = (rig.directions.norm(dim=-1) > 0.5) & (directions.norm(dim=-1) > 0.5)
        if bool(((rig.directions * directions.to(rig.directions)).sum(-1)[both] >= cos).all()):
            return rig
    return None
