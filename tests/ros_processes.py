"""Start and stop ROS node processes in tests (each its own process, the session's domain)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def ros_args(params: dict | None = None, remaps: dict | None = None) -> list[str]:
    args = ["--ros-args"]
    for name, value in (params or {}).items():
        if isinstance(value, bool):
            value = "true" if value else "false"
        elif isinstance(value, (list, tuple)):
            value = "[" + ",".join(f"'{v}'" if isinstance(v, str) else str(v) for v in value) + "]"
        args += ["-p", f"{name}:={value}"]
    for old, new in (remaps or {}).items():
        args += ["-r", f"{old}:={new}"]
    return args


class Process:
    def __init__(self, name: str, argv: list[str], log_dir: Path):
        self.name = name
        self.log_path = log_dir / f"{name}.log"
        self._log = open(self.log_path, "w")
        self.popen = subprocess.Popen(argv, stdout=self._log, stderr=subprocess.STDOUT, cwd=REPO,
                                      env=dict(os.environ), start_new_session=True)

    def wait(self, timeout: float) -> int:
        return self.popen.wait(timeout=timeout)

    def log(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text()

    def wait_for_log(self, text: str, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if text in self.log():
                return True
            if self.popen.poll() is not None:
                return text in self.log()
            time.sleep(0.05)
        return False

    def stop(self, timeout: float = 10.0) -> int:
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGINT)
            try:
                self.popen.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait()
        self._log.close()
        return self.popen.returncode


def start_node(module: str, log_dir: Path, params: dict | None = None, remaps: dict | None = None,
               name: str | None = None) -> Process:
    return Process(name or module.split(".")[0], [sys.executable, "-m", module, *ros_args(params, remaps)], log_dir)


def start_probe(log_dir: Path, topics: dict[str, str], duration: float, until: int = 0,
                name: str = "probe", reliable: bool = False) -> tuple[Process, Path]:
    out = log_dir / f"{name}.json"
    argv = [sys.executable, str(REPO / "tests" / "dds_probe.py"), "--out", str(out), "--duration", str(duration),
            "--until", str(until), *([f"{t}={ty}" for t, ty in topics.items()])]
    if reliable:
        argv.append("--reliable")
    return Process(name, argv, log_dir), out


def read_probe(process: Process, out: Path, timeout: float) -> dict:
    process.wait(timeout)
    assert out.exists(), f"probe wrote nothing; its log:\n{process.log()}"
    return json.loads(out.read_text())


def drive_into_probe(log_dir: Path, topics: dict[str, str], driver_params: dict, until: int,
                     duration: float = 40, reliable: bool = False, timeout: float = 60) -> tuple[dict, str]:
    """Start a probe on `topics`, then rig_driver with `driver_params`; (what the probe saw,
    the driver's log) once the driver has exited 0."""
    probe, out = start_probe(log_dir, topics, duration=duration, until=until, reliable=reliable)
    assert probe.wait_for_log("probe ready", 20), probe.log()
    driver = start_node("rig_driver.node", log_dir, driver_params)
    try:
        result = read_probe(probe, out, timeout=timeout)
        assert driver.wait(30) == 0, driver.log()
    finally:
        driver.stop()
    return result, driver.log()
