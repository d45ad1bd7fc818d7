"""``threads=-1``: torch's intra-op threads follow the cores that other processes leave free.

On a busy machine a thread waiting for a taken core stalls every parallel kernel (measured in
``benchmarks/threads.py``: with one of two cores busy, two threads ran a size-1 update 2-5x
slower than one thread). The governor reads the machine's CPU time (``/proc/stat``) and this
process's own, and every ``period`` seconds sets the threads to the cores the other processes
left idle over that interval (rounded, at least 1, at most the cores). It changes the thread
count, and with it the order of some floating-point sums: runs under it are not bit-identical
to each other, which is why it is not the default. Where ``/proc/stat`` does not exist it
leaves torch's default.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path

import torch

PROC_STAT = Path("/proc/stat")


def cpu_times(path: Path = PROC_STAT) -> tuple[float, float] | None:
    """(busy, total) seconds of all CPUs together since boot, or None where ``path`` is missing."""
    try:
        fields = path.read_text().splitlines()[0].split()
    except OSError:
        return None
    ticks = [float(x) for x in fields[1:]]
    idle = ticks[3] + (ticks[4] if len(ticks) > 4 else 0.0)  # idle + iowait
    hz = os.sysconf("SC_CLK_TCK")
    return (sum(ticks[:8]) - idle) / hz, sum(ticks[:8]) / hz  # guest time is counted in user already


def free_cores(busy_s: float, total_s: float, own_s: float, cores: int) -> int:
    """The cores others left idle over an interval: ``busy_s`` and ``total_s`` the machine's CPU
    seconds over it (busy, all), ``own_s`` this process's CPU seconds in it."""
    if total_s <= 0:
        return cores
    others = max(0.0, (busy_s - own_s) / total_s * cores)
    return max(1, min(cores, int(cores - others + 0.5)))


class ThreadGovernor:
    def __init__(
        self,
        cores: int | None = None,
        period: float = 10.0,
        read: Callable[[], tuple[float, float] | None] = cpu_times,
        clock: Callable[[], float] = time.monotonic,
        own: Callable[[], float] = time.process_time,
        apply: Callable[[int], None] = torch.set_num_threads,
    ) -> None:
        self.cores = cores or os.cpu_count() or 1
        self.period, self.read, self.clock, self.own, self.apply = period, read, clock, own, apply
        self.threads = torch.get_num_threads()
        self._last: tuple[float, float, float] | None = None  # (time, (busy, total), own) at the last decision

    def start(self, settle: float = 0.2) -> int:
        """A first decision from ``settle`` seconds of watching (the machine's load before this run)."""
        self._sample()
        time.sleep(settle)
        return self.tick(force=True)

    def _sample(self) -> bool:
        times = self.read()
        if times is None:
            return False
        self._last = (self.clock(), times, self.own())
        return True

    def tick(self, force: bool = False) -> int:
        """Re-decide if ``period`` seconds have passed since the last decision; returns the threads."""
        if self._last is None or (not force and self.clock() - self._last[0] < self.period):
            return self.threads
        (_, (busy0, total0), own0) = self._last
        if not self._sample():
            return self.threads
        _, (busy1, total1), own1 = self._last
        wanted = free_cores(busy1 - busy0, total1 - total0, own1 - own0, self.cores)
        if wanted != self.threads:
            self.apply(wanted)
            self.threads = wanted
        return self.threads


_ACTIVE: ThreadGovernor | None = None


def follow_free_cores(period: float = 10.0) -> int:
    """Start governing this process's threads (``threads=-1``); returns the first choice."""
    global _ACTIVE
    _ACTIVE = ThreadGovernor(period=period)
    return _ACTIVE.start()


def tick() -> None:
    """Called by the training loops once per step or update; a no-op unless governing."""
    if _ACTIVE is not None:
        _ACTIVE.tick()
