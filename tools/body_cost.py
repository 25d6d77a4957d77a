"""What the estimated body costs the refined capture, part by part. An analysis command: it
reads ground truth (the subject's true bones) by design, which capture never does.

For every clip of a dataset folder it synthesises a Recording under a condition, captures it with
the body estimated, and again on bodies mixed from the estimate and the truth (given to the
capture as the Recording's skeleton, ``--body recording``): the true bones; the true lengths
along the estimate's directions (the checkpoint's rest directions, else the neutral body's); the
estimated lengths along the true directions; with ``--groups`` the true directions of one group
of bones at a time. Every capture is scored with the true bones (the paper's protocol), refined
MPJPE in mm and root error in m (first frame aligned), frame-weighted over the clips.

    python tools/body_cost.py --data DIR --condition oracle [--groups] [--checkpoint CKPT]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace

import numpy as np
import torch

from diffcap.body.skeleton import forward_kinematics
from diffcap.eval.metrics import mpjpe_mm
from diffcap.eval.run import iter_synthesized
from diffcap.inference.pipeline import CaptureConfig, Pipeline

GROUPS = {"hips": [1, 2], "legs": [4, 5, 7, 8], "feet": [10, 11], "spine": [3, 6, 9], "neck, head": [12, 15],
          "collars": [13, 14], "shoulders": [16, 17], "arms": [18, 19, 20, 21]}


def score(cap, true: torch.Tensor, gt_joints: torch.Tensor, gt_trans: torch.Tensor) -> tuple[float, float]:
    """(refined MPJPE mm on the true bones, root error m with the first frame aligned)."""
    _, pj = forward_kinematics(cap.local_rot, true)
    root = ((cap.trans - cap.trans[:1]) - (gt_trans - gt_trans[:1])).norm(dim=-1).mean()
    return float(mpjpe_mm(pj, gt_joints).mean()), float(root)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--format", default="bvh")
    p.add_argument("--condition", default="clean")
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--groups", action="store_true", help="also the true directions of one group at a time")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    estimate = Pipeline.load(a.checkpoint, CaptureConfig(body="estimate"))
    given = Pipeline.load(a.checkpoint, CaptureConfig(body="recording"))
    rows: dict[str, list[tuple[float, float]]] = {}
    frames = []
    for name, rec in iter_synthesized(a.data, a.format, a.condition, imu_noise=True):
        true = torch.from_numpy(rec.rest_offsets).float()
        _, gj = forward_kinematics(torch.from_numpy(rec.gt_local_rot).float(), true)
        g = torch.from_numpy(rec.gt_trans).float()

        est = estimate.capture(replace(rec, rest_offsets=None))
        length = est.offsets.norm(dim=-1, keepdim=True)
        est_dir, true_dir = (torch.nn.functional.normalize(x, dim=-1) for x in (est.offsets, true))
        bodies = {"true bones": true,
                  "true lengths, estimate's directions": est_dir * true.norm(dim=-1, keepdim=True),
                  "estimated lengths, true directions": true_dir * length}
        if a.groups:
            for group, idx in GROUPS.items():
                d = est_dir.clone()
                d[idx] = true_dir[idx]
                bodies[f"true directions of the {group}"] = d * length
        truth = (true, gj, g)
        rows.setdefault("estimate", []).append(score(est, *truth))
        for key, offsets in bodies.items():
            cap = given.capture(replace(rec, rest_offsets=offsets.numpy()))
            rows.setdefault(key, []).append(score(cap, *truth))
        frames.append(rec.num_frames)
        print(f"{name[:40]:40s} estimate {rows['estimate'][-1][0]:.1f}  true {rows['true bones'][-1][0]:.1f}",
              flush=True)
    if not frames:
        print("no clips", file=sys.stderr)
        return 1
    w = np.asarray(frames, float)
    print(f"{len(frames)} clips, {a.condition}; refined MPJPE mm / root error m (frame-weighted):")
    for key, v in rows.items():
        m = np.asarray(v)
        print(f"  {key:40s} {np.average(m[:, 0], weights=w):6.2f} / {np.average(m[:, 1], weights=w):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
