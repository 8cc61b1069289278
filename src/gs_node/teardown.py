"""A node's way out once its outputs are written.

The DDS teardown after a node's last output (executor, node and context shutdown) can block:
seen once in CI, a restarted gs_loop wrote its counts and replica and then stayed in teardown
until the launcher SIGKILLed it. Nothing is left to lose at that point, so a stuck teardown
ends the process with the node's own exit code, after dumping every thread's stack to stderr
(the node's log) so the hang can be read afterwards.
"""
from __future__ import annotations

import contextlib
import faulthandler
import os
import signal
import sys
import threading

TEARDOWN_LIMIT_S = 15.0
STACK_DUMP_SIGNAL = signal.SIGUSR1        # the launcher sends it before a SIGKILL
STDERR_FD = 2              # the process's own stderr (the node's log), whatever sys.stderr is now


def dump_stacks_on_signal(signum: int = STACK_DUMP_SIGNAL) -> None:
    """Every thread's Python stack to stderr on signum: what a supervisor asks for before it
    kills a process that stopped making progress."""
    faulthandler.register(signum, file=STDERR_FD, all_threads=True, chain=False)


@contextlib.contextmanager
def exit_if_stuck(limit_s: float, exit_code: int, what: str):
    """Run the block; if it has not finished after limit_s, dump the stacks and os._exit(exit_code)."""
    def give_up() -> None:
        print(f"{what} still running after {limit_s:.0f} s; the outputs are written, exiting "
              f"with code {exit_code} (stacks follow)", file=sys.stderr, flush=True)
        faulthandler.dump_traceback(file=STDERR_FD, all_threads=True)
        os._exit(exit_code)

    timer = threading.Timer(limit_s, give_up)
    timer.daemon = True
    timer.start()
    try:
        yield
    finally:
        timer.cancel()
