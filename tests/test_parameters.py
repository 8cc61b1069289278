"""Node parameters: every one described, ranged and read-only; an integer for a
double taken; an unknown, mistyped or out-of-range override refused in one line; `--help`
answered without starting rclpy; the documents' tables generated from the declarations."""
from __future__ import annotations

import importlib
import importlib.util
import os
import subprocess
import sys

import pytest
import rclpy
from rclpy.parameter import Parameter

from gs_node.node_base import CountingNode, ParameterError, SlamNode
from tests.helpers import load_script
from tests.ros_processes import REPO


TABLES = load_script("parameter_tables")
NODES = sorted(TABLES.NODES)


def node_module(node: str):
    module_name, class_name = TABLES.NODES[node]
    module = importlib.import_module(module_name)
    return module, getattr(module, class_name)


def declaring_node(node: str, name: str):
    """A node that declares `node`'s parameters the way `node` does (through CountingNode or
    SlamNode), without the rest of its start-up (a simulator, a device, a map)."""
    module, cls = node_module(node)
    base = SlamNode if issubclass(cls, SlamNode) else CountingNode
    return base(name, module.PARAMETERS), cls.parameters(module.PARAMETERS)


@pytest.mark.parametrize("node", NODES)
def test_every_parameter_is_described_read_only_and_ranged_where_numeric(ros, node):
    ros()
    instance, declared = declaring_node(node, f"{node}_descriptor_test")
    try:
        assert set(instance.params) == set(declared)
        for name, descriptor in zip(declared, instance.describe_parameters(list(declared))):
            param = declared[name]
            assert descriptor.description == param.description and len(param.description) > 10, name
            assert descriptor.read_only, name
            if param.range is not None:
                ranges = descriptor.integer_range if isinstance(param.default, int) else \
                    descriptor.floating_point_range
                assert len(ranges) == 1, name
                low, high = param.range
                assert low is None or ranges[0].from_value == low, name
                assert high is None or ranges[0].to_value == high, name
    finally:
        instance.destroy_node()


def test_the_slam_nodes_that_keep_a_replica_declare_replica_out_with_the_rest():
    """Declared after the overrides are checked, `-p replica_out:=...` would be refused."""
    for node in ("gs_tracker", "gs_loop"):
        module, cls = node_module(node)
        assert "replica_out" in cls.parameters(module.PARAMETERS)


def test_an_integer_for_a_double_is_taken_as_a_double(ros):
    ros(["-p", "rate:=2", "-p", "sim_deg:=4"])
    instance, _ = declaring_node("rig_driver", "rig_driver")
    try:
        assert instance.params["rate"] == 2.0 and isinstance(instance.params["rate"], float)
        assert instance.params["sim_deg"] == 4.0
        assert instance.get_parameter("rate").type_ == Parameter.Type.DOUBLE
    finally:
        instance.destroy_node()


def test_an_undeclared_override_is_refused_naming_it_and_the_known_ones(ros):
    ros(["-p", "sourc:=bag", "-p", "use_sim_time:=false"])      # use_sim_time: rclpy's own, accepted
    with pytest.raises(ParameterError) as refused:
        declaring_node("rig_driver", "rig_driver")
    message = str(refused.value)
    assert "'sourc'" in message and "source" in message and "sim_scene" in message
    assert "use_sim_time" not in message


def test_a_parameter_without_a_description_is_a_bug_of_the_node():
    with pytest.raises(TypeError, match="rate"):
        CountingNode.parameters({"rate": 1.0})


@pytest.mark.parametrize("override, words", [
    ("source:=foo", ["'source'", "'foo'", "'live', 'sim', 'dataset', 'bag'"]),
    ("sim_width:=abc", ["'sim_width'", "an integer", "'abc'"]),
    ("sim_width:=0", ["'sim_width'", ">= 1"]),
    ("lockstep:=2", ["'lockstep'", "a bool"]),
])
def test_a_refused_override_is_one_line_and_exit_code_2(capsys, override, words):
    module, _ = node_module("rig_driver")
    assert module.main(["rig_driver", "--ros-args", "-p", override]) == 2
    assert not rclpy.ok()
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("python -m rig_driver.node: error: ")
    for word in words:
        assert word in err


def test_a_typo_in_a_parameter_name_ends_the_driver_before_it_starts_a_source():
    """The issue's report: `-p sourc:=bag` ran the simulator."""
    run = subprocess.run([sys.executable, "-m", "rig_driver.node", "--ros-args", "-p", "sourc:=bag"], cwd=REPO,
                         env=dict(os.environ), capture_output=True, text=True, timeout=120)
    assert run.returncode == 2
    assert "unknown parameter 'sourc'" in run.stderr and "Traceback" not in run.stderr


@pytest.mark.parametrize("node", NODES)
def test_help_lists_the_parameters_and_exits_without_starting_rclpy(monkeypatch, capsys, node):
    import gs_node.rosutil

    def no_rclpy(*_, **__):
        raise AssertionError("--help started rclpy")
    monkeypatch.setattr(gs_node.rosutil.rclpy, "init", no_rclpy)
    module, cls = node_module(node)
    for flag in ("--help", "-h"):
        assert module.main([node, flag]) == 0
        out = capsys.readouterr().out
        assert f"python -m {node}.node" in out
        for name, param in cls.parameters(module.PARAMETERS).items():
            assert f"  {name} (" in out and param.description in out, name


def test_python_m_node_help_exits_0_before_ros():
    run = subprocess.run([sys.executable, "-m", "rig_driver.node", "--help"], cwd=REPO,
                         env={**os.environ, "ROS_DOMAIN_ID": "not a domain"},     # rclpy.init would refuse it
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.startswith("usage: python -m rig_driver.node") and "sourc" not in run.stderr


def test_the_readme_tables_are_the_declarations():
    readme = load_script("readme_blocks").read_documents()
    assert TABLES.render(readme) == readme, "run python scripts/parameter_tables.py"
    assert "| `max_loop_correction_deg` | double | `10.0` | 0.0 .. 180.0 |" in readme


def test_a_table_out_of_step_with_a_declaration_is_rewritten():
    readme = load_script("readme_blocks").read_documents()
    stale = readme.replace("replay speed (1: real time; 0: as fast as possible)", "replay speed")
    assert stale != readme and TABLES.render(stale) == readme
