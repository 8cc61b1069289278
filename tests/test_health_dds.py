"""Health and QoS over DDS: /diagnostics every second while nothing
arrives, WARN after input_timeout_s; a SLAM node says it waits for the calibration; a
reliable-only subscriber gets rig_driver's frames under the default (REP-2003) output QoS."""
import time

from tests.ros_processes import drive_into_probe, start_node

RIG_FRAME = "gs_interfaces/msg/RigFrame"


def _diagnostics(node_name: str, seconds: float, started, until=lambda seen: False):
    """(monotonic s, DiagnosticStatus) of node_name's statuses on /diagnostics for `seconds`,
    or until until(seen)."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    listener = rclpy.create_node("health_listener")
    seen = []

    def on(msg):
        seen.extend((time.monotonic(), s) for s in msg.status if s.name == node_name)
    listener.create_subscription(DiagnosticArray, "/diagnostics", on,
                                 QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    stop = started(listener)
    try:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline and not until(seen):
            rclpy.spin_once(listener, timeout_sec=0.05)
    finally:
        stop()
        listener.destroy_node()
    return seen


def test_diagnostics_arrive_every_second_without_input_and_warn_after_the_timeout(ros, tmp_path):
    from gs_core.rig import default_rig
    ros()
    calibration = tmp_path / "rig.yaml"
    default_rig().save(calibration)
    live = []

    def started(_):
        live.append(start_node("rig_driver.node", tmp_path, {"source": "live", "calibration": str(calibration),
                                                             "input_timeout_s": 3.0}, name="live"))
        return live[0].stop
    seen = _diagnostics("/rig_driver", 30.0, started, until=lambda seen: len(seen) >= 8)
    log = live[0].log()
    assert len(seen) >= 6, (seen, log)
    gaps = [b - a for (a, _), (b, _) in zip(seen, seen[1:])]
    assert all(0.5 < gap < 1.6 for gap in gaps), gaps                  # about every second, from a timer
    levels = [int.from_bytes(s.level, "little") if isinstance(s.level, bytes) else int(s.level) for _, s in seen]
    assert levels[-1] == 1, [(lv, s.message) for lv, (_, s) in zip(levels, seen)]          # WARN
    assert "no input on /rig/up/color/image_raw" in seen[-1][1].message, seen[-1][1].message
    values = {kv.key: kv.value for kv in seen[-1][1].values}
    assert values["level"] == "WARN" and values["rate_hz /rig/up/color/image_raw"] == "0.00", values
    assert "no input on /rig/up/color/image_raw for" in log, log                   # and in the log
    assert log.count("no input on /rig/up/color/image_raw for") <= 5, log      # rate-limited


def test_a_slam_node_says_it_waits_for_the_calibration(ros, tmp_path):
    ros()
    node = []

    def started(_):
        node.append(start_node("gs_loop.node", tmp_path, {"input_timeout_s": 2.0}, name="loop"))
        return node[0].stop
    seen = _diagnostics("/gs_loop", 40.0, started,
                        until=lambda seen: any("no calibration" in s.message for _, s in seen))
    log = node[0].log()
    assert "waiting for the rig calibration on /rig/calibration" in log, log
    assert any("no calibration on /rig/calibration" in s.message for _, s in seen), ([s.message for _, s in seen], log)


def test_a_reliable_only_subscriber_gets_the_frames_under_the_default_output_qos(tmp_path):
    frames = 6
    result, log = drive_into_probe(tmp_path, {"/rig/frame": RIG_FRAME}, {
        "source": "sim", "sim_frames": frames, "sim_width": 80, "sim_height": 60, "rate": 0.5,
        "wait_for_subscribers": 1}, until=frames, reliable=True)
    assert result["counts"]["/rig/frame"] == frames, (result, log)
