"""How far the JDM's joints are from the truth on training windows against held-out ones: the
generalisation gap of a checkpoint, measured the way inference samples (its own sampler and
guidance, the same windows and the same noise for every checkpoint). A benchmark command:

    python tools/jdm_windows.py --shards WORK/shards/bn2 \\
        --set 'trained=^dataset-2_(?!.*youthful)' --set 'youthful=_youthful_' \\
        shipped=src/diffcap/assets/model r21=runs/lr1e5/checkpoint [--windows 512]

Each ``--set NAME=REGEX`` picks shards by name (mirror images left out); per set and checkpoint
it prints the JDM's MPJPE (mm, root frame, the 23 joints below the pelvis) with the camera
(the keypoint token, the checkpoint's guidance) and without it (the token dropped). Training
windows are the shards a run trained on, so the first set is the fit and the others the gap
(docs/data.md, "The JDM's first step").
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


def jdm_mpjpe_mm(model: TwoStageModel, batch: WindowBatch, x_T: torch.Tensor, camera: bool) -> float:
    """The JDM's sampled joints against ``batch``'s truth, MPJPE mm (root frame): with the
    keypoint token and the checkpoint's guidance, or (``camera`` False) with it dropped; the
    capture's own sampling call (:func:`diffcap.inference.offline.sample_jdm`)."""
    sampler = DdimSampler.from_config(model.config.sampler)
    imu_n, kp_n = model.norm_imu(batch.imu), model.norm_kp(batch.kp)
    with torch.no_grad():
        joints = model.denorm_joints(sample_jdm(model, sampler, imu_n, kp_n, camera, x_T).float())
    return float((joints.reshape(batch.joints_root.shape) - batch.joints_root).norm(dim=-1).mean() * 1000.0)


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
        sets = {name: ShardDataset(args.shards, include=regex, exclude=r"_mirror$")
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
    return 0


if __name__ == "__main__":
    sys.exit(main())
