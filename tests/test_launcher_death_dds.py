"""A launcher killed with SIGKILL takes its nodes with it: each gets SIGTERM from the kernel
(PR_SET_PDEATHSIG) and stops as on Ctrl-C, and the domain lock stays held while any of them
still runs (they inherit its descriptor)."""
from __future__ import annotations

import fcntl
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

from gs_node.ros_env import domain_lock_dir
from tests.ros_processes import REPO


def _children(pid: int) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                found.append(int(entry.name))
    return found


def _alive(pid: int) -> bool:
    try:
        state = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _lock_is_free(path: Path) -> bool:
    fd = os.open(path, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    finally:
        os.close(fd)
    return True


def test_nodes_stop_when_their_launcher_is_killed_and_hold_the_domain_until_then(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "ROS_DOMAIN_ID"}       # the launcher claims one
    log = tmp_path / "launcher.log"
    with open(log, "w") as handle:
        launcher = subprocess.Popen([sys.executable, "-m", "rigsplat.cli", "launch", "--sim", "--frames", "200",
                                     "--size", "64x48", "--out", str(tmp_path / "out")], cwd=REPO, env=env,
                                    stdout=handle, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and len(_children(launcher.pid)) < 3:
            time.sleep(0.2)
        nodes = _children(launcher.pid)
        assert len(nodes) >= 3, log.read_text()
        domain = re.search(r"ROS_DOMAIN_ID (\d+)", log.read_text())
        assert domain, log.read_text()
        lock = domain_lock_dir() / f"{domain.group(1)}.lock"
        assert not _lock_is_free(lock)
        nodes = _children(launcher.pid)               # rig_driver may have come since
        launcher.send_signal(signal.SIGKILL)
        launcher.wait(10)
        held_after = _lock_is_free(lock) is False or not any(_alive(pid) for pid in nodes)
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and any(_alive(pid) for pid in nodes):
            time.sleep(0.2)
        running = [pid for pid in nodes if _alive(pid)]
        assert not running, f"nodes {running} run on after their launcher's death"
        assert held_after, "the domain lock was free while nodes of the run still ran"
        while time.monotonic() < deadline and not _lock_is_free(lock):
            time.sleep(0.2)
        assert _lock_is_free(lock), "the domain stays taken after every node of the run is gone"
    finally:
        if launcher.poll() is None:
            launcher.kill()
