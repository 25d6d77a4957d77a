"""``diffcap demo``: the main job on a generated motion, with no dataset, download or GPU.

Generates a walk with gestures, synthesises six IMUs and the camera's keypoints under the
``clean`` and ``occluded`` conditions, captures it with the shipped model with and without the
camera, prints MPJPE / PA-MPJPE, and writes ``report.json``, ``capture.gif`` (captured skeleton
beside the truth) and ``error.png`` (error over time).
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from diffcap.data.procedural import procedural_walk
from diffcap.data.synthesize import synthesize_recording
from diffcap.eval.metrics import mpjpe_mm, pa_mpjpe_mm, root_aligned_joints
from diffcap.eval.plots import error_plot, skeleton_animation
from diffcap.inference.pipeline import CaptureConfig, Pipeline, resolve_checkpoint
from diffcap.models.checkpoint import load_checkpoint


def run_demo(out: str | Path = "demo_out", checkpoint: str | None = None, seconds: float = 12.0,
             seed: int = 0, config: CaptureConfig | None = None) -> dict:
    """``config``: how to capture (its method is replaced by each of the two compared)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    config = replace(config or CaptureConfig(), seed=seed)
    ckpt = resolve_checkpoint(checkpoint)
    model = load_checkpoint(ckpt)
    seq = procedural_walk(seconds=seconds, seed=seed)
    offsets = seq.skeleton.offsets
    gt = root_aligned_joints(seq.local_rot, offsets)
    rows, report = [], {"checkpoint": str(ckpt), "motion": seq.name, "frames": len(seq),
                        "fps": seq.fps, "results": []}
    keep: dict[str, np.ndarray] = {}
    errors: dict[str, np.ndarray] = {}
    shade = None
    for condition in ("clean", "occluded"):
        rec = synthesize_recording(seq, condition, seed=seed)
        if condition == "occluded":
            shade = (rec.kp2d[..., 2] < 0.5).sum(-1) >= 3
        for method in ("diffcap", "diffcap-no-camera"):
            pipe = Pipeline(model, replace(config, method=method), name=str(ckpt))
            t0 = time.perf_counter()
            cap = pipe.capture(rec)
            dt = time.perf_counter() - t0
            report["keypoints"] = rec.meta.get("detector", {}).get("model", "recorded")
            report["body"] = pipe.offsets(rec.rest_offsets)[1]
            pj = root_aligned_joints(cap.local_rot, offsets)
            e = mpjpe_mm(pj, gt).numpy()
            pa = float(pa_mpjpe_mm(pj, gt).mean())
            row = {"condition": condition, "method": method, "mpjpe_mm": round(float(e.mean()), 1),
                   "pa_mpjpe_mm": round(pa, 1), "seconds": round(dt, 2),
                   "realtime_factor": round(len(seq) / seq.fps / dt, 1)}
            report["results"].append(row)
            rows.append(row)
            if condition == "occluded":
                errors[method] = e
                keep[method] = pj.numpy()
    print(f"keypoints: the {report['keypoints']} detector model under each condition; body: "
          + ("the motion's own skeleton" if report["body"] == "recording" else report["body"]))
    print(f"{'condition':<10} {'method':<18} {'MPJPE mm':>9} {'PA-MPJPE mm':>12} {'x real time':>11}")
    for r in rows:
        print(f"{r['condition']:<10} {r['method']:<18} {r['mpjpe_mm']:>9.1f} {r['pa_mpjpe_mm']:>12.1f}"
              f" {r['realtime_factor']:>11.1f}")
    gif = skeleton_animation(keep, gt.numpy(), out / "capture.gif", fps=seq.fps)
    png = error_plot(errors, out / "error.png", fps=seq.fps, shade=shade,
                     shade_label="3+ keypoints occluded")
    report["files"] = {"animation": gif.name, "error_plot": png.name}
    (out / "report.json").write_text(json.dumps(report, indent=2))
    print(f"wrote {out / 'report.json'}, {gif}, {png}")
    return report
