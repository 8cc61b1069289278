"""The package a sourced ROS 2 Jazzy builds with colcon (ros_ws/src/rigsplat): package.xml is a
format-3 ament_python manifest naming what the nodes import, setup.py builds the repository's
sources with an executable per node where `ros2 run` looks, and the launch file gives each node
only parameters it declares. Running `ros2 launch` needs the launch packages, which the PyPI
wheels here do not have: that test says so when it skips."""
from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import pytest

from gs_conversions import names

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "ros_ws" / "src" / "rigsplat"
NODES = ("rig_driver", "gs_tracker", "gs_mapper", "gs_loop")


def _launch_file():
    spec = importlib.util.spec_from_file_location("rigsplat_launch_file", PACKAGE / "launch" / "rigsplat.launch.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_manifest_is_a_format_3_ament_python_package_naming_every_message_package_used():
    root = ET.parse(PACKAGE / "package.xml").getroot()
    assert root.tag == "package" and root.get("format") == "3"
    assert root.findtext("name") == "rigsplat" and root.findtext("export/build_type") == "ament_python"
    assert root.findtext("version") and root.findtext("license") and root.find("maintainer").get("email")
    depends = {e.text for e in root.findall("exec_depend")}
    used = {value.split("/")[0] for key, value in vars(names).items() if key.endswith("_TYPE") and "/" in value}
    assert used <= depends, used - depends
    assert {"rclpy", "launch", "launch_ros", "gs_interfaces"} <= depends


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> zipfile.ZipFile:
    """The package built as colcon's ament_python build does (setup.py), from a copy of the
    repository's layout (a build writes its egg-info next to the sources)."""
    root = tmp_path_factory.mktemp("package")
    shutil.copytree(PACKAGE, root / "ros_ws" / "src" / "rigsplat")
    shutil.copytree(REPO / "src", root / "src", ignore=shutil.ignore_patterns("*.egg-info", "__pycache__"))
    done = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                           str(root / "ros_ws" / "src" / "rigsplat"), "-w", str(root / "wheel")],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    (built,) = (root / "wheel").glob("rigsplat-*.whl")
    return zipfile.ZipFile(built)


def test_the_package_builds_the_nodes_with_an_executable_each_and_installs_the_launch_file(wheel):
    files = set(wheel.namelist())
    assert {f"{node}/node.py" for node in NODES} <= files
    assert {"gs_core/config.py", "gs_node/node_base.py", "gs_conversions/rosmsg.py", "rigsplat/cli.py"} <= files
    data = "rigsplat-0.1.0.data/data/share/"
    assert {data + "rigsplat/package.xml", data + "rigsplat/launch/rigsplat.launch.py",
            data + "ament_index/resource_index/packages/rigsplat"} <= files
    (entry_points,) = [n for n in files if n.endswith("entry_points.txt")]
    scripts = dict(line.split(" = ") for line in wheel.read(entry_points).decode().splitlines() if " = " in line)
    assert scripts == {**{node: f"{node}.node:main" for node in NODES}, "rigsplat": "rigsplat.cli:main"}
    config = (PACKAGE / "setup.cfg").read_text()
    assert "install_scripts=$base/lib/rigsplat" in config          # where `ros2 run rigsplat NODE` looks


@pytest.mark.parametrize("source", ["bag", "live", "sim"])
def test_the_launch_file_gives_each_node_only_parameters_it_declares(source):
    import importlib as imports
    launch_file = _launch_file()
    assert launch_file.NODES == NODES
    parameters = launch_file.node_parameters(source, path="/data/turn" if source == "bag" else "",
                                             calibration="rig.yaml", config="slam.yaml", out_dir="/tmp/out",
                                             lockstep=source == "bag", namespace="robot1")
    classes = {"rig_driver": "RigDriver", "gs_tracker": "GsTracker", "gs_mapper": "GsMapper", "gs_loop": "GsLoop"}
    for node in NODES:
        module = imports.import_module(f"{node}.node")
        declared = set(getattr(module, classes[node]).parameters(module.PARAMETERS)) | {"use_sim_time"}
        assert set(parameters[node]) <= declared, (node, set(parameters[node]) - declared)
    assert all(p.get("use_sim_time", False) == (source != "live") for p in parameters.values())
    assert parameters["rig_driver"]["frame_prefix"] == parameters["gs_mapper"]["frame_prefix"] == "robot1/"


def test_ros2_launch_builds_the_four_nodes():
    pytest.importorskip("launch_ros", reason="needs ROS 2's launch and launch_ros (a sourced Jazzy); the PyPI "
                                             "wheels here have neither")
    description = _launch_file().generate_launch_description()
    assert len(description.entities) == len(_launch_file().ARGUMENTS) + 1


def test_the_venv_build_takes_the_interface_packages_and_leaves_the_python_one_to_colcon():
    spec = importlib.util.spec_from_file_location("build_into_venv", REPO / "ros_ws" / "build_into_venv.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert [p.name for p in module.cmake_packages(REPO / "ros_ws" / "src")] == ["gs_interfaces"]
    assert module.build_type(PACKAGE / "package.xml") == "ament_python"
