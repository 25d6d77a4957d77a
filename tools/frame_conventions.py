"""How each rig's bone frames relate to its bones: where the retargeted frames point the child
joints, and what the thighs' local rotation is when the subject stands (docs/data.md, "Bone
frames across rigs, measured"):

    python tools/frame_conventions.py bandai-2=WORK/dev/youthful accad-f1=WORK/dev/accad [--clips 40]

Per folder of BVH files (read as the data path reads them: ``twist_reference="rest"``, rig
tables where a rig has one), the medians over its clips of

- each limb's child offset in its bone's frame, in degrees from the T-pose direction: knees
  and ankles (forward / to the body's left of straight down in the thigh's and the shin's
  frame), elbows and wrists (up / forward of the arm's line in the upper arm's and forearm's
  frame). The pose networks learn rotations of these frames; where two rigs put a child
  joint differently in the same frame, the same rotation places it differently. The shin and
  forearm frames are also the IMUs' frames;
- the thighs' local rotation (rotation vector in the pelvis frame, degrees: x = flexion
  about the hip axis, y = twist, z = abduction) over the clip's standing frames (each thigh
  within 10 degrees of vertical in the sagittal plane, each shin between 20 degrees back and
  5 degrees forward, no leg bone more than 30 degrees off vertical; at least 20 frames), with
  how many clips have such frames. A suit calibrated standing calls that pose the identity.

Reads ground truth only: a probe of the training data's conventions, not of a capture.
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys

import numpy as np
import torch

from diffcap.body.rig_frames import rotation_median
from diffcap.body.skeleton import forward_kinematics
from diffcap.errors import InputError
from diffcap.geometry import matrix_to_axis_angle
from diffcap.indices import JOINT_INDEX as J
from diffcap.io.formats import list_sources, load_sequences

LEGS = tuple((J[f"{s}_hip"], J[f"{s}_knee"], J[f"{s}_ankle"]) for s in ("left", "right"))
#: Child joint -> (sign of the T-pose direction's axis, that axis): legs down -Y, arms along ±X.
CHILDREN = {"left_knee": (-1, 1), "right_knee": (-1, 1), "left_ankle": (-1, 1), "right_ankle": (-1, 1),
            "left_elbow": (1, 0), "right_elbow": (-1, 0), "left_wrist": (1, 0), "right_wrist": (-1, 0)}
MIN_STANDING = 20


def offset_angles_deg(offsets: torch.Tensor) -> dict[str, tuple[float, float]]:
    """Each limb child's offset (``offsets`` (24, 3), metres, parent frames) as two angles from
    the T-pose direction, degrees: legs (forward +Z, left +X) of straight down; arms (up +Y,
    forward +Z) of the arm's line."""
    out = {}
    for name, (sign, axis) in CHILDREN.items():
        v = offsets[J[name]].double()
        along = sign * float(v[axis])
        first, second = (v[2], v[0]) if axis == 1 else (v[1], v[2])
        out[name] = tuple(math.degrees(math.atan2(float(c), along)) for c in (first, second))
    return out


def standing_frames(local_rot: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """(T,) bool: the frames whose legs stand (world Y up; see the module's docstring)."""
    p = forward_kinematics(local_rot.double(), offsets.double())[1]
    left = p[:, J["left_hip"]] - p[:, J["right_hip"]]
    left[:, 1] = 0
    left = left / left.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    forward = torch.linalg.cross(left, torch.tensor([0.0, 1.0, 0.0], dtype=p.dtype).expand_as(left))
    ok = torch.ones(len(p), dtype=torch.bool)
    for hip, knee, ankle in LEGS:
        for (a, b), (lo, hi) in (((hip, knee), (-10.0, 10.0)), ((knee, ankle), (-20.0, 5.0))):
            d = p[:, b] - p[:, a]
            sagittal = torch.rad2deg(torch.atan2((d * forward).sum(-1), -d[:, 1]))
            off = torch.rad2deg(torch.acos((-d[:, 1] / d.norm(dim=-1).clamp_min(1e-9)).clamp(-1, 1)))
            ok &= (sagittal > lo) & (sagittal < hi) & (off < 30)
    return ok


def rig_report(folder: str, clips: int) -> dict:
    """The medians of one folder's clips (see the module's docstring)."""
    angles, thighs, sources, n = [], {h: [] for h, _, _ in LEGS}, set(), 0
    paths = itertools.islice(list_sources(folder, "bvh"), clips)
    for path in paths:
        for _, seq in load_sequences(path, "bvh"):
            n += 1
            sources.add(seq.meta.get("bone_frames_from", "?"))
            angles.append([a for pair in offset_angles_deg(seq.skeleton.offsets).values() for a in pair])
            ok = standing_frames(seq.local_rot, seq.skeleton.offsets)
            if int(ok.sum()) >= MIN_STANDING:
                for hip in thighs:
                    thighs[hip].append(rotation_median(seq.local_rot[ok, hip].double()))
    if not n:
        raise InputError(folder, "no BVH clip to measure")
    med = np.median(np.array(angles), axis=0)
    out = {"clips": n, "frames_from": sorted(sources),
           "offsets_deg": {name: (float(med[2 * i]), float(med[2 * i + 1]))
                           for i, name in enumerate(CHILDREN)},
           "standing_clips": len(thighs[LEGS[0][0]])}
    for hip, rots in thighs.items():
        side = "left" if hip == J["left_hip"] else "right"
        out[f"{side}_thigh_standing_deg"] = (
            [float(x) for x in torch.rad2deg(matrix_to_axis_angle(rotation_median(torch.stack(rots))))]
            if rots else None)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sources", nargs="+", metavar="LABEL=FOLDER", help="a folder of one rig's BVH clips")
    ap.add_argument("--clips", type=int, default=40, help="the first N clips of each folder by name")
    args = ap.parse_args(argv)
    print("child offsets in their bone's frame (deg; legs forward / left of straight down, arms up / forward "
          "of the arm's line), median over clips; thighs' local rotation over standing frames (rotation "
          "vector in the pelvis frame, deg: x flexion, y twist, z abduction)")
    for spec in args.sources:
        label, sep, folder = spec.partition("=")
        if not sep:
            print(f"frame_conventions: expected LABEL=FOLDER, got {spec!r}", file=sys.stderr)
            return 2
        try:
            r = rig_report(folder, args.clips)
        except InputError as e:
            print(f"frame_conventions: {e}", file=sys.stderr)
            return 2
        o = r["offsets_deg"]
        cells = "  ".join(f"{k} {a:+.1f}/{b:+.1f}" for k, (a, b) in o.items())
        thigh = "  ".join(
            f"{s} thigh standing {np.round(r[f'{s}_thigh_standing_deg'], 1).tolist()}"
            if r[f"{s}_thigh_standing_deg"] else f"{s} thigh standing -" for s in ("left", "right"))
        print(f"{label}: {r['clips']} clips ({', '.join(r['frames_from'])})\n  {cells}\n  {thigh} "
              f"({r['standing_clips']} clips with standing frames)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
