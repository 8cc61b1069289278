"""CoreShare: torch's threads follow the cores other work leaves free while this process works."""
from __future__ import annotations

import subprocess
import sys
import time

import pytest
import torch

from gs_core.config import SlamConfig
from gs_core.threads import CoreShare, machine_and_own_cpu_s


@pytest.fixture(autouse=True)
def restore_threads():
    previous = torch.get_num_threads()
    yield
    torch.set_num_threads(previous)


class FakeMachine:
    """A window of `wall` seconds in which this process took `own` and others `others` cores."""

    def __init__(self):
        self.busy = self.own = self.now = 0.0

    def sample(self):
        return self.busy, self.own

    def clock(self):
        return self.now

    def run(self, share: CoreShare, wall: float, own_cores: float, others_cores: float) -> int:
        share.start()
        self.now += wall
        self.own += own_cores * wall
        self.busy += (own_cores + others_cores) * wall
        return share.stop()


@pytest.mark.parametrize("others, expected", [(0.0, 4), (0.2, 4), (0.3, 3), (1.0, 3), (1.7, 2), (2.9, 1), (6.0, 1)])
def test_threads_are_the_cores_others_leave_rounded_down_unless_nearly_whole(others, expected):
    machine = FakeMachine()
    share = CoreShare(cores=4, sample=machine.sample, clock=machine.clock)
    assert machine.run(share, 1.0, own_cores=1.0, others_cores=others) == expected
    assert torch.get_num_threads() == expected and share.others_cores == pytest.approx(others)


def test_the_threads_go_back_up_when_the_competitor_ends_and_each_change_is_reported():
    machine = FakeMachine()
    changes = []
    share = CoreShare(cores=2, sample=machine.sample, clock=machine.clock,
                      on_change=lambda threads, others: changes.append(threads))
    torch.set_num_threads(2)
    assert machine.run(share, 0.5, own_cores=1.3, others_cores=0.7) == 1       # a busy neighbour
    assert machine.run(share, 0.5, own_cores=1.0, others_cores=1.0) == 1
    assert machine.run(share, 0.5, own_cores=1.0, others_cores=0.0) == 2       # it ended
    assert changes == [1, 2] and share.changes == 2


def test_short_windows_are_judged_together_and_a_fixed_thread_count_changes_nothing():
    machine = FakeMachine()
    torch.set_num_threads(2)
    share = CoreShare(cores=2, sample=machine.sample, clock=machine.clock)
    assert machine.run(share, 0.125, own_cores=1.0, others_cores=2.0) == 2    # too short alone
    machine.now += 5.0                               # between windows: not this process's work
    machine.busy += 10.0
    assert machine.run(share, 0.125, own_cores=1.0, others_cores=0.0) == 2
    assert machine.run(share, 0.125, own_cores=1.0, others_cores=1.0) == 1    # 0.375 s: others took 1 core
    assert share.others_cores == pytest.approx(1.0)
    torch.set_num_threads(2)
    fixed = CoreShare.for_config(SlamConfig(threads=2), cores=2, sample=machine.sample, clock=machine.clock)
    assert not fixed.enabled
    assert machine.run(fixed, 1.0, own_cores=1.0, others_cores=2.0) == 2
    assert CoreShare.for_config(SlamConfig(), sample=machine.sample).enabled      # threads 0: adaptive


def test_a_stop_without_a_start_and_a_machine_without_proc_stat_change_nothing():
    torch.set_num_threads(2)
    assert CoreShare(cores=2).stop() == 2
    blind = CoreShare(cores=2, sample=lambda: None)
    assert not blind.enabled
    with blind.working():
        pass
    assert torch.get_num_threads() == 2


@pytest.mark.skipif(machine_and_own_cpu_s() is None, reason="needs Linux /proc/stat")
def test_a_busy_process_beside_this_one_is_measured_as_other_work():
    competitor = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.3)                            # running before the window opens
        share = CoreShare(cores=2)
        with share.working():
            end = time.monotonic() + 1.0
            while time.monotonic() < end:          # this process's own single-threaded work
                pass
    finally:
        competitor.kill()
        competitor.wait()
    assert share.others_cores is not None and share.others_cores >= 0.7, share.others_cores
    assert torch.get_num_threads() == 1
