"""What every rigsplat node shares: QoS profiles, raw (CDR) publishing, and a main loop
that shuts down cleanly on SIGINT / SIGTERM."""
from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys
import threading
from typing import Callable

import rclpy
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)

from .ros_env import LAUNCHER_PID_ENV, MALLOC_MMAP_THRESHOLD, MALLOC_TRIM_THRESHOLD
from .teardown import TEARDOWN_LIMIT_S, dump_stacks_on_signal, exit_if_stuck

# Sensor streams: best effort, keep last (a late image is worth less than the next one).
SENSOR_QOS = qos_profile_sensor_data
# Frames in lockstep replay and acknowledgements: nothing may be lost.
RELIABLE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
# Map updates, tracked frames and loop closures: a lost one breaks a replica, and a burst
# (a snapshot, a loop correction) must not push out the next ones.
MAP_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=200, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE)
# Calibration, /tf_static and the map cloud: late joiners must still get them.
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)


def stream_qos(reliability: str, depth: int, force_reliable: bool = False) -> QoSProfile:
    """A camera stream's profile from the input_/output_reliability and _depth parameters
    (gs_node.parameters): keep last `depth`, volatile; reliable where force_reliable (lockstep)."""
    reliable = force_reliable or reliability == "reliable"
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=int(depth), durability=DurabilityPolicy.VOLATILE,
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT)


def message_type(typename: str):
    """The rclpy class of 'pkg/msg/Name'."""
    package, kind, name = typename.split("/")
    module = __import__(f"{package}.{kind}", fromlist=[name])
    return getattr(module, name)


def rclpy_typename(message) -> str:
    """'pkg/msg/Name' of an rclpy message."""
    return class_typename(type(message))


def class_typename(cls) -> str:
    """'pkg/msg/Name' of an rclpy message class (it lives in module pkg.msg._name)."""
    package, kind = cls.__module__.split(".")[:2]
    return f"{package}/{kind}/{cls.__name__}"


def to_rclpy(message):
    """A gs_conversions.rosmsg (rosbags) message as the rclpy object services and actions need."""
    from rclpy.serialization import deserialize_message
    from gs_conversions import rosmsg
    return deserialize_message(rosmsg.serialize(message), message_type(message.__msgtype__))


def from_rclpy(message):
    """An rclpy message as a gs_conversions.rosmsg (rosbags) message, for the parsers there."""
    from rclpy.serialization import serialize_message
    from gs_conversions import rosmsg
    return rosmsg.deserialize(serialize_message(message), rclpy_typename(message))


# glibc malloc: a freed block above the mmap threshold (128 kB, raised by glibc to the largest
# block freed so far) goes back to the kernel, and so does a free heap top above twice that.
# An image message (0.9 MB at 640x480 rgb8, a rig frame 4.6 MB) is allocated and freed on
# every take and publish (rmw's serialised buffer, the Python bytes), so each one was mapped
# afresh and every page of it faulted on its first write: on the subscriber of
# bench/bench_transport.py, 1.3 s of system time per 1800 images (10 s at 30 Hz), 0.15 s with
# the thresholds below. Sizes up to 16 MB stay on the heap and up to 64 MB of freed heap is kept.
# The nodes get them from the environment the launcher gives them (ros_env.ros_environment);
# this sets them in a running process (the transport benchmark's).
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3          # glibc's mallopt parameters


def keep_message_buffers() -> bool:
    """Make glibc's malloc keep freed message-sized blocks mapped (MALLOC_MMAP_THRESHOLD,
    MALLOC_TRIM_THRESHOLD). Whoever set MALLOC_MMAP_THRESHOLD_ or MALLOC_TRIM_THRESHOLD_ in
    the environment keeps theirs. False where there is no glibc mallopt (musl, macOS) or it
    was left alone."""
    if os.environ.get("MALLOC_MMAP_THRESHOLD_") or os.environ.get("MALLOC_TRIM_THRESHOLD_"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, MALLOC_MMAP_THRESHOLD)) and \
        bool(mallopt(_M_TRIM_THRESHOLD, MALLOC_TRIM_THRESHOLD))


_PR_SET_PDEATHSIG = 1                                   # prctl(2)


def die_with_launcher() -> bool:
    """A node the launcher started (LAUNCHER_PID_ENV set) gets SIGTERM when the launcher dies,
    even by kill -9, and stops as on Ctrl-C (outputs written, state saved) instead of running
    on under init. False where prctl is missing (not Linux) or no launcher started the node."""
    launcher = os.environ.get(LAUNCHER_PID_ENV, "")
    if not launcher.isdigit():
        return False
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return False
    if prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
        return False
    if os.getppid() != int(launcher) and os.getppid() == 1:    # it died before the signal was armed
        raise SystemExit("the launcher that started this node is gone")
    return True


def _drain(executor) -> None:
    """Let the callbacks a multi-threaded executor handed to its threads finish before the
    node's entities are destroyed under them (a callback finishing on a destroyed service or
    timer raises; one dropped unstarted leaves a coroutine never awaited). Work callbacks
    still queued return at once (the node is closing). rclpy 7.1's Executor.shutdown does not
    wait for them, so the pool is shut down here."""
    pool = getattr(executor, "_executor", None)
    if pool is not None:
        pool.shutdown(wait=True)


def run_node(make_node: Callable[[], Node], args=None, parameters: dict | None = None,
             on_ready: Callable[[Node], None] | None = None) -> int:
    """Spin a node until it asks to stop, the context shuts down, or SIGINT/SIGTERM arrive.

    parameters (name -> node_base.Param): what `--help` lists; it is answered before rclpy
    starts, so asking a node what it takes joins no DDS domain. A parameter the node refuses
    is one line on stderr and exit code 2."""
    from gs_node.parameters import ParameterError, parameter_help
    argv = list(sys.argv if args is None else args)
    own = argv[1:argv.index("--ros-args")] if "--ros-args" in argv else argv[1:]
    module = make_node.__module__
    if module == "__main__":          # run as `python -m pkg.node`: the module's real name
        module = getattr(getattr(sys.modules["__main__"], "__spec__", None), "name", None)
    program = f"python -m {module}" if module else argv[0]
    if parameters is not None and ("--help" in own or "-h" in own):
        print(parameter_help(program, parameters), end="")
        return 0
    die_with_launcher()
    dump_stacks_on_signal()
    rclpy.init(args=argv)
    try:
        node = make_node()
    except ParameterError as exc:
        print(f"{program}: error: {exc}", file=sys.stderr)
        rclpy.shutdown()
        return 2
    stop = threading.Event()

    def request_stop(*_):
        stop.set()

    signal.signal(signal.SIGTERM, request_stop)
    signal.signal(signal.SIGINT, request_stop)
    # A node whose callbacks hold it for long (the mapper refining, the loop server detecting)
    # gets two threads: its work group runs one callback at a time in one, and parameter
    # services and diagnostics (the default group) are answered in the other meanwhile. The
    # others keep one: rclpy's multi-threaded executor takes messages more slowly, and a
    # driver's camera streams then overflow their queues (tests/test_rig_driver_dds.py).
    threads = int(getattr(node, "EXECUTOR_THREADS", 1))
    executor = MultiThreadedExecutor(num_threads=threads) if threads > 1 else SingleThreadedExecutor()
    executor.add_node(node)
    if on_ready is not None:
        on_ready(node)
    try:
        while not stop.is_set() and rclpy.ok() and not getattr(node, "finished", False):
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        # A work callback still running finishes before the outputs are written from its
        # state, and none starts after (CountingNode.work_lock); then what the executor's
        # threads still hold is finished or dropped, so close() has the node to itself.
        with getattr(node, "work_lock", contextlib.nullcontext()):
            node.closing = True
        _drain(executor)
        close = getattr(node, "close", None)
        if close is not None:
            close()
        exit_code = int(getattr(node, "exit_code", 0))
        with exit_if_stuck(TEARDOWN_LIMIT_S, exit_code, f"{program}: the DDS teardown"):
            executor.shutdown(timeout_sec=0)
            node.destroy_node()
            if rclpy.ok():
                rclpy.shutdown()
    return exit_code
