"""Training of every comparison method on DiffCap's windows, statistics and checkpoint format.

:func:`train_method` runs each method through the same :class:`~diffcap.train.engine.Engine` as
DiffCap's :class:`~diffcap.train.loop.Trainer`: the same :class:`~diffcap.train.dataset.ShardDataset`
windows, z-scored with the same :class:`NormStats` (those of the training shards, or of the
checkpoint whose JDM is reused), the same optimiser, logging, checkpoints and ``torchrun``
support; ``OUT/checkpoint`` is config.json (with its ``method``) + model.safetensors. ``diffcap``
itself is handed to the Trainer; ``diffcap-no-camera`` is the DiffCap model run without its
condition and has nothing of its own to train.

Losses (:class:`BaselineMethod`):

- regressors (``imu-only``, ``vision-only``, both ``robustcap-style`` branches at once): MSE of
  the normalised joints plus MSE of the normalised 6D rotations.
- diffusion (``one-stage``; the first stage of ``both-as-*``; every second stage but
  ``no-diffusion``'s): DiffCap's x0-prediction MSE at uniformly drawn levels of the cosine
  schedule, keypoints dropped with ``cond_drop_prob`` per window.
- ``no-diffusion``: the same MSE, with ``x_t = 0`` at the fixed level ``T - 1``.

Two-stage methods train their JDM for ``steps`` steps, then their PDM for ``steps`` steps on
the JDM's own estimates (DDIM-sampled, or regressed for ``no-diffusion``), as DiffCap does.
``jdm_from`` takes the JDM (frozen, with its statistics and schedule) from an existing
checkpoint instead, e.g. a DiffCap one for ``no-diffusion``, whose JDM is the same network;
the JDM stage is then skipped. A run starts from scratch unless ``resume`` asks to continue.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import torch
from torch import Tensor, nn
from torch.nn.functional import mse_loss

from diffcap.diffusion.ddim import DdimSampler
from diffcap.models.baselines import (
    TRAINABLE_METHODS,
    TWO_STAGE_METHODS,
    BaselineConfig,
    BaselineModel,
    ImuOnlyModel,
    NoDiffusionModel,
    OneStageModel,
    RobustCapStyleModel,
    VisionOnlyModel,
    build_baseline,
    load_method,
    load_weights,
    read_method,
    read_method_config,
    save_method_checkpoint,
)
from diffcap.models.checkpoint import read_checkpoint_config
from diffcap.models.config import JOINT_DIM, PRESETS
from diffcap.train.dataset import ShardDataset, WindowBatch
from diffcap.train.engine import Engine, LoopConfig, Method, Stage
from diffcap.train.loop import TrainConfig, Trainer
from diffcap.train.losses import alphas_cumprod, keep_mask, noised

__all__ = ["BaselineMethod", "train_method"]


def _reused_jdm(name: str, preset: str, path: Path) -> tuple[BaselineConfig, dict[str, torch.Tensor]]:
    """``name``'s config around the JDM of checkpoint ``path``, and that JDM's weights."""
    if name not in TWO_STAGE_METHODS:
        raise ValueError(f"{name} has no JDM to reuse; only {TWO_STAGE_METHODS} do")
    if read_method(path) == "diffcap":
        source = read_checkpoint_config(path)
        net, stats, sampler = source.jdm, source.stats, source.sampler
    else:
        base = read_method_config(path)
        if base.method not in TWO_STAGE_METHODS:
            raise ValueError(f"{path} holds {base.method}, which has no JDM")
        net, stats, sampler = base.net, base.stats, base.sampler
    if PRESETS[preset] != net:
        raise ValueError(f"preset {preset!r} differs from the JDM of {path} ({net})")
    jdm = {k.removeprefix("jdm."): v for k, v in load_weights(path).items() if k.startswith("jdm.")}
    # Baselines sample without guidance and both stages with one sampler: a DiffCap
    # checkpoint's scale and its JDM-only settings do not carry over.
    sampler = replace(sampler, guidance=1.0, jdm_ddim_steps=None, jdm_spacing=None, guided_steps=None)
    return BaselineConfig.from_preset(name, preset, stats=stats, sampler=sampler), jdm


class BaselineMethod(Method):
    """Comparison method ``name`` (a ``preset``-sized model, or one around ``jdm_from``'s JDM),
    ``steps`` optimiser steps per stage."""

    def __init__(self, name: str, shards: str | Path, preset: str, steps: int, exclude: str | None = None,
                 jdm_from: str | Path | None = None):
        self.name, self.shards, self.preset, self.steps = name, shards, preset, steps
        self.exclude = exclude
        self.jdm_from = None if jdm_from is None else Path(jdm_from)

    def dataset(self) -> ShardDataset:
        return ShardDataset(self.shards, window=PRESETS[self.preset].window, exclude=self.exclude)

    def build(self, data: ShardDataset, device: torch.device, resume: Path | None) -> BaselineModel:
        if resume is not None:
            model = load_method(resume, device)
            if not isinstance(model, BaselineModel) or model.method != self.name:
                raise ValueError(f"{resume} holds {read_method(resume)}, not {self.name}: cannot resume")
        elif self.jdm_from is not None:
            config, jdm_weights = _reused_jdm(self.name, self.preset, self.jdm_from)
            model = build_baseline(config).to(device)
            try:
                model.jdm.load_state_dict(jdm_weights)
            except RuntimeError as err:
                raise ValueError(f"the JDM of {self.jdm_from} does not fit {self.name}'s: {err}") from err
        else:
            model = build_baseline(BaselineConfig.from_preset(self.name, self.preset, stats=data.stats()))
            model = model.to(device)
        self.model = model
        self.abar = alphas_cumprod(model.config.sampler.num_train_timesteps, device)
        self.sampler = DdimSampler.from_config(model.config.sampler)
        return model

    def stages(self) -> tuple[Stage, ...]:
        m = self.model
        if self.name in TWO_STAGE_METHODS:
            return (Stage("jdm", 0 if self.jdm_from is not None else self.steps, m.jdm),
                    Stage("pdm", self.steps, m.pdm))
        # one-stage trains its denoiser; the regressors are run through their own forward
        return (Stage("net", self.steps, m.net if isinstance(m, OneStageModel) else m),)

    def _fixed_t(self, batch: int, device: torch.device) -> Tensor:
        return torch.full((batch,), self.model.config.regress_t, dtype=torch.long, device=device)

    def loss(self, stage: str, net: nn.Module, b: WindowBatch, generator: torch.Generator) -> Tensor:
        m = self.model
        imu, kp = m.norm_imu(b.imu), m.norm_kp(b.kp)
        joints0, rot0 = m.norm_joints(b.joints_root), m.norm_rot6d(b.rot6d_root)
        batch, dev = imu.shape[0], imu.device
        keep = keep_mask(batch, m.config.cond_drop_prob, generator, dev)
        if isinstance(m, ImuOnlyModel | VisionOnlyModel):
            j, r = net(imu) if isinstance(m, ImuOnlyModel) else net(kp)
            return mse_loss(j, joints0) + mse_loss(r, rot0)
        if isinstance(m, RobustCapStyleModel):
            (ji, ri), (jv, rv) = net(imu, kp)
            return mse_loss(ji, joints0) + mse_loss(ri, rot0) + mse_loss(jv, joints0) + mse_loss(rv, rot0)
        if isinstance(m, OneStageModel):
            x_t, t = noised(rot0, self.abar, generator)
            return mse_loss(net(x_t, t, imu, kp, keep), rot0)
        regress = isinstance(m, NoDiffusionModel)
        if stage == "jdm":
            if regress:
                x_t, t = torch.zeros_like(joints0), self._fixed_t(batch, dev)
            else:
                x_t, t = noised(joints0, self.abar, generator)
            return mse_loss(net(x_t, t, imu, kp, keep), joints0)
        with torch.no_grad():  # the PDM learns from the JDM's own estimates
            m.jdm.eval()
            if regress:
                joints_n = m.jdm(torch.zeros_like(joints0), self._fixed_t(batch, dev), imu, kp, keep)
            else:
                cond = m.jdm.encode(imu, kp, keep)
                x_T = torch.randn((batch, imu.shape[1], JOINT_DIM), generator=generator).to(dev)
                joints_n = self.sampler.sample(lambda x, t: m.jdm.denoise(x, t, cond), x_T.shape, x_T=x_T)
        if regress:
            x_t, t = torch.zeros_like(rot0), self._fixed_t(batch, dev)
        else:
            x_t, t = noised(rot0, self.abar, generator)
        return mse_loss(net(x_t, t, joints_n, imu), rot0)

    def save(self, path: Path) -> None:
        save_method_checkpoint(self.model, path, overwrite=True)


def train_method(
    name: str,
    shards: str | Path,
    out: str | Path,
    steps: int = 20000,
    batch: int = 64,
    lr: float = 1e-4,
    preset: str = "small",
    exclude: str | None = None,
    seed: int = 0,
    *,
    jdm_from: str | Path | None = None,
    data: ShardDataset | None = None,
    device: str = "auto",
    weight_decay: float = 0.0,
    log_every: int = 50,
    save_every: int = 1000,
    resume: bool = False,
    threads: int = 0,
) -> dict[str, list[float]]:
    """Train method ``name`` on the shards in ``shards`` (or ``data``); write ``out/checkpoint``.

    ``steps`` optimiser steps per stage (a two-stage method: JDM then PDM), batches of
    ``batch`` windows, AdamW at ``lr``; ``exclude`` is a regex of shard names held out;
    ``resume`` continues from ``out/train_state.pt`` when there is one; ``threads``: torch CPU
    threads (0: torch's default).
    Returns the mean loss of every ``log_every`` steps, per stage.
    """
    if name == "diffcap-no-camera":
        raise ValueError("diffcap-no-camera runs the diffcap model without its condition: train diffcap")
    if name not in TRAINABLE_METHODS:
        raise ValueError(f"unknown method {name!r}; choose from {TRAINABLE_METHODS}")
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {sorted(PRESETS)}")
    if name == "diffcap":
        cfg = TrainConfig(shards=str(shards), out=str(out), preset=preset, jdm_steps=steps, pdm_steps=steps,
                          batch=batch, lr=lr, weight_decay=weight_decay, exclude=exclude, seed=seed,
                          save_every=save_every, log_every=log_every, device=device, resume=resume,
                          threads=threads)
        return Trainer(cfg, data).run()
    loop = LoopConfig(out=str(out), batch=batch, lr=lr, weight_decay=weight_decay, seed=seed,
                      save_every=save_every, log_every=log_every, device=device, threads=threads)
    record = dict(method=name, shards=str(shards), steps=steps, batch=batch, lr=lr, preset=preset,
                  exclude=exclude, seed=seed, jdm_from=None if jdm_from is None else str(jdm_from),
                  weight_decay=weight_decay)
    method = BaselineMethod(name, shards, preset, steps, exclude=exclude, jdm_from=jdm_from)
    return Engine(loop, method, record, data=data, resume=resume).run()
