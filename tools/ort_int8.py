"""ONNX Runtime's own int8 quantiser against the repository's int8 path (issue 17), in one run.

Four numerics of the streaming engine (``mode="stream"``), side by side in one process:

- ``eager``: PyTorch fp32, the reference;
- ``int8``: PyTorch with every Linear layer dynamically quantised (``models/quantize.py``,
  ``to_int8``; the ``--path int8`` of ``diffcap``);
- ``fast``: the whole two-stage DDIM window as one ONNX Runtime graph, fp32 (``--path fast``);
- ``fast-int8``: the same graph, exported from the plain-Linear copy of the model and quantised
  by ONNX Runtime's ``quantize_dynamic`` (``models/quantize.py``, ``ort_int8``: int8 weights per
  tensor, activations on the fly; ``--path fast-int8``); ``fast-int8-pc``: weights per output
  channel (this script only). Both are ``inference/fast.py``'s ``OnnxWindowSampler(int8=True)``.

Accuracy: MPJPE / PA-MPJPE / JDM error / jitter of every variant on the same synthesised
Recordings (``--data``: BVH files, ``clean`` condition with the IMU noise model, as the model
card's held-out figures), frame-weighted as ``diffcap eval``. Speed: the streaming engine on the
benchmark stream of ``diffcap bench realtime`` (a procedural walk), each model's variants pushed
frame by frame in a rotating order, so that a change of the machine's load falls on all of them
alike; ms per window (median, p99) and the real-time factor (stream seconds / seconds spent)::

    .venv/bin/python tools/ort_int8.py --data /tmp/dev5 --json /tmp/ort_int8.json

The ``fast-*`` variants are set on the engine the way ``diffcap bench`` warms it (its ``fast``
attribute), so that every variant shares one graph per model across the engines of a run.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from dataclasses import replace
from pathlib import Path

import torch

from diffcap.data.synthesize import SynthConfig, synthesize_sources
from diffcap.inference.bench import _recording, load_model
from diffcap.inference.fast import OnnxWindowSampler
from diffcap.inference.pipeline import CaptureConfig, Pipeline, concat_captures

FAST = ("fast", "fast-int8", "fast-int8-pc")


def samplers(model, pipe: Pipeline, threads: int, variants: list[str]) -> dict:
    """The ONNX window samplers of the ``fast*`` variants (the camera's guided graph)."""
    out = {}
    for v in variants:
        t0 = time.perf_counter()
        if v == "fast":
            out[v] = OnnxWindowSampler(model, pipe.sampler, threads=threads)
        elif v.startswith("fast-int8"):
            out[v] = OnnxWindowSampler(model, pipe.sampler, threads=threads, int8=True,
                                       per_channel=v.endswith("-pc"))
        else:
            continue
        mb = out[v].path.stat().st_size / 2**20
        print(f"  {v}: graph {mb:.1f} MB, built in {time.perf_counter() - t0:.1f} s", flush=True)
    return out


def engines(model, cfg: CaptureConfig, variants, fast, rec, pipes=None):
    """One streaming engine per variant for ``rec``, built as ``Pipeline.stream`` builds it."""
    pipes = pipes or {v: Pipeline(model, replace(cfg, path="int8" if v == "int8" else "eager"))
                      for v in variants}
    out = {}
    for v in variants:
        eng = pipes[v].stream(rec.K, rec.cam_R, rec.cam_t, rec.fps, rec.rest_offsets)
        if v in FAST:
            eng.fast = fast[v]
        out[v] = eng
    return out, pipes


def accuracy(model, cfg, variants, fast, recs) -> dict:
    from diffcap.eval.metrics import pose_metrics

    per: dict[str, list[dict]] = {v: [] for v in variants}
    pipes = None
    for name, rec in recs:
        engs, pipes = engines(model, cfg, variants, fast, rec, pipes)
        for v, eng in engs.items():
            outs = [eng.push(rec.imu_ori[t], rec.imu_acc[t], rec.imu_valid[t], rec.kp2d[t])
                    for t in range(rec.num_frames)]
            cap = concat_captures([o for o in [*outs, eng.flush()] if o is not None], rec.fps)
            gt, offsets = (torch.from_numpy(a).float() for a in (rec.gt_local_rot, rec.rest_offsets))
            m = pose_metrics(cap.local_rot, gt, offsets, rec.fps, pred_joints_root=cap.jdm_joints)
            per[v].append(m | {"name": name, "frames": rec.num_frames})
        print(f"  {name}: " + ", ".join(f"{v} {per[v][-1]['mpjpe_mm']:.2f}" for v in variants), flush=True)
    rows = {}
    for v, seqs in per.items():
        n = sum(s["frames"] for s in seqs)
        rows[v] = {k: round(sum(s[k] * s["frames"] for s in seqs) / n, 3)
                   for k in ("mpjpe_mm", "pa_mpjpe_mm", "jdm_mpjpe_mm", "jitter")}
        rows[v] |= {"sequences": len(seqs), "frames": n}
    return rows


def speed(model, cfg, variants, fast, seconds: float) -> dict:
    rec = _recording(seconds)
    engs, pipes = engines(model, cfg, variants, fast, rec)
    warm, _ = engines(model, cfg, variants, fast, rec, pipes)
    for v in variants:  # first windows allocate (the same nets and graphs: the same pipelines)
        for t in range(model.config.window + cfg.stride):
            warm[v].push(rec.imu_ori[t], rec.imu_acc[t], rec.imu_valid[t], rec.kp2d[t])
    windows: dict[str, list[float]] = {v: [] for v in variants}
    total = dict.fromkeys(variants, 0.0)
    for t in range(rec.num_frames):
        k = t % len(variants)
        for v in variants[k:] + variants[:k]:  # rotate who goes first
            eng, runs = engs[v], engs[v].windows_run
            t0 = time.perf_counter()
            eng.push(rec.imu_ori[t], rec.imu_acc[t], rec.imu_valid[t], rec.kp2d[t])
            dt = time.perf_counter() - t0
            total[v] += dt
            if eng.windows_run > runs:
                windows[v].append(dt)
    rows = {}
    for v in variants:
        w = sorted(windows[v])
        rows[v] = {"ms_per_window_median": round(1000 * statistics.median(w), 2),
                   "ms_per_window_p99": round(1000 * w[min(len(w) - 1, int(0.99 * len(w)))], 2),
                   "realtime_factor": round(rec.num_frames / rec.fps / total[v], 2), "windows": len(w)}
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", help="BVH folder for the accuracy part (omit: speed only)")
    ap.add_argument("--presets", default="shipped,paper", help="models timed (paper: random weights)")
    ap.add_argument("--variants", default="eager,int8,fast,fast-int8,fast-int8-pc")
    ap.add_argument("--stride", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2,
                    help="PyTorch and ONNX Runtime threads (1 on a machine another job keeps busy)")
    ap.add_argument("--seconds", type=float, default=20.0, help="length of the timed stream")
    ap.add_argument("--no-speed", action="store_true", help="accuracy only")
    ap.add_argument("--json", help="write the results here")
    a = ap.parse_args()
    variants = a.variants.split(",")
    # The Recording's own bones, so that only the numerics differ between the variants.
    cfg = CaptureConfig(mode="stream", stride=a.stride, threads=a.threads, body="recording")
    torch.set_num_threads(a.threads)
    result: dict = {"stride": a.stride, "threads": a.threads, "variants": variants}
    for preset in a.presets.split(","):
        model = load_model(preset)
        print(f"{preset}:", flush=True)
        fast = samplers(model, Pipeline(model, cfg), a.threads, variants)
        result[preset] = {"graph_mb": {v: round(s.path.stat().st_size / 2**20, 1) for v, s in fast.items()}}
        if a.data and preset == "shipped":  # the only trained model
            recs = list(synthesize_sources(SynthConfig(data=a.data, format="bvh", condition="clean",
                                                       imu_noise=True)))
            result[preset]["accuracy"] = accuracy(model, cfg, variants, fast, recs)
        if not a.no_speed:
            result[preset]["speed"] = speed(model, cfg, variants, fast, a.seconds)
        for part in ("accuracy", "speed"):
            for v, row in result[preset].get(part, {}).items():
                print(f"  {part} {v}: " + " ".join(f"{k}={x}" for k, x in row.items()), flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(result, indent=2))
        print(f"wrote {a.json}")


if __name__ == "__main__":
    main()
