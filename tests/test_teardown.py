"""A node whose DDS teardown blocks after its outputs are written exits by itself, with its own
exit code and its stacks in the log, rather than waiting for the launcher's SIGKILL."""
import subprocess
import sys
import time

STUCK_TEARDOWN = """
import sys, threading, time
from gs_node.teardown import exit_if_stuck
print("outputs written", flush=True)
with exit_if_stuck(float(sys.argv[1]), 3, "the DDS teardown"):
    threading.Event().wait(float(sys.argv[2]))          # a teardown that blocks
print("teardown done", flush=True)
"""


def _run(limit_s: float, blocks_s: float) -> tuple[subprocess.CompletedProcess, float]:
    started = time.monotonic()
    done = subprocess.run([sys.executable, "-c", STUCK_TEARDOWN, str(limit_s), str(blocks_s)],
                          capture_output=True, text=True, timeout=60)
    return done, time.monotonic() - started


def test_a_teardown_stuck_past_its_limit_ends_the_process_with_the_nodes_code_and_its_stacks():
    done, took = _run(limit_s=1.0, blocks_s=30.0)
    assert done.returncode == 3, done
    assert "teardown done" not in done.stdout and took < 20
    assert "the DDS teardown still running after 1 s" in done.stderr
    assert "Current thread" in done.stderr or "Thread 0x" in done.stderr, done.stderr


def test_a_teardown_within_its_limit_goes_on_as_usual():
    done, _ = _run(limit_s=10.0, blocks_s=0.2)
    assert done.returncode == 0 and "teardown done" in done.stdout and done.stderr == "", done
