"""The training engine every method goes through: DiffCap (:mod:`diffcap.train.loop`) and the
comparison methods (:mod:`diffcap.train.baselines`).

A :class:`Method` contributes what differs: its windows, its model (fresh, or loaded to resume),
its stages and the loss of one batch. The :class:`Engine` does the rest, the same for all:

- one AdamW optimiser per stage (gradients clipped at norm 1), stages trained one after another
  (DiffCap: the JDM, then the PDM on the JDM's own estimates); the learning rate constant, or
  with ``lr_schedule="cosine"`` falling from ``lr`` to 0 along each stage (a function of the
  step alone, so a resumed run goes on where it was);
- batches of raw windows from :meth:`ShardDataset.sample`, drawn with the generator seeded
  ``seed * 1000 + rank``; initial weights and dropout follow ``torch.manual_seed(seed)``;
- ``OUT/loss.jsonl``: the mean loss of every ``log_every`` steps of a stage and of its last steps
  (a mean never mixes two stages), with the global step and the seconds since the start;
- ``OUT/train_config.json`` at the start; ``OUT/checkpoint`` (the method's checkpoint format) and
  ``OUT/train_state.pt`` (the step, every optimiser's state, the batch generator's state and torch's
  global one, which draws dropout's masks; read with ``weights_only=True``) every ``save_every``
  steps, at the end of each stage and at the end; with ``resume`` a run folder holding
  ``train_state.pt`` continues from it, drawing the windows, noise and dropout masks a run that was
  never cut would have drawn (on one process; under ``torchrun`` the other ranks, whose generators
  are not saved, and a state from before session 18 reseed from the step, so a resumed run never
  repeats its first batches);
- with ``ema``, an exponential moving average of every stage's weights: the checkpoints hold the
  average (smoother from save to save than the raw weights), ``train_state.pt`` the raw weights;
- several processes under ``torchrun``: DistributedDataParallel (nccl on GPU, gloo on CPU), each
  rank drawing its own batches, rank 0 alone writing files and showing progress.
"""

from __future__ import annotations

import atexit
import json
import math
import os
import pickle
import time
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, get_args

import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from diffcap.atomic import write_bytes_atomic
from diffcap.errors import InputError
from diffcap.train.dataset import ShardDataset, WindowBatch

__all__ = ["LR_SCHEDULES", "Engine", "LoopConfig", "LrSchedule", "Method", "Stage"]

LrSchedule = Literal["constant", "cosine"]
"""The learning-rate schedules of :attr:`LoopConfig.lr_schedule`."""
LR_SCHEDULES: tuple[str, ...] = get_args(LrSchedule)
Precision = Literal["fp32", "bf16"]
PRECISIONS: tuple[str, ...] = get_args(Precision)


@dataclass(frozen=True)
class LoopConfig:
    """Settings of the engine, the same for every method."""

    out: str
    """Run folder: ``checkpoint/``, ``loss.jsonl``, ``train_state.pt``, ``train_config.json``."""
    batch: int = 64
    """Windows per optimiser step (per rank)."""
    lr: float = 1e-4
    weight_decay: float = 0.0
    seed: int = 0
    save_every: int = 1000
    """Optimiser steps between checkpoints (also written at each stage's end)."""
    log_every: int = 50
    """Steps of a stage averaged into one ``loss.jsonl`` line."""
    device: str = "auto"
    """``auto``: this rank's GPU (``LOCAL_RANK``) when there is one, else the CPU."""
    threads: int = 0
    """torch CPU threads (0: leave torch's default)."""
    ema: float = 0.0
    """Decay of an exponential moving average of each stage's weights, updated after every
    optimiser step (0.995: about the last 200 steps); the checkpoints hold the average, and
    ``train_state.pt`` the raw weights to resume from. 0: off, the checkpoints hold the raw weights."""
    lr_schedule: LrSchedule = "constant"
    """``constant``: ``lr`` at every step; ``cosine``: ``lr * (1 + cos(pi * k / K)) / 2`` at step
    ``k`` of a stage of ``K`` steps (``lr`` at its first step, 0 after its last)."""
    stage_minutes: float = 0.0
    """Wall-clock budget of each stage in this process, minutes (0: none; for a machine lent for a
    fixed time): a stage that has run this long ends at the step it has reached as if that were
    its last (logged with ``"cut": true`` and the steps it ran, ``"stage_steps"``; saved, its
    average applied), and the step counter moves on to the stage's end, so a resumed run goes on
    with the next stage (the steps logged after it count from there). A ``cosine`` schedule cut
    short never reaches its low rates. Under ``torchrun`` rank 0's clock decides for every rank."""

    precision: Precision = "fp32"
    """``fp32``: every step in float32; ``bf16``: the method's loss under bfloat16 autocast,
    the sampling it does without gradients included (the PDM stage's JDM joints, a distillation's
    teacher): matrix products in bfloat16, the weights, the gradients, the optimiser and the
    average in float32. Faster where the hardware has bfloat16 (CPUs with AVX512-BF16 or AMX,
    NVIDIA Ampere and later), measured in ``docs/data.md``."""

    def __post_init__(self) -> None:
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")
        if not 0.0 <= self.ema < 1.0:
            raise ValueError(f"ema must be in [0, 1), got {self.ema}")
        if not (math.isfinite(self.stage_minutes) and self.stage_minutes >= 0.0):
            raise ValueError(f"stage_minutes must be a finite number >= 0, got {self.stage_minutes}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")

    def stage_lr(self, k: int, steps: int) -> float:
        """The learning rate of a stage's step ``k`` (0-based) of ``steps``."""
        if self.lr_schedule == "constant" or steps <= 0:
            return self.lr
        return self.lr * 0.5 * (1.0 + math.cos(math.pi * min(max(k, 0), steps) / steps))


@dataclass(frozen=True)
class Stage:
    """One stage of a method: ``steps`` optimiser steps on the parameters of ``module``."""

    name: str
    """``loss.jsonl``'s ``stage`` and the key of its losses (``jdm``, ``pdm``, ``net``)."""
    steps: int
    module: nn.Module
    """The network this stage trains; its forward is what :meth:`Method.loss` calls as ``net``."""


class Method(ABC):
    """What one method adds to the engine."""

    @abstractmethod
    def dataset(self) -> ShardDataset:
        """The training windows (used when the caller hands the engine none)."""

    @abstractmethod
    def build(self, data: ShardDataset, device: torch.device, resume: Path | None) -> nn.Module:
        """The model to train on ``device``: loaded from the checkpoint folder ``resume``, or new."""

    @abstractmethod
    def stages(self) -> Sequence[Stage]:
        """The stages of the model :meth:`build` returned, in training order."""

    @abstractmethod
    def loss(self, stage: str, net: nn.Module, batch: WindowBatch, generator: torch.Generator) -> Tensor:
        """Loss of ``stage`` on ``batch`` (raw windows on the model's device); ``net`` is the
        stage's module as the engine runs it (wrapped in DDP under ``torchrun``); random draws
        come from ``generator``."""

    @abstractmethod
    def save(self, path: Path) -> None:
        """Write the model to the checkpoint folder ``path``, replacing what is there."""


def _state_path(out: Path) -> Path:
    return out / "train_state.pt"


def _trim_log(path: Path, step: int) -> None:
    """Drop the lines of ``loss.jsonl`` after ``step``: what a run that was cut logged after its
    last save (a resumed run logs those steps again; a fresh one starts the log afresh)."""
    if not path.exists() or path.stat().st_size == 0:
        return
    lines = path.read_text().splitlines()
    keep = []
    for line in lines:
        try:
            if int(json.loads(line)["step"]) <= step:
                keep.append(line)
        except (ValueError, KeyError, TypeError):
            continue  # a line cut mid-write by the end of the run that wrote it
    if len(keep) != len(lines) or not path.read_text().endswith("\n"):
        write_bytes_atomic(path, "".join(line + "\n" for line in keep).encode())


@torch.no_grad()
def _set_weights(module: nn.Module, tensors: list[Tensor]) -> None:
    """Copy ``tensors`` (one per parameter, in order) into ``module``'s parameters."""
    for p, t in zip(module.parameters(), tensors, strict=True):
        p.copy_(t.to(p.device))


class Engine:
    """Trains ``method`` with ``cfg``; ``record`` is written to ``train_config.json``."""

    def __init__(self, cfg: LoopConfig, method: Method, record: dict[str, Any],
                 data: ShardDataset | None = None, resume: bool = True):
        self.loop_config, self.method, self.record = cfg, method, record
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not dist.is_initialized():
            dist.init_process_group("nccl" if torch.cuda.is_available() and cfg.device != "cpu" else "gloo")
            # One group for every run of this process (train-baselines trains several in a row):
            # tearing it down and setting it up again between runs can hang.
            atexit.register(dist.destroy_process_group)
        distributed = dist.is_available() and dist.is_initialized()
        self.rank, self.world = (dist.get_rank(), dist.get_world_size()) if distributed else (0, 1)
        torch.manual_seed(cfg.seed)  # initial weights and dropout follow the seed (torch seeds randomly)
        if cfg.device == "auto":
            dev = f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if torch.cuda.is_available() else "cpu"
        else:
            dev = cfg.device
        self.device = torch.device(dev)
        self.out = Path(cfg.out)
        self.data = data if data is not None else method.dataset()
        self.gen = torch.Generator().manual_seed(cfg.seed * 1000 + self.rank)
        state = self._load_state() if resume else None
        self.model = method.build(self.data, self.device, self.out / "checkpoint" if state else None)
        self.step = int(state["step"]) if state else 0
        self.stages = tuple(method.stages())
        self.nets = {s.name: self._wrap(s.module) for s in self.stages}
        self.opts = {s.name: torch.optim.AdamW(s.module.parameters(), lr=cfg.lr,
                                               weight_decay=cfg.weight_decay) for s in self.stages}
        if state:
            for name, opt in self.opts.items():
                opt.load_state_dict(state[f"opt_{name}"])
                for group in opt.param_groups:  # the lr asked for now, not the one saved with it
                    group["lr"], group["weight_decay"] = cfg.lr, cfg.weight_decay
        # The average starts from the weights as loaded: a resumed checkpoint holds the average
        # when the run kept one, and then the raw weights come from the state.
        self.ema = {s.name: [p.detach().clone() for p in s.module.parameters()]
                    for s in self.stages} if cfg.ema else {}
        if state:
            for s in self.stages:
                if (raw := state.get(f"raw_{s.name}")) is not None:
                    _set_weights(s.module, raw)
            self._restore_rng(state)

    def _restore_rng(self, state: dict) -> None:
        """The windows, the noise (``self.gen``) and dropout's masks (torch's global generator) go
        on where the saved run stopped. Another rank (only rank 0's are saved) or a state from
        before they were saved reseeds from the step: new draws, never the first steps' again."""
        cfg, step = self.loop_config, int(state["step"])
        saved, cpu, cuda = state.get("rng"), state.get("rng_torch"), state.get("rng_cuda")
        if self.rank == 0 and isinstance(saved, Tensor) and isinstance(cpu, Tensor):
            self.gen.set_state(saved)
            torch.set_rng_state(cpu)
            if isinstance(cuda, Tensor) and self.device.type == "cuda":
                torch.cuda.set_rng_state(cuda, self.device)
        else:
            self.gen.manual_seed(cfg.seed * 1000 + self.rank + 1_000_003 * step)
            torch.manual_seed(cfg.seed + 1_000_003 * step)

    def _wrap(self, m: nn.Module) -> nn.Module:
        return DistributedDataParallel(m) if self.world > 1 else m

    def _load_state(self) -> dict | None:
        p = _state_path(self.out)
        if not p.exists():
            return None
        try:  # weights_only: plain tensors and containers; anything else is refused unrun
            state = torch.load(p, map_location="cpu", weights_only=True)
        except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError) as e:
            first = str(e).splitlines()[0][:200] if str(e) else ""
            raise InputError(p, f"not a training state of this code ({type(e).__name__}: {first}); "
                             "remove it or use --no-resume") from None
        if not isinstance(state, dict) or "step" not in state:
            raise InputError(p, "not a training state of this code (no step); remove it or use --no-resume")
        return state

    def _update_ema(self, stage: Stage) -> None:
        if self.ema:
            with torch.no_grad():
                torch._foreach_lerp_(self.ema[stage.name], [p.detach() for p in stage.module.parameters()],
                                     1.0 - self.loop_config.ema)

    def _save_checkpoint(self) -> dict[str, list[Tensor]]:
        """The method's checkpoint, of the averaged weights with ``ema``; the raw weights back."""
        if not self.ema:
            self.method.save(self.out / "checkpoint")
            return {}
        raw = {s.name: [p.detach().clone() for p in s.module.parameters()] for s in self.stages}
        for s in self.stages:
            _set_weights(s.module, self.ema[s.name])
        try:
            self.method.save(self.out / "checkpoint")
        finally:
            for s in self.stages:
                _set_weights(s.module, raw[s.name])
        return {f"raw_{name}": [r.cpu() for r in tensors] for name, tensors in raw.items()}

    def save(self) -> None:
        """Write the checkpoint and the resume state (rank 0 only)."""
        if self.rank != 0:
            return
        raw = self._save_checkpoint()
        tmp = _state_path(self.out).with_suffix(".part")
        opts = {f"opt_{name}": opt.state_dict() for name, opt in self.opts.items()}
        rng = {"rng": self.gen.get_state(), "rng_torch": torch.get_rng_state()}
        if self.device.type == "cuda":
            rng["rng_cuda"] = torch.cuda.get_rng_state(self.device)
        state = {"step": self.step, **rng, **raw, **opts}
        torch.save(state, tmp)
        tmp.replace(_state_path(self.out))

    def _out_of_time(self, stage_t0: float) -> bool:
        """Whether the stage begun at ``stage_t0`` has spent ``stage_minutes`` (rank 0 decides)."""
        minutes = self.loop_config.stage_minutes
        if minutes <= 0:
            return False
        out = time.perf_counter() - stage_t0 >= 60.0 * minutes
        if self.world > 1:  # every rank must end the stage at the same step
            flag = torch.tensor([float(out)], device=self.device)
            dist.broadcast(flag, 0)
            out = bool(flag.item())
        return out

    def _batch(self) -> WindowBatch:
        b = self.data.sample(self.loop_config.batch, self.gen)
        return WindowBatch(*(x.to(self.device) for x in (b.imu, b.kp, b.joints_root, b.rot6d_root)),
                           anchored=None if b.anchored is None else b.anchored.to(self.device))

    def run(self) -> dict[str, list[float]]:
        """Train every stage to its end; the logged mean losses, per stage."""
        cfg = self.loop_config
        total = sum(s.steps for s in self.stages)
        self.out.mkdir(parents=True, exist_ok=True)
        log = None
        if self.rank == 0:
            (self.out / "train_config.json").write_text(json.dumps(self.record, indent=2))
            _trim_log(self.out / "loss.jsonl", self.step)
            log = open(self.out / "loss.jsonl", "a")
        bar = tqdm(total=total, initial=self.step, desc="train", disable=self.rank != 0, dynamic_ncols=True)
        t0 = time.perf_counter()
        history: dict[str, list[float]] = {s.name: [] for s in self.stages}
        start = 0
        for stage in self.stages:
            end = start + stage.steps
            net, opt = self.nets[stage.name], self.opts[stage.name]
            run_loss, n = 0.0, 0
            stage_t0 = time.perf_counter()
            while self.step < end:  # a resumed run skips the stages it has finished
                net.train()
                for group in opt.param_groups:
                    group["lr"] = cfg.stage_lr(self.step - start, stage.steps)
                with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=cfg.precision == "bf16"):
                    loss = self.method.loss(stage.name, net, self._batch(), self.gen).float()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
                opt.step()
                self._update_ema(stage)
                self.step += 1
                run_loss, n = run_loss + loss.item(), n + 1
                bar.update(1)
                cut = self.step < end and self._out_of_time(stage_t0)
                if (self.step - start) % cfg.log_every == 0 or self.step == end or cut:
                    avg = run_loss / n
                    history[stage.name].append(avg)
                    bar.set_postfix(stage=stage.name, loss=f"{avg:.4f}")
                    if log:
                        row = {"step": self.step, "stage": stage.name, "loss": avg,
                               "seconds": round(time.perf_counter() - t0, 1)}
                        cut_row = {"cut": True, "stage_steps": self.step - start} if cut else {}
                        log.write(json.dumps(row | cut_row) + "\n")
                        log.flush()
                    run_loss, n = 0.0, 0
                if cut:  # the stage's budget is spent: it ends here, as at its last step
                    bar.update(end - self.step)
                    self.step = end
                if self.step < total and (self.step % cfg.save_every == 0 or self.step == end):
                    self.save()
            if self.ema:  # a finished stage goes on as its average (the PDM learns from that JDM)
                _set_weights(stage.module, self.ema[stage.name])
            start = end
        bar.close()
        if log:
            log.close()
        self.save()
        if self.world > 1:
            dist.barrier()
        return history
