"""How much do the keypoints tell beyond the IMUs? Small regressors, with and without them.

Trains a per-frame MLP or a temporal transformer (over 60-frame windows) on preprocessed shards
to predict root-frame joints (metres, 23 joints, pelvis frame) from the pelvis-relative IMU
features, once without and once with each frame's 33 normalised keypoints, and prints the
root-frame joint error (mm) on the held-out shards' ``clean`` variants. Session 4 used it to
find where DiffCap's camera gain is lost (``docs/MODEL_CARD.md``)::

    python tools/camera_probes.py --shards /work/shards/allc --holdout _youthful_ \\
        --model mlp --train-conditions clean,occluded,out-of-view --steps 4000
"""

from __future__ import annotations

import argparse
import glob
import json
import re
import time
from pathlib import Path

import numpy as np
import torch

IMU, KP, JOINTS = 72, 99, 69


def load(files, allowed, window=1, step=1):
    """(samples, window, 72 + 99 + 69) arrays of the variants whose condition is in ``allowed``."""
    out = []
    for f in files:
        with np.load(f) as z:
            conds = json.loads(str(z["meta"]))["conditions"]
            for v, c in enumerate(conds):
                if c not in allowed:
                    continue
                a = np.concatenate([z[f"imu_{v}"], z[f"kp_{v}"].reshape(-1, KP),
                                    z["joints_root"].reshape(-1, JOINTS)], 1)
                out += [a[s:s + window] for s in range(0, len(a) - window + 1, step)]
    return torch.from_numpy(np.stack(out)).float()


class Temporal(torch.nn.Module):
    def __init__(self, d_in: int, width: int = 192, window: int = 60):
        super().__init__()
        self.inp = torch.nn.Linear(d_in, width)
        self.pe = torch.nn.Parameter(torch.randn(window, width) * 0.02)
        layer = torch.nn.TransformerEncoderLayer(width, 4, 2 * width, 0.0, batch_first=True, norm_first=True)
        self.enc = torch.nn.TransformerEncoder(layer, 3, enable_nested_tensor=False)
        self.out = torch.nn.Linear(width, JOINTS)

    def forward(self, x):
        return self.out(self.enc(self.inp(x) + self.pe[: x.shape[1]]))


def mlp(d_in: int, width: int = 512) -> torch.nn.Module:
    g = torch.nn.GELU
    return torch.nn.Sequential(torch.nn.Linear(d_in, width), g(), torch.nn.Linear(width, width), g(),
                               torch.nn.Linear(width, width), g(), torch.nn.Linear(width, JOINTS))


def run(a, train, test, use_kp: bool) -> float:
    torch.manual_seed(0)
    flat = train.reshape(-1, train.shape[-1])
    mu, sd = flat.mean(0), flat.std(0).clamp_min(1e-2)
    d_in = IMU + (KP if use_kp else 0)
    net = mlp(d_in) if a.model == "mlp" else Temporal(d_in)
    opt = torch.optim.AdamW(net.parameters(), a.lr)
    batch = 512 if a.model == "mlp" else 64

    def split(x):
        z = (x - mu) / sd
        return z[..., :d_in] if use_kp else z[..., :IMU], z[..., IMU + KP:]

    for s in range(a.steps):
        x, y = split(train[torch.randint(len(train), (batch,))])
        loss = ((net(x) - y) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if a.model == "mlp" and s == a.steps * 2 // 3:
            for g in opt.param_groups:
                g["lr"] = a.lr * 0.3
    with torch.no_grad():
        pred = torch.cat([net(split(test[i:i + 256])[0]) for i in range(0, len(test), 256)])
        pred = pred * sd[IMU + KP:] + mu[IMU + KP:]
        err = (pred - test[..., IMU + KP:]).reshape(-1, 23, 3).norm(dim=-1).mean()
    return float(err) * 1000


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--shards", required=True)
    p.add_argument("--holdout", default="_youthful_", help="regex of held-out shard names (tested)")
    p.add_argument("--model", choices=("mlp", "temporal"), default="mlp")
    p.add_argument("--train-conditions", default="clean,noisy,occluded,out-of-view")
    p.add_argument("--train-clips", type=int, default=900, help="random training clips used")
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--lr", type=float, default=None, help="default 1e-3 (mlp) / 5e-4 (temporal)")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args()
    a.lr = a.lr or (1e-3 if a.model == "mlp" else 5e-4)
    torch.set_num_threads(a.threads)
    files = sorted(glob.glob(f"{a.shards}/*.npz"))
    held = [f for f in files if re.search(a.holdout, Path(f).stem)]  # shard names, as ShardDataset
    rest = [f for f in files if not re.search(a.holdout, Path(f).stem)]
    rng = np.random.default_rng(0)
    rest = list(rng.choice(rest, min(a.train_clips, len(rest)), replace=False))
    win = 1 if a.model == "mlp" else 60
    train = load(rest, set(a.train_conditions.split(",")), win, 1 if win == 1 else 15)
    test = load(held, {"clean"}, win, 1 if win == 1 else 60)
    print(f"{a.model}: {len(train)} training / {len(test)} test samples of {win} frame(s)", flush=True)
    for use_kp in (False, True):
        t = time.time()
        err = run(a, train, test, use_kp)
        print(f"  {'IMU + keypoints' if use_kp else 'IMU only':16s} {err:5.1f} mm root-frame joints "
              f"({a.steps} steps, {time.time() - t:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
