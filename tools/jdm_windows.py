"""How far the JDM's joints are from the truth on training windows against held-out ones: the
generalisation gap of a checkpoint, measured the way inference samples (its own sampler and
guidance, the same windows and the same noise for every checkpoint). A benchmark command:

    python tools/jdm_windows.py --shards WORK/shards/bn2 \\
        --set 'trained=^dataset-2_(?!.*youthful)' --set 'youthful=_youthful_' \\
        shipped=src/diffcap/assets/model r21=runs/lr1e5/checkpoint [--windows 512]

Each ``--set NAME=REGEX`` picks shards by name (mirror images and their generated bodies left
out); per set and checkpoint it prints the JDM's MPJPE (mm, root frame, the 23 joints below the
pelvis) with the camera (the keypoint token, the checkpoint's guidance) and without it (the
token dropped). Training windows are the shards a run trained on, so the first set is the fit
and the others the gap (docs/data.md, "The JDM's first step").
"""

from __future__ import annotations

import argparse
import sys

import torch

from diffcap.diffusion.ddim import DdimSampler
from diffcap.errors import InputError
from diffcap.inference.offline import sample_jdm
from diffcap.models.checkpoint import load_checkpoint
from diffcap.models.config import JOINT_DIM
from diffcap.models.two_stage import TwoStageModel
from diffcap.train.dataset import ShardDataset, WindowBatch

#: Bones whose direction ``--directions`` reports: (parent joint, child joint), SMPL-24 (left side).
BONES = {"thigh": (1, 4), "shin": (4, 7), "upper arm": (16, 18), "forearm": (18, 20), "spine": (0, 9)}


def jdm_joints(model: TwoStageModel, batch: WindowBatch, x_T: torch.Tensor, camera: bool) -> torch.Tensor:
    """The JDM's sampled joints (B, N, 23, 3), metres, root frame: with the keypoint token and
    the checkpoint's guidance, or (``camera`` False) with it dropped; the capture's own sampling
    call (:func:`diffcap.inference.offline.sample_jdm`)."""
    sampler = DdimSampler.from_config(model.config.sampler)
    imu_n, kp_n = model.norm_imu(batch.imu), model.norm_kp(batch.kp)
    with torch.no_grad():
        joints = model.denorm_joints(sample_jdm(model, sampler, imu_n, kp_n, camera, x_T).float())
    return joints.reshape(batch.joints_root.shape)


def jdm_mpjpe_mm(model: TwoStageModel, batch: WindowBatch, x_T: torch.Tensor, camera: bool) -> float:
    """The JDM's sampled joints against ``batch``'s truth, MPJPE mm (root frame)."""
    return float((jdm_joints(model, batch, x_T, camera) - batch.joints_root).norm(dim=-1).mean() * 1000.0)


def bone_direction_deg(joints: torch.Tensor, truth: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per bone of :data:`BONES`, every frame's angle (degrees) between the bone's direction in
    ``joints`` and in ``truth`` (both (..., 23, 3) root-frame joints 1-23, the pelvis at 0):
    the pose apart from where a rig places its joints along the bones."""
    def with_pelvis(j: torch.Tensor) -> torch.Tensor:
        return torch.cat([torch.zeros_like(j[..., :1, :]), j], -2)

    p, t = with_pelvis(joints), with_pelvis(truth)
    out = {}
    for name, (a, c) in BONES.items():
        u = torch.nn.functional.normalize(p[..., c, :] - p[..., a, :], dim=-1)
        v = torch.nn.functional.normalize(t[..., c, :] - t[..., a, :], dim=-1)
        out[name] = torch.rad2deg(torch.atan2(torch.linalg.cross(u, v).norm(dim=-1), (u * v).sum(-1)))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoints", nargs="+", metavar="NAME=CHECKPOINT")
    ap.add_argument("--shards", required=True, help="a folder of diffcap preprocess shards")
    ap.add_argument("--set", action="append", required=True, metavar="NAME=REGEX",
                    help="shards whose name matches REGEX (repeatable)")
    ap.add_argument("--windows", type=int, default=512,
                    help="windows per set (batches of up to 128; rounded up to whole batches)")
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--directions", action="store_true",
                    help="also each bone's median direction error (degrees, no camera)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        pairs = [(spec.partition("=")[0], spec.partition("=")[2]) for spec in args.checkpoints + args.set]
        if any(not name or not value for name, value in pairs):
            raise InputError("arguments", "expected NAME=VALUE pairs")
        for group in (pairs[:len(args.checkpoints)], pairs[len(args.checkpoints):]):
            names = [name for name, _ in group]
            if len(set(names)) != len(names):
                raise InputError("arguments", f"a name given twice: {names}")
        models = {name: load_checkpoint(path).eval() for name, path in pairs[:len(args.checkpoints)]}
        sets = {name: ShardDataset(args.shards, include=regex, exclude=r"_mirror(_shape\d+)?$")
                for name, regex in pairs[len(args.checkpoints):]}
    except InputError as e:
        print(f"jdm_windows: {e}", file=sys.stderr)
        return 2
    batch = min(128, args.windows)
    print("JDM MPJPE mm (root frame), the same windows and noise for every checkpoint")
    for set_name, data in sets.items():
        g = torch.Generator().manual_seed(args.seed)
        draws = []
        for _ in range(max(1, -(-args.windows // batch))):
            b = data.sample(batch, g)
            draws.append((b, torch.randn((batch, b.imu.shape[1], JOINT_DIM), generator=g)))
        for name, model in models.items():
            cam, nocam = (sum(jdm_mpjpe_mm(model, b, x, c) for b, x in draws) / len(draws)
                          for c in (True, False))
            print(f"{set_name:14s} {name:12s} camera {cam:7.2f}   no camera {nocam:7.2f}", flush=True)
            if args.directions:
                per = [bone_direction_deg(jdm_joints(model, b, x, False), b.joints_root) for b, x in draws]
                cells = "  ".join(f"{bone} {torch.cat([d[bone].flatten() for d in per]).median():.1f}"
                                  for bone in BONES)
                print(f"{'':14s} {'':12s} bone directions, no camera (median deg): {cells}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
