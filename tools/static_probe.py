"""Where does the captured pose's error sit? An oracle probe, not a method: it reads the truth.

For each clip it captures as ``diffcap eval`` does (the checkpoint's capture settings, body
estimated), then splits each joint's rotation error (in the ROOT frame, right-multiplied: the
joint's own frame) into the sequence's constant part, the chordal mean of the error rotations,
and what varies in time. It prints both per joint (degrees) and the MPJPE after removing the
constant part of the listed joints (every joint's own global rotation replaced, the others
kept): the error a perfect per-sequence calibration of those joints would leave.

    python tools/static_probe.py --data DIR [--checkpoint CKPT] [--joints 16,17] [--condition clean]

Measured (session 11, the session-10 model, `clean` = the mediapipe-studio detector model, IMU
noise, body estimated; docs/refinement.md "Static errors"): development youthful 25.6 -> 16.1
mm with every listed joint's constant error removed, ACCAD Female1 58.9 -> 43.3.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import roma
import torch

from diffcap.body.skeleton import EVAL_JOINTS, global_to_local, local_to_global
from diffcap.eval.metrics import mpjpe_mm, root_aligned_joints
from diffcap.eval.run import iter_synthesized
from diffcap.geometry.rotations import matrix_to_axis_angle_direct
from diffcap.indices import JOINT_NAMES
from diffcap.inference.pipeline import CaptureConfig, Pipeline


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="folder of BVH clips with ground truth")
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--joints", default="1,2,3,6,9,12,13,14,15,16,17",
                   help="joints whose constant error is removed (SMPL-24 indices)")
    p.add_argument("--condition", default="clean")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    joints = [int(x) for x in a.joints.split(",")]
    pipe = Pipeline.load(a.checkpoint, CaptureConfig())
    static, varying, err, fixed, frames = [], [], 0.0, 0.0, 0
    for stem, rec in iter_synthesized(a.data, "bvh", a.condition, imu_noise=True):
        offsets = torch.from_numpy(rec.rest_offsets).float()
        truth = torch.from_numpy(rec.gt_local_rot).float()
        gt = root_aligned_joints(truth, offsets)
        cap = pipe.capture(rec)
        Gp, Gt = local_to_global(cap.local_rot), local_to_global(truth)
        Rp = Gp[:, :1].transpose(-1, -2) @ Gp  # root frame
        Rt = Gt[:, :1].transpose(-1, -2) @ Gt
        E = Rp.transpose(-1, -2) @ Rt  # per frame and joint: the correction the pose needed
        S = roma.special_procrustes(E.mean(0))  # its constant part: the nearest rotation
        static.append(matrix_to_axis_angle_direct(S).norm(dim=-1).rad2deg().numpy())
        rest = matrix_to_axis_angle_direct(S.transpose(-1, -2) @ E)
        varying.append(rest.norm(dim=-1).rad2deg().mean(0).numpy())
        Rc = Rp.clone()
        Rc[:, joints] = Rp[:, joints] @ S[joints]
        corrected = global_to_local(Gp[:, :1] @ Rc)
        n = len(gt)
        err += float(mpjpe_mm(root_aligned_joints(cap.local_rot, offsets), gt).mean()) * n
        fixed += float(mpjpe_mm(root_aligned_joints(corrected, offsets), gt).mean()) * n
        frames += n
        print(f"{stem[:40]:40s} {n:5d} frames", flush=True)
    if not frames:
        print("no clips", file=sys.stderr)
        return 1
    st, va = np.mean(static, 0), np.mean(varying, 0)
    print(f"{'joint':14s} constant deg  varying deg")
    for j in EVAL_JOINTS:
        if j:
            print(f"{JOINT_NAMES[j]:14s} {st[j]:9.1f} {va[j]:12.1f}")
    print(f"MPJPE {err / frames:.1f} mm; with the constant error of joints {a.joints} removed: "
          f"{fixed / frames:.1f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
