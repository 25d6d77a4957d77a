"""How well does ``--body estimate`` measure a subject's bones? A benchmark command, not a test.

For each clip of a dataset folder, and each stature scale of its skeleton (the motion's bones
and root path multiplied by it), and with ``--shapes N`` each of N generated skeletons (the
clip's rig with its limbs and torso re-proportioned, :func:`diffcap.body.shapes.reshaped`), it
synthesises a Recording under a capture condition, captures
it with the body estimated (the capture never reads the Recording's skeleton; with
``--given-height`` the tool reads it to give the capture the stature a tape measure would,
``stature_of``) and compares the estimated bone lengths with the true ones; the neutral body's
error is printed beside it.

    python tools/body_check.py --data DIR --format bvh --every 4 --scales 0.85,1,1.15 \\
        --condition clean --imu-noise [--shapes 3] [--no-proportions] [--gait] [--given-height] \\
        [--checkpoint CKPT] [--json OUT]

After the summary it prints every bone's mean signed error (estimate - truth, cm), its share
within 2 cm, and that share had the size been exact (the estimate scaled to the true total of
the body's bones): what the proportions miss, apart from the size.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from diffcap.body.shapes import SHAPE_GROUPS, reshaped
from diffcap.body.skeleton import Skeleton
from diffcap.data.synthesize import sequence_seed, synthesize_recording
from diffcap.indices import JOINT_NAMES
from diffcap.inference.body_estimate import stature_of
from diffcap.inference.pipeline import CaptureConfig, Pipeline
from diffcap.io.formats import FORMATS, list_sources, load_sequences
from diffcap.sensors.imu import ImuNoiseModel


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_clip_options(p)
    p.add_argument("--proportions", action=argparse.BooleanOptionalAction, default=True,
                   help="measure the proportions on the keypoints, as a capture does by default "
                        "(--no-proportions: as --no-body-proportions)")
    p.add_argument("--gait", action="store_true", help="the size from the gait too (--body-gait)")
    p.add_argument("--given-height", action="store_true",
                   help="give each capture the subject's stature, as a user who measured it does "
                        "(--body height:M, M the stature of the clip's own skeleton: stature_of)")
    p.add_argument("--landmark-bias", default=None, metavar="DETECTOR",
                   help="the proportions allow for this detector model's median landmark offsets "
                        "(CaptureConfig.body_landmark_bias, e.g. mediapipe-studio)")
    p.add_argument("--shapes", type=int, default=0, metavar="N",
                   help="also N generated skeletons per clip and scale: the rig's limbs and torso "
                        "re-proportioned by seeded draws (diffcap.body.shapes.reshaped)")
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    if a.shapes < 0:
        p.error(f"--shapes must be 0 or more, got {a.shapes}")
    torch.set_num_threads(1)
    cfg = CaptureConfig(body="estimate", refine=False, body_proportions=a.proportions, body_gait=a.gait,
                        body_landmark_bias=a.landmark_bias)
    pipe = Pipeline.load(a.checkpoint, cfg)
    neutral = Skeleton.smpl_neutral().offsets.norm(dim=-1)[1:]
    rows = []
    for stem, s, rec in scaled_recordings(a, shapes=a.shapes):
        true = torch.from_numpy(rec.rest_offsets).float().norm(dim=-1)[1:]
        run = pipe
        height = None
        if a.given_height:  # the tape measure's figure: the capture does not see the skeleton
            height = stature_of(torch.from_numpy(rec.rest_offsets).float())
            run = Pipeline(pipe.models, replace(cfg, body=f"height:{height:.3f}"), name=pipe.name)
        cap = run.capture(rec.without_truth())
        est = cap.offsets.norm(dim=-1)[1:]
        err, nerr = (est - true).abs() * 100, (neutral - true).abs() * 100  # cm
        size_true = float(true[:21].sum() / neutral[:21].sum())
        rows.append({"name": stem, "scale": s, "given_height_m": height, "true_size": size_true,
                     "size": cap.body.size, "gait_size": cap.body.gait_size,
                     "camera_size": cap.body.camera_size, "camera_frames": cap.body.camera_frames,
                     "err_cm": err.tolist(), "neutral_err_cm": nerr.tolist(),
                     "true_cm": (true * 100).tolist(), "est_cm": (est * 100).tolist()})
        cam = "-" if cap.body.camera_size is None else f"{cap.body.camera_size:.3f}"
        base, _, shape = stem.partition("#")
        label = base[:40] + (f"#{shape}" if shape else "")
        print(f"{label:48s} x{s:.2f} size true {size_true:.3f} est {cap.body.size:.3f} "
              f"(camera {cam}, {cap.body.camera_frames} frames)  bones mean {err.mean():.1f} "
              f"max {err.max():.1f} cm  [neutral {nerr.mean():.1f} / {nerr.max():.1f}]", flush=True)
    if not rows:
        print("no clips", file=sys.stderr)
        return 1
    groups = {"all": rows}
    if a.shapes:  # the rigs as recorded, and the generated skeletons, each on its own too
        groups["rigs"] = [r for r in rows if "#shape" not in r["name"]]
        groups["generated"] = [r for r in rows if "#shape" in r["name"]]
    summary = {}
    for label, group in groups.items():
        summary[label] = summarise(group, a.given_height, a.gait)
        print(f"{label}: " if a.shapes else "", end="")
        print_summary(summary[label])
    if a.shapes:
        summary["follows"] = follow_slopes(rows)
        print("how much of a generated re-proportioning the estimate follows (slope of log estimate "
              "ratio on log true ratio, 1 = all, 0 = none): "
              + ", ".join(f"{g} {v:.2f}" for g, v in summary["follows"].items()))
    else:
        summary = summary["all"]
    if a.json:
        Path(a.json).write_text(json.dumps({"summary": summary, "rows": rows}, indent=1))
    return 0


def summarise(rows: list[dict], given_height: bool, gait: bool) -> dict:
    """The captures' bone errors (cm) and sizes in one summary, with :func:`per_bone`."""
    e = np.array([r["err_cm"] for r in rows])
    n = np.array([r["neutral_err_cm"] for r in rows])
    return {"clips": len(rows), "given_height": given_height, "gait": gait,
            "mean_cm": float(e.mean()), "max_cm": float(e.max()), "within_2cm": float((e <= 2).mean()),
            "neutral_mean_cm": float(n.mean()), "neutral_max_cm": float(n.max()),
            "neutral_within_2cm": float((n <= 2).mean()),
            "size_abs_err": float(np.mean([abs(r["size"] - r["true_size"]) for r in rows])),
            "with_camera_cue": float(np.mean([r["camera_size"] is not None for r in rows])),
            "per_bone": per_bone(np.array([r["est_cm"] for r in rows]),
                                 np.array([r["true_cm"] for r in rows]))}


def print_summary(summary: dict) -> None:
    print(f"{summary['clips']} captures: bone error mean {summary['mean_cm']:.2f} cm, "
          f"max {summary['max_cm']:.1f}, "
          f"{100 * summary['within_2cm']:.0f} % of bones within 2 cm; size off by "
          f"{100 * summary['size_abs_err']:.1f} % on average, camera cue on "
          f"{100 * summary['with_camera_cue']:.0f} %"
          f" | neutral body: mean {summary['neutral_mean_cm']:.2f} cm, max {summary['neutral_max_cm']:.1f}, "
          f"{100 * summary['neutral_within_2cm']:.0f} % within 2 cm")
    print("bone (child joint): mean signed error cm, share within 2 cm (with the size exact)")
    print("  " + ", ".join(f"{b['bone']} {b['signed_cm']:+.1f} {100 * b['within_2cm']:.0f} % "
                           f"({100 * b['within_2cm_size_exact']:.0f} %)" for b in summary["per_bone"]))


def add_clip_options(p: argparse.ArgumentParser) -> None:
    """The clips, scales and capture condition (:func:`scaled_recordings`) and the checkpoint."""
    p.add_argument("--data", required=True)
    p.add_argument("--format", default="bvh", choices=FORMATS)
    p.add_argument("--every", type=int, default=1, help="take every N-th source file (sorted)")
    p.add_argument("--frames", type=int, default=900, help="frames per clip at most")
    p.add_argument("--scales", default="1", help="comma-separated stature scales")
    p.add_argument("--condition", default="clean")
    p.add_argument("--imu-noise", action="store_true")
    p.add_argument("--twist-reference", default=None, choices=("frame0", "rest"))
    p.add_argument("--checkpoint", default=None)


def scaled_recordings(a: argparse.Namespace, shapes: int = 0):
    """(stem, scale, Recording) of every ``a.every``-th source of ``a.data`` (its first
    ``a.frames`` frames) at each stature scale of ``a.scales``: the motion's bones and root path
    times the scale, synthesised under ``a.condition`` (IMU noise with ``a.imu_noise``), each
    clip's own seed whatever its scale. With ``shapes`` N, after each scale's own rig N generated
    skeletons of it (:func:`diffcap.body.shapes.reshaped`, draw k seeded by the clip and k; the
    root path times the legs' length ratio too), named ``STEM#shapeK``."""
    for path in list_sources(Path(a.data), a.format)[:: a.every]:
        for stem, seq in load_sequences(path, a.format, None, None, a.twist_reference):
            seq = seq.slice(0, min(len(seq), a.frames))
            for s in (float(x) for x in a.scales.split(",")):
                scaled = replace(seq, skeleton=replace(seq.skeleton, offsets=seq.skeleton.offsets * s),
                                 trans=seq.trans * s)
                for k in range(shapes + 1):
                    sq = reshaped(scaled, sequence_seed(stem, k)) if k else scaled
                    name = stem if k == 0 else f"{stem}#shape{k}"
                    yield name, s, synthesize_recording(sq, a.condition, seed=sequence_seed(stem, 0),
                                                        imu_noise=ImuNoiseModel() if a.imu_noise else None)


def follow_slopes(rows: list[dict]) -> dict[str, float]:
    """Per :data:`SHAPE_GROUPS` group, how much of the generated skeletons' change the estimate
    follows: the least-squares slope through 0 of log(estimate_k / estimate_rig) on log(true_k /
    true_rig) (each the group's summed bone length, cm) over every generated capture ``k`` and the
    capture of its clip's rig at the same scale (rows named ``STEM#shapeK`` and ``STEM``)."""
    rig = {(r["name"], r["scale"]): r for r in rows if "#shape" not in r["name"]}
    out = {}
    for group, (joints, _) in SHAPE_GROUPS.items():
        idx = [j - 1 for j in joints]
        x, y = [], []
        for r in rows:
            b = rig.get((r["name"].split("#shape")[0], r["scale"])) if "#shape" in r["name"] else None
            if b is None:
                continue
            x.append(np.log(np.sum(np.asarray(r["true_cm"])[idx]) / np.sum(np.asarray(b["true_cm"])[idx])))
            y.append(np.log(np.sum(np.asarray(r["est_cm"])[idx]) / np.sum(np.asarray(b["est_cm"])[idx])))
        x, y = np.asarray(x), np.asarray(y)
        out[group] = float((x * y).sum() / (x * x).sum()) if len(x) and (x * x).sum() > 0 else float("nan")
    return out


def per_bone(est_cm: np.ndarray, true_cm: np.ndarray) -> list[dict]:
    """Each of the 23 bones' (child joint 1..23) mean signed error (cm), its share within 2 cm, and
    that share with each capture's estimate scaled to its true body total (the 21 bones without
    the hands): ``est_cm``, ``true_cm`` (captures, 23) bone lengths in cm."""
    exact = est_cm * (true_cm[:, :21].sum(1, keepdims=True) / est_cm[:, :21].sum(1, keepdims=True))
    return [{"bone": JOINT_NAMES[k + 1], "signed_cm": float((est_cm - true_cm)[:, k].mean()),
             "within_2cm": float((np.abs(est_cm - true_cm)[:, k] <= 2).mean()),
             "within_2cm_size_exact": float((np.abs(exact - true_cm)[:, k] <= 2).mean())}
            for k in range(est_cm.shape[1])]


if __name__ == "__main__":
    sys.exit(main())
