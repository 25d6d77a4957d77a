"""The training engine with a toy two-stage method: per-stage logs, checkpoints, resume."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from torch import nn
from torch.nn.functional import mse_loss

from diffcap.train.dataset import WindowBatch
from diffcap.train.engine import Engine, LoopConfig, Method, Stage


class _Windows:
    """Random raw windows in place of a ShardDataset (only ``sample`` is used)."""

    def sample(self, batch: int, generator: torch.Generator) -> WindowBatch:
        def r(*shape: int) -> torch.Tensor:
            return torch.randn((batch, 4, *shape), generator=generator)

        return WindowBatch(r(72), r(33, 3), r(23, 3), r(24, 6))


class _TwoLinears(Method):
    """Stage ``a`` then stage ``b``, each a linear map from the IMU features to the joints."""

    def __init__(self, steps: tuple[int, int]):
        self.steps = steps
        self.losses: list[float] = []
        self.saved_after: list[int] = []  # steps of this run done at each save

    def dataset(self):
        raise AssertionError("the tests hand the engine its windows")

    def build(self, data, device, resume):
        torch.manual_seed(0)
        self.model = nn.ModuleDict({"a": nn.Linear(72, 69), "b": nn.Linear(72, 69)}).to(device)
        if resume is not None:
            self.model.load_state_dict(torch.load(resume / "weights.pt", weights_only=True))
        return self.model

    def stages(self):
        return (Stage("a", self.steps[0], self.model["a"]), Stage("b", self.steps[1], self.model["b"]))

    def loss(self, stage, net, batch, generator):
        loss = mse_loss(net(batch.imu), batch.joints_root.flatten(-2))
        self.losses.append(loss.item())
        return loss

    def save(self, path: Path) -> None:
        path.mkdir(parents=True, exist_ok=True)
        torch.save(self.model.state_dict(), path / "weights.pt")
        self.saved_after.append(len(self.losses))


def _engine(out: Path, steps: tuple[int, int], resume: bool = True, **loop) -> Engine:
    cfg = LoopConfig(out=str(out), batch=2, lr=1e-2, device="cpu", **loop)
    return Engine(cfg, _TwoLinears(steps), {"toy": True}, data=_Windows(), resume=resume)


def _log(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "loss.jsonl").read_text().splitlines()]


def test_a_logged_mean_never_mixes_two_stages(tmp_path):
    engine = _engine(tmp_path, (3, 2), log_every=2)
    history = engine.run()
    losses = engine.method.losses
    logs = _log(tmp_path)
    assert [(r["step"], r["stage"]) for r in logs] == [(2, "a"), (3, "a"), (5, "b")]
    expected = [sum(losses[:2]) / 2, losses[2], sum(losses[3:]) / 2]
    assert [r["loss"] for r in logs] == pytest.approx(expected)
    assert history == {"a": pytest.approx(expected[:2]), "b": pytest.approx(expected[2:])}
    assert json.loads((tmp_path / "train_config.json").read_text()) == {"toy": True}


@pytest.mark.parametrize(("save_every", "saves"), [(2, [2, 3, 4, 5]), (100, [3, 5])])
def test_checkpoints_every_save_every_steps_at_each_stage_end_and_at_the_end(tmp_path, save_every, saves):
    engine = _engine(tmp_path, (3, 2), save_every=save_every)
    engine.run()
    assert engine.method.saved_after == saves
    assert torch.load(tmp_path / "train_state.pt", weights_only=True)["step"] == 5


def test_resume_skips_finished_stages_and_restores_the_optimisers(tmp_path):
    first = _engine(tmp_path, (3, 0))
    first.run()
    after_a = {k: v.clone() for k, v in first.model.state_dict().items()}

    again = _engine(tmp_path, (3, 2))
    assert again.step == 3 and torch.equal(again.model["a"].weight, after_a["a.weight"])
    again.run()
    assert len(again.method.losses) == 2  # stage b only
    state = again.model.state_dict()
    assert torch.equal(state["a.weight"], after_a["a.weight"])
    assert not torch.equal(state["b.weight"], after_a["b.weight"])
    saved = torch.load(tmp_path / "train_state.pt", weights_only=True)
    assert saved["step"] == 5
    assert int(saved["opt_a"]["state"][0]["step"]) == 3 and int(saved["opt_b"]["state"][0]["step"]) == 2
    assert [r["step"] for r in _log(tmp_path)] == [3, 5]

    fresh = _engine(tmp_path, (3, 2), resume=False)
    assert fresh.step == 0
    fresh.run()
    assert len(fresh.method.losses) == 5
    assert torch.load(tmp_path / "train_state.pt", weights_only=True)["step"] == 5


def test_the_log_holds_each_step_once_after_a_cut_run_is_resumed(tmp_path):
    """A run cut after its last save has logged steps it will train again: resumed, those lines
    (and a line cut mid-write) are dropped, so the log holds each step once; a fresh run
    (``resume=False``) starts the log afresh."""
    _engine(tmp_path, (2, 0), log_every=1).run()  # saved at step 2
    with open(tmp_path / "loss.jsonl", "a") as f:  # what the cut run logged after it
        f.write(json.dumps({"step": 3, "stage": "a", "loss": 9.0}) + "\n" + '{"step": 4, "sta')
    _engine(tmp_path, (4, 0), log_every=1).run()
    logs = _log(tmp_path)
    assert [r["step"] for r in logs] == [1, 2, 3, 4] and logs[2]["loss"] != 9.0
    _engine(tmp_path, (1, 0), log_every=1, resume=False).run()
    assert [r["step"] for r in _log(tmp_path)] == [1]


def test_a_resumed_run_trains_at_the_lr_it_is_given_now(tmp_path):
    """AdamW's saved state carries its lr; a resume with another ``--lr`` (e.g. a later stage at a
    lower rate) must use the new one, with the moments kept."""
    _engine(tmp_path, (3, 0)).run()
    cfg = LoopConfig(out=str(tmp_path), batch=2, lr=1e-3, weight_decay=0.5, device="cpu")
    again = Engine(cfg, _TwoLinears((3, 2)), {"toy": True}, data=_Windows())
    for opt in again.opts.values():
        assert [(g["lr"], g["weight_decay"]) for g in opt.param_groups] == [(1e-3, 0.5)]
    assert int(again.opts["a"].state_dict()["state"][0]["step"]) == 3


class _Recorded(_TwoLinears):
    """Records each stage's weight before every step; ``crash_at``: raise at that loss call."""

    def __init__(self, steps, crash_at: int | None = None):
        super().__init__(steps)
        self.seen: dict[str, list[torch.Tensor]] = {"a": [], "b": []}
        self.crash_at = crash_at

    def loss(self, stage, net, batch, generator):
        if self.crash_at is not None and len(self.losses) == self.crash_at:
            raise KeyboardInterrupt("the session ended")
        self.seen[stage].append(net.weight.detach().clone())
        return super().loss(stage, net, batch, generator)


def _fold(weights: list[torch.Tensor], decay: float) -> torch.Tensor:
    e = weights[0]
    for w in weights[1:]:
        e = decay * e + (1 - decay) * w
    return e


def test_ema_checkpoints_hold_the_average_of_the_raw_trajectory(tmp_path):
    """``ema``: the raw weights move exactly as without it (the stages are separate modules);
    the checkpoint holds, per stage, the average of the weights after every step, starting from
    the initial ones."""
    decay = 0.6
    raw_run = _Recorded((3, 2))
    Engine(LoopConfig(out=str(tmp_path / "raw"), batch=2, lr=1e-2, device="cpu"), raw_run, {},
           data=_Windows()).run()
    final = raw_run.model.state_dict()
    ema_run = _Recorded((3, 2))
    Engine(LoopConfig(out=str(tmp_path / "ema"), batch=2, lr=1e-2, device="cpu", ema=decay), ema_run, {},
           data=_Windows()).run()
    for name in "ab":
        assert all(torch.equal(x, y) for x, y in zip(raw_run.seen[name], ema_run.seen[name], strict=True))
    saved = torch.load(tmp_path / "ema" / "checkpoint" / "weights.pt", weights_only=True)
    for name in "ab":
        want = _fold([*raw_run.seen[name], final[f"{name}.weight"]], decay)
        torch.testing.assert_close(saved[f"{name}.weight"], want)
        assert not torch.allclose(saved[f"{name}.weight"], final[f"{name}.weight"])
    with pytest.raises(ValueError, match="ema must be in"):
        LoopConfig(out=str(tmp_path), ema=1.0)


def test_a_run_with_ema_resumes_from_its_raw_weights_and_its_average(tmp_path):
    """Cut mid-stage (the last save at step 2 of stage a's 4): the checkpoint holds the average,
    ``train_state.pt`` the raw weights; the resumed engine trains the raw ones on and keeps
    averaging from the saved average."""
    cfg = LoopConfig(out=str(tmp_path), batch=2, lr=1e-2, device="cpu", ema=0.5, save_every=1)
    with pytest.raises(KeyboardInterrupt):
        Engine(cfg, _Recorded((4, 0), crash_at=2), {}, data=_Windows()).run()
    state = torch.load(tmp_path / "train_state.pt", weights_only=True)
    saved = torch.load(tmp_path / "checkpoint" / "weights.pt", weights_only=True)
    assert state["step"] == 2
    again = Engine(cfg, _Recorded((4, 0)), {}, data=_Windows())
    raw_a = state["raw_a"][0]
    assert not torch.allclose(raw_a, saved["a.weight"])
    assert torch.equal(again.model["a"].weight, raw_a)
    assert torch.equal(again.ema["a"][0], saved["a.weight"])
    again.run()
    assert len(again.method.losses) == 2
    # The stage ended: it goes on as its average, which the checkpoint holds.
    final = torch.load(tmp_path / "checkpoint" / "weights.pt", weights_only=True)
    assert torch.equal(again.model["a"].weight, final["a.weight"])


def test_a_foreign_training_state_is_refused_unrun(tmp_path):
    """A ``train_state.pt`` that would run code when unpickled: refused by ``weights_only``,
    reported as one InputError naming the file; the code never ran."""
    import os
    import pickle

    from diffcap.errors import InputError

    class Boom:
        def __reduce__(self):
            return (os.system, (f"touch {tmp_path / 'pwned'}",))

    out = tmp_path / "run"
    out.mkdir()
    (out / "train_state.pt").write_bytes(pickle.dumps({"step": Boom()}))
    with pytest.raises(InputError, match=r"train_state\.pt: not a training state of this code"):
        _engine(out, (2, 2)).run()
    assert not (tmp_path / "pwned").exists()


class _DrawnWindows(_Windows):
    """Records every batch's IMU windows."""

    def __init__(self):
        self.drawn: list[torch.Tensor] = []

    def sample(self, batch, generator):
        b = super().sample(batch, generator)
        self.drawn.append(b.imu.clone())
        return b


class _Dropped(_Recorded):
    """The loss through dropout, whose masks come from torch's global generator."""

    def loss(self, stage, net, batch, generator):
        x = torch.nn.functional.dropout(batch.imu, 0.5, training=True)
        return super().loss(stage, net, replace(batch, imu=x), generator)


def test_a_cut_and_resumed_run_draws_what_an_uncut_run_draws(tmp_path):
    """The batch generator's and dropout's states are saved with the step: cut at step 3 of 6
    and resumed, the run sees the same windows and masks and ends with the same weights as one
    never cut (it used to start both afresh and train its first batches again)."""
    def cfg(out):
        return LoopConfig(out=str(out), batch=2, lr=1e-2, device="cpu", save_every=1)

    whole_data = _DrawnWindows()
    whole = Engine(cfg(tmp_path / "whole"), _Dropped((4, 2)), {}, data=whole_data)
    whole.run()
    with pytest.raises(KeyboardInterrupt):
        Engine(cfg(tmp_path / "cut"), _Dropped((4, 2), crash_at=3), {}, data=_Windows()).run()
    again = Engine(cfg(tmp_path / "cut"), _Dropped((4, 2)), {}, data=_Windows())
    again.run()
    assert again.method.losses == whole.method.losses[3:]
    for name in ("a", "b"):
        assert torch.equal(again.model[name].weight, whole.model[name].weight)
    # a state without the generators' (written before they were saved) reseeds from the step:
    # the resumed run does not draw the first batches again
    state = torch.load(tmp_path / "whole" / "train_state.pt", weights_only=True)
    state["step"] = 3
    del state["rng"], state["rng_torch"]
    torch.save(state, tmp_path / "cut" / "train_state.pt")
    old_data = _DrawnWindows()
    Engine(cfg(tmp_path / "cut"), _Dropped((4, 2)), {}, data=old_data).run()
    assert len(old_data.drawn) == 3
    assert not any(torch.equal(old_data.drawn[0], first) for first in whole_data.drawn[:4])


def test_the_cosine_schedule_falls_from_lr_to_zero_along_each_stage():
    cosine = LoopConfig(out="x", lr=1e-2, lr_schedule="cosine")
    assert [cosine.stage_lr(k, 4) for k in range(5)] == pytest.approx(
        [1e-2, 1e-2 * (1 + 2**-0.5) / 2, 5e-3, 1e-2 * (1 - 2**-0.5) / 2, 0.0])
    assert LoopConfig(out="x", lr=1e-2).stage_lr(3, 4) == 1e-2
    with pytest.raises(ValueError, match="lr_schedule"):
        LoopConfig(out="x", lr_schedule="linear")


class _SeesLr(_TwoLinears):
    """Records the learning rate each step trains at (the engine sets it before the loss)."""

    engine: Engine

    def __init__(self, steps, crash_at: int | None = None):
        super().__init__(steps)
        self.lrs: list[tuple[str, float]] = []
        self.crash_at = crash_at

    def loss(self, stage, net, batch, generator):
        if self.crash_at is not None and len(self.losses) == self.crash_at:
            raise KeyboardInterrupt("the session ended")
        self.lrs.append((stage, self.engine.opts[stage].param_groups[0]["lr"]))
        return super().loss(stage, net, batch, generator)


def _seeing(out: Path, steps, crash_at=None) -> Engine:
    cfg = LoopConfig(out=str(out), batch=2, lr=1e-2, device="cpu", save_every=1, lr_schedule="cosine")
    method = _SeesLr(steps, crash_at)
    engine = Engine(cfg, method, {}, data=_Windows())
    method.engine = engine
    return engine


def test_each_stage_trains_along_its_own_cosine_and_a_resume_goes_on_along_it(tmp_path):
    whole = _seeing(tmp_path / "whole", (4, 2))
    whole.run()
    c = whole.loop_config
    assert whole.method.lrs == [("a", pytest.approx(c.stage_lr(k, 4))) for k in range(4)] + [
        ("b", pytest.approx(c.stage_lr(k, 2))) for k in range(2)]
    assert whole.method.lrs[4][1] == pytest.approx(1e-2)  # the PDM-like stage starts at the peak again
    with pytest.raises(KeyboardInterrupt):
        _seeing(tmp_path / "cut", (4, 2), crash_at=3).run()
    again = _seeing(tmp_path / "cut", (4, 2))
    again.run()
    assert again.method.lrs == whole.method.lrs[3:]
    for name in ("a", "b"):
        assert torch.equal(again.model[name].weight, whole.model[name].weight)


def test_the_schedule_reaches_the_engine_and_is_refused_for_a_baseline(tmp_path):
    from diffcap.errors import InputError
    from diffcap.train.loop import TrainConfig
    from diffcap.train.runs import MethodChoice, train_run

    cfg = TrainConfig(shards=str(tmp_path), out=str(tmp_path / "run"), lr=3e-4, lr_schedule="cosine")
    assert cfg.loop().lr_schedule == "cosine" and cfg.loop().stage_lr(5, 10) == pytest.approx(1.5e-4)
    with pytest.raises(InputError, match="--lr-schedule.*applies to --method diffcap only"):
        train_run(cfg, MethodChoice("imu-only"))
    budget = TrainConfig(shards=str(tmp_path), out=str(tmp_path / "run"), stage_minutes=5.0)
    assert budget.loop().stage_minutes == 5.0
    with pytest.raises(InputError, match="--stage-minutes.*applies to --method diffcap only"):
        train_run(budget, MethodChoice("imu-only"))


class _Clock:
    """``time.perf_counter`` for the engine: each reading a second after the last."""

    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        self.now += 1.0
        return self.now


def test_a_stage_out_of_minutes_ends_there_and_the_next_begins(tmp_path, monkeypatch):
    """``stage_minutes``: each stage stops at the step where its wall clock passes the budget
    (here a fake clock: every reading one second on), logged as a cut, saved as at its last step;
    the step counter moves on to the stage's end, so the next stage and a resume go on from there."""
    import diffcap.train.engine as engine_module

    monkeypatch.setattr(engine_module.time, "perf_counter", _Clock())
    engine = _engine(tmp_path, (50, 40), stage_minutes=6 / 60)  # 6 s a stage
    engine.run()
    losses, logs = engine.method.losses, _log(tmp_path)
    assert 0 < len(losses) < 20  # both stages cut long before their 50 / 40 steps
    cuts = [r for r in logs if r.get("cut")]
    assert [r["stage"] for r in cuts] == ["a", "b"] and cuts[0]["step"] < 50 < cuts[1]["step"] < 90
    assert len(losses) == cuts[0]["step"] + cuts[1]["step"] - 50  # b's steps counted from a's end
    assert [r["stage_steps"] for r in cuts] == [cuts[0]["step"], cuts[1]["step"] - 50]
    assert torch.load(tmp_path / "train_state.pt", weights_only=True)["step"] == 90
    assert engine.method.saved_after == [cuts[0]["step"], len(losses)]  # a's cut end and the last
    again = _engine(tmp_path, (50, 40), stage_minutes=6 / 60)
    assert again.step == 90
    again.run()
    assert again.method.losses == []  # nothing left: both stages are done


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf")])
def test_a_stage_budget_must_be_a_finite_number_of_minutes(tmp_path, bad):
    with pytest.raises(ValueError, match="stage_minutes"):
        LoopConfig(out=str(tmp_path), stage_minutes=bad)


class _DtypeSpy(_TwoLinears):
    """Records the dtype each stage's network answers in."""

    def loss(self, stage, net, batch, generator):
        out = net(batch.imu)
        self.dtypes = getattr(self, "dtypes", set()) | {out.dtype}
        return mse_loss(out.float(), batch.joints_root.flatten(-2))


@pytest.mark.parametrize("precision, passes", [("fp32", torch.float32), ("bf16", torch.bfloat16)])
def test_bf16_runs_the_passes_in_bfloat16_and_keeps_the_weights_in_float32(tmp_path, precision, passes):
    cfg = LoopConfig(out=str(tmp_path), batch=8, lr=1e-2, device="cpu", precision=precision, log_every=5)
    engine = Engine(cfg, _DtypeSpy((30, 30)), {"toy": True}, data=_Windows())
    engine.run()
    assert engine.method.dtypes == {passes}
    for name in ("a", "b"):
        assert engine.model[name].weight.dtype == torch.float32  # the weights, their average, the optimiser
    logged = [r["loss"] for r in _log(tmp_path) if r["stage"] == "a"]
    assert len(logged) == 6 and logged[-1] < logged[0], logged  # it trains in either precision


def test_an_unknown_precision_is_refused(tmp_path):
    with pytest.raises(ValueError, match="precision must be one of"):
        LoopConfig(out=str(tmp_path), precision="fp16")
