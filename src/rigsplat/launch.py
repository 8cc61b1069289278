"""`rigsplat launch`: the node suite as separate processes, on a private DDS domain.

    rig_driver (bag | sim) --rig/frame--> gs_tracker --slam/tracked_frame--> gs_mapper, gs_loop
    gs_mapper --map/updates--> gs_tracker, gs_loop;  gs_loop --loop/closure--> gs_mapper
    gs_mapper --loop/applied--> gs_tracker, gs_loop; gs_mapper --rig/frame_ack--> rig_driver

The topics are relative: `namespace` NS puts every node in /NS (`-r __ns:=/NS`), so its
topics are /NS/rig/frame, ..., and prefixes every TF frame id with `NS/` (frame_prefix);
/tf, /tf_static, /clock and /diagnostics stay global.

The launcher starts the SLAM nodes, waits until each has subscribed to what it needs,
then starts rig_driver; it follows the mapper's acknowledgements for progress. A mapper or
loop server that dies is started again (the mapper resumes from the state it saves every
few frames; the tracker's lockstep watchdog resends what the dead one missed), but not
into the same failure: one that dies again within `restart_window_s` of its restart (or,
the mapper, before it has mapped a frame since) ends the run, with the node and its log
named, as a tracker that dies does. When the source has finished it asks gs_loop for a
global optimisation (the loop candidates still held at the end of a sequence), waits for
the mapper to apply what it proposes, stops the nodes (SIGINT) and collects what the
mapper wrote to --out, with each node's counts (<node>.counts.json). A node that takes
long to stop (a mapper saving a large map) is SIGKILLed only after `stop_grace_s` seconds
in which neither its log nor (the mapper) what it writes to --out has changed, or after
`stop_limit_s` in all. Where the source has ground truth, the CLI evaluates the run like
`rigsplat run` does.

`lifecycle`: every node is a lifecycle node (lifecycle:=true), brought up through the standard
lifecycle_msgs services: the SLAM nodes are configured (each answers ~/change_state with
success and ~/get_state then says 'inactive'), the launcher waits for their subscriptions,
activates gs_mapper, gs_loop and gs_tracker in that order (each ready for what the next
sends), then starts, configures and activates rig_driver; a restarted node is brought up
the same way. A node that refuses a transition, does not answer, or dies on the way ends
the run with a LaunchError naming the node, the transition and its log.

A live launch (localhost_only False) uses the profile that reaches other hosts, prints
what that exposes, and switches off every service that changes the run (LIVE_CLOSED_SERVICES:
anyone on the domain could wipe, replace or move the map, stall a node or fill the disk)
unless allow_remote_services; the mapper then refines on idle time only, not at the end.
"""
from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

from gs_conversions import names
from gs_conversions.authentication import KEY_ENV, Authenticator, AuthKeyError, new_key
from gs_node.ros_env import (CONFIG, LAUNCHER_PID_ENV, claim_domain_id, exposure_notice, held_domain_lock_fds,
                              ros_environment, write_peer_profile)
from gs_node.teardown import STACK_DUMP_SIGNAL

SLAM_NODES = ("gs_tracker", "gs_mapper", "gs_loop")
BACKGROUND_NODES = ("gs_mapper", "gs_loop")
# Off by default: a niced loop server can miss the loop a live frame offers, and beside busy
# work a niced mapper maps next to nothing (docs/results.md, "Live").
BACKGROUND_NICE = 0
STACK_DUMP_WAIT_S = 2.0
RVIZ_CONFIG = CONFIG / "rigsplat.rviz"
READY = {names.RigTopics(names.NODE_PREFIX).frame: 1, names.TRACKED_FRAME_TOPIC: 2, names.MAP_UPDATES_TOPIC: 2,
         names.LOOP_PROPOSAL_TOPIC: 1}


def slam_node_parameters(out: Path, lockstep: bool, background_nice: int = BACKGROUND_NICE) -> dict[str, dict]:
    """What the launcher sets on each SLAM node, over the nodes' defaults (a parameter file
    given to the launcher does not change these)."""
    own = {
        # Reliable and deep from rig_driver: the tracker takes every frame in at once, but a
        # burst (frames held while the calibration was on its way) must not overflow DDS.
        "gs_tracker": {"lockstep": lockstep, "replica_out": str(out / "tracker_replica.ply"), "min_consumers": 2,
                       "out_dir": str(out), "input_reliability": "reliable", "input_depth": 100},
        # Lockstep refines a fixed count per frame (mapping.refine_per_frame), never on idle
        # time, so that a replay gives the offline run's map.
        "gs_mapper": {"out_dir": str(out), **({"idle_refine_s": 0.0} if lockstep else {})},
        "gs_loop": {"replica_out": str(out / "loop_replica.ply")},
    }
    if not lockstep and background_nice:
        # Free-running, all three compute at once on the same cores: mapping and the loop
        # search can wait, a live pose cannot.
        for name in BACKGROUND_NODES:
            own[name]["nice"] = background_nice
    return own


def node_command(module: str, parameters: dict[str, Any], params_file: str | None,
                 namespace: str | None = None, log_level: str | None = None) -> list[str]:
    """log_level: the node's own logger at that level (debug: the tracker's and the mapper's
    seconds per frame); rcl's and rmw's loggers stay as they are."""
    command = [sys.executable, "-m", f"{module}.node", "--ros-args"]
    if namespace:
        command += ["-r", f"__ns:={namespaced(namespace)}"]
    if log_level:
        logger = ".".join([*namespaced(namespace)[1:].split("/"), module] if namespace else [module])
        command += ["--log-level", f"{logger}:={log_level}"]
    if params_file:
        command += ["--params-file", params_file]
    for key, value in parameters.items():
        text = str(value).lower() if isinstance(value, bool) else str(value)
        command += ["-p", f"{key}:={text or repr('')}"]      # rcl refuses a bare "key:="
    return command


def namespaced(namespace: str) -> str:
    """'/robot1' of 'robot1', '/robot1', 'robot1/'; ValueError for what ROS refuses as a namespace."""
    name = "/" + namespace.strip("/")
    parts = name[1:].split("/")
    if not name[1:] or not all(part and (part[0].isalpha() or part[0] == "_") and
                               all(c.isalnum() or c == "_" for c in part) for part in parts):
        raise ValueError(f"namespace {namespace!r}: letters, digits and '_' in '/'-separated words, "
                         "each not starting with a digit")
    return name


def netns_addresses(netns: str) -> tuple[str, str]:
    """(this namespace's address, the address in network namespace `netns`) of the link between
    them (a veth pair): its IPv4 address in `netns` and the source address this namespace's
    route to it uses. LaunchError where there is none (no such namespace, no ip, not root)."""
    try:
        shown = subprocess.run(["ip", "-n", netns, "-4", "-o", "addr", "show", "scope", "global"], check=True,
                               capture_output=True, text=True).stdout
        theirs = [line.split()[3].split("/")[0] for line in shown.splitlines() if " inet " in line]
        route = subprocess.run(["ip", "-4", "-o", "route", "get", theirs[0]], check=True, capture_output=True,
                               text=True).stdout if theirs else ""
    except (OSError, subprocess.CalledProcessError) as exc:
        raise LaunchError(f"network namespace {netns}: {getattr(exc, 'stderr', None) or exc}") from exc
    ours = route.split(" src ")[1].split()[0] if " src " in route else None
    if not theirs or not ours:
        raise LaunchError(f"network namespace {netns}: no IPv4 address in it, or no route to it from here")
    return ours, theirs[0]


def frame_prefix(namespace: str | None) -> str:
    """The TF frame prefix of a namespace: 'robot1/' for /robot1."""
    return namespaced(namespace)[1:] + "/" if namespace else ""


RESTARTABLE = ("gs_mapper", "gs_loop")
# lifecycle: the SLAM nodes are activated in this order, rig_driver after them.
ACTIVATION_ORDER = ("gs_mapper", "gs_loop", "gs_tracker")
TRANSITION_TIMEOUT_S = 120.0      # a node's ~/change_state: to appear (a node imports torch) and to answer
DRAIN_QUIET_S = 10.0          # after the source ends: stop once no frame was mapped for this long
# ... unless the tracker or the mapper says on /diagnostics that frames still wait: then up to
# this long without an acknowledgement (a stalled mapper), with a warning.
DRAIN_STALL_S = 300.0


class LaunchError(RuntimeError):
    """The run cannot go on; the message names the node and its log."""


def log_hint(log: Path, lines: int = 3) -> str:
    """'see LOG (it ends: ...)', on one line, for an error that ends a run."""
    try:
        text = [line.strip() for line in log.read_text(errors="replace").splitlines() if line.strip()]
    except OSError:
        text = []
    tail = " | ".join(text[-lines:])
    return f"see {log}" + (f" (it ends: {tail[-400:]})" if tail else "")


def exit_causes(exit_codes: dict[str, int | None], log_dir: Path) -> list[str]:
    """A line per node that exited with an error, with the end of its log (where the cause is)."""
    return [f"{name} exited with code {code}; {log_hint(log_dir / f'{name}.log')}"
            for name, code in exit_codes.items() if code not in (0, None)]


# Per node, the switches of the services that change the run.
LIVE_CLOSED_SERVICES = {
    "gs_mapper": ("allow_reset", "allow_load", "allow_save", "allow_refine"),
    "gs_tracker": ("allow_set_pose", "allow_pause"),
    "rig_driver": ("allow_pause",),
}


def live_service_parameters(localhost_only: bool, allow_remote_services: bool | None) -> dict[str, dict[str, bool]]:
    """Per node, the service switches to override: closed on a live domain unless asked for."""
    if allow_remote_services is None:
        allow_remote_services = localhost_only
    if allow_remote_services:
        return {}
    return {node: {switch: False for switch in switches} for node, switches in LIVE_CLOSED_SERVICES.items()}


def watch_notice(env: dict[str, str]) -> str:
    """Which domain the run is on and the environment a viewer needs to see it: a private domain
    no one is told of cannot be watched, and a viewer finds nodes on the loopback profile
    only with the same profile."""
    # FASTRTPS_: the name the wheels' Fast DDS 2.14 reads (FASTDDS_ is only read from 3.0 on).
    names = ("ROS_DOMAIN_ID", "FASTRTPS_DEFAULT_PROFILES_FILE", "ROS_AUTOMATIC_DISCOVERY_RANGE")
    settings = " ".join(f"{name}={env[name]}" for name in names if env.get(name))
    return (f"the nodes are on ROS_DOMAIN_ID {env.get('ROS_DOMAIN_ID', '0')}; to watch them (RViz, Foxglove "
            f"bridge, ros2 topic), start the viewer with: {settings} (fixed frame 'map'; /slam/path, "
            f"/map/cloud, /map/grid, /map/render/image, /tf; RViz: rviz2 -d {RVIZ_CONFIG})")


def launch(source_parameters: dict[str, Any], out: Path, lockstep: bool = True, params_file: str | None = None,
           config: str | None = None, expected_frames: int | None = None, progress: bool = True,
           timeout_s: float = 3600.0, domain_id: int | None = None,
           node_parameters: dict[str, dict[str, Any]] | None = None, max_restarts: int = 3,
           on_progress: Callable[[int, dict], None] | None = None, optimise_at_end: bool = True,
           localhost_only: bool = True, allow_remote_services: bool | None = None, stop_grace_s: float = 60.0,
           stop_limit_s: float = 3600.0, restart_window_s: float = 20.0,
           namespace: str | None = None, transport: str = "shm", mapper_netns: str | None = None,
           lifecycle: bool = False, node_log_level: str | None = None,
           background_nice: int = BACKGROUND_NICE) -> dict[str, Any]:
    """Run the suite once over a rig_driver source; returns what was collected. domain_id:
    default, one no other rigsplat run on this machine holds. node_parameters: per node
    name, parameters over the launcher's. on_progress(frames acknowledged, processes) runs
    while the source plays (tests use it to kill nodes). localhost_only False lets a live
    rig's camera drivers on other hosts be seen. allow_remote_services (default: localhost_only)
    leaves the LIVE_CLOSED_SERVICES open. stop_grace_s, stop_limit_s and
    restart_window_s: see the module. namespace: every node in /NAMESPACE, its TF frames
    prefixed NAMESPACE/. transport "udp": every process (the nodes and the launcher's own
    participant) on the loopback profile without shared memory, as between two hosts.
    mapper_netns NAME: gs_mapper runs in that network namespace (`ip netns exec NAME`, root
    only), the other processes here; every process on a UDPv4-only profile naming the two
    addresses of the link between them (netns_addresses), written to OUT/fastdds_profile_netns.xml.
    lifecycle: lifecycle nodes, configured and activated by the launcher (see the module).
    node_log_level: every node's own logger at that level (node_command).
    background_nice: without lockstep, the niceness of BACKGROUND_NODES (slam_node_parameters).
    A run that cannot go on raises LaunchError."""
    from rclpy.executors import ExternalShutdownException
    if namespace:
        namespace = namespaced(namespace)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    env = ros_environment(domain_id=claim_domain_id() if domain_id is None else domain_id,
                          localhost_only=localhost_only, ros_home=tempfile.mkdtemp(prefix="rigsplat-launch-"),
                          transport=transport)
    prefix = {}
    if mapper_netns:
        profile = write_peer_profile(out / "fastdds_profile_netns.xml", list(netns_addresses(mapper_netns)))
        env.update(FASTDDS_DEFAULT_PROFILES_FILE=str(profile), FASTRTPS_DEFAULT_PROFILES_FILE=str(profile),
                   ROS_AUTOMATIC_DISCOVERY_RANGE="SYSTEM_DEFAULT")
        prefix["gs_mapper"] = ["ip", "netns", "exec", mapper_netns]
    # Node logs go to files: unbuffered, so a stalled run's log says where it stands.
    env.update(PYTHONUNBUFFERED="1", RCUTILS_LOGGING_BUFFERED_STREAM="0")
    # The run's key (gs_conversions.authentication): the user's, to share it, else a new one.
    env[KEY_ENV] = env.get(KEY_ENV) or new_key()
    try:
        Authenticator.from_environment(env)
    except AuthKeyError as exc:
        raise LaunchError(str(exc)) from exc
    print(f"launch: {watch_notice(env)}", file=sys.stderr, flush=True)
    exposure = exposure_notice(env)
    if not localhost_only:
        print(f"launch: {exposure}", file=sys.stderr, flush=True)
    common = {"config": config} if config else {}
    if namespace:
        common["frame_prefix"] = frame_prefix(namespace)
    # A replay runs on the recording's time: rig_driver publishes it on /clock, and every node
    # stamps what is not data (diagnostics, renders, loop updates) with it (timers stay steady).
    replay_clock = {"use_sim_time": True} if source_parameters.get("source") != "live" else {}
    common.update(replay_clock)
    overrides = {**(node_parameters or {})}
    for name, switches in live_service_parameters(localhost_only, allow_remote_services).items():
        overrides[name] = {**switches, **overrides.get(name, {})}
    if not localhost_only:
        opened = [f"{name}/{switch}" for name, switches in LIVE_CLOSED_SERVICES.items() for switch in switches
                  if overrides.get(name, {}).get(switch) is not False]
        print("launch: the services that change the run (reset, load, save, refine, set_pose, pause) are " +
              (f"OPEN to everyone on the domain: {', '.join(opened)}" if opened
               else "closed (--allow-remote-services opens them)"), file=sys.stderr, flush=True)
    logs = {name: open(out / f"{name}.log", "w") for name in (*SLAM_NODES, "rig_driver")}
    processes: dict[str, subprocess.Popen] = {}
    restarts: dict[str, int] = {name: 0 for name in SLAM_NODES}
    started_at: dict[str, float] = {}
    acked_at_start: dict[str, int] = {}
    started = time.monotonic()
    own = slam_node_parameters(out, lockstep, background_nice)

    def start(name: str, parameters: dict) -> None:
        parameters = {**parameters, **({"lifecycle": True} if lifecycle else {}), **overrides.get(name, {})}
        command = prefix.get(name, []) + node_command(name, parameters, params_file, namespace, node_log_level)
        processes[name] = subprocess.Popen(command, env={**env, LAUNCHER_PID_ENV: str(os.getpid())},
                                           stdout=logs[name], stderr=subprocess.STDOUT,
                                           pass_fds=held_domain_lock_fds())
        started_at[name] = time.monotonic()
        acked_at_start[name] = watcher.acked

    def start_slam_node(name: str, resume: bool = False) -> None:
        parameters = {**common, **own[name], "counts_out": str(out / f"{name}.counts.json")}
        if resume:
            parameters["resume"] = True
        start(name, parameters)

    def restart(name: str) -> None:
        """A dead SLAM node: start it again where that is safe, else raise LaunchError."""
        code = processes[name].returncode
        logs[name].flush()
        hint = log_hint(out / f"{name}.log")
        if name not in RESTARTABLE:
            kept = out / "received"
            rerun = (f"; the frames it received are in {kept}: `rigsplat bag reindex {kept}` (if it was killed), "
                     f"then `rigsplat run {kept}`") if name == "gs_tracker" and kept.exists() else ""
            raise LaunchError(f"{name} exited (code {code}) during the run; {hint}{rerun}")
        if restarts[name]:
            up_s = time.monotonic() - started_at[name]
            idle = name == "gs_mapper" and watcher.acked == acked_at_start[name]
            if up_s < restart_window_s or idle:
                raise LaunchError(f"{name} exited again (code {code}) {up_s:.1f} s after restart {restarts[name]}"
                                  f"{', before mapping a frame' if idle else ''}: not restarting it into the same "
                                  f"failure; {hint}")
        if restarts[name] >= max_restarts:
            raise LaunchError(f"{name} exited (code {code}) after {max_restarts} restarts; {hint}")
        restarts[name] += 1
        from gs_core.state import STATE_FILE        # torch: not for the CLI's start, which reads this module
        resume = name == "gs_mapper" and (out / "state" / STATE_FILE).exists()
        logs[name].write(f"\n--- rigsplat launch: {name} exited (code {code}); restart {restarts[name]}"
                         f"{' from the saved state' if resume else ''} ---\n")
        logs[name].flush()
        start_slam_node(name, resume)
        if lifecycle:
            watcher.bring_up([name], processes, out, ("configure", "activate"))

    watcher = _Watcher(env, namespace)
    acked = 0
    loops, refinement = {}, {}
    try:
        for name in SLAM_NODES:
            start_slam_node(name)
        if lifecycle:          # a lifecycle node subscribes on configure
            watcher.bring_up(SLAM_NODES, processes, out, ("configure",))
        watcher.wait_ready(processes, READY, timeout_s=120.0, log_dir=out)
        if lifecycle:
            watcher.bring_up(ACTIVATION_ORDER, processes, out, ("activate",))
        # The driver holds its first frame until it has matched the tracker itself (a reliable
        # volatile frame sent before that is lost, and lockstep would wait out its timeout) and
        # every SLAM node has matched its latched calibration (a short replay can be over
        # before a slow discovery completes, and the calibration leaves with the driver).
        start("rig_driver", {**source_parameters, **replay_clock,
                             **({"frame_prefix": common["frame_prefix"]} if namespace else {}),
                             "lockstep": lockstep, "output_reliability": "reliable", "output_depth": 100,
                             "publish_camera_topics": False, "ack_timeout_s": 120.0, "wait_for_subscribers": 1,
                             "wait_for_calibration_subscribers": len(SLAM_NODES), "wait_timeout_s": 60.0})
        if lifecycle:
            watcher.bring_up(["rig_driver"], processes, out, ("configure", "activate"))
        try:
            acked = watcher.follow(processes, expected_frames, progress, started + timeout_s, restart, on_progress)
        # Ctrl-C: stop (the nodes save what they have), no optimisation. rclpy's own SIGINT
        # handler may get there first and end the spin with ExternalShutdownException.
        except (KeyboardInterrupt, ExternalShutdownException):
            acked, optimise_at_end = watcher.acked, False
        if optimise_at_end:
            loops = watcher.optimise(processes, restart, deadline=started + timeout_s)
            if overrides.get("gs_mapper", {}).get("allow_refine") is False:
                refinement = {"success": False, "message": "not run: ~/refine is closed (allow_refine:=false); "
                              "the mapper refined on idle time"}
            else:
                refinement = watcher.refine(processes, restart, deadline=started + timeout_s)
            print(f"launch: map refinement: {refinement['message']}", file=sys.stderr, flush=True)
    finally:
        ordered = {name: processes[name] for name in ("rig_driver", *SLAM_NODES) if name in processes}
        killed = stop_processes(ordered, lambda name: node_output_signature(out, name), grace_s=stop_grace_s,
                                limit_s=stop_limit_s)
        for name, why in killed.items():
            logs[name].write(f"\n--- rigsplat launch: SIGKILLed {name}: {why} ---\n")
            print(f"launch: SIGKILLed {name}: {why}; see {out / (name + '.log')}", file=sys.stderr, flush=True)
        watcher.close()
        for handle in logs.values():
            handle.close()
    counts = {}
    for name in SLAM_NODES:
        path = out / f"{name}.counts.json"
        counts[name] = json.loads(path.read_text()) if path.exists() else None
    done = watcher.source_done_at
    return {"frames_acknowledged": acked, "wall_s": time.monotonic() - started,
            # the source's end to the outputs written (the mapper writes the map as it stops)
            "last_frame_to_final_map_s": None if done is None else time.monotonic() - done,
            "exit_codes": {name: p.returncode for name, p in processes.items()}, "restarts": restarts,
            "final_optimisation": loops, "final_refinement": refinement,
            "loops_applied": watcher.loops, "counts": counts, "out": str(out),
            "killed_at_stop": killed, "exposure": exposure, "unauthenticated": watcher.unauthenticated}


def node_output_signature(out: Path, name: str) -> tuple:
    """What changes while a node makes progress: its log and, the mapper's, what it writes to
    --out (a large map being saved shows there, not in the log)."""
    watched = [out / f"{name}.log"]
    if name == "gs_mapper":
        watched += [p for p in (*out.iterdir(), *(out / "state").glob("*")) if p.is_file() and p.suffix != ".log"]
    return file_signature(watched)


def file_signature(paths) -> tuple:
    """(path, size, mtime) of each existing file: what changes while a process writes."""
    signature = []
    for path in paths:
        try:
            info = os.stat(path)
        except OSError:
            continue
        signature.append((str(path), info.st_size, info.st_mtime_ns))
    return tuple(sorted(signature))


def stop_processes(processes: dict[str, subprocess.Popen], progress: Callable[[str], object],
                   grace_s: float, limit_s: float, poll_s: float = 0.5) -> dict[str, str]:
    """SIGINT every running process (in the given order), then wait for them. One is SIGKILLed
    only once progress(name) has stayed the same for grace_s, or limit_s after the SIGINT:
    a node saving a large map is still writing. Returns {name: why} of those killed."""
    for process in processes.values():
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
    asked = time.monotonic()
    seen = {name: progress(name) for name in processes}
    changed = dict.fromkeys(processes, asked)
    killed: dict[str, str] = {}
    while any(p.poll() is None for p in processes.values()):
        time.sleep(poll_s)
        now = time.monotonic()
        for name, process in processes.items():
            if process.poll() is not None:
                continue
            current = progress(name)
            if current != seen[name]:
                seen[name], changed[name] = current, now
            if now - changed[name] >= grace_s or now - asked >= limit_s:
                # Its stacks to its log first (gs_node.teardown), so the hang can be read.
                process.send_signal(STACK_DUMP_SIGNAL)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    process.wait(timeout=STACK_DUMP_WAIT_S)
                process.kill()
                process.wait()
                killed[name] = (f"no progress (log or output) for {now - changed[name]:.0f} s after SIGINT"
                                if now - asked < limit_s else f"still running {limit_s:.0f} s after SIGINT")
    return killed


class _Watcher:
    """A plain rclpy node in the launcher: readiness checks and progress from the acks."""

    def __init__(self, env: dict[str, str], namespace: str | None = None):
        # rclpy reads the DDS settings from this process's environment; they are put back on close.
        dds = {k: v for k, v in env.items() if k.startswith(("ROS_", "FASTRTPS", "FASTDDS", "RMW"))}
        self._saved = {k: os.environ.get(k) for k in dds}
        os.environ.update(dds)
        import rclpy
        from gs_node.rosutil import MAP_QOS, RELIABLE_QOS, message_type
        self.rclpy = rclpy
        rclpy.init()
        # In the nodes' namespace: the relative topics below are theirs.
        self.node = rclpy.create_node("rigsplat_launch", namespace=namespace or "")
        self.acked = 0
        self.source_done_at: float | None = None        # when rig_driver finished
        self._acked_frames: set[int] = set()
        self.applied = 0
        self.loops: list[dict] = []          # the loop closures the mapper applied
        self.auth = Authenticator.from_environment(env)
        self.unauthenticated = 0             # acks and loop closures not from this run's nodes
        # Deep: acks queue up while the launcher is busy (a supervisor hook, an optimise call).
        self.node.create_subscription(message_type(names.FRAME_ACK_TYPE), names.FRAME_ACK_TOPIC, self._on_ack,
                                      MAP_QOS, raw=True)
        self.node.create_subscription(message_type(names.LOOP_CLOSURE_TYPE), names.LOOP_APPLIED_TOPIC,
                                      self._on_applied, MAP_QOS, raw=True)
        self.namespace = namespace or ""
        self.node_values: dict[str, dict[str, str]] = {}     # node name -> its last /diagnostics values
        self.node.create_subscription(message_type(names.DIAGNOSTIC_ARRAY_TYPE), names.DIAGNOSTICS_TOPIC,
                                      self._on_diagnostics, RELIABLE_QOS, raw=True)
        from rclpy.action import ActionClient
        self.GlobalOptimise = message_type(names.GLOBAL_OPTIMISE_TYPE)
        self.optimise_client = ActionClient(self.node, self.GlobalOptimise, "gs_loop/optimise")
        self._clients: dict[str, Any] = {}          # lifecycle services, by name
        # Made now, as the optimise client, so that discovery is over when the scan ends.
        self.refine_client = self.node.create_client(message_type(names.TRIGGER_TYPE), "gs_mapper/refine")

    def _on_ack(self, data: bytes) -> None:
        """Progress is the set of frames acknowledged: a repeated, foreign or garbled ack is no progress."""
        from gs_conversions import rosmsg
        if not self.auth.verify(names.FRAME_ACK_TYPE, data):
            self.unauthenticated += 1
            return
        try:
            self._acked_frames.add(int(rosmsg.deserialize(data, names.FRAME_ACK_TYPE).frame_index))
        except Exception:          # noqa: BLE001 - anyone on the domain can publish here
            return
        self.acked = len(self._acked_frames)

    def _on_diagnostics(self, data: bytes) -> None:
        from gs_conversions import rosmsg
        try:
            statuses = rosmsg.deserialize(data, names.DIAGNOSTIC_ARRAY_TYPE).status
            for status in statuses:
                namespace, _, node = str(status.name).rpartition("/")
                if namespace.strip("/") == self.namespace.strip("/") and node in SLAM_NODES:
                    self.node_values[node] = {str(v.key): str(v.value) for v in status.values}
        except Exception:          # noqa: BLE001 - anyone on the domain can publish here
            return

    def frames_left(self) -> int:
        """Frames the tracker took in that are not acknowledged yet (less those it failed to
        track, which no mapper will see), or that the tracker or the mapper report waiting (0
        where they have not said)."""
        def number(node: str, key: str) -> int:
            try:
                return int(float(self.node_values.get(node, {}).get(key, 0)))
            except ValueError:
                return 0
        unacknowledged = number("gs_tracker", "frames_received") - number("gs_tracker", "frames_not_kept") \
            - number("gs_tracker", "frames_failed") - number("gs_tracker", "frames_of_unregistered_stations") \
            - self.acked
        return max(unacknowledged, number("gs_tracker", "frames_waiting") + number("gs_mapper", "frames_waiting"), 0)

    def _on_applied(self, data: bytes) -> None:
        from gs_conversions import rosmsg
        if not self.auth.verify(names.LOOP_CLOSURE_TYPE, data):
            self.unauthenticated += 1
            return
        try:
            msg = rosmsg.deserialize(data, names.LOOP_CLOSURE_TYPE)
        except Exception:          # noqa: BLE001 - anyone on the domain can publish here
            return
        self.applied += 1
        self.loops.append({"frame_i": int(msg.frame_i), "frame_j": int(msg.frame_j),
                           "correction_m": float(msg.correction_m)})

    def wait_ready(self, processes: dict, wanted: dict[str, int], timeout_s: float, log_dir: Path) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            dead = [name for name, p in processes.items() if p.poll() is not None]
            if dead:
                raise LaunchError("; ".join(f"{name} exited during start-up (code {processes[name].returncode}): "
                                            f"{log_hint(log_dir / (name + '.log'))}" for name in dead))
            if all(self.node.count_subscribers(topic) >= count for topic, count in wanted.items()):
                return
            self.rclpy.spin_once(self.node, timeout_sec=0.1)
        raise LaunchError(f"the SLAM nodes did not subscribe within {timeout_s:.0f} s; see the logs in {log_dir}")

    def follow(self, processes: dict, expected: int | None, progress: bool, deadline: float,
               restart: Callable[[str], None], on_progress=None) -> int:
        """Until rig_driver has finished and the mapper has mapped what it sent (or the deadline
        passed); dead SLAM nodes go to restart()."""
        from tqdm import tqdm
        bar = tqdm(total=expected, desc="frames mapped", unit="frame", disable=not progress, dynamic_ncols=True)
        try:
            while processes["rig_driver"].poll() is None and time.monotonic() < deadline:
                self._restart_dead(processes, restart)
                self.rclpy.spin_once(self.node, timeout_sec=0.2)
                bar.update(self.acked - bar.n)
                if on_progress is not None:
                    on_progress(self.acked, processes)
            self.source_done_at = time.monotonic()
            # The source is done, but frames it sent may still be on their way through the
            # tracker and the mapper (a real-time replay queues them, and the tracker tracks the
            # frames it skipped): wait while they report frames left or acknowledgements keep
            # coming, until DRAIN_QUIET_S pass without one and none is left (or all expected
            # are in); DRAIN_STALL_S without an acknowledgement ends the wait regardless.
            last_ack, seen = time.monotonic(), self.acked
            while time.monotonic() < deadline and (expected is None or self.acked < expected):
                self.rclpy.spin_once(self.node, timeout_sec=0.1)
                self._restart_dead(processes, restart)
                if on_progress is not None:
                    on_progress(self.acked, processes)
                now = time.monotonic()
                if self.acked != seen:
                    last_ack, seen = now, self.acked
                    bar.update(self.acked - bar.n)
                quiet = now - last_ack
                if quiet >= DRAIN_QUIET_S and not self.frames_left():
                    break
                if quiet >= DRAIN_STALL_S:
                    print(f"launch: no frame acknowledged for {quiet:.0f} s while {self.frames_left()} are said to "
                          "wait; stopping", file=sys.stderr, flush=True)
                    break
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

    def refine(self, processes: dict, restart: Callable[[str], None], deadline: float) -> dict:
        """The mapper's end-of-scan map refinement (its ~/refine, bounded by its
        mapping.refine_end_seconds; progress is in its log)."""
        if not self.refine_client.wait_for_service(timeout_sec=30.0):
            return {"success": False, "message": "gs_mapper's refine service did not answer"}
        answer = self.refine_client.call_async(self.refine_client.srv_type.Request())
        while time.monotonic() < deadline and not answer.done():
            self._restart_dead(processes, restart)
            self.rclpy.spin_once(self.node, timeout_sec=0.2)
        if not answer.done():
            return {"success": False, "message": "no answer before the deadline"}
        return {"success": answer.result().success, "message": answer.result().message}

    # --- lifecycle ------------------------------------------------------------------------------
    def bring_up(self, nodes, processes: dict, log_dir: Path, transitions: tuple[str, ...],
                 timeout_s: float = TRANSITION_TIMEOUT_S) -> None:
        """Each of `nodes` through `transitions` ('configure', 'activate'), one node at a time,
        with lifecycle_msgs ChangeState on NODE/change_state; LaunchError where one fails."""
        for name in nodes:
            for transition in transitions:
                self._change_state(name, transition, processes, log_dir, timeout_s)

    def _change_state(self, name: str, transition: str, processes: dict, log_dir: Path, timeout_s: float) -> None:
        """One transition, checked with NODE/get_state. A request sent before this client has
        matched the node's service (a node just started, or restarted: the dead one's service
        can still look ready) is lost, so one unanswered is asked again, unless the node has
        got where it was sent meanwhile (ChangeState is not idempotent)."""
        from lifecycle_msgs.msg import Transition
        from gs_node.rosutil import message_type
        ChangeState, GetState = message_type(names.CHANGE_STATE_TYPE), message_type(names.GET_STATE_TYPE)
        ids = {"configure": (Transition.TRANSITION_CONFIGURE, "inactive"),
               "activate": (Transition.TRANSITION_ACTIVATE, "active")}
        transition_id, goal = ids[transition]
        deadline = time.monotonic() + timeout_s
        change = self._client(ChangeState, f"{name}/change_state")
        get = self._client(GetState, f"{name}/get_state")

        def failed(why: str) -> LaunchError:
            return LaunchError(f"{name}: lifecycle transition '{transition}' {why}; "
                               f"{log_hint(log_dir / (name + '.log'))}")
        while True:
            request = ChangeState.Request(transition=Transition(id=transition_id))
            answer = self._call(change, request, name, processes, deadline, failed)
            state = self._call(get, GetState.Request(), name, processes, deadline, failed)
            label = state.current_state.label if state is not None else None
            if answer is not None and not answer.success:
                raise failed(f"refused (ChangeState success=false; the node is {label or 'not answering'})")
            if label == goal:
                return
            if answer is not None:
                raise failed(f"answered success, but the node is {label or 'not answering'}, not {goal}")
            if time.monotonic() > deadline:
                raise failed(f"not answered within {timeout_s:.0f} s (service {change.srv_name})")

    def _client(self, srv_type, service: str):
        """One client per service for the run: a client made just before its call may not have
        matched the server when the request goes out."""
        if service not in self._clients:
            self._clients[service] = self.node.create_client(srv_type, service)
        return self._clients[service]

    def _call(self, client, request, name: str, processes: dict, deadline: float, failed, answer_s: float = 20.0):
        """The response, or None if none came within answer_s; LaunchError if `name` died or
        the deadline passed before its service appeared."""
        def check_alive() -> None:
            if processes[name].poll() is not None:
                raise failed(f"not done: {name} exited (code {processes[name].returncode})")
        while not client.service_is_ready():
            check_alive()
            if time.monotonic() > deadline:
                raise failed(f"not possible: no service {client.srv_name} before the deadline "
                             "(is it a lifecycle node?)")
            self.rclpy.spin_once(self.node, timeout_sec=0.1)
        future = client.call_async(request)
        give_up = min(deadline, time.monotonic() + answer_s)
        while not future.done() and time.monotonic() < give_up:
            check_alive()
            self.rclpy.spin_once(self.node, timeout_sec=0.1)
        if not future.done():
            client.remove_pending_request(future)
            return None
        return future.result()

    def close(self) -> None:
        self.node.destroy_node()
        if self.rclpy.ok():
            self.rclpy.shutdown()
        for key, value in self._saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
