"""Torch's thread count: fixed, or following the cores other work leaves free.

OpenMP's threads spin at every barrier. Two of them on a 2-core machine beside one busy
process ran the node suite's 40-frame bag more than 10x slower than one thread did, while on
an idle machine two threads are 1.3-1.5x faster than one. The count that wins therefore depends
on what else runs, and that changes: in lockstep the tracker and the mapper take turns (each
may use every core), free-running they compute at once, and a robot runs other work beside
them. `CoreShare` measures, over each window of this process's own work, the CPU time the
rest of the machine took (/proc/stat's busy time less this process's), and sets the threads
to the cores left, rounded down unless nearly whole.
"""
from __future__ import annotations

import contextlib
import os
import resource
import time
from collections.abc import Callable, Iterator

import torch

from .config import SlamConfig

# A core counts as free when at most this much of it is taken: a part-time neighbour does
# not earn a spinning thread beside it.
FREE_MARGIN = 0.25
# /proc/stat counts in clock ticks (10 ms): shorter windows (a tracked frame takes 0.1-0.2 s)
# are added up until they span this much.
MIN_WINDOW_S = 0.3


def apply_threads(config: SlamConfig, sharing: int | None = None) -> int:
    """Torch's thread count for this process, which it returns: `threads` if set; with 0, the
    cores divided among `sharing` processes that compute at once, or (sharing None) torch's
    own choice, left as it is. It is where a CoreShare starts."""
    if config.threads > 0:
        torch.set_num_threads(config.threads)
    elif sharing:
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // sharing))
    return torch.get_num_threads()


def machine_and_own_cpu_s() -> tuple[float, float] | None:
    """(busy CPU seconds of the whole machine, of this process) since boot / start; None
    without /proc/stat."""
    try:
        with open("/proc/stat") as handle:
            fields = [int(v) for v in handle.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    # user nice system idle iowait irq softirq steal: idle and iowait are not busy.
    busy = (sum(fields[:8]) - fields[3] - fields[4]) / os.sysconf("SC_CLK_TCK")
    own = resource.getrusage(resource.RUSAGE_SELF)
    return busy, own.ru_utime + own.ru_stime


class CoreShare:
    """Adapts torch's threads between windows of this process's work (`working`, or
    `checkpoint` inside a long one). `enabled` False (a fixed `threads` in the config, or no
    /proc/stat) leaves them alone."""

    def __init__(self, enabled: bool = True, cores: int | None = None,
                 sample: Callable[[], tuple[float, float] | None] = machine_and_own_cpu_s,
                 clock: Callable[[], float] = time.monotonic, on_change: Callable[[int, float], None] | None = None):
        self.cores = max(1, cores or os.cpu_count() or 1)
        self.sample, self.clock, self.on_change = sample, clock, on_change
        self.enabled = enabled and sample() is not None
        self.others_cores: float | None = None       # what other work took in the last window
        self.changes = 0
        self._start: tuple[float, float, float] | None = None
        self._others_s = self._wall_s = 0.0       # windows too short to judge alone, summed

    @classmethod
    def for_config(cls, config: SlamConfig, **kwargs) -> "CoreShare":
        return cls(enabled=config.threads == 0, **kwargs)

    def start(self) -> None:
        if self.enabled:
            now = self.sample()
            self._start = None if now is None else (*now, self.clock())

    def stop(self) -> int:
        """End the window: set the threads from what others took during it; returns them."""
        started, self._start = self._start, None
        if not self.enabled or started is None:
            return torch.get_num_threads()
        now = self.sample()
        if now is None:
            return torch.get_num_threads()
        self._others_s += max(0.0, (now[0] - started[0]) - (now[1] - started[1]))
        self._wall_s += self.clock() - started[2]
        if self._wall_s < MIN_WINDOW_S:
            return torch.get_num_threads()
        others = self._others_s / self._wall_s
        self._others_s = self._wall_s = 0.0
        self.others_cores = others
        wanted = int(min(self.cores, max(1.0, self.cores - others + FREE_MARGIN)))
        if wanted != torch.get_num_threads():
            torch.set_num_threads(wanted)
            self.changes += 1
            if self.on_change is not None:
                self.on_change(wanted, others)
        return wanted

    def checkpoint(self) -> int:
        """Inside a long piece of work: adapt now and go on measuring."""
        threads = self.stop()
        self.start()
        return threads

    @contextlib.contextmanager
    def working(self) -> Iterator[None]:
        self.start()
        try:
            yield
        finally:
            self.stop()
