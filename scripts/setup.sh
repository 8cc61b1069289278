#!/usr/bin/env bash
# One-command set-up of a fresh machine: system libraries, .venv with pinned packages,
# the ROS 2 interface packages, the compiled rasterizer. Idempotent: each step checks
# whether it is already done, so a second run takes seconds.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3.11}
command -v "$PYTHON" >/dev/null || PYTHON=python3

# EGL + Mesa's software rasteriser, for the simulator's off-screen rendering.
missing=()
for pkg in libegl1 libegl-mesa0 libgl1-mesa-dri; do
  dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing ${missing[*]}"
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO=sudo
  $SUDO apt-get update -qq && $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
fi

[ -x "$VENV/bin/python" ] || { echo "setup: creating $VENV"; "$PYTHON" -m venv "$VENV"; }

deps_stamp="$VENV/.rigsplat-deps"
deps_digest=$(cat requirements.txt requirements-build.txt | sha256sum | cut -d' ' -f1)
if [ "$(cat "$deps_stamp" 2>/dev/null)" != "$deps_digest" ]; then
  echo "setup: installing pinned packages (first run: a few minutes)"
  "$VENV/bin/python" -m pip install -q --upgrade pip 2>&1 | grep -v '^WARNING: Location' || true
  "$VENV/bin/python" -m pip install -q -r requirements.txt -r requirements-build.txt 2>&1 \
    | grep -v '^WARNING: Location' || true
  "$VENV/bin/python" -c "import torch, rclpy, gtsam, moderngl, rosbags, mcap_ros2" \
    || { echo "setup: packages did not install" >&2; exit 1; }
  echo "$deps_digest" > "$deps_stamp"
fi

project_stamp="$VENV/.rigsplat-project"
project_digest=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ "$(cat "$project_stamp" 2>/dev/null)" != "$project_digest" ]; then
  "$VENV/bin/python" -m pip install -q --no-deps --no-build-isolation -e . 2>&1 \
    | grep -v '^WARNING: Location' || true
  echo "$project_digest" > "$project_stamp"
fi

"$VENV/bin/python" ros_ws/build_into_venv.py "$VENV"
"$VENV/bin/python" -c "import sys; from gs_core.raster.build import main; sys.exit(main())"
echo "setup: ready ($VENV)"
