"""Training runs as ``diffcap train`` and ``diffcap train-baselines`` start them.

``diffcap train`` trains one method: DiffCap through the :class:`~diffcap.train.loop.Trainer`
(its whole :class:`~diffcap.train.loop.TrainConfig`), a baseline or an ablation through
:func:`~diffcap.train.baselines.train_method`, ``jdm_steps`` steps per stage. ``diffcap
train-baselines`` trains every baseline and ablation into ``OUT/METHOD/checkpoint``, the layout
``diffcap benchmark --checkpoints`` reads, on one copy of the shard windows shared by all.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from diffcap.errors import InputError
from diffcap.models.baselines import BASELINE_METHODS, TRAINABLE_METHODS
from diffcap.models.checkpoint import checkpoint_dir
from diffcap.models.config import PRESETS
from diffcap.train.baselines import train_method
from diffcap.train.dataset import ShardDataset
from diffcap.train.loop import TrainConfig, Trainer


@dataclass(frozen=True)
class MethodChoice:
    """Which method ``diffcap train`` trains."""

    method: Literal[TRAINABLE_METHODS] = "diffcap"  # type: ignore[valid-type]
    """diffcap, or a baseline / ablation (trained for --jdm-steps per stage)."""
    jdm_from: str | None = None
    """Baselines: reuse (frozen) the JDM of this checkpoint (no-diffusion: a DiffCap one's)."""

    def __post_init__(self) -> None:
        if self.method not in TRAINABLE_METHODS:
            raise ValueError(f"method must be one of {list(TRAINABLE_METHODS)}, got {self.method!r}")


@dataclass(frozen=True)
class BaselineSweep:
    """Which baselines and ablations ``diffcap train-baselines`` trains, and for how long."""

    methods: str | None = None
    """Comma-separated subset (default: all)."""
    steps: int = 3000
    """Optimiser steps per stage."""
    overwrite: bool = False
    """Retrain a method whose checkpoint exists (else it is skipped)."""

    @property
    def names(self) -> list[str]:
        names = self.methods.split(",") if self.methods else list(BASELINE_METHODS)
        if unknown := sorted(set(names) - set(BASELINE_METHODS)):
            raise InputError("--methods", f"unknown {unknown}; choose from {list(BASELINE_METHODS)}")
        return names


def train_run(cfg: TrainConfig, choice: MethodChoice) -> Path | None:
    """Train ``choice.method`` with ``cfg``; the checkpoint folder written, printed (None in the
    processes of a ``torchrun`` job other than rank 0)."""
    ckpt = Path(cfg.out) / "checkpoint"
    if choice.method == "diffcap":
        trainer = Trainer(cfg)
        trainer.run()
        if trainer.rank != 0:
            return None
        print(f"checkpoint: {ckpt}")
        return ckpt
    for flag, value in (("--conditions", cfg.conditions), ("--guidance", cfg.guidance),
                        ("--steps", cfg.steps),
                        ("--jdm-ddim-steps", cfg.jdm_ddim_steps), ("--guided-steps", cfg.guided_steps),
                        ("--spacing", cfg.spacing), ("--jdm-spacing", cfg.jdm_spacing),
                        ("--ema", cfg.ema or None),
                        ("--lr-schedule", None if cfg.lr_schedule == "constant" else cfg.lr_schedule),
                        ("--first-step-share", cfg.first_step_share or None),
                        ("--jdm-first-step-share", cfg.jdm_first_step_share or None),
                        ("--jdm-target", None if cfg.jdm_target == "rig" else cfg.jdm_target),
                        ("--distill", cfg.distill), ("--anchor", cfg.anchor),
                        ("--time-reverse", cfg.time_reverse or None),
                        ("--imu-dropout", cfg.imu_dropout or None), ("--trainable", cfg.trainable),
                        ("--pdm-fk-weight", cfg.pdm_fk_weight or None),
                        ("--stage-minutes", cfg.stage_minutes or None),
                        ("--precision", None if cfg.precision == "fp32" else cfg.precision)):
        if value is not None:
            raise InputError(flag, f"applies to --method diffcap only, not {choice.method}")
    train_method(choice.method, cfg.shards, cfg.out, steps=cfg.jdm_steps, batch=cfg.batch, lr=cfg.lr,
                 preset=cfg.preset, exclude=cfg.exclude, seed=cfg.seed, jdm_from=choice.jdm_from,
                 device=cfg.device, save_every=cfg.save_every, resume=cfg.resume, threads=cfg.threads)
    print(f"checkpoint: {ckpt}")
    return ckpt


def train_baselines(cfg: TrainConfig, sweep: BaselineSweep, jdm_from: str | None = None) -> None:
    """Train each method of ``sweep`` into ``cfg.out/METHOD`` (``jdm_from``: no-diffusion's JDM)."""
    names = sweep.names
    # Loaded once and shared by every method (the windows train_method would load itself).
    data = ShardDataset(cfg.shards, window=PRESETS[cfg.preset].window, exclude=cfg.exclude)
    for m in names:
        dest = Path(cfg.out) / m
        if (done := checkpoint_dir(dest)) != dest and not sweep.overwrite:  # a run folder: trained
            print(f"{m}: {done} exists, skipped (--overwrite to retrain)")
            continue
        print(f"{m}: training {sweep.steps} steps per stage -> {dest}", flush=True)
        train_method(m, cfg.shards, dest, steps=sweep.steps, batch=cfg.batch, lr=cfg.lr, preset=cfg.preset,
                     exclude=cfg.exclude, seed=cfg.seed, data=data, device=cfg.device,
                     save_every=cfg.save_every, jdm_from=jdm_from if m == "no-diffusion" else None,
                     threads=cfg.threads)
