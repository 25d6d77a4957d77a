"""``diffcap bench``: speed of streaming (per window, real-time factor, latency, memory) and of
batched offline capture. Timing does not need trained weights: presets run with random ones.

Each configuration runs in its own process, so its peak memory is its own. ``--busy`` measures
the stream while another process keeps one core busy, as live capture does: ``mediapipe`` runs
the real MediaPipe Pose detector (the ``video`` extra) on a 640 x 480 video of a person as fast
as it can, pinned to the machine's last core (its frame rate is reported as ``busy_fps``);
``spin`` is a plain Python loop there instead.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import resource
import statistics
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from diffcap.data.procedural import procedural_walk
from diffcap.data.recording import Recording
from diffcap.data.synthesize import synthesize_recording
from diffcap.diffusion.ddim import Spacing
from diffcap.inference.pipeline import CaptureConfig, PathName, Pipeline
from diffcap.inference.sliding import LIVE_STRIDE
from diffcap.models.config import PRESETS, ModelConfig
from diffcap.models.two_stage import TwoStageModel

Busy = Literal["none", "mediapipe", "spin"]
BUSY = ("none", "mediapipe", "spin")


def _busy_video() -> np.ndarray:
    """640 x 480 RGB frame of a person (matplotlib's sample photograph of Grace Hopper, shipped
    with every matplotlib install); the busy process shifts it sideways frame by frame."""
    import matplotlib.cbook as cbook
    from PIL import Image

    with Image.open(cbook.get_sample_data("grace_hopper.jpg")) as img:
        return np.asarray(img.convert("RGB").resize((640, 480)))


def _busy_worker(kind: str, cpu: int, frames, stop) -> None:
    """The other process: pinned to core ``cpu``, ``kind`` work until ``stop``; counts frames."""
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {cpu})
    if kind == "spin":
        while not stop.is_set():
            sum(range(100_000))
            with frames.get_lock():
                frames.value += 1
        return
    from diffcap.intake.detect import PoseDetector

    img = _busy_video()
    with PoseDetector() as detect:
        i = 0
        while not stop.is_set():
            detect(np.ascontiguousarray(np.roll(img, 4 * (i % 40) - 80, axis=1)))
            i += 1
            with frames.get_lock():
                frames.value += 1


class BusyCore:
    """``with BusyCore(kind):`` another process keeps the last core busy inside the block (it
    has done its first frame, the detector loaded, when the block starts); ``fps()`` its rate
    over the block so far."""

    def __init__(self, kind: Busy):
        if kind not in BUSY:
            raise ValueError(f"busy must be one of {list(BUSY)}, got {kind!r}")
        self.kind = kind

    def __enter__(self) -> BusyCore:
        if self.kind == "none":
            return self
        if self.kind == "mediapipe":
            from diffcap.intake.detect import _mediapipe

            _mediapipe()  # a clear error here when the video extra is missing
        ctx = mp.get_context("spawn")
        self._frames, self._stop = ctx.Value("l", 0), ctx.Event()
        cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [0]
        self._proc = ctx.Process(target=_busy_worker, args=(self.kind, cpus[-1], self._frames, self._stop),
                                 daemon=True)
        self._proc.start()
        deadline = time.monotonic() + 120
        while self._frames.value == 0:
            if not self._proc.is_alive() or time.monotonic() > deadline:
                raise RuntimeError(f"the busy process ({self.kind}) did not start")
            time.sleep(0.05)
        self._t0, self._n0 = time.perf_counter(), self._frames.value
        return self

    def fps(self) -> float:
        if self.kind == "none":
            return 0.0
        return (self._frames.value - self._n0) / max(time.perf_counter() - self._t0, 1e-9)

    def __exit__(self, *exc) -> None:
        if self.kind != "none":
            self._stop.set()
            self._proc.join(10)
            if self._proc.is_alive():
                self._proc.kill()


@dataclass(frozen=True)
class BenchSpec:
    model: str
    """"shipped", a preset name (random weights) or a checkpoint folder."""
    stride: int = LIVE_STRIDE
    """Frames between windows (the streaming latency is 2 * stride - 1 frames)."""
    steps: int | None = None
    """DDIM steps of both models (default: the checkpoint's; a preset's: 5)."""
    jdm_ddim_steps: int | None = None
    """DDIM steps of the JDM alone (default: the checkpoint's)."""
    guided_steps: int | None = None
    """The JDM's steps that apply the guidance (default: the checkpoint's)."""
    spacing: Spacing | None = None
    """Timestep spacing of both models (default: the checkpoint's)."""
    jdm_spacing: Spacing | None = None
    """Timestep spacing of the JDM alone (default: the checkpoint's)."""
    path: PathName = "eager"
    """PyTorch fp32, ONNX Runtime (fp32 or its own int8), int8 or bf16 (docs/realtime.md)."""
    seconds: float = 20.0
    """Length of the benchmark stream (seconds at 60 fps)."""
    threads: int = 0
    """CPU threads of the networks (0: one per core, the engine's default)."""
    repeats: int = 5
    """Offline: captures of the recording timed after the warm-up (the median is reported)."""
    busy: Busy = "none"
    """Other work on one core while the stream is measured: "mediapipe" (the real detector on a
    video, in another process), "spin" (a Python loop) or "none"."""

    def __post_init__(self) -> None:
        if isinstance(self.repeats, bool) or not isinstance(self.repeats, int) or self.repeats < 1:
            raise ValueError(f"repeats must be an integer >= 1, got {self.repeats!r}")


def load_model(name: str) -> TwoStageModel:
    if name == "shipped":
        from diffcap.models.checkpoint import load_checkpoint
        from diffcap.models.shipped import shipped_checkpoint

        model = load_checkpoint(shipped_checkpoint())
    elif name not in PRESETS:  # a checkpoint folder, or a run folder holding one
        from diffcap.models.checkpoint import checkpoint_dir, load_checkpoint

        model = load_checkpoint(checkpoint_dir(name))
    else:
        torch.manual_seed(0)
        model = TwoStageModel(ModelConfig.from_preset(name)).eval()
    return model


def _recording(seconds: float) -> Recording:
    return synthesize_recording(procedural_walk(seconds=seconds, seed=0), "clean", seed=0)


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


_SAMPLING = ("steps", "jdm_ddim_steps", "guided_steps", "spacing", "jdm_spacing")


def _sampling(spec: BenchSpec) -> dict:
    return {k: getattr(spec, k) for k in _SAMPLING}


def _sampled(pipe: Pipeline) -> dict:
    """The sampling a bench row really ran (the checkpoint's unless overridden)."""
    applied = pipe.applied()
    row = {k: applied[k] for k in ("steps", "jdm_ddim_steps", "guided_steps")}
    return row | {k: ",".join(map(str, applied[k])) for k in ("timesteps", "jdm_timesteps")}


def measure_realtime(spec: BenchSpec) -> dict:
    model = load_model(spec.model)
    rec = _recording(spec.seconds)
    cfg = CaptureConfig(mode="stream", stride=spec.stride, path=spec.path, threads=spec.threads,
                        **_sampling(spec))
    pipe = Pipeline(model, cfg)
    eng = pipe.stream(rec.K, rec.cam_R, rec.cam_t, rec.fps)
    warm = Pipeline(model, replace(cfg, path="eager")).stream(rec.K, rec.cam_R, rec.cam_t, rec.fps)
    warm.fast, warm.net = eng.fast, eng.net  # warm the path being measured
    for t in range(model.config.window + spec.stride):  # warm-up: first windows allocate
        warm.push(rec.imu_ori[t], rec.imu_acc[t], rec.imu_valid[t], rec.kp2d[t])
    per_window, per_frame = [], []
    t_all = time.perf_counter()
    for t in range(rec.num_frames):
        t0 = time.perf_counter()
        runs = eng.windows_run
        eng.push(rec.imu_ori[t], rec.imu_acc[t], rec.imu_valid[t], rec.kp2d[t])
        dt = time.perf_counter() - t0
        (per_window if eng.windows_run > runs else per_frame).append(dt)
    total = time.perf_counter() - t_all
    med = statistics.median(per_window)
    p99 = sorted(per_window)[min(len(per_window) - 1, int(0.99 * len(per_window)))]
    algo = eng.latency_frames / rec.fps
    return {
        "preset": spec.model, "stride": spec.stride, **_sampled(pipe), "path": spec.path,
        "windows": len(per_window), "frames": rec.num_frames,
        "ms_per_window_median": round(1000 * med, 2), "ms_per_window_p99": round(1000 * p99, 2),
        "ms_per_frame_overhead": round(1000 * statistics.median(per_frame), 3) if per_frame else 0.0,
        "realtime_factor": round(rec.num_frames / total / rec.fps, 2),
        # A pose waits its algorithmic latency, then the window that emits it must be computed.
        "algorithmic_latency_s": round(algo, 3),
        "latency_s": round(algo + med, 3),
        "latency_p99_s": round(algo + p99, 3),
        "peak_mem_mb": round(_peak_mb(), 1),
        "threads": eng.thread_usage(),
    }  # fmt: skip


def measure_offline(spec: BenchSpec) -> dict:
    pipe = Pipeline(load_model(spec.model), CaptureConfig(stride=spec.stride, threads=spec.threads,
                                                          path=spec.path, **_sampling(spec)))
    rec = _recording(spec.seconds)
    pipe.capture(rec)  # warm-up
    times = []
    for _ in range(spec.repeats):  # a 1 s job on a shared machine: the median of several runs
        t0 = time.perf_counter()
        pipe.capture(rec)
        times.append(time.perf_counter() - t0)
    dt = statistics.median(times)
    return {"preset": spec.model, "stride": spec.stride, **_sampled(pipe), "path": f"{spec.path}-batched",
            "frames": rec.num_frames, "seconds": round(dt, 3), "seconds_min": round(min(times), 3),
            "seconds_max": round(max(times), 3), "repeats": spec.repeats,
            "fps": round(rec.num_frames / dt, 1),
            "realtime_factor": round(rec.num_frames / dt / rec.fps, 1), "peak_mem_mb": round(_peak_mb(), 1),
            "threads": pipe.net_threads.usage()}  # network calls per kind and thread count


def _child(args):
    kind, spec = args
    return (measure_realtime if kind == "realtime" else measure_offline)(BenchSpec(**spec))


def run_isolated(kind: str, specs: list[BenchSpec]) -> list[dict]:
    """Measure each spec in a fresh process, one after another (never two at once), with its
    busy work (:class:`BusyCore`) running beside it from before the process starts."""
    rows = []
    ctx = mp.get_context("spawn")
    for spec in specs:
        with BusyCore(spec.busy) as busy, ctx.Pool(1) as pool:
            row = pool.apply(_child, ((kind, asdict(spec)),))
            row.update(busy=spec.busy, busy_fps=round(busy.fps(), 1))
        print(" ".join(f"{k}={v}" for k, v in row.items()), flush=True)
        rows.append(row)
    return rows


@dataclass(frozen=True)
class BenchSweep:
    """Which settings ``diffcap bench`` measures: every combination of the models, strides and
    paths, each in its own process."""

    kind: Literal["realtime", "offline"]
    """realtime: the streaming engine window by window; offline: batched capture of a recording."""
    preset: str | None = None
    """"shipped", a preset (paper, small, tiny: random weights) or a checkpoint folder; default:
    the shipped model (and, for realtime, the paper's preset at stride 10 on the eager path)."""
    stride: int | None = None
    """Frames between windows (default: 5 and 10, the live strides; offline: 30)."""
    path: PathName | None = None
    """Numerics (default: eager, fast and fast-int8; offline: eager)."""
    json: str | None = None
    """Write the rows as a JSON list."""

    def specs(self, base: BenchSpec) -> list[BenchSpec]:
        live = self.kind == "realtime"
        models = [self.preset] if self.preset else ["shipped"]
        strides = [self.stride] if self.stride else [5, 10] if live else [30]
        paths = [self.path] if self.path else ["eager", "fast", "fast-int8"] if live else ["eager"]
        out = [replace(base, model=m, stride=s, path=p) for m in models for s in strides for p in paths]
        if live and not (self.preset or self.stride or self.path):  # the paper's size, for scale
            out.append(replace(base, model="paper", stride=10, path="eager"))
        return out


def bench(sweep: BenchSweep, base: BenchSpec) -> list[dict]:
    """Measure every spec of ``sweep`` (the rest of the settings from ``base``); the rows, also
    written to ``sweep.json`` when given."""
    rows = run_isolated(sweep.kind, sweep.specs(base))
    if sweep.json:
        Path(sweep.json).parent.mkdir(parents=True, exist_ok=True)
        Path(sweep.json).write_text(json.dumps(rows, indent=2))
        print(f"wrote {sweep.json}")
    return rows
