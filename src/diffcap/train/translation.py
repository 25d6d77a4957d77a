"""Training of the translation network (:mod:`diffcap.models.translation_net`) on motion capture.

Data: the same source motions as the pose model — the sources listed in a shard folder's
metadata (``--shards``, honouring ``--exclude``) or every file of a dataset folder — each turned
into six virtual IMUs with the IMU noise model (no camera: the network never reads keypoints).
Per clip and frame:

- inputs: :func:`~diffcap.models.translation_net.translation_inputs` of the noisy IMU and the
  true pose (joints relative to the pelvis); in training the joint part gets Gaussian noise of
  ``joint_noise_m`` so that the network tolerates a captured pose's errors;
- ``contact`` (2): a foot (mean of ankle and foot joint) moves less than ``contact_m`` in one
  frame (TransPose's rule, 0.008 m at 60 fps);
- ``vel_root`` (3): the pelvis velocity (m/s) in the frame of the measured pelvis sensor, so that
  rotating a prediction back with that sensor reproduces the world velocity.

Loss (TransPose / RobustCap style): binary cross-entropy of the contacts, plus the error of the
world-frame pelvis displacement accumulated over 1, 3, 9 and 27 frames (centimetres, squared),
which penalises drift rather than only per-frame velocity. Windows of ``window`` frames, the
recurrence starting from zero; AdamW; progress bar and ``loss.jsonl`` as the pose model's.
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch.nn.functional import binary_cross_entropy_with_logits
from tqdm import tqdm

from diffcap.body.motion import MotionSequence
from diffcap.data.features import fill_root_gaps
from diffcap.data.synthesize import sequence_seed
from diffcap.errors import InputError, check_share
from diffcap.indices import PELVIS_IMU
from diffcap.io.bvh_motion import TwistReference
from diffcap.io.formats import FORMATS, list_sources, load_sequences
from diffcap.models.translation_net import (
    TranslationNet,
    TranslationNetConfig,
    save_translation_net,
    translation_inputs,
)
from diffcap.sensors.imu import ImuNoiseModel, synthesize_imu

__all__ = ["ClipTargets", "TranslationData", "TranslationTrainConfig", "clip_targets", "shard_sources",
           "train_on", "train_translation"]

#: Foot points of the contact labels: (ankle, foot) joints of each side (SMPL-24 ids).
FEET = ((7, 10), (8, 11))
HORIZONS = (1, 3, 9, 27)


@dataclass
class ClipTargets:
    inputs: torch.Tensor  # (N, 135), true pose
    contact: torch.Tensor  # (N, 2) 0/1
    vel_root: torch.Tensor  # (N, 3) m/s, pelvis-sensor frame
    root_ori: torch.Tensor  # (N, 3, 3) measured pelvis sensor, world


def clip_targets(seq: MotionSequence, seed: int, contact_m: float = 0.008,
                 imu_noise: ImuNoiseModel | None = None) -> ClipTargets:
    """Network inputs and targets of one motion (resampled to 60 fps), its IMUs synthesised."""
    if abs(seq.fps - 60.0) > 1e-6:
        seq = seq.resample(60.0)
    glob, joints = seq.fk()  # world, metres
    ori, acc = synthesize_imu(glob, joints, seq.fps)
    noise = ImuNoiseModel() if imu_noise is None else imu_noise
    ori, acc, valid = noise.apply(ori, acc, seq.fps, torch.Generator().manual_seed(seed))
    ori = torch.nan_to_num(ori)
    # A dropped pelvis sample holds its last valid orientation, as offline capture does.
    root = fill_root_gaps(ori[:, PELVIS_IMU], valid[:, PELVIS_IMU])
    ori[:, PELVIS_IMU] = root
    valid[:, PELVIS_IMU] = True
    x = translation_inputs(ori, acc, valid, joints - joints[:, :1])
    feet = torch.stack([joints[:, list(f)].mean(1) for f in FEET], 1)  # (N, 2, 3)
    step = torch.cat([feet[1:2] - feet[:1], feet[1:] - feet[:-1]], 0).norm(dim=-1)
    contact = (step < contact_m).float()
    pelvis = joints[:, 0]
    vel = torch.cat([pelvis[1:2] - pelvis[:1], pelvis[1:] - pelvis[:-1]], 0) * seq.fps
    vel_root = (root.transpose(-1, -2) @ vel[..., None])[..., 0]
    return ClipTargets(x.float(), contact, vel_root.float(), root.float())


def shard_sources(shards: str | Path, exclude: str | None = None) -> list[str]:
    """The source files a ``diffcap preprocess`` folder was made from (shards whose name matches
    ``exclude`` left out), each once, sorted."""
    rx = re.compile(exclude) if exclude else None
    out = set()
    for f in sorted(Path(shards).glob("*.npz")):
        if rx and rx.search(f.stem):
            continue
        try:
            with np.load(f) as z:
                out.add(json.loads(str(z["meta"]))["source"])
        except (OSError, KeyError, ValueError) as err:
            raise InputError(f, f"not a preprocessed shard ({err})") from None
    return sorted(out)


@dataclass(frozen=True)
class TranslationTrainConfig:
    out: str
    """Checkpoint folder to write (its loss log beside it: OUT.loss.jsonl)."""
    steps: int = 4000
    """AdamW steps (cosine learning-rate decay)."""
    batch: int = 32
    """Windows per step."""
    window: int = 180
    """Training window, frames (60 fps)."""
    lr: float = 1e-3
    """AdamW learning rate."""
    seed: int = 0
    """Seed of the IMU noise, the windows and the initialisation."""
    joint_noise_m: float = 0.02
    """Std (metres) of the Gaussian noise on the input joints: tolerance of captured poses' errors."""
    contact_m: float = 0.008
    """A foot moving less than this in one frame (metres) is in contact."""
    hidden: int = 128
    """Width of the recurrent layers."""
    layers: int = 2
    """Recurrent layers."""
    threads: int | None = None
    """CPU threads (None or 0: torch's default)."""
    time_reverse: float = 0.0
    """Share of the training windows taken from the clips played backwards in time
    (:meth:`~diffcap.body.motion.MotionSequence.reversed`, its IMUs synthesised with their own
    noise): walking and running backwards, which the data has few of. 0: none."""

    def __post_init__(self) -> None:
        check_share("time_reverse", self.time_reverse)


@dataclass(frozen=True)
class TranslationData:
    """The training motions: the source motions of a shard folder, or a dataset folder."""

    shards: str | None = None
    """Train on the source motions of these shards (a diffcap preprocess folder)."""
    data: str | None = None
    """Or: a dataset folder (with --format)."""
    format: Literal[FORMATS] | None = None  # type: ignore[valid-type]
    """Format of --data (with --shards: of their sources, default bvh)."""
    exclude: str | None = None
    """Regex of shard names to hold out (with --shards)."""
    twist_reference: TwistReference | None = None
    """BVH bone-twist rule (default rest: per rig, as the shipped model; frame0: the legacy rule)."""
    limit: int = 0
    """Use only the first N source files (0: all)."""

    def sources(self) -> tuple[list[Path], str]:
        """The source files and their format."""
        if self.shards:
            files, fmt = [Path(s) for s in shard_sources(self.shards, self.exclude)], self.format or "bvh"
        elif self.data and self.format:
            files, fmt = list_sources(self.data, self.format), self.format
        else:
            raise InputError("train-translation",
                             "give --shards (their source motions), or --data with --format")
        return (files[: self.limit] if self.limit else files), fmt

    def sequences(self, files: list[Path], fmt: str) -> Iterator[tuple[str, MotionSequence]]:
        """(name, motion) of every sequence of ``files``, read as they are needed."""
        for path in files:
            if not path.exists():
                raise InputError(path, "source motion of a shard is missing")
            yield from load_sequences(path, fmt, twist_reference=self.twist_reference)


def _windows(clips: list[ClipTargets], window: int, batch: int, gen: torch.Generator,
             backwards: list[ClipTargets] | None = None, share: float = 0.0):
    """``batch`` windows drawn by clip length; with ``backwards`` (the clips reversed, in the
    same order) a window comes from the reversed clip with probability ``share``."""
    lengths = torch.tensor([len(c.inputs) for c in clips], dtype=torch.float64)
    p = (lengths - window + 1).clamp_min(0)
    if float(p.sum()) == 0:
        raise InputError("training data", f"no clip has {window} frames")
    idx = torch.multinomial(p / p.sum(), batch, replacement=True, generator=gen)
    back = [False] * batch
    if backwards is not None and share > 0.0:  # drawn only then: runs without it keep their batches
        back = (torch.rand(batch, generator=gen) < share).tolist()
    parts = {k: [] for k in ("inputs", "contact", "vel_root", "root_ori")}
    for i, b in zip(idx.tolist(), back, strict=True):
        c = backwards[i] if b else clips[i]
        s = int(torch.randint(0, len(c.inputs) - window + 1, (1,), generator=gen))
        for k in parts:
            parts[k].append(getattr(c, k)[s : s + window])
    return {k: torch.stack(v) for k, v in parts.items()}


def translation_loss(net: TranslationNet, b: dict, fps: float = 60.0) -> tuple[torch.Tensor, dict]:
    """BCE of contacts + accumulated world displacement error (cm²) over :data:`HORIZONS`."""
    logit, vel, _ = net(b["inputs"])
    bce = binary_cross_entropy_with_logits(logit, b["contact"])
    R = b["root_ori"]
    d_pred = (R @ vel[..., None])[..., 0] / fps * 100.0  # cm per frame, world
    d_true = (R @ b["vel_root"][..., None])[..., 0] / fps * 100.0
    zero = torch.zeros_like(d_pred[:, :1])
    c_pred = torch.cat([zero, d_pred.cumsum(1)], 1)
    c_true = torch.cat([zero, d_true.cumsum(1)], 1)
    disp = sum(((c_pred[:, n:] - c_pred[:, :-n]) - (c_true[:, n:] - c_true[:, :-n])).pow(2).sum(-1).mean()
               / n for n in HORIZONS)
    return bce + disp, {"bce": float(bce.detach()), "disp_cm2": float(disp.detach())}


def train_translation(cfg: TranslationTrainConfig, sequences, progress: bool = True) -> dict:
    """Train on ``sequences`` (an iterable of (name, MotionSequence)); writes ``cfg.out``
    (a checkpoint directory) and ``loss.jsonl`` beside it. Returns a summary."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    t0 = time.time()
    clips, backwards = [], []
    for name, seq in tqdm(sequences, desc="synthesising IMUs", unit="clip", disable=not progress):
        clips.append(clip_targets(seq, sequence_seed(name, cfg.seed), cfg.contact_m))
        if cfg.time_reverse > 0.0:
            backwards.append(clip_targets(seq.reversed(), sequence_seed(f"{name}_reversed", cfg.seed),
                                          cfg.contact_m))
    if not clips:
        raise InputError(cfg.out, "no training motion")
    frames = sum(len(c.inputs) for c in clips)
    x = torch.cat([c.inputs for c in clips])
    net = TranslationNet(TranslationNetConfig(hidden=cfg.hidden, layers=cfg.layers))
    net.set_normalization(x.mean(0), x.std(0))
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.steps)
    gen = torch.Generator().manual_seed(cfg.seed)
    out.parent.mkdir(parents=True, exist_ok=True)
    log_path = out.parent / f"{out.name}.loss.jsonl"
    log = log_path.open("w")
    first = last = None
    bar = tqdm(range(cfg.steps), desc="training translation", disable=not progress)
    net.train()
    for step in bar:
        b = _windows(clips, cfg.window, cfg.batch, gen, backwards, cfg.time_reverse)
        b["inputs"] = b["inputs"].clone()
        b["inputs"][..., -69:] += cfg.joint_noise_m * torch.randn(b["inputs"][..., -69:].shape, generator=gen)
        loss, parts = translation_loss(net, b)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
        sched.step()
        last = float(loss.detach())
        first = last if first is None else first
        if step % 50 == 0 or step == cfg.steps - 1:
            row = {"step": step, "loss": last, **parts, "seconds": round(time.time() - t0, 1)}
            log.write(json.dumps(row) + "\n")
            log.flush()
            bar.set_postfix(loss=f"{last:.3f}")
    log.close()
    net.eval()
    save_translation_net(net, out, overwrite=True)
    summary = {"clips": len(clips), "frames": frames, "first_loss": first, "last_loss": last,
               "seconds": round(time.time() - t0, 1), "config": asdict(cfg)}
    (out / "train_summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def train_on(data: TranslationData, cfg: TranslationTrainConfig) -> dict:
    """:func:`train_translation` on the motions of ``data``, with what it does printed."""
    files, fmt = data.sources()
    print(f"train-translation: {len(files)} source files -> {cfg.out}", flush=True)
    res = train_translation(cfg, data.sequences(files, fmt))
    print(f"{res['clips']} clips, {res['frames']} frames, loss {res['first_loss']:.3f} -> "
          f"{res['last_loss']:.3f} in {res['seconds']:.0f} s -> {cfg.out}")
    return res
