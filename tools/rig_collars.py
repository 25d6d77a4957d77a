"""Collar conventions of rigs: what a retargeted collar rotation means on each.

For a few clips of each BVH folder it prints, after retargeting (the current data path):
where the bone frames came from, the mean angle of each collar's local rotation (degrees), the
physical elevation of the shoulder joint above the collar joint (the collar -> shoulder vector
in the spine3 bone frame, degrees above the horizontal, time-averaged) and the same elevation
of the rig's rest offset (the rotation the collar has to make up between the two).

    python tools/rig_collars.py LABEL=GLOB [LABEL=GLOB ...] [--clips 6]

Measured (session 12, docs/refinement.md "Collars"): ACCAD Female1's collars turn by about 30
degrees throughout because her rig's rest offset points 5 degrees up (a T-pose rest), while her
shoulder sits 20-23 degrees below her collar joint, as on ACCAD's male rigs (19-30 degrees
below), whose rest offsets already point 26-30 degrees down (collar rotations 9-16 degrees).
Since session 15 the retargeting re-bases collars on each clip's arms-down frames where the
frames come from a reference pose: Female1's collars then turn by 5 degrees and her rest
offsets point 27 degrees down ("+ arms-down collars" in the frames column).
"""

from __future__ import annotations

import argparse
import glob
import random

import numpy as np
import torch

from diffcap.body.skeleton import forward_kinematics
from diffcap.geometry.rotations import matrix_to_axis_angle_direct
from diffcap.indices import JOINT_INDEX
from diffcap.io.bvh_motion import load_bvh

J = JOINT_INDEX
COLLARS = ((J["left_collar"], J["left_shoulder"]), (J["right_collar"], J["right_shoulder"]))


def _elevation_deg(v: torch.Tensor) -> torch.Tensor:
    """Degrees above the horizontal of vectors (..., 3) in a Y-up frame, sideways = |X|."""
    return torch.rad2deg(torch.atan2(v[..., 1], v[..., 0].abs()))


def clip_row(path: str) -> tuple[str, list[float]]:
    """(bone frames from, [rotation L, elevation L, rotation R, elevation R, rest elevation L])."""
    seq = load_bvh(path)
    local, offsets = seq.local_rot.float(), seq.skeleton.offsets.float()
    glob_rot, joints = forward_kinematics(local, offsets)  # world, metres
    row = []
    for collar, shoulder in COLLARS:
        row.append(float(matrix_to_axis_angle_direct(local[:, collar]).norm(dim=-1).rad2deg().mean()))
        spine3 = glob_rot[:, J["spine3"]]
        v = torch.einsum("tji,tj->ti", spine3, joints[:, shoulder] - joints[:, collar])  # spine3 frame
        row.append(float(_elevation_deg(v).mean()))
    row.append(float(_elevation_deg(offsets[J["left_shoulder"]])))
    return seq.meta["bone_frames_from"], row


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("sets", nargs="+", help="LABEL=GLOB of BVH files")
    p.add_argument("--clips", type=int, default=6, help="clips per set (a seeded random choice)")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    print("set        bone frames from         collar rotation L / R deg   shoulder elevation L / R deg"
          "   rest offset elevation deg")
    for item in a.sets:
        label, pattern = item.split("=", 1)
        files = sorted(glob.glob(pattern))
        random.Random(0).shuffle(files)
        rows, ref = [], "-"
        for f in files[: a.clips]:
            ref, row = clip_row(f)
            rows.append(row)
        if not rows:
            print(f"{label:10s} no files match {pattern}")
            continue
        m = np.mean(rows, 0)
        rot, elev = f"{m[0]:6.1f} / {m[2]:5.1f}", f"{m[1]:6.1f} / {m[3]:5.1f}"
        print(f"{label:10s} {ref:24s} {rot}{'':16s}{elev}{'':17s}{m[4]:6.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
