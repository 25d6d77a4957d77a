"""What does a measured stature (``--body height:M``) do to the pose and the root? A benchmark
command, not a test.

For each clip of a dataset folder it synthesises a Recording under a capture condition (each
clip its own camera and IMU noise, as ``diffcap eval`` does), captures it twice with the same
pipeline settings, once with ``--body estimate`` and once with ``--body height:M`` where M is the
stature a tape measure would give the clip's own skeleton (:func:`stature_of` its rest offsets:
the tool reads the skeleton for that one figure; the capture never does), and scores both as
``diffcap eval`` does (MPJPE on the true bones, root error, built-on bone error). It prints the
frame-weighted means and the per-clip paired differences with their standard errors.

    python tools/height_probe.py --data DIR [--format bvh] [--condition clean] [--checkpoint CKPT] \\
        [--json OUT]
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace

import numpy as np
import torch

from diffcap.eval.run import evaluate, iter_synthesized
from diffcap.inference.body_estimate import stature_of
from diffcap.inference.pipeline import CaptureConfig, Pipeline

METRICS = ("mpjpe_mm", "root_err_m", "bone_err_mm")


def paired(rows: list[dict], key: str) -> dict:
    """Frame-weighted means of ``key`` for both bodies and the per-clip difference (height - estimate)."""
    frames = np.array([r["estimate"]["frames"] for r in rows], dtype=float)
    est = np.array([r["estimate"][key] for r in rows])
    hgt = np.array([r["height"][key] for r in rows])
    d = hgt - est
    se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else float("nan")
    return {"estimate": float(est @ frames / frames.sum()), "height": float(hgt @ frames / frames.sum()),
            "delta_per_clip": float(d.mean()), "delta_se": se}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--format", default="bvh")
    p.add_argument("--condition", default="clean")
    p.add_argument("--checkpoint", default=None, help="checkpoint folder (default: the shipped model)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    base = CaptureConfig(threads=a.threads)
    pipe = Pipeline.load(a.checkpoint, base)
    rows, keypoints = [], set()
    for name, rec in iter_synthesized(a.data, a.format, a.condition, imu_noise=True):
        stature = stature_of(torch.from_numpy(rec.rest_offsets).float())  # the tape measure's figure
        row = {"name": name, "stature_m": stature}
        at_height = Pipeline(pipe.model, replace(base, body=f"height:{stature:.4f}"), name=pipe.name)
        for tag, pl in (("estimate", pipe), ("height", at_height)):
            m = evaluate(pl, [(name, rec)], progress=False)
            row[tag] = {k: m[k] for k in (*METRICS, "frames")}
            keypoints.update(m["keypoints"])  # the detector model the Recordings' keypoints came from
        rows.append(row)
        print(f"{name}: stature {stature:.3f} m, MPJPE {row['estimate']['mpjpe_mm']:.2f} -> "
              f"{row['height']['mpjpe_mm']:.2f} mm, root {row['estimate']['root_err_m']:.3f} -> "
              f"{row['height']['root_err_m']:.3f} m", flush=True)
    if not rows:
        raise SystemExit(f"no clips in {a.data}")
    summary = {k: paired(rows, k) for k in METRICS}
    for k, s in summary.items():
        print(f"{k}: estimate {s['estimate']:.4f}, height:M {s['height']:.4f}, per clip "
              f"{s['delta_per_clip']:+.4f} ± {s['delta_se']:.4f}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"data": a.data, "condition": a.condition, "keypoints": sorted(keypoints),
                       "rows": rows, "summary": summary}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
