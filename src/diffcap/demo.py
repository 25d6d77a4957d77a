"""``diffcap demo``: the main job on a real motion shipped in the package (no dataset, download
or GPU).

The motion is an excerpt of a clip of the CMU Graphics Lab Motion Capture Database (subject
14, our held-out development subject: no model of ours trains on it), shipped as a BVH file
(``assets/demo``, with its attribution). The demo unpacks it into the output folder and reads
it as ``diffcap synth --format bvh`` reads a BVH file, synthesises six IMUs and the camera's
keypoints under the ``clean`` and ``occluded`` conditions (with ``diffcap synth``'s seed for
the clip), captures it with the shipped model with and without the camera, prints MPJPE /
PA-MPJPE, and writes ``report.json``, ``capture.gif`` (truth and capture in 3D from the front
and the side, the camera's keypoints over the projected skeletons, the error over time),
``capture.png`` (one frame of it) and ``error.png``. ``procedural=True`` captures the
generated walk of :mod:`diffcap.data.procedural` instead.
"""

from __future__ import annotations

import gzip
import json
import time
from dataclasses import dataclass, replace
from importlib.resources import files
from pathlib import Path

import numpy as np

from diffcap.body.motion import MotionSequence
from diffcap.data.procedural import procedural_walk
from diffcap.data.synthesize import sequence_seed, synthesize_recording
from diffcap.errors import InputError
from diffcap.eval.metrics import mpjpe_mm, pa_mpjpe_mm, root_aligned_joints
from diffcap.eval.plots import CameraPanel, demo_animation, error_plot
from diffcap.inference.pipeline import CaptureConfig, Pipeline, resolve_checkpoint
from diffcap.io.formats import load_sequences
from diffcap.models.checkpoint import load_checkpoint
from diffcap.models.shipped import SHIPPED

#: The shipped clip: ``assets/demo/<DEMO_CLIP>.bvh.gz`` and its facts ``<DEMO_CLIP>.json``
#: (written by ``tools/make_demo_clip.py``).
DEMO_CLIP = "cmu_14_07"


def demo_asset(suffix: str, clip: str = DEMO_CLIP):
    """The package resource ``assets/demo/<clip><suffix>`` (an importlib Traversable)."""
    return files("diffcap") / "assets" / "demo" / f"{clip}{suffix}"


def demo_clip_info(clip: str = DEMO_CLIP) -> dict:
    """The shipped clip's source, seconds, citation and licence (its JSON beside the BVH)."""
    res = demo_asset(".json", clip)
    if not res.is_file():
        raise InputError(str(res), "the demo motion is missing from this installation")
    return json.loads(res.read_text(encoding="utf-8"))


def unpack_demo_clip(out: str | Path, clip: str = DEMO_CLIP) -> Path:
    """Write the shipped clip as ``out/<clip>.bvh`` (plain BVH, any tool reads it) and return it."""
    res = demo_asset(".bvh.gz", clip)
    if not res.is_file():
        raise InputError(str(res), "the demo motion is missing from this installation")
    path = Path(out) / f"{clip}.bvh"
    path.write_bytes(gzip.decompress(res.read_bytes()))
    return path


def load_demo_motion(bvh: str | Path, seconds: float | None = None) -> tuple[str, MotionSequence]:
    """(stem, motion) of the unpacked clip, read as ``diffcap synth --format bvh`` reads it, less
    its frame 0 (the source's calibration T-pose, kept in the file because retargeting measures
    bone frames on a clip's first frame) and cut to ``seconds`` (None: all of it)."""
    stem, seq = next(load_sequences(Path(bvh), "bvh"))
    stop = len(seq) if seconds is None else min(len(seq), 1 + max(1, round(seconds * seq.fps)))
    return stem, seq.slice(1, stop)


@dataclass(frozen=True)
class DemoOptions:
    """``diffcap demo``'s own options (the capture's are :class:`CaptureConfig`'s)."""

    out: str = "demo_out"
    """Output folder: report.json, capture.gif, capture.png, error.png and the motion's BVH."""
    seconds: float | None = None
    """Seconds of the motion (default: all 9 s of the shipped clip; 12 of the procedural walk)."""
    procedural: bool = False
    """Capture a generated walk instead of the shipped CMU clip."""


def run_demo(out: str | Path = "demo_out", checkpoint: str | None = None, seconds: float | None = None,
             seed: int = 0, config: CaptureConfig | None = None, procedural: bool = False,
             every: int = 6) -> dict:
    """``config``: how to capture (its method is replaced by each of the two compared; its body
    is used as given). ``seconds``: of the shipped clip, at most all of it (None: all); of the
    procedural walk (``procedural=True``), its length (None: 12). ``every``: the animation draws
    every ``every``-th frame (played in real time)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    config = replace(config or CaptureConfig(), seed=seed)
    ckpt = resolve_checkpoint(checkpoint)
    model = load_checkpoint(ckpt)
    files_out: dict[str, str] = {}
    if procedural:
        seq = procedural_walk(seconds=12.0 if seconds is None else seconds, seed=seed)
        rec_seed = seed
        source = {"kind": "procedural", "generator": "diffcap.data.procedural.procedural_walk"}
        label = "procedural walk with gestures"
    else:
        info = demo_clip_info()
        bvh = unpack_demo_clip(out)
        stem, seq = load_demo_motion(bvh, seconds)
        rec_seed = sequence_seed(stem, seed)  # the seed `diffcap synth --seed SEED` gives the clip
        used = round(len(seq) / seq.fps, 2)
        source = {"kind": "motion capture", **info, "seconds_used": used,
                  "retargeting": {k: seq.meta[k] for k in ("joint_map", "twist_reference", "up",
                                                            "unit_scale", "source_fps")}}
        files_out["motion_bvh"] = bvh.name
        label = (f"CMU {info['clip']} ({info['description']}), {info['start_s']:g}-"
                 f"{info['start_s'] + used:g} s of the clip")
    offsets = seq.skeleton.offsets
    gt = root_aligned_joints(seq.local_rot, offsets)
    rows, report = [], {"checkpoint": str(ckpt), "motion": seq.name, "frames": len(seq),
                        "fps": seq.fps, "source": source, "results": []}
    keep: dict[str, np.ndarray] = {}
    errors: dict[str, np.ndarray] = {}
    shade = view = None
    for condition in ("clean", "occluded"):
        rec = synthesize_recording(seq, condition, seed=rec_seed)
        if condition == "occluded":
            shade = (rec.kp2d[..., 2] < 0.5).sum(-1) >= 3
        for method in ("diffcap", "diffcap-no-camera"):
            pipe = Pipeline(model, replace(config, method=method), name=str(ckpt))
            t0 = time.perf_counter()
            cap = pipe.capture(rec)
            dt = time.perf_counter() - t0
            report["keypoints"] = rec.meta.get("detector", {}).get("model", "recorded")
            report["body"] = pipe.offsets(rec.rest_offsets)[1]
            if method == "diffcap" and "capture" not in report:  # its settings (smoothing, hinges...)
                report["capture"] = pipe.applied(body=report["body"])
            pj = root_aligned_joints(cap.local_rot, offsets)
            e = mpjpe_mm(pj, gt).numpy()
            pa = float(pa_mpjpe_mm(pj, gt).mean())
            row = {"condition": condition, "method": method, "mpjpe_mm": round(float(e.mean()), 1),
                   "pa_mpjpe_mm": round(pa, 1), "seconds": round(dt, 2),
                   "realtime_factor": round(len(seq) / seq.fps / dt, 1)}
            stature = getattr(getattr(cap, "body", None), "stature_m", None)
            if stature is not None:  # an estimated body: its stature
                row["body_stature_m"] = round(float(stature), 3)
            report["results"].append(row)
            rows.append(row)
            if condition == "occluded":
                errors[method] = e
                keep[method] = pj.numpy()
                if method == "diffcap":  # what the camera saw, and the capture as it came out
                    view = CameraPanel(rec.kp2d, rec.K, rec.cam_R, rec.cam_t,
                                       (int(rec.image_size[0]), int(rec.image_size[1])),
                                       {"truth": rec.gt_joints, method: cap.joints.numpy()},
                                       note=_calibration_note(rec.meta.get("detector", {})))
    body = {"recording": "the motion's own skeleton",
            "estimate": "estimated from the capture's data"}.get(report["body"], report["body"])
    print(f"motion: {label}" + (f"; {source['citation']}" if "citation" in source else ""))
    print(f"keypoints: the {report['keypoints']} detector model under each condition; body: {body}")
    print(f"{'condition':<10} {'method':<18} {'MPJPE mm':>9} {'PA-MPJPE mm':>12} {'x real time':>11}")
    for r in rows:
        print(f"{r['condition']:<10} {r['method']:<18} {r['mpjpe_mm']:>9.1f} {r['pa_mpjpe_mm']:>12.1f}"
              f" {r['realtime_factor']:>11.1f}")
    t0 = time.perf_counter()
    still = _still_frame(shade)
    gif = demo_animation(
        gt.numpy(), keep, errors, view, out / "capture.gif", fps=seq.fps, every=every,
        title=f"{label}: condition occluded",
        subtitle=(f"keypoints: {report['keypoints']} detector model + moving occluders;  body: {body};  "
                  f"model: {_model_label(ckpt)}"),
        shade=shade, shade_label="3+ keypoints occluded", still=out / "capture.png", still_frame=still)
    png = error_plot(errors, out / "error.png", fps=seq.fps, shade=shade,
                     shade_label="3+ keypoints occluded")
    report["files"] = {"animation": gif.name, "error_plot": png.name, "still": "capture.png", **files_out}
    (out / "report.json").write_text(json.dumps(report, indent=2))
    print(f"wrote {out / 'report.json'}, {gif}, {out / 'capture.png'}, {png} "
          f"(pictures in {time.perf_counter() - t0:.0f} s)")
    return report


def _calibration_note(detector: dict) -> str:
    """How the Recording's camera differs from the true one (both skeletons are projected with
    the Recording's camera: the system's calibration, not the truth's)."""
    if "rotation_error_deg" not in detector:
        return "projected with the exact camera"
    return (f"projected with the calibrated camera ({detector['rotation_error_deg']:.1f}\N{DEGREE SIGN}, "
            f"focal {100 * (detector['focal_scale'] - 1):+.1f} % off)")


def _model_label(ckpt: Path) -> str:
    return "the shipped one" if Path(ckpt).resolve() == SHIPPED.resolve() else str(ckpt)


def _still_frame(shade: np.ndarray | None) -> int:
    """The frame of the still picture: the middle of the longest occluded stretch, else the middle
    of the clip."""
    if shade is None or not shade.any():
        return 0 if shade is None else len(shade) // 2
    s = np.r_[False, shade, False].astype(int)
    starts, stops = np.flatnonzero(np.diff(s) == 1), np.flatnonzero(np.diff(s) == -1)
    k = int(np.argmax(stops - starts))
    return int((starts[k] + stops[k]) // 2)
