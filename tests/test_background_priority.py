"""Free-running, the mapper and the loop server can yield the CPU to the tracker: the launcher
gives them a niceness (`nice`, `--background-nice`), and a SLAM node takes it on configure."""
import os

import pytest

from rigsplat.launch import BACKGROUND_NICE, BACKGROUND_NODES, slam_node_parameters
from tests.ros_processes import start_node


def test_free_running_with_a_background_nice_the_background_nodes_are_nicer_and_the_tracker_is_not(tmp_path):
    own = slam_node_parameters(tmp_path, lockstep=False, background_nice=10)
    assert {name: own[name].get("nice") for name in own} == {
        "gs_tracker": None, **{name: 10 for name in BACKGROUND_NODES}}


def test_by_default_or_in_lockstep_no_node_is_made_nicer(tmp_path):
    """In lockstep the nodes take turns, so there is nothing to yield to."""
    assert BACKGROUND_NICE == 0
    for own in (slam_node_parameters(tmp_path, lockstep=False), slam_node_parameters(tmp_path, True, 10)):
        assert not any("nice" in parameters for parameters in own.values())


@pytest.mark.dds
def test_a_slam_node_given_nice_runs_that_much_nicer(tmp_path):
    base = os.getpriority(os.PRIO_PROCESS, 0)
    node = start_node("gs_loop.node", tmp_path, {"nice": 3})
    try:
        assert node.wait_for_log("scheduling niceness +3", 60), node.log()
        assert os.getpriority(os.PRIO_PROCESS, node.popen.pid) == min(19, base + 3)
    finally:
        node.stop()
