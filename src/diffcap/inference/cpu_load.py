"""How much CPU the machine's other processes use, in cores, so that a stream does not try a
second network thread while another process (the detector, a browser) keeps a core busy.

Why it matters: PyTorch's and ONNX Runtime's threads wait for each other at every operation;
with one of two cores busy, a window on two threads waits for the descheduled one each time.
Measured (session 20, AMD EPYC 2 cores, shipped model, eager, stride 5, MediaPipe detecting a
video in another process): with 5 of the 229 windows on two threads (the chooser's probes) the
p99 window took 374-1,370 ms and the real-time factor was 1.8-2.8 (3 runs); pinned to one
thread, p99 32 ms and 3.96.

Linux only (``/proc/stat``, the cores this process may run on); elsewhere the load is unknown
(None) and nothing is held back. The choosers offer one thread or every core: on a machine with
many cores a busy core holds the all-core option back too, and the stream runs on one thread
(slower, never stalled).
"""

from __future__ import annotations

import os
import time

_CLOCK_TICKS = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
# /proc/stat's first line: user nice system idle iowait irq softirq steal (ticks, all CPUs)
_BUSY_FIELDS = (0, 1, 2, 5, 6, 7)


def _sample() -> tuple[float, float, float] | None:
    """(wall s, CPU s every process used on the cores this process may run on, CPU s this
    process used), or None without /proc."""
    mine = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    busy = 0
    try:
        with open("/proc/stat") as f:
            for line in f:
                name, *fields = line.split()
                if not name.startswith("cpu") or name == "cpu":
                    continue  # the per-core lines only: "cpu0", "cpu1", ...
                if mine is not None and int(name[3:]) not in mine:
                    continue
                busy += sum(int(fields[i]) for i in _BUSY_FIELDS if i < len(fields))
    except (OSError, ValueError):
        return None
    own = os.times()
    return time.monotonic(), busy / _CLOCK_TICKS, own.user + own.system


class OtherLoad:
    """:meth:`cores` is the CPU the other processes used since the previous reading (at least
    ``min_interval`` seconds before; a reading asked for sooner repeats the last one), in cores:
    0 on an idle machine, about 1 beside a process computing on one core."""

    def __init__(self, min_interval: float = 0.2):
        self.min_interval = min_interval
        self._ref = _sample()
        self._last: float | None = None

    def cores(self) -> float | None:
        """Cores the other processes kept busy lately; None where it cannot be read or before
        ``min_interval`` has passed since this meter was made."""
        if self._ref is None:
            return None
        if time.monotonic() - self._ref[0] < self.min_interval:
            return self._last  # /proc is read at most once per interval (a stream asks per window)
        now = _sample()
        if now is None:
            return None
        dt = now[0] - self._ref[0]
        other = ((now[1] - self._ref[1]) - (now[2] - self._ref[2])) / dt
        self._ref, self._last = now, max(0.0, other)
        return self._last


#: One meter per process, made at import (a capture's first network call comes after loading
#: the model, so its first reading already covers a fraction of a second).
OTHER_LOAD = OtherLoad()
