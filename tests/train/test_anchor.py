"""``TrainConfig.anchor``: a fine-tune's target moved toward the anchor's own prediction on the
anchored windows (learning without forgetting), the truth elsewhere."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch
from tests.train.test_distill import _record_targets, _teacher
from tests.train.test_train import write_walk_shards

from diffcap.errors import InputError
from diffcap.models.checkpoint import load_checkpoint, save_checkpoint
from diffcap.models.two_stage import TwoStageModel
from diffcap.train.dataset import ShardDataset
from diffcap.train.loop import TrainConfig, Trainer


def test_the_dataset_marks_the_windows_of_the_anchored_shards(tmp_path):
    write_walk_shards(tmp_path, range(3), seconds=1.5)
    g = torch.Generator().manual_seed(0)
    assert ShardDataset(tmp_path).sample(8, g).anchored is None
    every = ShardDataset(tmp_path, anchor="").sample(8, g).anchored
    assert every.dtype == torch.bool and bool(every.all())
    data = ShardDataset(tmp_path, anchor="walk_01")
    b = data.sample(256, torch.Generator().manual_seed(1))
    # each window's frames come from one shard: its first frame's shard is the window's
    n = data.frames // 3  # three shards of equal length, in name order
    first = data.starts[torch.randint(len(data.starts), (256,), generator=torch.Generator().manual_seed(1))]
    torch.testing.assert_close(b.anchored, (first >= n) & (first < 2 * n))
    assert 0 < int(b.anchored.sum()) < 256


@pytest.mark.parametrize("stage", ["jdm", "pdm"])
def test_the_anchored_target_is_the_truth_moved_toward_the_anchor(tmp_path, monkeypatch, stage):
    """At share 0 the target is the truth, halfway it lies midway between the truth and the
    anchor's prediction (same seed: the same batch, noise and input)."""
    torch.set_num_threads(1)
    write_walk_shards(tmp_path / "shards", range(1), seconds=1.5)
    anchor = _teacher(tmp_path / "anchor", tmp_path / "shards")
    targets = _record_targets(monkeypatch)
    got = {}
    steps = {"jdm_steps": 1, "pdm_steps": 0} if stage == "jdm" else {"jdm_steps": 0, "pdm_steps": 1}
    for name, extra in {"none": {}, "a0": {"anchor_share": 0.0}, "a5": {"anchor_share": 0.5},
                        "a1": {"anchor_share": 1.0}}.items():
        targets.clear()
        kw = {"anchor": str(anchor), **extra} if name != "none" else {}
        cfg = TrainConfig(shards=str(tmp_path / "shards"), out=str(tmp_path / name), init=str(anchor),
                          batch=4, save_every=1000, device="cpu", threads=1, seed=0, **steps, **kw)
        Trainer(cfg).run()
        got[name] = targets[0]
    torch.testing.assert_close(got["a0"], got["none"])
    assert not torch.allclose(got["a1"], got["none"])
    torch.testing.assert_close(got["a5"], (got["none"] + got["a1"]) / 2)


@pytest.mark.parametrize("stage", ["jdm", "pdm"])
def test_only_the_named_windows_are_anchored_on_the_students_input(tmp_path, monkeypatch, stage):
    """Two shards, one named: its rows of the target are the anchor's prediction, the other
    shard's the truth (both kinds in the batch); the anchor is asked on exactly the student's
    noised input, level and condition mask (also where the JDM's first step is trained)."""
    import diffcap.train.loop as loop
    from diffcap.models.denoiser import JointDiffusionModel, PoseDiffusionModel

    torch.set_num_threads(1)
    write_walk_shards(tmp_path / "shards", range(2), seconds=1.5)
    anchor = _teacher(tmp_path / "anchor", tmp_path / "shards")
    targets = _record_targets(monkeypatch)
    flags = []
    real = loop.DiffCapMethod._anchored
    monkeypatch.setattr(loop.DiffCapMethod, "_anchored",
                        lambda self, x0, batch, fn: flags.append(batch.anchored) or real(self, x0, batch, fn))
    net = JointDiffusionModel if stage == "jdm" else PoseDiffusionModel
    calls = []
    forward = net.forward
    monkeypatch.setattr(net, "forward",
                        lambda self, *a, **k: calls.append((self, a)) or forward(self, *a, **k))
    steps = {"jdm_steps": 1, "pdm_steps": 0, "jdm_first_step_share": 0.5} if stage == "jdm" else {
        "jdm_steps": 0, "pdm_steps": 1}
    got = {}
    for name, kw in {"none": {}, "named": {"anchor": str(anchor), "anchor_windows": "walk_01"},
                     "all": {"anchor": str(anchor)}}.items():
        targets.clear(), flags.clear(), calls.clear()
        Trainer(TrainConfig(shards=str(tmp_path / "shards"), out=str(tmp_path / name), init=str(anchor),
                            batch=16, save_every=1000, device="cpu", threads=1, seed=0, **steps, **kw)).run()
        got[name] = (targets[0], flags[0] if flags else None, list(calls))
    on = got["named"][1]
    assert on is not None and 0 < int(on.sum()) < len(on)
    named = got["named"][0]
    torch.testing.assert_close(named[~on], got["none"][0][~on])
    torch.testing.assert_close(named[on], got["all"][0][on])
    assert not torch.allclose(named[on], got["none"][0][on])
    passes = got["all"][2]  # the student trains (its dropout on), the anchor is in eval mode
    student = [c for c in passes if c[0].training][-1]
    teacher = [c for c in passes if not c[0].training][-1]
    assert student[0] is not teacher[0]
    for a, b in zip(student[1], teacher[1], strict=True):
        torch.testing.assert_close(a, b)


def test_an_anchor_is_refused_where_its_target_cannot_mean_anything(tmp_path):
    with pytest.raises(ValueError, match="apply with anchor only"):
        TrainConfig(shards="s", out="o", anchor_windows="^dataset-2")
    with pytest.raises(ValueError, match="apply with anchor only"):
        TrainConfig(shards="s", out="o", anchor_share=0.5)
    with pytest.raises(ValueError, match="pdm_fk_weight"):
        TrainConfig(shards="s", out="o", anchor="a", pdm_fk_weight=1.0)
    with pytest.raises(ValueError, match="give one"):
        TrainConfig(shards="s", out="o", anchor="a", distill="t")
    with pytest.raises(ValueError, match="canonical"):
        TrainConfig(shards="s", out="o", anchor="a", jdm_target="canonical")
    with pytest.raises(ValueError, match="anchor_share must be in"):
        TrainConfig(shards="s", out="o", anchor="a", anchor_share=1.5)
    with pytest.raises(ValueError, match="not a regular expression"):
        TrainConfig(shards="s", out="o", anchor="a", anchor_windows="(")
    # an anchor normalised otherwise than the run's model predicts in other units: refused, named
    torch.set_num_threads(1)
    write_walk_shards(tmp_path / "shards", range(1), seconds=1.5)
    anchor = _teacher(tmp_path / "anchor", tmp_path / "shards")
    m = load_checkpoint(anchor)
    stats = m.config.stats
    other = TwoStageModel(replace(m.config, stats=replace(stats, rot6d_std=stats.rot6d_std * 2)))
    other.load_state_dict(m.state_dict())
    save_checkpoint(other, tmp_path / "other")
    with pytest.raises(InputError, match="normalises") as e:
        Trainer(TrainConfig(shards=str(tmp_path / "shards"), out=str(tmp_path / "run"), init=str(anchor),
                            anchor=str(tmp_path / "other"), jdm_steps=1, pdm_steps=0, batch=4,
                            device="cpu", threads=1)).run()
    assert str(tmp_path / "other") in str(e.value.where)
    # a pattern that names no shard would train the paper's loss: refused before any step
    with pytest.raises(InputError, match="no training window is anchored"):
        Trainer(TrainConfig(shards=str(tmp_path / "shards"), out=str(tmp_path / "run2"), init=str(anchor),
                            anchor=str(anchor), anchor_windows="^nothing", jdm_steps=1, pdm_steps=0, batch=4,
                            device="cpu", threads=1)).run()
