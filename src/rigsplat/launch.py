"""`rigsplat launch`: the node suite as separate processes, on a private DDS domain.

    rig_driver (bag | sim) --/rig/frame--> gs_tracker --/slam/tracked_frame--> gs_mapper, gs_loop
    gs_mapper --/map/updates--> gs_tracker, gs_loop;  gs_loop --/loop/closure--> gs_mapper
    gs_mapper --/loop/applied--> gs_tracker, gs_loop; gs_mapper --/rig/frame_ack--> rig_driver

The launcher starts the SLAM nodes, waits until each has subscribed to what it needs,
then starts rig_driver; it follows the mapper's acknowledgements for progress. A mapper or
loop server that dies is started again (the mapper resumes from the state it saves every
few frames; the tracker's lockstep watchdog resends what the dead one missed); a tracker
that dies ends the run. When the source has finished it asks gs_loop for a global
optimisation (the loop candidates still held at the end of a sequence), waits for the
mapper to apply what it proposes, stops the nodes (SIGINT) and collects what the mapper
wrote to --out, with each node's counts (<node>.counts.json). Where the source has ground
truth, the CLI evaluates the run like `rigsplat run` does.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

from gs_core.state import STATE_FILE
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
        command += ["-p", f"{key}:={text or repr('')}"]      # rcl refuses a bare "key:="
    return command


RESTARTABLE = ("gs_mapper", "gs_loop")


def launch(source_parameters: dict[str, Any], out: Path, lockstep: bool = True, params_file: str | None = None,
           config: str | None = None, expected_frames: int | None = None, progress: bool = True,
           timeout_s: float = 3600.0, domain_id: int | None = None,
           node_parameters: dict[str, dict[str, Any]] | None = None, max_restarts: int = 3,
           on_progress: Callable[[int, dict], None] | None = None, optimise_at_end: bool = True,
           localhost_only: bool = True) -> dict[str, Any]:
    """Run the suite once over a rig_driver source; returns what was collected. domain_id:
    default, one no other rigsplat run on this machine holds. node_parameters: per node
    name, parameters over the launcher's. on_progress(frames acknowledged, processes) runs
    while the source plays (tests use it to kill nodes). localhost_only False lets a live
    rig's camera drivers on other hosts be seen."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    env = ros_environment(domain_id=claim_domain_id() if domain_id is None else domain_id, localhost_only=localhost_only,
                          ros_home=tempfile.mkdtemp(prefix="rigsplat-launch-"))
    # Node logs go to files: unbuffered, so a stalled run's log says where it stands.
    env.update(PYTHONUNBUFFERED="1", RCUTILS_LOGGING_BUFFERED_STREAM="0")
    common = {"config": config} if config else {}
    overrides = node_parameters or {}
    logs = {name: open(out / f"{name}.log", "w") for name in (*SLAM_NODES, "rig_driver")}
    processes: dict[str, subprocess.Popen] = {}
    restarts: dict[str, int] = {name: 0 for name in SLAM_NODES}
    started = time.monotonic()
    own = {
        "gs_tracker": {"lockstep": lockstep, "replica_out": str(out / "tracker_replica.ply"), "min_consumers": 2},
        "gs_mapper": {"out_dir": str(out)},
        "gs_loop": {"replica_out": str(out / "loop_replica.ply")},
    }

    def start(name: str, parameters: dict) -> None:
        parameters = {**parameters, **overrides.get(name, {})}
        processes[name] = subprocess.Popen(node_command(name, parameters, params_file), env=env,
                                           stdout=logs[name], stderr=subprocess.STDOUT)

    def start_slam_node(name: str, resume: bool = False) -> None:
        parameters = {**common, **own[name], "counts_out": str(out / f"{name}.counts.json")}
        if resume:
            parameters["resume"] = True
        start(name, parameters)

    def restart(name: str) -> None:
        """A dead SLAM node: start it again where that is safe, else raise."""
        code = processes[name].returncode
        if name not in RESTARTABLE or restarts[name] >= max_restarts:
            raise RuntimeError(f"{name} exited (code {code}) during the run; see {out / (name + '.log')}")
        restarts[name] += 1
        resume = name == "gs_mapper" and (out / "state" / STATE_FILE).exists()
        logs[name].write(f"\n--- rigsplat launch: {name} exited (code {code}); restart {restarts[name]}"
                         f"{' from the saved state' if resume else ''} ---\n")
        logs[name].flush()
        start_slam_node(name, resume)

    watcher = _Watcher(env)
    acked = 0
    loops = {}
    try:
        for name in SLAM_NODES:
            start_slam_node(name)
        watcher.wait_ready(processes, READY, timeout_s=120.0)
        # The driver holds its first frame until it has matched the tracker itself (a reliable
        # volatile frame sent before that is lost, and lockstep would wait out its timeout) and
        # every SLAM node has matched its latched calibration (a short replay can be over
        # before a slow discovery completes, and the calibration leaves with the driver).
        start("rig_driver", {**source_parameters, "lockstep": lockstep, "reliable_frames": True,
                             "publish_camera_topics": False, "ack_timeout_s": 120.0, "wait_for_subscribers": 1,
                             "wait_for_calibration_subscribers": len(SLAM_NODES), "wait_timeout_s": 60.0})
        try:
            acked = watcher.follow(processes, expected_frames, progress, started + timeout_s, restart, on_progress)
        except KeyboardInterrupt:     # Ctrl-C: stop (the nodes save what they have), no optimisation
            acked, optimise_at_end = watcher.acked, False
        if optimise_at_end:
            loops = watcher.optimise(processes, restart, deadline=started + timeout_s)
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
    counts = {}
    for name in SLAM_NODES:
        path = out / f"{name}.counts.json"
        counts[name] = json.loads(path.read_text()) if path.exists() else None
    return {"frames_acknowledged": acked, "wall_s": time.monotonic() - started,
            "exit_codes": {name: p.returncode for name, p in processes.items()}, "restarts": restarts,
            "final_optimisation": loops, "loops_applied": watcher.loops, "counts": counts, "out": str(out)}


class _Watcher:
    """A plain rclpy node in the launcher: readiness checks and progress from the acks."""

    def __init__(self, env: dict[str, str]):
        # rclpy reads the DDS settings from this process's environment; they are put back on close.
        dds = {k: v for k, v in env.items() if k.startswith(("ROS_", "FASTRTPS", "FASTDDS", "RMW"))}
        self._saved = {k: os.environ.get(k) for k in dds}
        os.environ.update(dds)
        import rclpy
        from gs_core import rosmsg, rosmsg_map
        from rigsplat.rosutil import MAP_QOS, RELIABLE_QOS, message_type
        self.rclpy = rclpy
        rclpy.init()
        self.node = rclpy.create_node("rigsplat_launch")
        self.acked = 0
        self.applied = 0
        self.loops: list[dict] = []          # the loop closures the mapper applied
        self.node.create_subscription(message_type(rosmsg.FRAME_ACK), topics.FRAME_ACK, self._on_ack, RELIABLE_QOS,
                                      raw=True)
        self.node.create_subscription(message_type(rosmsg_map.LOOP_CLOSURE), topics.LOOP_APPLIED, self._on_applied,
                                      MAP_QOS, raw=True)
        from rclpy.action import ActionClient
        self.GlobalOptimise = message_type("gs_interfaces/action/GlobalOptimise")
        self.optimise_client = ActionClient(self.node, self.GlobalOptimise, "/gs_loop/optimise")

    def _on_ack(self, _data: bytes) -> None:
        self.acked += 1

    def _on_applied(self, data: bytes) -> None:
        from gs_core import rosmsg, rosmsg_map
        msg = rosmsg.deserialize(data, rosmsg_map.LOOP_CLOSURE)
        self.applied += 1
        self.loops.append({"frame_i": int(msg.frame_i), "frame_j": int(msg.frame_j),
                           "correction_m": float(msg.correction_m)})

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

    def follow(self, processes: dict, expected: int | None, progress: bool, deadline: float,
               restart: Callable[[str], None], on_progress=None) -> int:
        """Until rig_driver has finished (or the deadline passed); dead SLAM nodes go to restart()."""
        from tqdm import tqdm
        bar = tqdm(total=expected, desc="frames mapped", unit="frame", disable=not progress, dynamic_ncols=True)
        try:
            while processes["rig_driver"].poll() is None and time.monotonic() < deadline:
                self._restart_dead(processes, restart)
                self.rclpy.spin_once(self.node, timeout_sec=0.2)
                bar.update(self.acked - bar.n)
                if on_progress is not None:
                    on_progress(self.acked, processes)
            end = time.monotonic() + 5.0          # the last acknowledgement in flight
            while time.monotonic() < end and (expected is None or self.acked < expected):
                self.rclpy.spin_once(self.node, timeout_sec=0.1)
            bar.update(self.acked - bar.n)
        finally:
            bar.close()
        return self.acked

    @staticmethod
    def _restart_dead(processes: dict, restart: Callable[[str], None]) -> None:
        for name in SLAM_NODES:
            if processes[name].poll() is not None:
                restart(name)

    def optimise(self, processes: dict, restart: Callable[[str], None], deadline: float) -> dict:
        """gs_loop's global optimisation, then (if it proposed a loop) the mapper applying it.

        The client exists since the start of the run: a client made just now is not yet
        known to the server, and its goal or the answer can be lost. A goal still not
        answered after a while (a loop server restarted late) is sent again."""
        if not self.optimise_client.wait_for_server(timeout_sec=30.0):
            return {"success": False, "message": "gs_loop's optimise action did not answer"}
        applied_before = self.applied
        result_future = None
        for attempt in range(1, 4):
            goal = self.optimise_client.send_goal_async(self.GlobalOptimise.Goal())
            give_up = min(deadline, time.monotonic() + 15.0)
            while time.monotonic() < give_up and not goal.done():
                self._restart_dead(processes, restart)
                self.rclpy.spin_once(self.node, timeout_sec=0.2)
            if goal.done():
                break
        else:
            return {"success": False, "message": "no answer to three goals"}
        if not goal.result().accepted:
            return {"success": False, "message": "goal refused"}
        result_future = goal.result().get_result_async()
        while time.monotonic() < deadline and not result_future.done():
            self._restart_dead(processes, restart)
            self.rclpy.spin_once(self.node, timeout_sec=0.2)
        if not result_future.done():
            return {"success": False, "message": "no result before the deadline"}
        result = result_future.result().result
        summary = {"success": result.success, "message": result.message, "goals_sent": attempt,
                   "loops_proposed": result.loops_proposed, "loops_accepted": result.loops_accepted}
        # The mapper's Gaussian update and bundle adjustment take a while; its /loop/applied ends it.
        while result.loops_accepted and self.applied == applied_before and time.monotonic() < deadline:
            self._restart_dead(processes, restart)
            self.rclpy.spin_once(self.node, timeout_sec=0.2)
        summary["applied"] = self.applied - applied_before
        if summary["applied"]:
            end = time.monotonic() + 3.0      # the tracker and loop server take the correction too
            while time.monotonic() < end:
                self.rclpy.spin_once(self.node, timeout_sec=0.1)
        return summary

    def close(self) -> None:
        self.node.destroy_node()
        if self.rclpy.ok():
            self.rclpy.shutdown()
        for key, value in self._saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
