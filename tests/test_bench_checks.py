"""The benchmarks' short --check cases (what `make test` holds them to, in well under a minute):
a run whose figures miss what the README claims exits 1 (see bench/common.py CLAIMS)."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from tests.ros_processes import REPO

SHORT_CASES = {
    # Deterministic (fixed seeds): the simulator's pose noise, the encoder model and the
    # ATE / rotation metrics, held to 0.002 of the claimed figures.
    "encoder_alone": ["bench.bench_slam", "--encoder-only", "--sequences", "room3n1"],
}
# No timed case: speed is what `make bench` checks (bench-sim --check and the others), on a
# quiet machine; in a test it measures the machine's load (the simulator's clean room ran
# 19-28 ms an image here against a bound of 22.6 while other tests ran beside it).


@pytest.mark.parametrize("case", sorted(SHORT_CASES))
def test_the_short_benchmark_meets_the_readme(case):
    run = subprocess.run([sys.executable, "-m", *SHORT_CASES[case], "--check"], cwd=REPO, capture_output=True,
                         text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-4000:]
    assert " ok " in run.stdout and "--check: 0 misses" in run.stdout, run.stdout
