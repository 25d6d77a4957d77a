"""``diffcap bench``: the busy-core option really keeps a core busy in another process, and the
realtime rows say what was measured (threads, busy work, its rate)."""

from __future__ import annotations

import os
import time

import pytest

from diffcap.errors import InputError
from diffcap.inference.bench import BenchSpec, BenchSweep, BusyCore, run_isolated


def test_busy_spin_runs_in_another_process_on_one_core_and_stops():
    with BusyCore("spin") as busy:
        pid = busy._proc.pid
        if hasattr(os, "sched_getaffinity"):
            assert len(os.sched_getaffinity(pid)) == 1  # pinned to one core
        time.sleep(1.0)
        fps = busy.fps()
    assert fps > 5  # loops of 100,000 additions a second: it computed
    assert not busy._proc.is_alive()  # and it is gone after the block

def test_busy_mediapipe_detects_frames():
    pytest.importorskip("mediapipe", reason='the video extra: pip install -e ".[video]"')
    with BusyCore("mediapipe") as busy:
        time.sleep(1.5)
        fps = busy.fps()
    assert fps > 2 and not busy._proc.is_alive()

def test_busy_rejects_unknown_work():
    with pytest.raises(ValueError, match="busy must be one of"):
        BusyCore("browser")

def test_an_offline_row_is_the_median_of_its_repeats(monkeypatch):
    """``bench offline`` times ``repeats`` captures after a warm-up and reports their median
    (and the extremes): one run of a one-second job on a shared machine is noise."""
    import diffcap.inference.bench as bench

    clock = iter([0.0, 1.0, 1.0, 4.0, 4.0, 4.5])  # captures of 1.0, 3.0 and 0.5 s
    monkeypatch.setattr(bench.time, "perf_counter", lambda: next(clock))
    row = bench.measure_offline(BenchSpec(model="tiny", stride=30, seconds=2.0, threads=1, repeats=3))
    assert (row["seconds"], row["seconds_min"], row["seconds_max"], row["repeats"]) == (1.0, 0.5, 3.0, 3)
    assert row["realtime_factor"] == round(row["frames"] / 1.0 / 60.0, 1)
    with pytest.raises(ValueError, match="repeats must be an integer >= 1"):
        BenchSpec(model="tiny", repeats=0)


def test_a_realtime_row_names_its_threads_and_busy_work():
    spec = BenchSpec(model="tiny", stride=10, seconds=2.0, threads=1, busy="spin")
    (row,) = run_isolated("realtime", [spec])
    assert row["busy"] == "spin" and row["busy_fps"] > 0 and row["threads"] == f"1:{row['windows']}"
    assert row["windows"] > 0 and row["realtime_factor"] > 0


def test_a_checkpoint_folder_is_benched_with_its_own_sampler(tmp_path):
    """``--preset FOLDER`` measures that checkpoint (a distilled one samples one pass each); a
    folder that is no checkpoint is one error naming it, raised in the measuring process and
    carried back to the caller (an InputError pickles)."""
    from dataclasses import replace

    import torch

    from diffcap.models.checkpoint import save_checkpoint
    from diffcap.models.config import ModelConfig
    from diffcap.models.two_stage import TwoStageModel

    cfg = ModelConfig.from_preset("tiny")
    cfg = replace(cfg, sampler=replace(cfg.sampler, num_steps=1, spacing="trailing", guidance=1.0))
    torch.manual_seed(0)
    save_checkpoint(TwoStageModel(cfg), tmp_path / "ckpt")
    spec = BenchSpec(model=str(tmp_path / "ckpt"), stride=30, seconds=2.0, threads=1, repeats=1)
    (row,) = run_isolated("offline", [spec])
    assert (row["preset"], row["steps"], row["timesteps"]) == (str(tmp_path / "ckpt"), 1, "999")
    with pytest.raises(InputError, match="not a checkpoint directory") as e:
        run_isolated("offline", [replace(spec, model=str(tmp_path / "none"))])
    assert e.value.where == str(tmp_path / "none")


def test_the_default_realtime_sweep_is_the_live_strides_and_one_paper_run():
    specs = BenchSweep("realtime").specs(BenchSpec("shipped"))
    assert [(s.model, s.stride, s.path) for s in specs] == [
        ("shipped", 5, "eager"), ("shipped", 5, "fast"), ("shipped", 5, "fast-int8"),
        ("shipped", 10, "eager"), ("shipped", 10, "fast"), ("shipped", 10, "fast-int8"),
        ("paper", 10, "eager")]


def test_the_thread_chooser_takes_the_faster_session_and_notices_a_change_of_load():
    from diffcap.inference.fast import ThreadChooser

    ch = ThreadChooser(2, probe_every=4)
    assert ch.fastest() is None  # nothing compared yet
    cost = [0.05, 0.04]  # seconds a window takes on session 0 (1 thread) and 1 (all cores)
    picks = []
    for k in range(80):
        if k == 40:
            cost = [0.05, 0.065]  # a core became busy: the spinning pair is now the slower
        i = ch.pick()
        picks.append(i)
        ch.report(i, cost[i])
    assert picks[:2] == [0, 1]  # each tried once first
    assert picks[10:40].count(1) >= 22  # idle: mostly all cores, probing one thread
    assert picks[50:80].count(0) >= 25  # busy: mostly one thread, within a few probes
    assert 0 < picks[50:80].count(1)  # and it keeps probing the other
    assert ch.fastest() == 0


def test_auto_threads_keep_two_sessions_with_the_same_output(model):
    pytest.importorskip("onnxruntime")
    import torch

    from diffcap.diffusion.ddim import DdimSampler
    from diffcap.inference.fast import OnnxWindowSampler

    fast = OnnxWindowSampler(model, DdimSampler.from_config(model.config.sampler), threads=0, cores=2)
    assert fast.threads == [1, 2]
    w = model.config.window
    g = torch.Generator().manual_seed(0)
    args = (torch.randn(1, w, 72, generator=g), torch.rand(1, w, 33, 3, generator=g), torch.ones(1),
            torch.randn(1, w, 69, generator=g), torch.randn(1, w, 144, generator=g))
    a, b = fast(*args), fast(*args)  # untried first: the 1-thread session, then the 2-thread one
    assert fast.chooser.runs == [1, 1] and fast.usage() == "1:1 2:1"
    assert torch.allclose(a[0], b[0], atol=1e-5) and torch.allclose(a[1], b[1], atol=1e-5)
    single = OnnxWindowSampler(model, DdimSampler.from_config(model.config.sampler), threads=1)
    assert single.threads == [1] and len(single.sessions) == 1


def test_offline_network_threads_follow_the_measured_speed_per_kind_of_call(monkeypatch):
    import torch

    import diffcap.inference.offline as off

    policy = off.NetworkThreads([2, 1])
    assert policy.between() == 1  # nothing compared yet: the work between calls on one thread
    seen, clock = [], [0.0]
    per_pass = {2: 0.004, 1: 0.001}  # a busy core: two threads now take four times as long

    def call():
        n = torch.get_num_threads()
        seen.append(n)
        clock[0] += per_pass[n]

    monkeypatch.setattr(off, "perf_counter", lambda: clock[0])
    with off.network_threads_of(policy):
        for _ in range(30):
            off.run_network(call, 1.0, "jdm")
            off.run_network(call, 4.0, "pdm")  # another kind: its own comparison
    assert seen[:4] == [2, 2, 1, 1]  # each kind tries every core, then one thread
    assert seen[20:].count(1) >= 35  # then mostly one thread, probing the other now and then
    assert policy.between() == 1
    with off.network_threads_of(policy), off.between_network_calls():
        assert torch.get_num_threads() == 1
    assert policy.usage().startswith("jdm ") and ", pdm " in policy.usage()
    off.run_network(call, 1.0)  # outside the block: the caller's threads, no policy
    assert len(seen) == 61 and sum(c.runs[0] + c.runs[1] for c in policy.choosers.values()) == 60
    idle = off.NetworkThreads([2, 1])  # idle cores: the second thread pays
    per_pass.update({2: 0.001, 1: 0.004})
    with off.network_threads_of(idle):
        for _ in range(3):
            off.run_network(call, 1.0, "jdm")
        with off.between_network_calls():
            assert torch.get_num_threads() == 2
