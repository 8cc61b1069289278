"""The packages' layers: gs_core (the SLAM) imports nothing of ROS, not even its message code;
gs_conversions (ROS messages and bags, with rosbags) runs without a ROS runtime; gs_node (the
node framework) imports none of the nodes nor the rigsplat applications."""
import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
APPLICATIONS = ("rigsplat", "gs_tracker", "gs_mapper", "gs_loop", "rig_driver")
NODES = ("gs_node", *APPLICATIONS)
FORBIDDEN = {
    "gs_core": ("rclpy", "rosbags", "rcl_interfaces", "gs_interfaces", "gs_conversions", *NODES),
    "gs_conversions": ("rclpy", "rcl_interfaces", *NODES),
    # the node framework: under every node and the CLI, above none of them
    "gs_node": APPLICATIONS,
}


def imported_modules(path: Path, root: Path = SRC) -> set[str]:
    """Every module `path` (under `root`) imports, at any depth (relative imports resolved)."""
    package = ".".join(path.relative_to(root).with_suffix("").parts[:-1])
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:len(package.split(".")) - node.level + 1]
                found.add(".".join(base + ([node.module] if node.module else [])))
            else:
                found.add(node.module)
    return found


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_a_package_imports_nothing_of_the_layers_above_it(package):
    wrong = {}
    for path in sorted((SRC / package).rglob("*.py")):
        bad = sorted(m for m in imported_modules(path) if m.split(".")[0] in FORBIDDEN[package])
        if bad:
            wrong[str(path.relative_to(SRC))] = bad
    assert not wrong, f"{package} must not import {', '.join(FORBIDDEN[package])}: {wrong}"


def test_the_scan_sees_relative_and_absolute_imports(tmp_path):
    module = tmp_path / "gs_core" / "sub" / "m.py"
    module.parent.mkdir(parents=True)
    module.write_text("import rclpy.node\nfrom ..rosmsg import x\nfrom . import y\n"
                      "def f():\n    from gs_conversions import rosmsg\n")
    assert imported_modules(module, tmp_path) == {"rclpy.node", "gs_core.rosmsg", "gs_core.sub", "gs_conversions"}
