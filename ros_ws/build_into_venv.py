"""Build the ROS 2 interface packages of ros_ws/ into a Python venv that holds the ROS wheels.

With the PyPI ROS 2 Jazzy wheels there is no /opt/ros to source: the venv itself is the
install prefix (share/, lib/, include/). This script makes `import gs_interfaces.msg`
(and `tf2_msgs.msg`, which the wheels lack) work in any process started from the venv.

Usage: python ros_ws/build_into_venv.py VENV [--force]

Idempotent: a package whose sources and prefix are unchanged since its last build is
skipped, so a second run takes well under a second. In a sourced ROS 2 install use colcon
instead (see README); this script is only for the wheels.
"""
from __future__ import annotations

import argparse
import hashlib
import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
# The wheels' exported CMake targets name include directories of the machine they were
# built on (Python's and numpy's); CMake refuses a missing include directory, so they
# must point at this venv's.
WHEEL_BUILD_PYTHON_INCLUDE = "/opt/python/cp311-cp311/include/python3.11"
WHEEL_BUILD_NUMPY_INCLUDE = "/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include"


def venv_python(venv: Path) -> Path:
    return venv / "bin" / "python"


def include_dir_replacements(venv: Path) -> dict[str, str]:
    out = subprocess.run([str(venv_python(venv)), "-c",
                          "import sysconfig, numpy; print(sysconfig.get_paths()['include']); "
                          "print(numpy.get_include())"],
                         check=True, capture_output=True, text=True, env=_clean_env())
    python_include, numpy_include = out.stdout.strip().splitlines()[-2:]
    return {WHEEL_BUILD_PYTHON_INCLUDE: python_include, WHEEL_BUILD_NUMPY_INCLUDE: numpy_include}


def _clean_env() -> dict:
    env = dict(os.environ)
    # The wheels' bootstrapper re-executes Python once to set LD_LIBRARY_PATH; let it.
    env.pop("_ROS_WHEELS_BOOTSTRAP_COMPLETE", None)
    return env


def repoint_wheel_include_dirs(venv: Path, replacements: dict[str, str]) -> int:
    patched = 0
    for cmake_file in (venv / "share").rglob("*.cmake"):
        text = cmake_file.read_text(errors="surrogateescape")
        new_text = text
        for old, new in replacements.items():
            new_text = new_text.replace(old, new)
        if new_text != text:
            cmake_file.write_text(new_text, errors="surrogateescape")
            patched += 1
    return patched


def source_digest(package: Path, venv: Path) -> str:
    digest = hashlib.sha256(str(venv).encode())
    for path in sorted(p for p in package.rglob("*") if p.is_file()):
        digest.update(str(path.relative_to(package)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def is_provided_elsewhere(package_name: str, venv: Path) -> bool:
    """True when a package of that name is already installed by someone other than us."""
    marker = venv / "share" / package_name / ".rigsplat_fallback"
    if marker.exists():
        return False
    prefixes = [venv] + [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    return any((prefix / "share" / "ament_index" / "resource_index" / "packages" / package_name).exists()
               for prefix in prefixes)


def build_package(package: Path, venv: Path, build_root: Path, force: bool) -> str:
    name = package.name
    build_dir = build_root / name
    stamp = build_dir / ".rigsplat_stamp"
    digest = source_digest(package, venv)
    if not force and stamp.exists() and stamp.read_text() == digest \
            and (venv / "share" / name / "package.xml").exists():
        return "up to date"
    env = _clean_env()
    env["AMENT_PREFIX_PATH"] = str(venv)
    env["CMAKE_PREFIX_PATH"] = str(venv)
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    env["LD_LIBRARY_PATH"] = f"{venv / 'lib'}{os.pathsep}{env.get('LD_LIBRARY_PATH', '')}"
    build_dir.mkdir(parents=True, exist_ok=True)
    configure = ["cmake", "-S", str(package), "-B", str(build_dir),
                 f"-DCMAKE_INSTALL_PREFIX={venv}", f"-DCMAKE_PREFIX_PATH={venv}",
                 f"-DPython3_EXECUTABLE={venv_python(venv)}", "-DBUILD_TESTING=OFF",
                 "-DCMAKE_BUILD_TYPE=Release"]
    for step in (configure,
                 ["cmake", "--build", str(build_dir), "-j", str(os.cpu_count() or 2)],
                 ["cmake", "--install", str(build_dir)]):
        result = subprocess.run(step, env=env, capture_output=True, text=True)
        if result.returncode != 0:
            log = build_dir / "build.log"
            log.write_text(result.stdout + "\n" + result.stderr)
            tail = "\n".join((result.stdout + result.stderr).splitlines()[-25:])
            raise SystemExit(f"building {name} failed at `{' '.join(step[:3])}` (full log: {log}):\n{tail}")
    stamp.write_text(digest)
    return "built"


def build_type(package_xml: Path) -> str:
    import xml.etree.ElementTree as ET
    return ET.parse(package_xml).getroot().findtext("export/build_type") or "ament_cmake"


def cmake_packages(src: Path) -> list[Path]:
    """The CMake (interface) packages under src. The ament_python one (the nodes,
    ros_ws/src/rigsplat) is for colcon in a sourced ROS 2: the venv has them (pip install -e .)."""
    return sorted(p.parent for p in src.glob("*/package.xml") if build_type(p) == "ament_cmake")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("venv", type=Path)
    parser.add_argument("--force", action="store_true", help="rebuild even if up to date")
    parser.add_argument("--build-dir", type=Path, default=HERE.parent / "build" / "ros_ws")
    args = parser.parse_args(argv)
    venv = args.venv.resolve()
    if not venv_python(venv).exists():
        raise SystemExit(f"{venv} is not a venv (no bin/python)")
    patched = repoint_wheel_include_dirs(venv, include_dir_replacements(venv))
    if patched:
        print(f"re-pointed the build-machine include directories in {patched} CMake files of the wheels")
    packages = []
    if not is_provided_elsewhere("tf2_msgs", venv):
        packages.append(HERE / "fallback" / "tf2_msgs")
    packages += cmake_packages(HERE / "src")
    for package in packages:
        status = build_package(package, venv, args.build_dir, args.force)
        if package.parent.name == "fallback":
            (venv / "share" / package.name / ".rigsplat_fallback").touch()
        print(f"{package.name}: {status}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
