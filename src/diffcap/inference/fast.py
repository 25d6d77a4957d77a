"""The fast CPU path: the whole two-stage DDIM sampling of a batch of windows as ONE graph.

:class:`WindowSampler` unrolls the deterministic DDIM steps of the JDM (its own count, the
first ``guided_steps`` of them guided) and then the PDM's ``K``, with the sampler's precomputed
coefficients baked in as constants, and computes the
keypoint condition once. Exported to ONNX and run by ONNX Runtime it has no per-step Python
overhead; the eager path (:func:`diffcap.inference.offline.sample_jdm` / ``sample_pdm``) stays
the reference, and ``tests/inference/test_streaming.py`` checks both agree.
"""

from __future__ import annotations

import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from diffcap.diffusion.ddim import DdimSampler
from diffcap.inference.cpu_load import OTHER_LOAD
from diffcap.models.two_stage import TwoStageModel, jdm_denoiser

INPUTS = ("imu_n", "kp_n", "keep", "noise_joints", "noise_rot")
OUTPUTS = ("joints_n", "rot6d")


class WindowSampler(nn.Module):
    """(imu_n, kp_n, keep, x_T of both stages) -> (normalised JDM joints, 6D root-frame rotations).

    Shapes: imu_n (B, W, 72), kp_n (B, W, 33, 3) normalised inputs; keep (B,) float, 1 = use
    the keypoint condition; noise_joints (B, W, 69), noise_rot (B, W, 144).
    """

    def __init__(self, model: TwoStageModel, sampler: DdimSampler, guidance: float | None = None):
        super().__init__()
        if sampler.eta != 0.0:
            raise ValueError("the fast path supports deterministic DDIM (eta = 0) only")
        self.model = model.eval()
        self.jdm_plan = [(int(t), float(a), float(b)) for t, a, b, _ in sampler.jdm._steps]
        self.pdm_plan = [(int(t), float(a), float(b)) for t, a, b, _ in sampler._steps]
        self.guided_at = sampler.jdm.guided_at
        self.guidance = float(sampler.jdm.guidance if guidance is None else guidance)
        """Fixed in the exported graph: the sampler's, unless given (1 when no camera is used)."""

    @staticmethod
    def _loop(fn, x: torch.Tensor, steps: list[tuple[int, float, float]]) -> torch.Tensor:
        batch = x.shape[0]
        for t, a, b in steps:
            x = a * fn(x, torch.full((batch,), t, dtype=torch.long)) + b * x
        return x

    def forward(self, imu_n, kp_n, keep, noise_joints, noise_rot):
        m = self.model
        emb = m.jdm.kp_proj(kp_n.flatten(1)) * keep[:, None]
        jdm = jdm_denoiser(m, imu_n, kp_n, emb, self.guidance, self.guided_at)
        joints_n = self._loop(jdm, noise_joints, self.jdm_plan)
        rot = self._loop(lambda x, t: m.pdm(x, t, joints_n, imu_n), noise_rot, self.pdm_plan)
        return joints_n, m.denorm_rot6d(rot)


def export_onnx(model: TwoStageModel, sampler: DdimSampler, path: str | Path,
                guidance: float | None = None) -> Path:
    """Write the :class:`WindowSampler` graph (dynamic batch) to ``path``."""
    path = Path(path)
    w = model.config.window
    ws = WindowSampler(model, sampler, guidance).eval()
    args = (torch.zeros(1, w, 72), torch.zeros(1, w, 33, 3), torch.ones(1),
            torch.zeros(1, w, 69), torch.zeros(1, w, 144))  # fmt: skip
    dyn = {name: {0: "batch"} for name in INPUTS + OUTPUTS}
    # Traced with autograd on: under no_grad nn.TransformerEncoderLayer takes its fused CPU kernel,
    # which has no ONNX form.
    with warnings.catch_warnings(), torch.enable_grad():
        warnings.simplefilter("ignore")  # tracer warnings about shape checks that are constant here
        torch.onnx.export(ws, args, str(path), dynamo=False, opset_version=17, input_names=list(INPUTS),
                          output_names=list(OUTPUTS), dynamic_axes=dyn)
    model.eval()  # the exporter restores the wrapper's mode; keep the model in eval
    return path


class ThreadChooser:
    """Which of several options (thread counts) runs the next window: the one whose recent
    windows were fastest (exponential average of its times); now and then the other one, so a
    change of load (a detector starting beside the stream, a browser) is noticed. A probe that
    loses doubles the wait before the next (``probe_every`` up to ``max_every`` windows: a
    stalled probe costs several windows' time); one that wins resets it. Untried options go
    first.

    With ``threads`` (each option's thread count) and ``load`` (the cores other processes keep
    busy, :data:`~diffcap.inference.cpu_load.OTHER_LOAD`'s ``cores``), an option is not tried
    (first or as a probe) while it needs more cores than the others leave free, with half a
    core of slack: beside a busy core the probes' two-thread windows put the p99 window above a
    third of a second (``diffcap.inference.cpu_load``). The fewest-thread option is always allowed."""

    def __init__(self, n: int, probe_every: int = 12, max_every: int = 96, alpha: float = 0.3,
                 threads: list[int] | None = None, load=None):
        if threads is not None and len(threads) != n:
            raise ValueError(f"threads must name the {n} options' thread counts, got {threads}")
        self.seconds: list[float | None] = [None] * n
        self.runs = [0] * n
        self.base, self.max_every, self.alpha = probe_every, max_every, alpha
        self.every = probe_every
        self._since = 0
        self._probe: int | None = None
        self.threads, self.load = threads, load
        self.held_back = 0  # tries not made because the other processes kept the cores busy

    def _allowed(self, i: int) -> bool:
        if self.threads is None or self.load is None or self.threads[i] <= min(self.threads):
            return True
        other = self.load()
        if other is not None and other + self.threads[i] > max(self.threads) + 0.5:
            self.held_back += 1
            return False
        return True

    def _best(self) -> int:
        tried = [i for i, t in enumerate(self.seconds) if t is not None]
        return min(tried, key=lambda i: self.seconds[i])

    def fastest(self) -> int | None:
        """The option found fastest once every option has been tried, else None."""
        return None if None in self.seconds else self._best()

    def pick(self) -> int:
        untried = [i for i, t in enumerate(self.seconds) if t is None]
        for i in untried:  # the fewest-thread option is always allowed: one of them runs
            if self._allowed(i):
                return i
        best = self._best()
        if untried:  # an untried option waits (window by window) for the cores to free up
            return best
        self._since += 1
        if len(self.seconds) > 1 and self._since >= self.every:
            self._since = 0
            probe = (best + 1) % len(self.seconds)
            if self._allowed(probe):
                self._probe = probe
                return probe
        return best

    def report(self, i: int, seconds: float) -> None:
        old = self.seconds[i]
        self.seconds[i] = seconds if old is None else (1 - self.alpha) * old + self.alpha * seconds
        self.runs[i] += 1
        if self._probe == i:
            self._probe = None
            won = self._best() == i
            self.every = self.base if won else min(2 * self.every, self.max_every)

    def usage(self, threads: list[int]) -> str:
        """Windows run per option, e.g. ``"1:12 2:97"`` for ``threads`` [1, 2]."""
        return " ".join(f"{t}:{r}" for t, r in zip(threads, self.runs, strict=True))


def _session(path: Path, threads: int, spinning: bool):
    """An ONNX Runtime CPU session of ``path`` with ``threads`` intra-op threads. ``spinning``:
    its threads spin between the graph's nodes (fast on idle cores, and stopped when the run
    ends, so they do not take the core from the work after it, with work handed out in small
    blocks to whichever thread is free); otherwise they sleep between nodes (each node then
    pays the wake-up, but a busy core costs nothing more)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    if spinning:
        opts.add_session_config_entry("session.force_spinning_stop", "1")
        opts.add_session_config_entry("session.dynamic_block_base", "4")
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


class OnnxWindowSampler:
    """ONNX Runtime session over an exported :class:`WindowSampler`, same call as the module.

    ``int8`` (``--path fast-int8``): the graph is exported from the plain-Linear copy of the model
    (:func:`~diffcap.models.quantize.plain_encoder`) and quantised by ONNX Runtime's own dynamic
    int8 quantiser (:func:`~diffcap.models.quantize.ort_int8`: int8 weights per tensor, or per
    output channel with ``per_channel``; activations quantised on the fly), in a temporary folder
    unless ``path`` is given (then the int8 graph is written there). Needs ``onnx``.

    Threads: ``threads`` > 0 runs one session with that many sleeping threads. ``threads`` = 0
    (auto) on a machine with several cores keeps two sessions of the same graph, one thread and
    every core (spinning), and a :class:`ThreadChooser` runs each window on the faster one as
    measured: on 2 idle cores the spinning pair is about 25 % faster, with one core busy it is
    about 25 % slower than one thread (docs/realtime.md). Their outputs are the same.
    """

    def __init__(self, model: TwoStageModel, sampler: DdimSampler, threads: int = 0,
                 path: str | Path | None = None, guidance: float | None = None,
                 int8: bool = False, per_channel: bool = False, cores: int | None = None):
        """``cores``: the machine's cores to plan for on auto (default: this process's)."""
        if per_channel and not int8:
            raise ValueError("per_channel applies to the int8 graph only (int8=True)")
        if path is None or int8:
            self._tmp = tempfile.TemporaryDirectory(prefix="diffcap-onnx-")
        if int8:
            from diffcap.models.quantize import ort_int8, plain_encoder

            fp32 = export_onnx(plain_encoder(model), sampler, Path(self._tmp.name) / "fp32.onnx", guidance)
            path = ort_int8(fp32, Path(self._tmp.name) / "int8.onnx" if path is None else path,
                            per_channel=per_channel)
        else:
            if path is None:
                path = Path(self._tmp.name) / "window_sampler.onnx"
            export_onnx(model, sampler, path, guidance)
        self.path = Path(path)
        self.int8 = int8
        from diffcap.inference.pipeline import thread_options

        self.threads = thread_options(threads, cores)
        # Auto's all-core session spins (stopped after each run); pinned threads sleep.
        self.sessions = [_session(self.path, t, spinning=not threads and t > 1) for t in self.threads]
        self.chooser = ThreadChooser(len(self.sessions), threads=self.threads, load=OTHER_LOAD.cores)

    def __call__(self, imu_n, kp_n, keep, noise_joints, noise_rot) -> tuple[torch.Tensor, torch.Tensor]:
        feeds = dict(zip(INPUTS, (imu_n, kp_n, keep, noise_joints, noise_rot), strict=True))
        feeds = {k: np.ascontiguousarray(v.numpy(), dtype=np.float32) for k, v in feeds.items()}
        i = self.chooser.pick()
        t0 = time.perf_counter()
        joints_n, rot6d = self.sessions[i].run(list(OUTPUTS), feeds)
        self.chooser.report(i, time.perf_counter() - t0)
        return torch.from_numpy(joints_n), torch.from_numpy(rot6d)

    def usage(self) -> str:
        """Windows run per thread count, e.g. ``"1:12 2:97"``."""
        return self.chooser.usage(self.threads)
