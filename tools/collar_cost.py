"""What a set's collar convention costs: each clip captured, then scored three ways.

An analysis tool for synthetic sets with ground truth (it reads the truth by design; capture
itself never does): the capture as it is; its collars' world rotations replaced by the truth's
frame by frame (the arms' world rotations kept); and its collars turned by one constant per
clip, the clip-mean of (predicted local)ᵀ (true local), which is what a different collar
convention on the truth's rig costs. MPJPE mm over the evaluation joints, on the true bones.

    python tools/collar_cost.py --data SET_FOLDER [--checkpoint CKPT]

Measured (session 15, shipped model, `clean` = the mediapipe-studio detector model, body
estimated, IMU noise; before Female1's collars were re-based): ACCAD Female1's 11 held-out
clips 54.57 / 44.61 / 46.48, Bandai-1's 6 38.81 / 38.13 / 38.75, CMU-Daz 14's 11 72.85 /
71.99 / 72.42; after the re-basing Female1's 46.54 / 44.61 / 46.48.
"""

from __future__ import annotations

import argparse

import roma
import torch

from diffcap.body.skeleton import EVAL_JOINTS, forward_kinematics, global_to_local, local_to_global
from diffcap.eval.run import iter_synthesized
from diffcap.indices import JOINT_INDEX
from diffcap.inference.pipeline import CaptureConfig, Pipeline
from diffcap.models.checkpoint import load_checkpoint

COLLARS = [JOINT_INDEX["left_collar"], JOINT_INDEX["right_collar"]]


def _mpjpe(local: torch.Tensor, gt_joints: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """Per-frame MPJPE (mm), pelvis-aligned, of ``local`` on ``offsets``."""
    _, p = forward_kinematics(local, offsets)
    d = (p - p[:, :1])[:, EVAL_JOINTS] - (gt_joints - gt_joints[:, :1])[:, EVAL_JOINTS]
    return 1000 * d.norm(dim=-1).mean(-1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="BVH folder of a synthetic set")
    ap.add_argument("--checkpoint", default="src/diffcap/assets/model")
    ap.add_argument("--condition", default="clean")
    args = ap.parse_args()
    torch.set_num_threads(1)
    pipe = Pipeline(load_checkpoint(args.checkpoint), CaptureConfig(threads=1))
    totals: dict[str, list[torch.Tensor]] = {"capture": [], "truth's collars": [], "one turn a clip": []}
    for name, rec in iter_synthesized(args.data, "bvh", args.condition, imu_noise=True):
        offsets = torch.from_numpy(rec.rest_offsets).float()
        gt = torch.from_numpy(rec.gt_local_rot).float()
        gt_joints = forward_kinematics(gt, offsets)[1]
        cap = pipe.capture(rec)
        pred_glob, gt_glob = local_to_global(cap.local_rot), local_to_global(gt)
        per_frame, constant = pred_glob.clone(), pred_glob.clone()
        per_frame[:, COLLARS] = gt_glob[:, COLLARS]
        for c in COLLARS:
            fix = roma.special_procrustes((cap.local_rot[:, c].transpose(-1, -2) @ gt[:, c]).mean(0))
            constant[:, c] = pred_glob[:, c] @ fix
        rows = [_mpjpe(local, gt_joints, offsets)
                for local in (cap.local_rot, global_to_local(per_frame), global_to_local(constant))]
        for key, v in zip(totals, rows, strict=True):
            totals[key].append(v)
        cells = "  ".join(f"{k} {v.mean():6.1f}" for k, v in zip(totals, rows, strict=True))
        print(f"{name[:34]:34s} {cells}", flush=True)
    print("all " + "  ".join(f"{k} {torch.cat(v).mean():.2f}" for k, v in totals.items()))


if __name__ == "__main__":
    main()
