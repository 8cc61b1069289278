"""rosutil.keep_message_buffers: glibc malloc keeps freed image-sized blocks mapped, so a
node taking and publishing ~1 MB messages does not fault every page of each one afresh
(bench/bench_transport.py; README, transport). Each case runs in a process of its own: the
setting stays for a process's lifetime."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

# Three 1 MB blocks alive at once, as a take has (rmw's buffer, the Python bytes, ...), then
# freed: the minor page faults of 100 rounds.
CHURN = """
import ctypes, resource, sys
from gs_node.rosutil import keep_message_buffers
print(keep_message_buffers() if sys.argv[1] == "keep" else None)
libc = ctypes.CDLL(None)
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(100):
    blocks = [libc.malloc(1 << 20) for _ in range(3)]
    for block in blocks:
        ctypes.memset(block, 1, 1 << 20)
    for block in blocks:
        libc.free(block)
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _churn(mode: str, **env: str) -> tuple[str, int]:
    environ = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    out = subprocess.run([sys.executable, "-c", CHURN, mode], env={**environ, **env}, capture_output=True,
                         text=True, check=True).stdout.split()
    return out[0], int(out[1])


@pytest.mark.skipif(not sys.platform.startswith("linux") or os.confstr("CS_GNU_LIBC_VERSION") is None,
                    reason="glibc's mallopt")
def test_freed_message_buffers_stay_mapped():
    _, plain = _churn("plain")
    applied, kept = _churn("keep")
    assert applied == "True"
    assert plain > 100 * 3 * 200            # about one fault per 4 kB page of every block, every round
    assert kept < plain / 10                # the first round's pages only


def test_a_malloc_setting_in_the_environment_is_left_alone():
    applied, _ = _churn("keep", MALLOC_TRIM_THRESHOLD_="131072")
    assert applied == "False"


def test_the_launcher_environment_carries_the_thresholds_unless_the_user_set_one():
    from gs_node.ros_env import MALLOC_MMAP_THRESHOLD, ros_environment
    env = ros_environment(base={})
    assert env["MALLOC_MMAP_THRESHOLD_"] == str(MALLOC_MMAP_THRESHOLD) and int(env["MALLOC_TRIM_THRESHOLD_"]) > 0
    mine = ros_environment(base={"MALLOC_TRIM_THRESHOLD_": "131072"})
    assert mine["MALLOC_TRIM_THRESHOLD_"] == "131072" and "MALLOC_MMAP_THRESHOLD_" not in mine
