"""DiffCap's training: the JDM first, then the PDM on the JDM's own estimates (paper, Sec. 4.1).

Loss = MSE between predicted and true clean data (x0-prediction, :mod:`diffcap.train.losses`),
uniform timesteps, the keypoint condition dropped with probability ``cond_drop_prob``. AdamW,
lr 1e-4, batch 64 by default. The loop, logging, checkpoints, resume and ``torchrun`` are the
:class:`~diffcap.train.engine.Engine`'s; the model itself is the checkpoint folder
``OUT/checkpoint`` (config.json + model.safetensors).
"""

from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Literal

import torch
from torch import Tensor, nn
from torch.nn.functional import mse_loss

from diffcap.body.skeleton import Skeleton
from diffcap.diffusion.ddim import DdimSampler, Spacing
from diffcap.errors import InputError, check_share
from diffcap.models.checkpoint import checkpoint_dir, load_checkpoint, save_checkpoint
from diffcap.models.config import JOINT_DIM, ROT_DIM, ModelConfig
from diffcap.models.two_stage import TwoStageModel, jdm_denoiser
from diffcap.train.dataset import ShardDataset, WindowBatch
from diffcap.train.engine import Engine, LoopConfig, LrSchedule, Method, Precision, Stage
from diffcap.train.losses import alphas_cumprod, as_first_step, canonical_joints, fk_loss, keep_mask, noised

__all__ = ["DiffCapMethod", "TrainConfig", "Trainer"]

_SAMPLING = ("guidance", "steps", "jdm_ddim_steps", "guided_steps", "spacing", "jdm_spacing")
"""The sampler settings a run can set on the model it saves."""
_ONE_PASS = {"num_steps": 1, "spacing": "trailing", "jdm_ddim_steps": None, "jdm_spacing": None,
             "guidance": 1.0, "guided_steps": None}
"""A distilled model's sampler: one pass of each network at t = 999, no unconditional pass."""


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
    """Windows (60 frames each) per optimiser step."""
    lr: float = 1e-4
    """AdamW learning rate (the peak of a ``cosine`` schedule)."""
    lr_schedule: LrSchedule = "constant"
    """``constant``: ``lr`` throughout; ``cosine``: from ``lr`` down to 0 along each stage (JDM,
    then PDM), as a fine-tune that ends annealed rather than mid-stride (resumable: the rate is a
    function of the step)."""
    weight_decay: float = 0.0
    """AdamW weight decay."""
    exclude: str | None = None
    """Regex of shard names to hold out."""
    conditions: tuple[str, ...] | None = None
    """Train only on shard variants synthesised under these capture conditions (None: all)."""
    oversample: str | None = None
    """Regex of shard names whose windows are drawn ``oversample_times`` times as often as the
    others (e.g. the smaller sources of a mix)."""
    oversample_times: int = 2
    """How many times as often ``oversample``'s windows are drawn."""
    time_reverse: float = 0.0
    """Share of the training windows played backwards in time (an augmentation: walking
    forwards becomes walking backwards; exact for every feature, :class:`ShardDataset`). 0: none."""
    imu_dropout: float = 0.0
    """Share of the training windows in which one of the five limb and head sensors (drawn at
    random) is missing for the whole window, its features zero as an invalid sensor's are (an
    augmentation: the JDM must then place that limb from the keypoints). 0: none."""
    pdm_fk_weight: float = 0.0
    """Weight of a joint-position term in the PDM's loss, added to the paper's rotation MSE: the
    mean squared distance, in decimetres, between the joints of the predicted and of the true
    rotations, both on the SMPL neutral skeleton (:func:`~diffcap.train.losses.fk_loss`). The
    rotation MSE weighs a bone's twist like its direction; this term weighs where the joints
    land. 0: the paper's loss alone."""
    trainable: str | None = None
    """Regex of the parameter names a fine-tune trains (``re.search`` on names such as
    ``jdm.kp_proj.weight``); every other weight stays as loaded (``requires_grad`` off, no
    optimiser state, its average unchanged). E.g. ``^jdm[.]kp_proj[.]`` trains only the keypoint
    projection of the JDM's condition token, which leaves the camera-free path (condition dropped:
    a zero token) exactly as it was. None: every weight."""
    guidance: float | None = None
    """Set the model's classifier-free guidance scale (saved in its sampler config); the PDM then
    trains on JDM joints sampled with it, as inference will produce them. None: keep the model's."""
    steps: int | None = None
    """Set both models' DDIM steps (saved likewise; clears ``jdm_ddim_steps`` unless that is given
    too), as ``--steps`` does on the capture commands. None: keep the model's."""
    jdm_ddim_steps: int | None = None
    """Set the DDIM steps the JDM samples with (saved in the sampler config, like ``guidance``;
    the PDM trains on joints sampled so). None: keep the model's."""
    guided_steps: int | None = None
    """Set how many of the JDM's first steps are guided (saved likewise). None: keep the model's."""
    spacing: Spacing | None = None
    """Set both models' timestep spacing (saved likewise; clears ``jdm_spacing``). None: keep the
    model's."""
    jdm_spacing: Spacing | None = None
    """Set the JDM's own timestep spacing (saved likewise). None: keep the model's."""
    jdm_target: Literal["rig", "canonical"] = "rig"
    """The JDM's target joints: "rig", the shard's own (each rig's joint geometry: where it
    places its hips, its spine); "canonical", the same rotations on the SMPL neutral skeleton at
    the window's size (:func:`diffcap.train.losses.canonical_joints`), the same joints from
    every rig (docs/data.md, "The JDM's first step": an unseen rig's hips came out 35 mm off)."""
    seed: int = 0
    """Seed of the initial weights, the data order and the diffusion noise."""
    save_every: int = 1000
    """Steps between checkpoints (and resumable training states)."""
    stage_minutes: float = 0.0
    """Wall-clock budget of each stage (JDM, PDM) in minutes, 0: none; a stage that has run this
    long ends there, saved, and the next begins (for a machine lent for a fixed time:
    ``tools/device_campaign.py``). The steps stay the most each stage runs."""
    log_every: int = 50
    """Steps averaged into one loss.jsonl line."""
    precision: Precision = "fp32"
    """"fp32", or "bf16": the passes under bfloat16 autocast, the weights and the optimiser in
    float32 (faster on hardware with bfloat16; docs/data.md "Training in bfloat16")."""
    device: str = "auto"
    """"auto" (CUDA when available, else CPU), "cpu", "cuda" or "cuda:N"."""
    threads: int = 0
    """torch CPU threads (0: leave torch's default)."""
    first_step_share: float = 0.0
    """Share of the PDM's training windows noised to its sampler's first (noisiest) timestep
    instead of a uniformly drawn one (0: the paper's uniform draw). For a PDM sampled in one
    step (``--steps 1 --spacing trailing``: t = 999) that level is all inference asks of it."""
    jdm_first_step_share: float = 0.0
    """Share of the JDM's training windows given as its sampler meets them first: pure noise,
    labelled with the sampler's first timestep (the official spacing's 500 for two steps: there
    the sampler starts from pure noise although it names t = 500, a level the uniform draw trains
    on half-noised joints), instead of the uniform draw (0: the paper's). docs/data.md,
    "The JDM's first step"."""
    ema: float = 0.0
    """Decay of the exponential moving average of the weights the checkpoints hold (e.g. 0.995;
    0: the raw weights). A stage that ends goes on as its average."""
    init: str | None = None
    """Start from this checkpoint's weights and normalisation (fine-tuning) instead of a fresh
    ``preset`` model; the optimiser and the step counter start afresh. Ignored when resuming."""
    resume: bool = True
    """Continue from ``OUT/train_state.pt`` when there is one; False: start afresh, replacing it."""
    init_stats: Literal["checkpoint", "data"] = "checkpoint"
    """With ``init`` (or ``distill``'s teacher as the start): keep the checkpoint's normalisation
    statistics, or take these shards' (when the data path changed what the features look like,
    e.g. another bone-twist rule: with the old rotation statistics a fine-tune's PDM loss starts
    near 70 instead of 0.1)."""

    distill: str | None = None
    """Teacher checkpoint: train ONE pass of each network to give what the teacher's sampler
    gives from the same noise (progressive and guidance distillation: Salimans & Ho 2022, Meng
    et al. 2023): the JDM at t = 999 with the teacher's guidance folded in (its windows whose
    condition is dropped learn the teacher's unguided sample), then the PDM at t = 999 on the
    distilled JDM's joints. The student starts from ``init`` (default: the teacher) and is saved
    with that one-pass sampler (``steps`` 1, trailing spacing, guidance 1): two network passes a
    window instead of the teacher's. With ``jdm_steps`` 0 only the PDM is distilled: the JDM
    keeps the teacher's weights and sampling (its steps, spacing and guidance), and the PDM learns
    from joints sampled so; an ``init`` must then hold the teacher's JDM (an earlier student of
    it, whose PDM the run continues). The teacher must sample deterministically (eta 0). None:
    the paper's diffusion loss."""

    distill_truth: float = 0.0
    """With ``distill``: the share of the truth in the student's target, ``(1 - a) * teacher's
    sample + a * truth`` (0: the teacher's sample alone; 1: the truth, one pass at t = 999)."""

    anchor: str | None = None
    """Anchor checkpoint (e.g. the model a fine-tune starts from): on the windows of
    ``anchor_windows`` the target of the diffusion loss becomes ``(1 - a) * truth + a * the
    anchor's own x0 prediction`` from the same noised input (``a``: ``anchor_share``), so the
    fine-tune keeps the anchor's function where it already fits (learning without forgetting,
    Li & Hoiem 2016, at the denoiser) and learns the truth elsewhere. The run's model must be
    normalised as the anchor is (start from it with ``init_stats`` "checkpoint"). None: the
    paper's loss."""
    anchor_share: float = 1.0
    """With ``anchor``: the anchor's share in the anchored windows' target (1: the anchor alone)."""
    anchor_windows: str | None = None
    """With ``anchor``: regex of the shard names whose windows are anchored (e.g. the source the
    anchor has memorised, ``'^dataset-2'``); None: every window."""

    def __post_init__(self) -> None:
        for name in ("distill_truth", "first_step_share", "jdm_first_step_share", "time_reverse",
                     "imu_dropout", "anchor_share"):
            check_share(name, getattr(self, name))
        w = self.pdm_fk_weight
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not (math.isfinite(w) and w >= 0.0):
            raise ValueError(f"pdm_fk_weight must be a finite number >= 0, got {self.pdm_fk_weight!r}")
        if self.trainable is not None:
            try:
                re.compile(self.trainable)
            except re.error as e:
                raise ValueError(f"trainable {self.trainable!r} is not a regular expression ({e})") from None
        if self.jdm_target not in ("rig", "canonical"):
            raise ValueError(f"jdm_target must be 'rig' or 'canonical', got {self.jdm_target!r}")
        if self.jdm_target != "rig" and self.distill is not None:
            raise ValueError("jdm_target 'canonical' trains on the truth; distill trains on the teacher")
        if self.distill_truth and self.distill is None:
            raise ValueError("distill_truth applies with distill only")
        if self.anchor is None and (self.anchor_windows is not None or self.anchor_share != 1.0):
            raise ValueError("anchor_windows and anchor_share apply with anchor only")
        if self.anchor is not None:
            if self.distill is not None:
                raise ValueError("anchor and distill are two targets for the same windows: give one")
            if self.jdm_target != "rig" and self.jdm_steps:  # (an anchor's own target is not recorded:
                # the JDMs trained here predict the rig's joints unless a run asked otherwise)
                raise ValueError("an anchor predicts the rig's joints; jdm_target 'canonical' "
                                 "asks for others")
            if self.pdm_fk_weight and self.pdm_steps:
                raise ValueError("pdm_fk_weight measures against the truth, which an anchored window "
                                 "does not train on: give one")
            if self.anchor_windows is not None:
                try:
                    re.compile(self.anchor_windows)
                except re.error as e:
                    raise ValueError(f"anchor_windows {self.anchor_windows!r} is not a regular "
                                     f"expression ({e})") from None
        if self.distill is not None:
            asked = [k for k in _SAMPLING if getattr(self, k) is not None]
            if self.first_step_share or self.jdm_first_step_share:
                asked.append("first_step_share" if self.first_step_share else "jdm_first_step_share")
            if asked:
                raise ValueError("distill trains the one-pass sampler (steps 1, trailing, guidance 1);"
                                 f" it takes no {', '.join(asked)}")
            if self.pdm_steps < 1:  # the saved one-pass PDM would be the teacher's first x0 guess
                raise ValueError("distill needs pdm_steps >= 1 (the PDM is always distilled)")
            own = {Path(self.out).resolve(), (Path(self.out) / "checkpoint").resolve()}
            if Path(self.distill).resolve() in own:
                raise ValueError(f"distill {self.distill!r} is this run's own output folder")

    def loop(self) -> LoopConfig:
        """The engine's part of this config."""
        return LoopConfig(out=self.out, batch=self.batch, lr=self.lr, weight_decay=self.weight_decay,
                          seed=self.seed, save_every=self.save_every, log_every=self.log_every,
                          device=self.device, threads=self.threads, ema=self.ema,
                          lr_schedule=self.lr_schedule, stage_minutes=self.stage_minutes,
                          precision=self.precision)


def freeze_except(model: nn.Module, pattern: str, steps: dict[str, int]) -> list[str]:
    """Turn ``requires_grad`` off for every parameter of ``model`` whose name ``pattern`` does not
    match (``re.search``); the names left trainable. A stage with steps to run (``steps``: the
    stage's submodule name -> its steps) that has nothing left to train is refused: it would run
    its steps for nothing."""
    rx = re.compile(pattern)
    kept = []
    for name, p in model.named_parameters():
        p.requires_grad_(bool(rx.search(name)))
        if p.requires_grad:
            kept.append(name)
    for stage, n in steps.items():
        if n > 0 and not any(k.startswith(f"{stage}.") for k in kept):
            raise InputError("--trainable", f"{pattern!r} leaves the {stage.upper()} nothing to train, but "
                             f"it has {n} steps (give --{stage}-steps 0 or widen the pattern)")
    return kept


class DiffCapMethod(Method):
    """DiffCap's model (a ``preset``, an ``init`` checkpoint or the run's own) and its two losses."""

    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg

    def dataset(self) -> ShardDataset:
        c = self.cfg
        return ShardDataset(c.shards, exclude=c.exclude, conditions=c.conditions,
                            oversample=c.oversample, oversample_times=c.oversample_times,
                            reverse=c.time_reverse, imu_dropout=c.imu_dropout,
                            anchor=(c.anchor_windows or "") if c.anchor is not None else None)

    def build(self, data: ShardDataset, device: torch.device, resume: Path | None) -> TwoStageModel:
        cfg = self.cfg
        self.teacher = self.teacher_sampler = None
        if cfg.distill is not None:
            self.teacher = _frozen(cfg.distill, device)
            if self.teacher.config.sampler.eta != 0.0:  # a target must be a function of the noise
                raise InputError(cfg.distill, "a teacher to distil must sample deterministically (eta 0)")
            self.teacher_sampler = DdimSampler.from_config(self.teacher.config.sampler)
        self.anchor = None
        if cfg.anchor is not None:
            self.anchor = _frozen(cfg.anchor, device)
        init = cfg.init or cfg.distill
        if resume is not None:
            model = load_checkpoint(resume, device)
        elif init:
            model = load_checkpoint(checkpoint_dir(init), device)
            if cfg.init_stats == "data":  # the same weights, normalised as these shards are
                fresh = TwoStageModel(replace(model.config, stats=data.stats()))
                fresh.load_state_dict(model.state_dict())
                fresh.capture_defaults = model.capture_defaults
                model = fresh.to(device)
        else:
            model = TwoStageModel(ModelConfig.from_preset(cfg.preset, stats=data.stats())).to(device)
        if self.teacher is not None and cfg.jdm_steps == 0 and not _same_jdm(model, self.teacher):
            # whatever the start (an init, a resumed run, data statistics): the PDM learns on the
            # joints this JDM samples, which must be the teacher's
            where = resume if resume is not None else cfg.init or cfg.distill
            raise InputError(where, "distill with jdm_steps 0 keeps the teacher's JDM, and this start's JDM "
                             "(its weights or its normalisation) is another: start from the teacher or a "
                             "student of it, with init_stats 'checkpoint'")
        if not {"rest_directions", "rest_lengths"} <= model.capture_defaults.keys() and (
                dirs := data.rest_directions(cfg.exclude)):
            # a start without them (from scratch, or an init that lacks one): the body estimate's
            # bones along the rigs of these shards; an init's own entries are kept, and lengths
            # added to an init's directions say where they came from
            added = {k: v for k, v in dirs.items() if k not in model.capture_defaults}
            if "rest_lengths" in added and "rest_directions_from" not in added:
                added["rest_lengths_from"] = dirs["rest_directions_from"]
            model.capture_defaults = {**model.capture_defaults, **added}
        if cfg.distill is not None:  # no sampler option comes with it (TrainConfig refuses them)
            sampling = dict(_ONE_PASS)
            if cfg.jdm_steps == 0:  # the PDM alone: the JDM samples as the teacher does
                ts = self.teacher.config.sampler
                jdm = ts.for_jdm()
                sampling.update(jdm_ddim_steps=jdm.num_steps, jdm_spacing=jdm.spacing,
                                guidance=ts.guidance, guided_steps=ts.guided_steps)
        else:
            sampling = {k: v for k in _SAMPLING if k != "steps" and (v := getattr(cfg, k)) is not None}
            if cfg.steps is not None:  # both models, as on the capture commands
                sampling["num_steps"] = cfg.steps
                sampling.setdefault("jdm_ddim_steps", None)
            if cfg.spacing is not None:
                sampling.setdefault("jdm_spacing", None)
        if sampling:  # saved with the model; the PDM learns from joints sampled as inference will
            mc = model.config
            model.config = replace(mc, sampler=replace(mc.sampler, **sampling))
        if cfg.trainable is not None:
            freeze_except(model, cfg.trainable, {"jdm": cfg.jdm_steps, "pdm": cfg.pdm_steps})
        if self.anchor is not None:
            levels = (m.config.sampler.num_train_timesteps for m in (model, self.anchor))
            if not _same_stats(model, self.anchor) or len(set(levels)) != 1:
                raise InputError(cfg.anchor, "the anchor normalises its inputs and outputs (or numbers its "
                                 "noise levels) otherwise than this run's model: start from the anchor "
                                 "(init) with init_stats 'checkpoint'")
            if data.anchored is None or not bool(data.anchored.any()):
                raise InputError(cfg.anchor_windows or cfg.shards, "no training window is anchored: the "
                                 "pattern names no shard (or the data was loaded without it)")
        self.model = model
        self.abar = alphas_cumprod(model.config.sampler.num_train_timesteps, device)
        # pdm_fk_weight's skeleton, and jdm_target "canonical"'s
        self.fk_offsets = self.canonical_offsets = Skeleton.smpl_neutral().offsets.float().to(device)
        self.sampler = DdimSampler.from_config(model.config.sampler)
        return model

    def stages(self) -> tuple[Stage, ...]:
        return (Stage("jdm", self.cfg.jdm_steps, self.model.jdm),
                Stage("pdm", self.cfg.pdm_steps, self.model.pdm))

    def loss(self, stage: str, net: nn.Module, batch: WindowBatch, generator: torch.Generator) -> Tensor:
        m = self.model
        keep = keep_mask(batch.imu.shape[0], m.config.cond_drop_prob, generator, batch.imu.device)
        if self.teacher is not None:
            return self._distill_loss(stage, net, batch, keep, generator)
        imu_n, kp_n = m.norm_imu(batch.imu), m.norm_kp(batch.kp)
        if stage == "jdm":
            target = batch.joints_root
            if self.cfg.jdm_target == "canonical":  # in float32 under bf16 autocast too (a chain of
                # rotations in bfloat16 would put millimetres of rounding into the target)
                with torch.autocast(batch.imu.device.type, enabled=False):
                    target = canonical_joints(batch.rot6d_root.float(), batch.joints_root.float(),
                                              self.canonical_offsets)
            x0 = m.norm_joints(target)
            x_t, t = noised(x0, self.abar, generator)
            if self.cfg.jdm_first_step_share > 0.0:
                first = int(self.sampler.jdm.timesteps[0])
                x_t, t = as_first_step(x_t, t, first, self.cfg.jdm_first_step_share, generator)
            if self.anchor is not None:
                x0 = self._anchored(x0, batch, lambda: self.anchor.jdm(x_t, t, imu_n, kp_n, keep))
            return mse_loss(net(x_t, t, imu_n, kp_n, keep), x0)
        with torch.no_grad():  # the PDM learns from the JDM's own estimates
            x_T = torch.randn((*imu_n.shape[:2], JOINT_DIM), generator=generator).to(imu_n.device)
            joints_n = self._sampled_joints(imu_n, kp_n, keep, x_T)
        x0 = m.norm_rot6d(batch.rot6d_root)
        x_t, t = noised(x0, self.abar, generator, int(self.sampler.timesteps[0]), self.cfg.first_step_share)
        target = x0
        if self.anchor is not None:
            target = self._anchored(x0, batch, lambda: self.anchor.pdm(x_t, t, joints_n, imu_n))
        return self._pdm_loss(net(x_t, t, joints_n, imu_n), target, batch)

    def _anchored(self, x0: Tensor, batch: WindowBatch, anchor_x0) -> Tensor:
        """The target ``x0`` (normalised) with the anchored windows' moved toward the anchor's
        prediction ``anchor_x0()`` (called without gradients, only when a window is anchored)."""
        on = batch.anchored
        if on is None or not bool(on.any()):
            return x0
        with torch.no_grad():
            pred = anchor_x0().to(x0.dtype)
        mixed = torch.lerp(x0, pred, self.cfg.anchor_share)
        return torch.where(on.to(x0.device)[:, None, None], mixed, x0)

    def _pdm_loss(self, pred_n: Tensor, target_n: Tensor, batch: WindowBatch) -> Tensor:
        """The PDM's loss of its normalised x0 prediction: the MSE to ``target_n``, plus
        ``pdm_fk_weight`` times the joint-position error against the true rotations."""
        loss = mse_loss(pred_n, target_n)
        if self.cfg.pdm_fk_weight:
            # In float32 even under bf16 autocast: the joints of nearly right poses differ by
            # millimetres, below bfloat16's resolution of a chain of rotations.
            with torch.autocast(pred_n.device.type, enabled=False):
                pred = self.model.denorm_rot6d(pred_n.float())
                term = fk_loss(pred, batch.rot6d_root.float(), self.fk_offsets)
            loss = loss + self.cfg.pdm_fk_weight * term
        return loss

    def _sampled_joints(self, imu_n: Tensor, kp_n: Tensor, keep: Tensor, x_T: Tensor) -> Tensor:
        """The model's JDM joints from ``x_T``, sampled as inference will sample them: with the
        config's guidance (windows whose condition is dropped unguided). Call under no_grad."""
        m, s = self.model, self.sampler.jdm
        m.jdm.eval()
        fn = jdm_denoiser(m, imu_n, kp_n, m.jdm.encode_keypoints(kp_n, keep), s.guidance, s.guided_at)
        return s.sample(fn, x_T.shape, x_T=x_T)

    def _distill_loss(self, stage: str, net: nn.Module, batch: WindowBatch, keep: Tensor,
                      generator: torch.Generator) -> Tensor:
        """MSE of the student's one pass to the teacher's sample from the same ``x_T``, in the
        student's normalised units (the teacher's sample is denormalised with its own stats)."""
        m, tm, ts = self.model, self.teacher, self.teacher_sampler
        imu_n, kp_n, imu_t = m.norm_imu(batch.imu), m.norm_kp(batch.kp), tm.norm_imu(batch.imu)
        t_one = torch.full((imu_n.shape[0],), int(self.sampler.timesteps[0]), device=imu_n.device)
        x_T = torch.randn((*imu_n.shape[:2], JOINT_DIM), generator=generator).to(imu_n.device)
        if stage == "jdm":
            with torch.no_grad():
                kp_t = tm.norm_kp(batch.kp)
                fn = jdm_denoiser(tm, imu_t, kp_t, tm.jdm.encode_keypoints(kp_t, keep),
                                  ts.jdm.guidance, ts.jdm.guided_at)
                target = m.norm_joints(tm.denorm_joints(ts.jdm.sample(fn, x_T.shape, x_T=x_T)))
                target = torch.lerp(target, m.norm_joints(batch.joints_root), self.cfg.distill_truth)
            return mse_loss(net(x_T, t_one, imu_n, kp_n, keep), target)
        with torch.no_grad():  # the student PDM learns from the joints its JDM samples
            joints_n = self._sampled_joints(imu_n, kp_n, keep, x_T)
            joints_t = tm.norm_joints(m.denorm_joints(joints_n))
            x_rot = torch.randn((*imu_n.shape[:2], ROT_DIM), generator=generator).to(imu_n.device)
            rot = ts.sample(lambda x, t: tm.pdm(x, t, joints_t, imu_t), x_rot.shape, x_T=x_rot)
            target = m.norm_rot6d(tm.denorm_rot6d(rot))
            target = torch.lerp(target, m.norm_rot6d(batch.rot6d_root), self.cfg.distill_truth)
        return self._pdm_loss(net(x_rot, t_one, joints_n, imu_n), target, batch)

    def save(self, path: Path) -> None:
        save_checkpoint(self.model, path, overwrite=True)


class Trainer(Engine):
    """DiffCap trained by the engine: ``Trainer(cfg).run()``; ``rank`` 0 writes the run folder."""

    def __init__(self, cfg: TrainConfig, data: ShardDataset | None = None):
        self.cfg = cfg
        super().__init__(cfg.loop(), DiffCapMethod(cfg), asdict(cfg), data=data, resume=cfg.resume)


def _frozen(path: str, device: torch.device) -> TwoStageModel:
    """A checkpoint that gives targets (a teacher, an anchor): in eval mode, no gradients."""
    return load_checkpoint(checkpoint_dir(path), device).eval().requires_grad_(False)


#: The normalisation buffers of a model's inputs and outputs (``Normalizer``); the JDM reads
#: the first six (IMU, keypoints, joints).
_STATS = ("imu_mean", "imu_std", "kp_mean", "kp_std", "joints_mean", "joints_std", "rot6d_mean", "rot6d_std")
_JDM_STATS = _STATS[:6]


def _same_stats(a: TwoStageModel, b: TwoStageModel, keys: tuple[str, ...] = _STATS) -> bool:
    """Whether two models normalise these inputs and outputs alike (the statistics buffers)."""
    return all(torch.equal(getattr(a, k), getattr(b, k).to(getattr(a, k).device)) for k in keys)


def _same_jdm(a: TwoStageModel, b: TwoStageModel) -> bool:
    """Whether two models' JDMs sample alike: the same weights and the same normalisation of
    their inputs and output (IMU, keypoints, joints: the statistics are buffers outside the
    JDM's own state)."""
    sa, sb = a.jdm.state_dict(), b.jdm.state_dict()
    if sa.keys() != sb.keys() or not all(torch.equal(sa[k], sb[k].to(sa[k].device)) for k in sa):
        return False
    return _same_stats(a, b, _JDM_STATS)
