"""`rigsplat launch`: the node suite as separate processes, on a private DDS domain.

    rig_driver (bag | sim) --/rig/frame--> gs_tracker --/slam/tracked_frame--> gs_mapper, gs_loop
    gs_mapper --/map/updates--> gs_tracker, gs_loop;  gs_loop --/loop/closure--> gs_mapper
    gs_mapper --/loop/applied--> gs_tracker, gs_loop; gs_mapper --/rig/frame_ack--> rig_driver

The launcher starts the SLAM nodes, waits until each has subscribed to what it needs,
then starts rig_driver; it follows the mapper's acknowledgements for progress, stops the
nodes (SIGINT) when the source has finished, and collects what the mapper wrote to --out.
Where the source has ground truth, it evaluates the run like `rigsplat run` does.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from rigsplat import slam_topics as topics
from rigsplat.ros_env import claim_domain_id, ros_environment

SLAM_NODES = ("gs_tracker", "gs_mapper", "gs_loop")
READY = {"/rig/frame": 1, topics.TRACKED_FRAME: 2, topics.MAP_UPDATES: 2, topics.LOOP_PROPOSAL: 1}


def node_command(module: str, parameters: dict[str, Any], params_file: str | None) -> list[str]:
    command = [sys.executable, "-m", f"{module}.node", "--ros-args"]
    if params_file:
        command += ["--params-file", params_file]
    for key, value in parameters.items():
        text = str(value).lower() if isinstance(value, bool) else str(value)
        command += ["-p", f"{key}:={text}"]
    return command


def launch(source_parameters: dict[str, Any], out: Path, lockstep: bool = True, params_file: str | None = None,
           config: str | None = None, expected_frames: int | None = None, progress: bool = True,
           timeout_s: float = 3600.0, domain_id: int | None = None) -> dict[str, Any]:
    """Run the suite once over a rig_driver source; returns what was collected. domain_id:
    default, one no other rigsplat run on this machine holds."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    env = ros_environment(domain_id=claim_domain_id() if domain_id is None else domain_id, localhost_only=True,
                          ros_home=tempfile.mkdtemp(prefix="rigsplat-launch-"))
    common = {"config": config} if config else {}
    logs = {name: open(out / f"{name}.log", "w") for name in (*SLAM_NODES, "rig_driver")}
    processes: dict[str, subprocess.Popen] = {}
    started = time.monotonic()

    def start(name: str, module: str, parameters: dict) -> None:
        processes[name] = subprocess.Popen(node_command(module, parameters, params_file), env=env,
                                           stdout=logs[name], stderr=subprocess.STDOUT)

    watcher = _Watcher(env)
    try:
        start("gs_tracker", "gs_tracker", {**common, "lockstep": lockstep,
                                           "replica_out": str(out / "tracker_replica.ply")})
        start("gs_mapper", "gs_mapper", {**common, "out_dir": str(out)})
        start("gs_loop", "gs_loop", common)
        watcher.wait_ready(processes, READY, timeout_s=120.0)
        # The driver holds its first frame until it has matched the tracker itself: a reliable
        # volatile frame sent before that is lost, and lockstep would wait out its timeout.
        start("rig_driver", "rig_driver", {**source_parameters, "lockstep": lockstep, "reliable_frames": True,
                                           "publish_camera_topics": False, "ack_timeout_s": 120.0,
                                           "wait_for_subscribers": 1})
        acked = watcher.follow(processes, expected_frames, progress, deadline=started + timeout_s)
    finally:
        for name in ("rig_driver", *SLAM_NODES):
            process = processes.get(name)
            if process is not None and process.poll() is None:
                process.send_signal(signal.SIGINT)
        for name, process in processes.items():
            try:
                process.wait(timeout=60)
            except subprocess.TimeoutExpired:
                process.kill()
        watcher.close()
        for handle in logs.values():
            handle.close()
    return {"frames_acknowledged": acked, "wall_s": time.monotonic() - started,
            "exit_codes": {name: p.returncode for name, p in processes.items()}, "out": str(out)}


class _Watcher:
    """A plain rclpy node in the launcher: readiness checks and progress from the acks."""

    def __init__(self, env: dict[str, str]):
        # rclpy reads the DDS settings from this process's environment; they are put back on close.
        dds = {k: v for k, v in env.items() if k.startswith(("ROS_", "FASTRTPS", "FASTDDS", "RMW"))}
        self._saved = {k: os.environ.get(k) for k in dds}
        os.environ.update(dds)
        import rclpy
        from gs_core import rosmsg
        from rigsplat.rosutil import RELIABLE_QOS, message_type
        self.rclpy = rclpy
        rclpy.init()
        self.node = rclpy.create_node("rigsplat_launch")
        self.acked = 0
        self.node.create_subscription(message_type(rosmsg.FRAME_ACK), topics.FRAME_ACK, self._on_ack, RELIABLE_QOS,
                                      raw=True)

    def _on_ack(self, _data: bytes) -> None:
        self.acked += 1

    def wait_ready(self, processes: dict, wanted: dict[str, int], timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            dead = [name for name, p in processes.items() if p.poll() is not None]
            if dead:
                raise RuntimeError(f"{', '.join(dead)} exited during start-up; see the logs")
            if all(self.node.count_subscribers(topic) >= count for topic, count in wanted.items()):
                return
            self.rclpy.spin_once(self.node, timeout_sec=0.1)
        raise RuntimeError(f"the SLAM nodes did not subscribe within {timeout_s:.0f} s")

    def follow(self, processes: dict, expected: int | None, progress: bool, deadline: float) -> int:
        """Until rig_driver has finished (or a SLAM node died, or the deadline passed)."""
        from tqdm import tqdm
        bar = tqdm(total=expected, desc="frames mapped", unit="frame", disable=not progress, dynamic_ncols=True)
        while processes["rig_driver"].poll() is None and time.monotonic() < deadline:
            dead = [name for name in SLAM_NODES if processes[name].poll() is not None]
            if dead:
                bar.close()
                raise RuntimeError(f"{', '.join(dead)} exited during the run; see the logs")
            self.rclpy.spin_once(self.node, timeout_sec=0.2)
            bar.update(self.acked - bar.n)
        end = time.monotonic() + 5.0          # the last acknowledgement in flight
        while time.monotonic() < end and (expected is None or self.acked < expected):
            self.rclpy.spin_once(self.node, timeout_sec=0.1)
        bar.update(self.acked - bar.n)
        bar.close()
        return self.acked

    def close(self) -> None:
        self.node.destroy_node()
        if self.rclpy.ok():
            self.rclpy.shutdown()
        for key, value in self._saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
