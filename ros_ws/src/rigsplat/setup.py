"""The rigsplat nodes as an ament_python package, for `colcon build` in a sourced ROS 2 Jazzy:
the Python sources stay in the repository's src/ (one copy), the executables go where `ros2
run rigsplat NODE` finds them, and the launch file to share/rigsplat/launch."""
from pathlib import Path

from setuptools import find_packages, setup

HERE = Path(__file__).resolve().parent
SRC = HERE.parents[2] / "src"
NODES = ("rig_driver", "gs_tracker", "gs_mapper", "gs_loop")

setup(
    name="rigsplat",
    version="0.1.0",
    package_dir={"": str(SRC)},
    packages=find_packages(str(SRC)),
    package_data={"": ["*.yaml", "*.xml", "*.cpp", "*.h", "*.glsl"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/rigsplat"]),
        ("share/rigsplat", ["package.xml"]),
        ("share/rigsplat/launch", ["launch/rigsplat.launch.py"]),
    ],
    zip_safe=False,
    entry_points={"console_scripts": [f"{node} = {node}.node:main" for node in NODES]
                  + ["rigsplat = rigsplat.cli:main"]},
)
