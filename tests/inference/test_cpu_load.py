"""The other processes' CPU load, and the thread choice that keeps a second network thread off
a busy core (beside one, the probes' 2-thread windows put the p99 window at 0.37-1.37 s:
cpu_load's docstring)."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from diffcap.inference.cpu_load import OtherLoad
from diffcap.inference.fast import ThreadChooser

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/stat")


def _background(meter: OtherLoad, test: str, spare: float, seconds: float = 0.5) -> float:
    """The other processes' load (cores) over ``seconds`` before the test starts its child, the
    baseline its readings are compared with. Skips (naming the test and the load) when fewer
    than ``spare`` of the meter's cores are left: a child cannot be seen beside processes that
    already fill the machine (a CI runner with other jobs, a training run beside the tests)."""
    meter.cores()
    time.sleep(seconds)
    busy = meter.cores()
    if busy is None:
        return 0.0
    free = len(os.sched_getaffinity(0)) - busy if hasattr(os, "sched_getaffinity") else 1.0
    if free < spare:
        pytest.skip(f"{test}: other processes keep {busy:.2f} cores busy, {free:.2f} left; needs {spare}")
    return busy


def _spin(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


@linux_only
def test_the_meter_counts_another_process_and_not_this_one():
    meter = OtherLoad(min_interval=0.2)
    base = _background(meter, "the meter counts another process", spare=0.9)
    child = subprocess.Popen([sys.executable, "-c", "import time\nend = time.time() + 1.2\n"
                              "while time.time() < end: pass"])
    try:
        time.sleep(0.3)
        meter.cores()  # from here on, the child has been spinning
        time.sleep(0.6)
        beside = meter.cores()
    finally:
        child.wait()
    assert beside is not None and beside - base > 0.5  # cores: the child kept one more busy
    _spin(0.2)  # this process's own work is not "other"
    meter.cores()
    _spin(0.5)
    own = meter.cores()
    assert own is not None and own < base + 0.8
    assert meter.cores() == own  # asked again within min_interval: the last reading


@linux_only
@pytest.mark.skipif(not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs two cores to pin to")
def test_the_meter_reads_only_the_cores_this_process_may_run_on():
    """Pinned to one core, a process spinning on the other is not load on ours."""
    old = os.sched_getaffinity(0)
    a, b = sorted(old)[:2]
    # Another process computing anywhere (a training run beside the tests) is pushed onto core a
    # when the child takes core b, and moves back after it: a reading no re-check can tell from
    # the meter's fault. Such a machine cannot run this test.
    anywhere = _background(OtherLoad(min_interval=0.2), "the meter reads only this process's cores",
                           spare=0.7)
    if anywhere > 0.3:
        pytest.skip(f"the meter reads only this process's cores: other processes keep {anywhere:.2f} "
                    "cores busy, and would move onto the test's core")
    os.sched_setaffinity(0, {a})
    try:  # the baseline on core a alone, before the child starts on core b
        base = _background(OtherLoad(min_interval=0.2), "the meter reads only this process's cores",
                           spare=0.7)
    finally:
        os.sched_setaffinity(0, old)
    child = subprocess.Popen([sys.executable, "-c", f"import os, time\nos.sched_setaffinity(0, {{{b}}})\n"
                              "end = time.time() + 1.2\nwhile time.time() < end: pass"])
    try:
        os.sched_setaffinity(0, {a})
        meter = OtherLoad(min_interval=0.2)
        time.sleep(0.3)
        meter.cores()
        time.sleep(0.6)
        other_core = meter.cores()
    finally:
        os.sched_setaffinity(0, old)
        child.wait()
    assert other_core is not None
    if other_core >= base + 0.5:  # the child seen on our core, or another process moved there?
        os.sched_setaffinity(0, {a})
        try:  # the child has ended: _background skips (naming the load) if core a is still busy
            _background(OtherLoad(min_interval=0.2), "the meter reads only this process's cores "
                        f"(another process moved onto core {a} during the test?)", spare=0.7)
        finally:
            os.sched_setaffinity(0, old)
    assert other_core < base + 0.5


def test_a_second_thread_is_not_tried_while_the_other_core_is_busy():
    """Stream order [1, 2]: busy, the 2-thread option is neither tried first nor probed; once
    the core is free, it is tried and wins."""
    load = [1.0]  # cores the other processes use
    ch = ThreadChooser(2, probe_every=4, threads=[1, 2], load=lambda: load[0])
    cost = [0.02, 0.015]  # seconds a window takes on 1 and 2 threads (were the core free)
    picks = []
    for k in range(60):
        if k == 30:
            load[0] = 0.1
        i = ch.pick()
        picks.append(i)
        ch.report(i, cost[i])
    assert picks[:30] == [0] * 30 and ch.held_back == 29  # held back each window after the first
    assert picks[30] == 1 and picks[40:].count(1) >= 15  # free: tried, then mostly the faster


def test_offline_order_starts_on_one_thread_when_the_machine_is_busy():
    """Offline order [2, 1] (every core first): busy, the first call runs on one thread."""
    ch = ThreadChooser(2, threads=[2, 1], load=lambda: 1.0)
    assert ch.pick() == 1
    ch.report(1, 0.5)
    assert ch.pick() == 1 and ch.fastest() is None
    unknown = ThreadChooser(2, threads=[2, 1], load=lambda: None)  # no /proc: as before
    assert unknown.pick() == 0


def test_thread_counts_must_match_the_options():
    with pytest.raises(ValueError, match="thread counts"):
        ThreadChooser(2, threads=[1])


def test_offline_capture_reads_the_machine_load(monkeypatch):
    """NetworkThreads (offline capture's calls) asks the process meter: beside a busy core its
    first call of each kind runs on one thread, not on every core."""
    import torch

    from diffcap.inference import cpu_load
    from diffcap.inference.offline import NetworkThreads

    monkeypatch.setattr(cpu_load.OTHER_LOAD, "cores", lambda: 1.0)
    used = []
    policy = NetworkThreads([2, 1])
    policy.run(lambda: used.append(torch.get_num_threads()), work=1.0)
    assert used == [1] and policy.choosers["net"].held_back == 1
