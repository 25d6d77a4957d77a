"""Training: the JDM first, then the PDM on the JDM's own estimates (paper, Sec. 4.1).

Loss = MSE between predicted and true clean data (x0-prediction), uniform timesteps, the
keypoint condition dropped with probability ``cond_drop_prob``. AdamW, lr 1e-4, batch 64 by
default. Single process, or several under ``torchrun`` (DistributedDataParallel; gloo on CPU,
nccl on GPU), each rank drawing its own batches. Rank 0 writes checkpoints, ``loss.jsonl`` and
``train_state.pt`` (optimiser and step, loaded with ``weights_only=True``) for resume; the
model itself is the checkpoint folder ``OUT/checkpoint`` (config.json + model.safetensors).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from diffcap.diffusion.ddim import DdimSampler
from diffcap.diffusion.schedule import cosine_schedule
from diffcap.models.checkpoint import load_checkpoint, save_checkpoint
from diffcap.models.config import ModelConfig
from diffcap.models.two_stage import TwoStageModel, jdm_denoiser
from diffcap.train.dataset import ShardDataset, WindowBatch


@dataclass(frozen=True)
class TrainConfig:
    shards: str
    """Folder of preprocessed shards."""
    out: str
    """Checkpoint folder (config.json + model.safetensors), also holds loss.jsonl."""
    preset: str = "small"
    """Model size: paper | small | tiny."""
    jdm_steps: int = 20000
    """Optimiser steps of the Joint Diffusion Model."""
    pdm_steps: int = 20000
    """Optimiser steps of the Pose Diffusion Model (after the JDM)."""
    batch: int = 64
    lr: float = 1e-4
    weight_decay: float = 0.0
    exclude: str | None = None
    """Regex of shard names to hold out."""
    conditions: tuple[str, ...] | None = None
    """Train only on shard variants synthesised under these capture conditions (None: all)."""
    guidance: float | None = None
    """Set the model's classifier-free guidance scale (saved in its sampler config); the PDM then
    trains on JDM joints sampled with it, as inference will produce them. None: keep the model's."""
    seed: int = 0
    save_every: int = 1000
    log_every: int = 50
    device: str = "auto"
    threads: int = 0
    """torch CPU threads (0: leave torch's default)."""
    init: str | None = None
    """Start from this checkpoint's weights and normalisation (fine-tuning) instead of a fresh
    ``preset`` model; the optimiser and the step counter start afresh. Ignored when resuming."""


def _rank() -> tuple[int, int]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def _checkpoint_dir(path: Path) -> Path:
    """A checkpoint folder, or a training run folder holding one in ``checkpoint/``."""
    return path / "checkpoint" if (path / "checkpoint" / "config.json").exists() else path


def _state_path(out: Path) -> Path:
    return out / "train_state.pt"


class Trainer:
    def __init__(self, cfg: TrainConfig, data: ShardDataset | None = None):
        self.cfg = cfg
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not dist.is_initialized():
            backend = "nccl" if torch.cuda.is_available() and cfg.device != "cpu" else "gloo"
            dist.init_process_group(backend)
        self.rank, self.world = _rank()
        torch.manual_seed(cfg.seed)  # initial weights and dropout follow cfg.seed (torch seeds randomly)
        if cfg.device == "auto":
            dev = f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if torch.cuda.is_available() else "cpu"
        else:
            dev = cfg.device
        self.device = torch.device(dev)
        self.out = Path(cfg.out)
        self.data = data or ShardDataset(cfg.shards, exclude=cfg.exclude, conditions=cfg.conditions)
        self.gen = torch.Generator().manual_seed(cfg.seed * 1000 + self.rank)
        state = self._load_state()
        if state is not None:
            self.model = load_checkpoint(self.out / "checkpoint", self.device)
            self.step = int(state["step"])
        elif cfg.init:
            self.model = load_checkpoint(_checkpoint_dir(Path(cfg.init)), self.device)
            self.step = 0
        else:
            mcfg = ModelConfig.from_preset(cfg.preset, stats=self.data.stats())
            self.model = TwoStageModel(mcfg).to(self.device)
            self.step = 0
        if cfg.guidance is not None:  # saved with the model; the PDM learns from guided joints
            mc = self.model.config
            self.model.config = replace(mc, sampler=replace(mc.sampler, guidance=cfg.guidance))
        self.schedule = cosine_schedule(self.model.config.sampler.num_train_timesteps)
        self.abar = self.schedule.alphas_cumprod.float().to(self.device)
        self.sampler = DdimSampler.from_config(self.model.config.sampler)
        self.jdm = self._wrap(self.model.jdm)
        self.pdm = self._wrap(self.model.pdm)
        opt = dict(lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.opt_jdm = torch.optim.AdamW(self.model.jdm.parameters(), **opt)
        self.opt_pdm = torch.optim.AdamW(self.model.pdm.parameters(), **opt)
        if state is not None:
            self.opt_jdm.load_state_dict(state["opt_jdm"])
            self.opt_pdm.load_state_dict(state["opt_pdm"])

    def _wrap(self, m: torch.nn.Module) -> torch.nn.Module:
        return DistributedDataParallel(m) if self.world > 1 else m

    def _load_state(self) -> dict | None:
        p = _state_path(self.out)
        if not p.exists():
            return None
        return torch.load(p, map_location="cpu", weights_only=True)

    def save(self) -> None:
        if self.rank != 0:
            return
        save_checkpoint(self.model, self.out / "checkpoint", overwrite=True)
        tmp = _state_path(self.out).with_suffix(".part")
        torch.save({"step": self.step, "opt_jdm": self.opt_jdm.state_dict(),
                    "opt_pdm": self.opt_pdm.state_dict()}, tmp)
        tmp.replace(_state_path(self.out))
        (self.out / "train_config.json").write_text(json.dumps(asdict(self.cfg), indent=2))

    def _noised(self, x0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        t = torch.randint(0, len(self.abar), (x0.shape[0],), generator=self.gen).to(self.device)
        noise = torch.randn(x0.shape, generator=self.gen).to(self.device)
        a = self.abar[t].reshape(-1, 1, 1)
        return a.sqrt() * x0 + (1 - a).sqrt() * noise, t

    def _batch(self) -> tuple[WindowBatch, torch.Tensor]:
        b = self.data.sample(self.cfg.batch, self.gen)
        b = WindowBatch(*(x.to(self.device) for x in (b.imu, b.kp, b.joints_root, b.rot6d_root)))
        keep = (torch.rand(self.cfg.batch, generator=self.gen) >= self.model.config.cond_drop_prob)
        return b, keep.to(self.device)

    def jdm_loss(self) -> torch.Tensor:
        b, keep = self._batch()
        m = self.model
        x0 = m.norm_joints(b.joints_root)
        x_t, t = self._noised(x0)
        pred = self.jdm(x_t, t, m.norm_imu(b.imu), m.norm_kp(b.kp), keep)
        return torch.nn.functional.mse_loss(pred, x0)

    def pdm_loss(self) -> torch.Tensor:
        b, keep = self._batch()
        m = self.model
        imu_n, kp_n = m.norm_imu(b.imu), m.norm_kp(b.kp)
        with torch.no_grad():  # the PDM learns from the JDM's own estimates
            m.jdm.eval()
            kp_emb = m.jdm.encode_keypoints(kp_n, keep)
            x_T = torch.randn((imu_n.shape[0], imu_n.shape[1], 69), generator=self.gen).to(self.device)
            # With the config's guidance, as inference will sample them (dropped windows unguided).
            joints_n = self.sampler.sample(jdm_denoiser(m, imu_n, kp_n, kp_emb, self.sampler.guidance),
                                           x_T.shape, x_T=x_T)
        x0 = m.norm_rot6d(b.rot6d_root)
        x_t, t = self._noised(x0)
        pred = self.pdm(x_t, t, joints_n, imu_n)
        return torch.nn.functional.mse_loss(pred, x0)

    def run(self) -> dict:
        cfg = self.cfg
        total = cfg.jdm_steps + cfg.pdm_steps
        self.out.mkdir(parents=True, exist_ok=True)
        log = open(self.out / "loss.jsonl", "a") if self.rank == 0 else None
        bar = tqdm(total=total, initial=self.step, desc="train", disable=self.rank != 0,
                   dynamic_ncols=True)
        t0, run_loss, n = time.perf_counter(), 0.0, 0
        history: dict[str, list[float]] = {"jdm": [], "pdm": []}
        while self.step < total:
            stage = "jdm" if self.step < cfg.jdm_steps else "pdm"
            net, opt = (self.jdm, self.opt_jdm) if stage == "jdm" else (self.pdm, self.opt_pdm)
            net.train()
            loss = self.jdm_loss() if stage == "jdm" else self.pdm_loss()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
            opt.step()
            self.step += 1
            run_loss, n = run_loss + loss.item(), n + 1
            bar.update(1)
            if self.step % cfg.log_every == 0 or self.step == total:
                avg = run_loss / n
                history[stage].append(avg)
                bar.set_postfix(stage=stage, loss=f"{avg:.4f}")
                if log:
                    log.write(json.dumps({"step": self.step, "stage": stage, "loss": avg,
                                          "seconds": round(time.perf_counter() - t0, 1)}) + "\n")
                    log.flush()
                run_loss, n = 0.0, 0
            if self.step % cfg.save_every == 0 or self.step == cfg.jdm_steps or self.step == total:
                self.save()
        bar.close()
        if log:
            log.close()
        self.save()
        if self.world > 1:
            dist.barrier()
            dist.destroy_process_group()
        return history
