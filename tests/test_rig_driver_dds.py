"""rig_driver over DDS, between separate processes."""
import sys
import time

from tests.ros_processes import Process, REPO, drive_into_probe, read_probe, start_node, start_probe

IMAGE = "sensor_msgs/msg/Image"
RIG_FRAME = "gs_interfaces/msg/RigFrame"
DIAGNOSTICS = "diagnostic_msgs/msg/DiagnosticArray"
CAMERAS = ("up", "mid", "down")


def image_topics():
    topics = {}
    for cam in CAMERAS:
        topics[f"/rig/{cam}/color/image_raw"] = IMAGE
        topics[f"/rig/{cam}/depth/image_rect_raw"] = IMAGE
    return topics


def test_sim_source_delivers_95_percent_of_frames_at_30hz_320x240(tmp_path):
    frames = 60
    result, log = drive_into_probe(tmp_path, {**image_topics(), "/rig/frame": RIG_FRAME}, {
        "source": "sim", "sim_frames": frames, "sim_width": 320, "sim_height": 240, "rate": 1.0,
        "wait_for_subscribers": 1}, until=frames, reliable=True)      # as the driver publishes (REP-2003)
    for topic in image_topics():
        assert result["counts"][topic] >= 0.95 * frames, (topic, result["counts"], log)
    assert result["counts"]["/rig/frame"] >= 0.95 * frames, result["counts"]
    assert result["last"]["/rig/frame"]["cameras"] == list(CAMERAS)


def test_live_source_synchronises_camera_topics_into_rig_frames(tmp_path):
    """Without a calibration file: the extrinsics come from the sim driver's /tf_static."""
    frames = 40
    live = start_node("rig_driver.node", tmp_path, {"source": "live", "stats_period_s": 1.0}, name="live")
    assert live.wait_for_log("live: synchronising", 30), live.log()
    probe, out = start_probe(tmp_path, {"/rig/frame": RIG_FRAME, "/sim/frame": RIG_FRAME}, duration=60,
                             until=frames)
    assert probe.wait_for_log("probe ready", 20), probe.log()
    sim = start_node("rig_driver.node", tmp_path, {
        "source": "sim", "sim_frames": frames, "sim_width": 160, "sim_height": 120, "rate": 0.25,
        "wait_for_subscribers": 1, "wait_for_topic": "/rig/down/depth/image_rect_raw"},
        remaps={"/rig/frame": "/sim/frame"}, name="sim")
    try:
        result = read_probe(probe, out, timeout=90)
        assert sim.wait(30) == 0, sim.log()
    finally:
        sim.stop()
        live.stop()
    # The sim waits for the live driver's subscriptions, not for the probe's: with loopback
    # unicast discovery the probe can match it a few best-effort frames late (seen: 35 of 40
    # in 1 of 4 runs). What is under test is the live synchroniser's output, below.
    assert result["counts"]["/sim/frame"] >= 0.85 * frames
    assert result["counts"]["/rig/frame"] >= 0.8 * frames, (result, live.log())
    assert result["last"]["/rig/frame"]["cameras"] == list(CAMERAS)


def _wait_for_the_graph(ros, topic: str, timeout: float = 30.0) -> None:
    """Until the graph shows a publisher and a subscriber of topic, then a second for the pair
    to match: a reliable volatile frame sent before that is lost (a loaded machine is slow)."""
    import rclpy
    ros()
    node = rclpy.create_node("graph_watch")
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not (node.count_publishers(topic) and node.count_subscribers(topic)):
            rclpy.spin_once(node, timeout_sec=0.1)
        assert node.count_publishers(topic) and node.count_subscribers(topic), topic
    finally:
        node.destroy_node()
    time.sleep(1.0)


def test_bad_input_to_live_synchroniser_is_counted_not_fatal(tmp_path, ros):
    from gs_core.rig import default_rig
    calibration = tmp_path / "rig.yaml"      # live mode needs the extrinsics (no /tf_static here)
    default_rig().save(calibration)
    live = start_node("rig_driver.node", tmp_path, {"source": "live", "stats_period_s": 0.5,
                                                    "output_reliability": "reliable", "calibration": str(calibration)},
                      name="live")
    assert live.wait_for_log("live: synchronising", 30), live.log()
    probe, out = start_probe(tmp_path, {"/rig/frame": RIG_FRAME, "/diagnostics": DIAGNOSTICS}, duration=25,
                             reliable=True)
    assert probe.wait_for_log("probe ready", 20), probe.log()
    _wait_for_the_graph(ros, "/rig/frame")
    bad = Process("bad_publisher", [sys.executable, str(REPO / "tests" / "bad_rig_publisher.py"), "1"], tmp_path)
    try:
        assert bad.wait(60) == 0, bad.log()
        assert live.wait_for_log("dropped input (stale_stamp", 10), live.log()
        probe.popen.terminate()
        result = read_probe(probe, out, timeout=20)
        assert live.popen.poll() is None, "the live driver died:\n" + live.log()
    finally:
        live.stop()
    counts = result["last"]["/diagnostics"]["/rig_driver"]
    assert int(counts["dropped_bad_encoding"]) == 3
    assert int(counts["dropped_size_mismatch"]) == 3
    assert int(counts["dropped_incomplete_frame"]) >= 3
    # The stale images: behind the last frame sent (stale_stamp), or, when that frame is still
    # being assembled under load, on a stamp the driver holds already (duplicate).
    assert int(counts["dropped_stale_stamp"]) + int(counts.get("dropped_duplicate", 0)) >= 2 * 6 - 1, counts
    # the good frames still come through: 3 before the stale ones and 5 after
    assert result["counts"]["/rig/frame"] == 8, (result, live.log())
