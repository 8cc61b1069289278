"""Test-session isolation for DDS: a private ROS_HOME, localhost-only discovery, and a
ROS_DOMAIN_ID that no other test session on this machine holds at the same time."""
from __future__ import annotations

import os
import tempfile

import pytest
import torch

from gs_node.ros_env import claim_domain_id, release_domain_id, ros_environment


def pytest_configure(config):
    config.addinivalue_line("markers", "dds: starts nodes as processes and talks DDS (every tests/*_dds.py)")
    config.addinivalue_line("markers", "slow: a whole turn or a benchmark run; left out of `make test-fast`")
    ros_home = tempfile.mkdtemp(prefix="rigsplat-ros-home-")
    os.environ.update(ros_environment(domain_id=claim_domain_id(), localhost_only=True, ros_home=ros_home))


# Benchmark runs and whole `rigsplat run`s: 150 s of the 310 s the tests without DDS took
# (junit times of a full run on 2 cores), left out of `make test-fast`.
SLOW_MODULES = {"test_bench_suite", "test_bench_checks", "test_bench_profile", "test_runner", "test_cli_run"}


def pytest_collection_modifyitems(items):
    for item in items:
        if item.path.stem.endswith("_dds"):
            item.add_marker(pytest.mark.dds)
        if item.path.stem in SLOW_MODULES:
            item.add_marker(pytest.mark.slow)


@pytest.fixture(scope="session")
def ros_domain_id() -> int:
    return int(os.environ["ROS_DOMAIN_ID"])


@pytest.fixture
def own_domain_id() -> int:
    """A ROS_DOMAIN_ID for this test alone (claimed like the session's, released after it): no
    node, service or latched sample of an earlier test can be discovered in it."""
    domain = claim_domain_id()
    yield domain
    release_domain_id(domain)


@pytest.fixture
def one_torch_thread():
    """Two OpenMP threads on cores shared with other jobs make small tensor ops ~30x slower."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture
def ros():
    """rclpy in this test's process; `ros(args)` initialises it with global ROS arguments
    (`-p name:=value` for the nodes the test then constructs), and it is shut down after."""
    import rclpy

    def start(args=()):
        rclpy.init(args=["node", "--ros-args", *args])
    yield start
    if rclpy.ok():
        rclpy.shutdown()
