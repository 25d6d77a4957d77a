"""Does the diffusion know when it is wrong? A probe for a refinement gated by the model's spread.

    python tools/spread_probe.py measure --data DEV_SET --base CKPT --candidate CKPT --out probe.json
    python tools/spread_probe.py score probe.json [probe2.json ...] [--windows 1,60,120] [--taus 7,8,9]

``measure`` captures every clip of DEV_SET (``clean`` = the ``mediapipe-studio`` detector model,
IMU noise, body estimated, as ``diffcap eval``) with two refinement settings, BASE and
CANDIDATE (checkpoint folders; e.g. the shipped one and a copy whose ``capture.refine`` follows
the keypoints further), and twice without refinement (``--seed 0`` and ``1``), and stores per
frame the two refined captures' MPJPE (mm; the true bones, pelvis-aligned, as ``diffcap eval``
scores) and the **spread**: the mean distance (mm) between the two unrefined samples' joints.

``score`` then picks, per frame, CANDIDATE's pose where the causal running median of the spread
over the last W frames (the frame itself included) is above TAU mm and BASE's elsewhere, and
prints each set's frame-weighted MPJPE before and after and the mean ratio over the sets. It is
an offline prototype (two captures chosen between, not one refinement switched per frame) and
reads ground truth: it measures what such a gate could give on development clips, it is not a
capture method. Session 22 on the development sets: ``docs/refinement.md``, "Session 22".
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from diffcap.inference.sliding import causal_median  # the capture's own running median (NaN ignored)


def gated_error(clips: dict, window: int, tau: float) -> tuple[float, float, float]:
    """(BASE's frame-weighted MPJPE, the gated choice's, the share of frames that took CANDIDATE)."""
    frames = base = gated = taken = 0.0
    for clip in clips.values():
        b, c, spread = (np.asarray(clip[k], dtype=float) for k in ("base", "candidate", "spread"))
        if not len(b) == len(c) == len(spread):
            raise ValueError("a clip's base, candidate and spread must have one value per frame")
        use = causal_median(spread, window) > tau
        frames += len(b)
        base += b.sum()
        gated += np.where(use, c, b).sum()
        taken += use.sum()
    if not frames:
        raise ValueError("no frames to score")
    return base / frames, gated / frames, taken / frames


def measure(data: str, base: str, candidate: str, out: str) -> None:
    import torch

    from diffcap.body.skeleton import forward_kinematics
    from diffcap.eval.metrics import mpjpe_mm
    from diffcap.eval.run import iter_synthesized
    from diffcap.inference.pipeline import CaptureConfig, Pipeline

    refined = [Pipeline.load(base), Pipeline.load(candidate)]
    raw = [Pipeline.load(base, CaptureConfig(refine=False, seed=k)) for k in (0, 1)]
    clips = {}
    for name, rec in iter_synthesized(data, "bvh", "clean", imu_noise=True):
        bones = torch.from_numpy(rec.rest_offsets).float()
        _, truth = forward_kinematics(torch.from_numpy(rec.gt_local_rot).float(), bones)
        err = [mpjpe_mm(forward_kinematics(p.capture(rec, where=name).local_rot, bones)[1], truth)
               for p in refined]
        two = [forward_kinematics(p.capture(rec, where=name).local_rot, bones)[1] for p in raw]
        clips[name] = {"base": err[0].tolist(), "candidate": err[1].tolist(),
                       "spread": mpjpe_mm(two[0], two[1]).tolist()}
        print(f"{name}: spread median {np.median(clips[name]['spread']):.1f} mm", file=sys.stderr)
    Path(out).write_text(json.dumps({"data": data, "base": base, "candidate": candidate, "clips": clips}))


def score(files: list[str], windows: list[int], taus: list[float]) -> None:
    sets = {Path(f).stem: json.loads(Path(f).read_text())["clips"] for f in files}
    for w in windows:
        for tau in taus:
            rows = [(name, *gated_error(clips, w, tau)) for name, clips in sets.items()]
            ratio = float(np.mean([g / b for _, b, g, _ in rows]))
            print(f"W {w:>3} tau {tau:g}: " + "  ".join(f"{n} {b:.2f}->{g:.2f} ({100 * t:.0f} %)"
                                                       for n, b, g, t in rows) + f"  mean ratio {ratio:.4f}")


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",")]


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",")]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="what", required=True)
    m = sub.add_parser("measure", help="capture a development set: per-frame errors and spread")
    m.add_argument("--data", required=True, help="folder of BVH clips")
    m.add_argument("--base", required=True, help="checkpoint folder of the default refinement")
    m.add_argument("--candidate", required=True, help="checkpoint folder of the other refinement")
    m.add_argument("--out", required=True, help="JSON to write")
    s = sub.add_parser("score", help="the gated choice's MPJPE per set")
    s.add_argument("files", nargs="+", help="JSONs of measure (one per set; the file name is the set's)")
    s.add_argument("--windows", type=_ints, default=[1, 60, 120, 240], help="running-median windows, frames")
    s.add_argument("--taus", type=_floats, default=[7.0, 8.0, 9.0], help="spread thresholds, mm")
    a = ap.parse_args(argv)
    if a.what == "measure":
        measure(a.data, a.base, a.candidate, a.out)
    else:
        score(a.files, a.windows, a.taus)
    return 0


if __name__ == "__main__":
    sys.exit(main())
