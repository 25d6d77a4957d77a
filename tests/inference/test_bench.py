"""``diffcap bench``: the busy-core option really keeps a core busy in another process, and the
realtime rows say what was measured (threads, busy work, its rate)."""

from __future__ import annotations

import os
import time

import pytest

from diffcap.inference.bench import BenchSpec, BenchSweep, BusyCore, measure_realtime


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

def test_a_realtime_row_names_its_threads_and_busy_work():
    row = measure_realtime(BenchSpec(model="tiny", stride=10, seconds=2.0, threads=1, busy="spin"))
    assert row["busy"] == "spin" and row["busy_fps"] > 0 and row["threads"] == 1
    assert row["windows"] > 0 and row["realtime_factor"] > 0

def test_the_default_realtime_sweep_is_the_live_strides_and_one_paper_run():
    specs = BenchSweep("realtime").specs(BenchSpec("shipped"))
    assert [(s.model, s.stride, s.path) for s in specs] == [
        ("shipped", 5, "eager"), ("shipped", 5, "fast"), ("shipped", 5, "fast-int8"),
        ("shipped", 10, "eager"), ("shipped", 10, "fast"), ("shipped", 10, "fast-int8"),
        ("paper", 10, "eager")]
