"""Measure the bone frames of rigs whose rest is no body pose, over all of each rig's clips.

Groups the given BVH files by rig (joint names and rest bone directions, see
:mod:`diffcap.body.rig_frames`), estimates every clip's frames as the reader does without a
table (the rest or the clip's calibration frame, limb twists from the elbows and knees), keeps
the better half (clips whose rest is a body pose, or whose calibration frame is closest to a
T- or N-pose), takes the rotation median per bone, and writes the table the BVH reader uses
(``src/diffcap/assets/rig_frames.json``).
It reports, per rig and IMU bone, how far the clips' estimates lie from the median.

    .venv/bin/python tools/rig_frames.py bandai-2=/work/data/bn2/data bandai-1=/work/data/bn1/data \\
        cmu-iclone=/work/data/cmu/All_BVH accad=/work/data/accad/accad \\
        cmu-daz=/work/data/cmudaz/cmu-daz --exclude '*/Female1_bvh/*' --exclude '*/cmu-daz/14/*'
"""

from __future__ import annotations

import argparse
import json
from fnmatch import fnmatch
from pathlib import Path

import torch

from diffcap.body.retarget import calibrate_clip, detect_joint_map, strip_namespace
from diffcap.body.rig_frames import TABLE, RigFrames, bone_directions, find_rig, rotation_median, to_json
from diffcap.geometry import geodesic_angle
from diffcap.indices import IMU_JOINTS, IMU_NAMES
from diffcap.io.bvh import read_bvh
from diffcap.io.bvh_motion import detect_up_and_unit

#: The share of a rig's clips used: those whose calibration frame is closest to a T- or N-pose.
KEEP = 0.5
#: The fewest clips a rig is measured on.
MIN_CLIPS = 3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sources", nargs="+", help="LABEL=FOLDER (searched for *.bvh recursively)")
    ap.add_argument("--out", default=str(TABLE))
    ap.add_argument("--exclude", action="append", default=[],
                    help="leave out files whose path matches this glob (held-out clips)")
    args = ap.parse_args()
    groups: list[dict] = []
    for spec in args.sources:
        label, folder = spec.split("=", 1)
        for path in sorted(Path(folder).rglob("*.bvh")):
            if any(fnmatch(str(path), pattern) for pattern in args.exclude):
                continue
            m = read_bvh(path)
            names = [strip_namespace(n) for n in m.names]
            key = detect_joint_map(names, str(path))
            rest = m.rest_positions()
            dirs = bone_directions(m.local_transforms()[1])
            R, P = m.global_transforms()
            up, scale = detect_up_and_unit(names, P, key, rest)
            table = tuple(RigFrames(g["name"], key, tuple(g["names"]), g["dirs"], torch.eye(3), 0)
                          for g in groups if g["map"] == key)
            found = find_rig(names, dirs, key, table)
            if found is None:
                groups.append(dict(name=f"{label}-{sum(g['label'] == label for g in groups) + 1}",
                                   label=label, map=key, names=names, dirs=dirs, clips=[], costs=[],
                                   first=path.name))
                group = groups[-1]
            else:
                group = next(g for g in groups if g["name"] == found.name)
            Q, cost = calibrate_clip(names, R, P, rest, joint_map=key, scale=scale, up=up)
            group["clips"].append(Q)
            group["costs"].append(cost)
    rigs = []
    for g in groups:
        Q = torch.stack(g["clips"])
        cost = torch.tensor(g["costs"])
        # A rig of a few clips keeps them all (rigs differ within a dataset: performers' sessions).
        keep = cost <= cost.quantile(KEEP)
        if len(cost) < 2 * MIN_CLIPS:
            keep = torch.ones_like(keep)
        if int(keep.sum()) < MIN_CLIPS:
            print(f"{g['name']:14s} {len(cost):5d} clips  too few to measure the rig; not stored")
            continue
        frames = torch.stack([rotation_median(Q[keep, j]) for j in range(24)])
        spread = torch.rad2deg(geodesic_angle(Q[keep][:, list(IMU_JOINTS)], frames[list(IMU_JOINTS)]))
        rigs.append(RigFrames(g["name"], g["map"], tuple(g["names"]), g["dirs"], frames, int(keep.sum())))
        print(f"{g['name']:14s} {len(cost):5d} clips, {int(keep.sum())} used (calibration pose within "
              f"{float(cost[keep].max()):.0f} deg); clip deviation from the rig's frames, median/90th "
              "pct deg: " + " ".join(
                  f"{n} {float(spread[:, k].median()):.0f}/{float(spread[:, k].quantile(0.9)):.0f}"
                  for k, n in enumerate(IMU_NAMES)) + f"  (first file {g['first']})")
    Path(args.out).write_text(json.dumps(to_json(rigs)) + "\n")
    print(f"wrote {len(rigs)} rigs to {args.out}")


if __name__ == "__main__":
    torch.set_grad_enabled(False)
    main()
