"""The network-namespace checks of tests/netns_checks.py, in a pytest process of their own:
Fast DDS reads its profile once per process, and the launcher's participant in that process
must be on the run's UDP peer profile, which one already started in this process is not."""
import re
import subprocess
import sys

import pytest

from tests.ros_processes import REPO


def test_the_network_namespace_checks_pass_in_a_process_of_their_own():
    done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider",
                           str(REPO / "tests" / "netns_checks.py")], cwd=REPO, capture_output=True, text=True,
                          timeout=900)
    output = done.stdout + done.stderr
    skipped = re.search(r"SKIPPED \[\d+\] [^:]+:\d+: (no network namespace: .*)", output)
    if done.returncode == 0 and skipped:
        pytest.skip(skipped.group(1))        # needs root and iproute2 (see netns_checks.py)
    assert done.returncode == 0 and re.search(r"\b5 passed\b", output), output[-4000:]
