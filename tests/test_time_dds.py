"""Time over DDS: /clock from rig_driver's replays and `rigsplat bag play
--clock`, use_sim_time honoured by the node base, and `loop` at `rate`."""
import time

import numpy as np
import pytest

from gs_conversions.sources import from_path
from tests.ros_processes import Process, REPO, start_node
from tests.test_cli_run import BAG


def _listen(topics: dict, until, timeout: float, started=None, best_effort=()):
    """Spin a listener on {topic: type} until until(seen) or timeout; seen: topic -> [(wall s, msg)]."""
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    node = rclpy.create_node("time_listener")
    seen = {topic: [] for topic in topics}
    for topic, kind in topics.items():
        qos = qos_profile_sensor_data if topic in best_effort else QoSProfile(
            depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        node.create_subscription(kind, topic, lambda m, s=seen[topic]: s.append((time.monotonic(), m)), qos)
    processes = started(node) if started is not None else []
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not until(seen):
            rclpy.spin_once(node, timeout_sec=0.05)
    finally:
        for process in processes:
            process.stop()
        node.destroy_node()
    return seen, processes


def _ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


@pytest.mark.parametrize("source", ["bag", "sim"])
def test_rig_driver_replays_publish_the_frames_stamps_on_clock(ros, tmp_path, source):
    from rosgraph_msgs.msg import Clock
    ros()
    if source == "bag":
        params, frames = {"source": "bag", "path": str(BAG)}, 40
        stamps = [round(f.timestamp * 1e9) for f in from_path(BAG).frames()]
    else:
        params, frames = {"source": "sim", "sim_frames": 8, "sim_width": 64, "sim_height": 48}, 8
        stamps = None

    def started(_node):
        return [start_node("rig_driver.node", tmp_path, {**params, "rate": 0.0, "publish_camera_topics": False,
                                                         "wait_for_subscribers": 1, "wait_for_topic": "/clock"})]
    seen, (driver,) = _listen({"/clock": Clock}, lambda s: len(s["/clock"]) >= frames, 120, started)
    clock = [_ns(m.clock) for _, m in seen["/clock"]]
    assert len(clock) == frames, (clock, driver.log())
    assert all(b > a for a, b in zip(clock, clock[1:])), clock
    if stamps is not None:
        assert clock == stamps          # the bag's own stamps, not wall time


def test_bag_play_clock_publishes_the_recorded_times(ros, tmp_path):
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import Image
    from gs_conversions.bagio import RigBag
    ros()
    bag = RigBag(BAG)
    summary = bag.topic_summary()
    bag.close()
    images = [t for t in summary if t.endswith(("/image_raw", "/image_rect_raw"))]

    players = []

    def started(_node):
        # It waits until this listener has subscribed to every image topic (best effort, as it plays them).
        players.append(Process("player", [str(REPO / ".venv" / "bin" / "rigsplat"), "bag", "play", str(BAG),
                                          "--clock", "--rate", "2", "--wait-for-subscribers", "1"], tmp_path))
        return players
    seen, (player,) = _listen({"/clock": Clock, **{t: Image for t in images}},
                              lambda s: players[0].popen.poll() is not None, 120, started, best_effort=images)
    clock = [_ns(m.clock) for _, m in seen["/clock"]]
    assert len(clock) >= 40 * len(images), (len(clock), player.log())          # one per message
    assert all(b >= a for a, b in zip(clock, clock[1:]))
    assert 1_700_000_000 * 10 ** 9 <= clock[0] < clock[-1] <= 1_700_000_002 * 10 ** 9, (clock[0], clock[-1])


def test_use_sim_time_makes_the_node_stamps_follow_clock(ros):
    """The node base accepts rclpy's own use_sim_time, and stamps what is not data (here
    /diagnostics) with the node's clock: under use_sim_time, /clock's time."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rosgraph_msgs.msg import Clock
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from gs_node.node_base import CountingNode
    ros(["-p", "use_sim_time:=true", "-p", "stats_period_s:=0.05"])
    node = CountingNode("sim_time_node", {})
    assert node.get_parameter("use_sim_time").value is True
    node.counts["frames"] = 1
    helper = rclpy.create_node("clock_source")
    clock_pub = helper.create_publisher(Clock, "/clock", 10)
    stamps = []
    helper.create_subscription(DiagnosticArray, "/diagnostics", lambda m: stamps.append(_ns(m.header.stamp)),
                               QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    executor = rclpy.executors.SingleThreadedExecutor()
    executor.add_node(node)
    executor.add_node(helper)
    start = 1000 * 10 ** 9
    sim_ns = start
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and len(stamps) < 5:
        sim_ns += 20_000_000
        clock_pub.publish(Clock(clock=_time(sim_ns)))
        executor.spin_once(timeout_sec=0.01)
    executor.shutdown()
    node.destroy_node()
    helper.destroy_node()
    assert len(stamps) >= 5, stamps
    assert all(start <= s <= sim_ns for s in stamps), (stamps, sim_ns)       # not the wall clock (~1.7e18)
    assert np.all(np.diff(stamps) > 0)


def test_under_use_sim_time_the_work_runs_on_steady_timers_so_a_stopped_clock_stops_nothing(ros, tmp_path):
    """A replay's /clock stops when the bag ends, with frames still waiting in the mapper: its
    timers (mapping the next frame, idle refinement, the grid, the render) must not stop with it."""
    import rclpy
    from rclpy.clock import ClockType
    from gs_mapper.node import GsMapper
    ros(["-p", "use_sim_time:=true", "-p", f"out_dir:={tmp_path}"])
    mapper = GsMapper()
    try:
        assert mapper.get_clock().clock_type == ClockType.ROS_TIME           # stamps follow /clock
        timers = list(mapper.timers)
        assert len(timers) >= 5
        assert all(timer.clock.clock_type == ClockType.STEADY_TIME for timer in timers)
        ticks = []
        mapper.create_timer(0.05, lambda: ticks.append(1))          # made as the mapper makes its own
        executor = rclpy.executors.SingleThreadedExecutor()
        executor.add_node(mapper)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and len(ticks) < 5:      # no /clock at all
            executor.spin_once(timeout_sec=0.05)
        executor.shutdown()
        assert len(ticks) >= 5
    finally:
        mapper.destroy_node()


def _time(ns: int):
    from builtin_interfaces.msg import Time
    return Time(sec=ns // 10 ** 9, nanosec=ns % 10 ** 9)


def test_loop_replays_at_the_rate(ros, tmp_path):
    """30 Hz bag, rate 1, loop: about 30 frames a second, pass after pass (it was ~400/s)."""
    from gs_interfaces.msg import RigFrame
    ros()
    rate, window_s = 1.0, 4.0

    def started(_node):
        return [start_node("rig_driver.node", tmp_path, {"source": "bag", "path": str(BAG), "rate": rate,
                                                         "loop": True, "output_reliability": "reliable",
                                                         "publish_camera_topics": False, "wait_for_subscribers": 1})]

    def enough(seen):
        arrivals = seen["/rig/frame"]
        return arrivals and arrivals[-1][0] - arrivals[0][0] >= window_s
    seen, (driver,) = _listen({"/rig/frame": RigFrame}, enough, 120, started)
    arrivals = seen["/rig/frame"]
    assert enough(seen), (len(arrivals), driver.log())
    elapsed = arrivals[-1][0] - arrivals[0][0]
    frames = len(arrivals) - 1
    indices = [m.frame_index for _, m in arrivals]
    assert max(indices) >= 40, "it did not loop"
    assert frames / elapsed <= 2 * 30 * rate, f"{frames} frames in {elapsed:.1f} s at rate {rate} (30 Hz bag)"
