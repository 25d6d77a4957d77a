"""Training of every comparison method on DiffCap's windows, statistics and checkpoint format.

:func:`train_method` draws the same :class:`~diffcap.train.dataset.ShardDataset` windows as
:class:`~diffcap.train.loop.Trainer`, z-scores them with the same :class:`NormStats` (those of the
training shards, or of the checkpoint whose JDM is reused), and writes ``OUT/checkpoint``
(config.json with its ``method`` + model.safetensors) and ``OUT/loss.jsonl`` the same way.
``diffcap`` itself is handed to the Trainer; ``diffcap-no-camera`` is the DiffCap model run
without its condition and has nothing of its own to train.

Losses (AdamW, gradients clipped at 1, as DiffCap):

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
the JDM stage is then skipped. There is no resume: a run starts from scratch.
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import torch
from torch.nn.functional import mse_loss

from diffcap.diffusion.ddim import DdimSampler
from diffcap.diffusion.schedule import cosine_schedule
from diffcap.inference.methods import METHOD_NAMES
from diffcap.models.baselines import (
    TWO_STAGE_METHODS,
    BaselineConfig,
    BaselineModel,
    ImuOnlyModel,
    NoDiffusionModel,
    OneStageModel,
    RobustCapStyleModel,
    VisionOnlyModel,
    build_baseline,
    load_weights,
    read_method,
    read_method_config,
    save_method_checkpoint,
)
from diffcap.models.checkpoint import read_checkpoint_config
from diffcap.models.config import JOINT_DIM, PRESETS
from diffcap.train.dataset import ShardDataset, WindowBatch
from diffcap.train.loop import TrainConfig, Trainer

__all__ = ["TRAINABLE", "BaselineLosses", "train_method"]

#: Methods with something to train (``diffcap-no-camera`` reuses ``diffcap``'s model).
TRAINABLE = tuple(m for m in METHOD_NAMES if m != "diffcap-no-camera")


class BaselineLosses:
    """The training loss of each stage of a baseline model, on one batch of raw windows."""

    def __init__(self, model: BaselineModel, generator: torch.Generator):
        self.model = model
        self.gen = generator
        cfg = model.config
        self.device = next(model.parameters()).device
        self.abar = cosine_schedule(cfg.sampler.num_train_timesteps).alphas_cumprod.float().to(self.device)
        self.sampler = DdimSampler.from_config(cfg.sampler)

    def _noised(self, x0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        t = torch.randint(0, len(self.abar), (x0.shape[0],), generator=self.gen).to(self.device)
        noise = torch.randn(x0.shape, generator=self.gen).to(self.device)
        a = self.abar[t].reshape(-1, 1, 1)
        return a.sqrt() * x0 + (1 - a).sqrt() * noise, t

    def _fixed_t(self, batch: int) -> torch.Tensor:
        return torch.full((batch,), self.model.config.regress_t, dtype=torch.long, device=self.device)

    def __call__(self, stage: str, b: WindowBatch) -> torch.Tensor:
        """Loss of ``stage`` (``"net"``, or ``"jdm"`` / ``"pdm"`` of a two-stage method)."""
        m = self.model
        imu, kp = m.norm_imu(b.imu.to(self.device)), m.norm_kp(b.kp.to(self.device))
        joints0, rot0 = (
            m.norm_joints(b.joints_root.to(self.device)),
            m.norm_rot6d(b.rot6d_root.to(self.device)),
        )
        batch = imu.shape[0]
        keep = (torch.rand(batch, generator=self.gen) >= m.config.cond_drop_prob).to(self.device)
        if isinstance(m, ImuOnlyModel | VisionOnlyModel):
            j, r = m(imu) if isinstance(m, ImuOnlyModel) else m(kp)
            return mse_loss(j, joints0) + mse_loss(r, rot0)
        if isinstance(m, RobustCapStyleModel):
            (ji, ri), (jv, rv) = m(imu, kp)
            return mse_loss(ji, joints0) + mse_loss(ri, rot0) + mse_loss(jv, joints0) + mse_loss(rv, rot0)
        if isinstance(m, OneStageModel):
            x_t, t = self._noised(rot0)
            return mse_loss(m.net(x_t, t, imu, kp, keep), rot0)
        regress = isinstance(m, NoDiffusionModel)
        if stage == "jdm":
            x_t, t = (torch.zeros_like(joints0), self._fixed_t(batch)) if regress else self._noised(joints0)
            return mse_loss(m.jdm(x_t, t, imu, kp, keep), joints0)
        with torch.no_grad():  # the PDM learns from the JDM's own estimates
            m.jdm.eval()
            if regress:
                joints_n = m.jdm(torch.zeros_like(joints0), self._fixed_t(batch), imu, kp, keep)
            else:
                cond = m.jdm.encode(imu, kp, keep)
                x_T = torch.randn((batch, imu.shape[1], JOINT_DIM), generator=self.gen).to(self.device)
                joints_n = self.sampler.sample(lambda x, t: m.jdm.denoise(x, t, cond), x_T.shape, x_T=x_T)
        x_t, t = (torch.zeros_like(rot0), self._fixed_t(batch)) if regress else self._noised(rot0)
        return mse_loss(m.pdm(x_t, t, joints_n, imu), rot0)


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
    # Baselines sample without guidance: a DiffCap checkpoint's scale does not carry over.
    sampler = replace(sampler, guidance=1.0)
    return BaselineConfig.from_preset(name, preset, stats=stats, sampler=sampler), jdm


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
) -> dict[str, list[float]]:
    """Train method ``name`` on the shards in ``shards`` (or ``data``); write ``out/checkpoint``.

    ``steps`` optimiser steps per stage (a two-stage method: JDM then PDM), batches of
    ``batch`` windows, AdamW at ``lr``; ``exclude`` is a regex of shard names held out.
    Returns the mean loss of every ``log_every`` steps, per stage.
    """
    if name == "diffcap-no-camera":
        raise ValueError("diffcap-no-camera runs the diffcap model without its condition: train diffcap")
    if name not in TRAINABLE:
        raise ValueError(f"unknown method {name!r}; choose from {TRAINABLE}")
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {sorted(PRESETS)}")
    if name == "diffcap":
        cfg = TrainConfig(
            shards=str(shards),
            out=str(out),
            preset=preset,
            jdm_steps=steps,
            pdm_steps=steps,
            batch=batch,
            lr=lr,
            weight_decay=weight_decay,
            exclude=exclude,
            seed=seed,
            save_every=save_every,
            log_every=log_every,
            device=device,
        )
        return Trainer(cfg, data).run()
    out = Path(out)
    data = data or ShardDataset(shards, window=PRESETS[preset].window, exclude=exclude)
    dev = torch.device(("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device)
    torch.manual_seed(seed)  # initial weights and dropout
    jdm_weights = None
    if jdm_from is not None:
        config, jdm_weights = _reused_jdm(name, preset, Path(jdm_from))
    else:
        config = BaselineConfig.from_preset(name, preset, stats=data.stats())
    model = build_baseline(config).to(dev)
    if jdm_weights is not None:
        try:
            model.jdm.load_state_dict(jdm_weights)
        except RuntimeError as err:
            raise ValueError(f"the JDM of {jdm_from} does not fit {name}'s: {err}") from err
    gen = torch.Generator().manual_seed(seed * 1000)
    losses = BaselineLosses(model, gen)
    if name in TWO_STAGE_METHODS:
        stages = [("jdm", 0 if jdm_weights is not None else steps), ("pdm", steps)]
    else:
        stages = [("net", steps)]
    out.mkdir(parents=True, exist_ok=True)
    settings = dict(
        method=name,
        shards=str(shards),
        steps=steps,
        batch=batch,
        lr=lr,
        preset=preset,
        exclude=exclude,
        seed=seed,
        jdm_from=None if jdm_from is None else str(jdm_from),
        weight_decay=weight_decay,
    )
    (out / "train_config.json").write_text(json.dumps(settings, indent=2))
    history: dict[str, list[float]] = {stage: [] for stage, _ in stages}
    step, t0 = 0, time.perf_counter()
    with open(out / "loss.jsonl", "a") as log:
        for stage, stage_steps in stages:
            net = getattr(model, stage) if stage != "net" else model
            opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=weight_decay)
            run_loss, n = 0.0, 0
            for k in range(1, stage_steps + 1):
                net.train()
                loss = losses(stage, data.sample(batch, gen))
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
                opt.step()
                step += 1
                run_loss, n = run_loss + loss.item(), n + 1
                if k % log_every == 0 or k == stage_steps:
                    history[stage].append(run_loss / n)
                    log.write(
                        json.dumps(
                            {
                                "step": step,
                                "stage": stage,
                                "loss": run_loss / n,
                                "seconds": round(time.perf_counter() - t0, 1),
                            }
                        )
                        + "\n"
                    )
                    log.flush()
                    run_loss, n = 0.0, 0
                if step % save_every == 0:
                    save_method_checkpoint(model, out / "checkpoint", overwrite=True)
    save_method_checkpoint(model, out / "checkpoint", overwrite=True)
    return history
