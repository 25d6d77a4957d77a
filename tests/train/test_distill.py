"""``TrainConfig.distill``: one pass of each network trained to give the teacher's sample."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
import torch
from tests.train.test_train import write_walk_shards

from diffcap.diffusion.ddim import DdimSampler
from diffcap.models.checkpoint import load_checkpoint, save_checkpoint
from diffcap.models.config import JOINT_DIM, ModelConfig
from diffcap.models.two_stage import TwoStageModel, jdm_denoiser
from diffcap.train.dataset import ShardDataset
from diffcap.train.loop import TrainConfig, Trainer


def _teacher(folder: Path, shards: Path) -> Path:
    """A tiny random-weight teacher sampling with 2 guided-then-plain JDM steps and 2 PDM steps."""
    torch.manual_seed(3)
    cfg = ModelConfig.from_preset("tiny", stats=ShardDataset(str(shards)).stats())
    sampler = replace(cfg.sampler, num_steps=2, spacing="trailing", guidance=3.0, guided_steps=1,
                      jdm_ddim_steps=2, jdm_spacing="official")
    model = TwoStageModel(replace(cfg, sampler=sampler)).eval()
    save_checkpoint(model, folder)
    return folder


def _record_targets(monkeypatch) -> list:
    """The targets of every loss the training loop computes, in order."""
    import diffcap.train.loop as loop

    targets = []
    real_mse = loop.mse_loss
    monkeypatch.setattr(loop, "mse_loss",
                        lambda pred, target: targets.append(target) or real_mse(pred, target))
    return targets


def _gap_to_teacher(student: TwoStageModel, teacher: TwoStageModel,
                    data: ShardDataset) -> tuple[float, float]:
    """RMS (normalised units) of the student's one pass from the teacher's sample, JDM and PDM,
    on a fixed batch and noise, every window's condition kept."""
    g = torch.Generator().manual_seed(99)
    b = data.sample(16, g)
    keep = torch.ones(16, dtype=torch.bool)
    x_T = torch.randn((*b.imu.shape[:2], JOINT_DIM), generator=g)
    ts = DdimSampler.from_config(teacher.config.sampler)
    with torch.no_grad():
        imu, kp = teacher.norm_imu(b.imu), teacher.norm_kp(b.kp)
        fn = jdm_denoiser(teacher, imu, kp, teacher.jdm.encode_keypoints(kp, keep), ts.jdm.guidance,
                          ts.jdm.guided_at)
        joints_t = ts.jdm.sample(fn, x_T.shape, x_T=x_T)
        t999 = torch.full((16,), 999)
        joints_s = student.eval().jdm(x_T, t999, imu, kp, keep)
        x_rot = torch.randn((*b.imu.shape[:2], 144), generator=g)
        rot_t = ts.sample(lambda x, t: teacher.pdm(x, t, joints_t, imu), x_rot.shape, x_T=x_rot)
        rot_s = student.pdm(x_rot, t999, joints_t, imu)
    rms = lambda a, c: float((a - c).pow(2).mean().sqrt())  # noqa: E731
    return rms(joints_s, joints_t), rms(rot_s, rot_t)


def test_distill_takes_no_sampler_settings_and_no_settings_it_cannot_honour(tmp_path):
    for extra in ({"steps": 2}, {"guidance": 3.0}, {"jdm_spacing": "official"}, {"first_step_share": 0.5}):
        with pytest.raises(ValueError, match="distill trains the one-pass sampler"):
            TrainConfig(shards="s", out="o", distill="teacher", **extra)
    with pytest.raises(ValueError, match="pdm_steps >= 1"):
        TrainConfig(shards="s", out="o", distill="teacher", pdm_steps=0)
    with pytest.raises(ValueError, match="this run's own output folder"):
        TrainConfig(shards="s", out=str(tmp_path), distill=str(tmp_path / "checkpoint"))


def test_the_targets_are_the_teachers_sample_in_the_students_units(tmp_path, monkeypatch):
    """A student normalised otherwise than its teacher (``init_stats="data"`` on other shards)
    learns the same joints in metres: the teacher's sample, renormalised with its stats."""
    torch.set_num_threads(1)
    write_walk_shards(tmp_path / "a", range(2), seconds=2.0)
    write_walk_shards(tmp_path / "b", range(5, 7), seconds=2.0)
    teacher_dir = _teacher(tmp_path / "teacher", tmp_path / "a")
    targets = _record_targets(monkeypatch)
    metres = {}
    for how in ("checkpoint", "data"):
        targets.clear()
        cfg = TrainConfig(shards=str(tmp_path / "b"), out=str(tmp_path / how), distill=str(teacher_dir),
                          init_stats=how, jdm_steps=1, pdm_steps=1, batch=4, save_every=1000, device="cpu",
                          threads=1, seed=0)
        trainer = Trainer(cfg)
        student = trainer.model
        stats_before = student.joints_mean.clone()
        trainer.run()
        metres[how] = (student.denorm_joints(targets[0]), stats_before)
    (a, stats_a), (b, stats_b) = metres["checkpoint"], metres["data"]
    assert not torch.allclose(stats_a, stats_b)  # the two students are normalised otherwise
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_the_student_learns_the_teachers_sample_in_one_pass_each(tmp_path, monkeypatch):
    torch.set_num_threads(1)
    write_walk_shards(tmp_path / "shards", range(3), seconds=3.0)
    data = ShardDataset(str(tmp_path / "shards"))
    teacher_dir = _teacher(tmp_path / "teacher", tmp_path / "shards")
    teacher = load_checkpoint(teacher_dir)
    before = _gap_to_teacher(load_checkpoint(teacher_dir), teacher, data)

    import diffcap.train.loop as loop

    passes = []
    real = loop.jdm_denoiser

    def spy(*a):
        fn = real(*a)
        return lambda x_t, t: passes.append((int(t[0]), a[4])) or fn(x_t, t)

    monkeypatch.setattr(loop, "jdm_denoiser", spy)
    cfg = TrainConfig(shards=str(tmp_path / "shards"), out=str(tmp_path / "run"), distill=str(teacher_dir),
                      jdm_steps=60, pdm_steps=60, batch=16, lr=1e-3, save_every=1000, device="cpu",
                      threads=1, seed=0)
    Trainer(cfg, data=data).run()
    # The JDM stage samples the teacher as inference does (its guided step at 500, then 0); the
    # PDM stage the student's JDM, one plain pass at 999.
    assert passes == [(500, 3.0), (0, 3.0)] * 60 + [(999, 1.0)] * 60

    student = load_checkpoint(tmp_path / "run" / "checkpoint")
    s = student.config.sampler
    assert (s.num_steps, s.spacing, s.guidance, s.jdm_ddim_steps) == (1, "trailing", 1.0, None)
    assert DdimSampler.from_config(s).timesteps.tolist() == [999]
    after = _gap_to_teacher(student, teacher, data)
    assert after[0] < 0.5 * before[0], (before, after)
    assert after[1] < 0.5 * before[1], (before, after)


def test_with_no_jdm_steps_only_the_pdm_is_distilled(tmp_path, monkeypatch):
    """``jdm_steps`` 0: the JDM keeps its weights and the teacher's sampling (2 steps, the first
    guided); the PDM learns from joints sampled so and is saved to run one pass."""
    torch.set_num_threads(1)
    write_walk_shards(tmp_path / "shards", range(1), seconds=1.5)
    teacher_dir = _teacher(tmp_path / "teacher", tmp_path / "shards")
    import diffcap.train.loop as loop

    student_passes = []
    real = loop.jdm_denoiser

    def spy(model, *a):
        fn = real(model, *a)
        mine = model is not None and model is not spy.teacher
        return lambda x_t, t: (student_passes.append((int(t[0]), a[3])) if mine else None) or fn(x_t, t)

    spy.teacher = None
    orig_build = loop.DiffCapMethod.build

    def build(self, *a):
        model = orig_build(self, *a)
        spy.teacher = self.teacher
        return model

    teacher_pdm = []

    def build_and_watch(self, *a):
        model = build(self, *a)
        real_pdm = self.teacher.pdm.forward
        self.teacher.pdm.forward = lambda x, t, *r: teacher_pdm.append(int(t[0])) or real_pdm(x, t, *r)
        return model

    monkeypatch.setattr(loop, "jdm_denoiser", spy)
    monkeypatch.setattr(loop.DiffCapMethod, "build", build_and_watch)
    cfg = TrainConfig(shards=str(tmp_path / "shards"), out=str(tmp_path / "run"), distill=str(teacher_dir),
                      jdm_steps=0, pdm_steps=2, batch=4, save_every=1000, device="cpu", threads=1)
    Trainer(cfg).run()
    assert student_passes == [(500, 3.0), (0, 3.0)] * 2  # the student's JDM, sampled as the teacher's
    assert teacher_pdm == [999, 499] * 2  # the target: the teacher's two-step PDM sample
    student, teacher = load_checkpoint(tmp_path / "run" / "checkpoint"), load_checkpoint(teacher_dir)
    s = student.config.sampler
    assert (s.num_steps, s.spacing, s.jdm_ddim_steps, s.jdm_spacing, s.guidance, s.guided_steps) == \
        (1, "trailing", 2, "official", 3.0, 1)
    assert all(torch.equal(a, b) for a, b in zip(student.jdm.state_dict().values(),
                                                  teacher.jdm.state_dict().values(), strict=True))
    assert not all(torch.equal(a, b) for a, b in zip(student.pdm.state_dict().values(),
                                                      teacher.pdm.state_dict().values(), strict=True))


def test_distill_truth_mixes_the_truth_into_the_target(tmp_path, monkeypatch):
    """``distill_truth`` a: the target is ``(1 - a)`` the teacher's sample ``+ a`` the truth, so
    at 1 it is the truth itself and halfway it lies midway (same seed, same batch and noise)."""
    torch.set_num_threads(1)
    write_walk_shards(tmp_path / "shards", range(1), seconds=1.5)
    teacher_dir = _teacher(tmp_path / "teacher", tmp_path / "shards")
    targets = _record_targets(monkeypatch)
    got = {}
    for a in (0.0, 0.5, 1.0):
        targets.clear()
        cfg = TrainConfig(shards=str(tmp_path / "shards"), out=str(tmp_path / f"r{a}"),
                          distill=str(teacher_dir), distill_truth=a, jdm_steps=1, pdm_steps=1, batch=4,
                          save_every=1000, device="cpu", threads=1, seed=0)
        trainer = Trainer(cfg)
        first = trainer.data.sample(4, torch.Generator().manual_seed(0))
        truth = trainer.model.norm_joints(first.joints_root)
        trainer.run()
        got[a] = targets[0]
    torch.testing.assert_close(got[1.0], truth)  # the engine's first batch, drawn with seed 0
    torch.testing.assert_close(got[0.5], (got[0.0] + got[1.0]) / 2)
    assert not torch.allclose(got[0.0], got[1.0])
    with pytest.raises(ValueError, match="distill_truth applies with distill only"):
        TrainConfig(shards="s", out="o", distill_truth=0.5)
    with pytest.raises(ValueError, match="distill_truth must be in"):
        TrainConfig(shards="s", out="o", distill="t", distill_truth=1.5)


def test_a_pdm_student_continues_from_an_earlier_student_of_its_teacher_only(tmp_path):
    """``jdm_steps`` 0 with an ``init``: its PDM is where the run starts, and its JDM must be the
    teacher's (the PDM learns on joints the teacher's JDM samples); another JDM is refused
    before any step, naming the init."""
    from diffcap.errors import InputError

    torch.set_num_threads(1)
    write_walk_shards(tmp_path / "shards", range(1), seconds=1.5)
    teacher_dir = _teacher(tmp_path / "teacher", tmp_path / "shards")
    earlier = load_checkpoint(teacher_dir)
    with torch.no_grad():
        for p in earlier.pdm.parameters():
            p.add_(0.01)
    save_checkpoint(earlier, tmp_path / "earlier")
    base = dict(shards=str(tmp_path / "shards"), distill=str(teacher_dir), jdm_steps=0, pdm_steps=1,
                batch=4, save_every=1000, device="cpu", threads=1, lr=1e-12)
    Trainer(TrainConfig(out=str(tmp_path / "run"), init=str(tmp_path / "earlier"), **base)).run()
    student = load_checkpoint(tmp_path / "run" / "checkpoint")
    for a, b in zip(student.pdm.state_dict().values(), earlier.pdm.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=0)  # the earlier student's PDM, barely moved
    other = TwoStageModel(earlier.config)  # fresh weights: another JDM
    save_checkpoint(other, tmp_path / "other")
    with pytest.raises(InputError, match="this start's JDM") as e:
        Trainer(TrainConfig(out=str(tmp_path / "run2"), init=str(tmp_path / "other"), **base)).run()
    assert str(tmp_path / "other") in str(e.value.where)
    # The teacher's JDM weights on other statistics sample other joints: refused too.
    stats = earlier.config.stats
    shifted = replace(earlier.config, stats=replace(stats, joints_mean=stats.joints_mean + 0.01))
    renormed = TwoStageModel(shifted)
    renormed.load_state_dict(earlier.state_dict())
    save_checkpoint(renormed, tmp_path / "renormed")
    with pytest.raises(InputError, match="this start's JDM"):
        Trainer(TrainConfig(out=str(tmp_path / "run3"), init=str(tmp_path / "renormed"), **base)).run()
