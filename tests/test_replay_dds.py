"""Bag replay and recording over DDS, and the replay check (bag play -> live rig_driver), between separate processes."""
import json
import subprocess
import sys

from gs_conversions.bagio import RigBag
from tests.ros_processes import REPO, Process, start_node

SAMPLE_BAG = REPO / "bags" / "sample_room3_160x120"


def test_lockstep_play_waits_for_each_acknowledgement(tmp_path):
    out = tmp_path / "consumer.json"
    # and, at the first frame, an acknowledgement stamped 2^31 s (a frame not yet played: no ack)
    consumer = Process("consumer", [sys.executable, str(REPO / "tests" / "ack_consumer.py"), "--ack-first", "3",
                                    "--out", str(out), "--duration", "12", "--ack-ahead"], tmp_path)
    assert consumer.wait_for_log("consumer ready", 20), consumer.log()
    player = Process("player", [sys.executable, "-m", "rigsplat.cli", "bag", "play", str(SAMPLE_BAG), "--lockstep",
                                "--ack-timeout", "60", "--wait-for-subscribers", "1"], tmp_path)
    try:
        assert consumer.wait(40) == 0, consumer.log()
    finally:
        player.stop()
    result = json.loads(out.read_text())
    # frames 0, 1, 2 acknowledged -> frame 3 goes out, and the player then waits for ack 3
    assert result["frames_seen"] == 4, (result, player.log())
    assert result["stamps"] == sorted(result["stamps"])
    # its timers (diagnostics every second) ran without an error while it waited
    assert "error_" not in player.log() and "Traceback" not in player.log(), player.log()


def test_record_live_topics_into_a_bag_that_reads_back(tmp_path):
    bag_path = tmp_path / "recorded"
    topics = ["/rig/up/color/image_raw", "/rig/up/depth/image_rect_raw", "/rig/up/color/camera_info",
              "/rig/mid/color/image_raw", "/rig/mid/depth/image_rect_raw", "/rig/mid/color/camera_info",
              "/rig/down/color/image_raw", "/rig/down/depth/image_rect_raw", "/rig/down/color/camera_info",
              "/rig/motor/joint_states", "/tf_static", "/rig/calibration"]
    expected = 20 * 10 + 2            # 20 frames of 10 streamed topics, plus the two latched ones
    recorder = Process("recorder", [sys.executable, "-m", "rigsplat.cli", "bag", "record", *topics, "-o",
                                    str(bag_path), "--duration", "40", "--max-messages", str(expected)], tmp_path)
    assert recorder.wait_for_log("recorder ready", 20), recorder.log()
    driver = start_node("rig_driver.node", tmp_path, {
        "source": "sim", "sim_frames": 20, "sim_width": 64, "sim_height": 48, "rate": 0.5,
        "wait_for_subscribers": 1, "wait_for_topic": "/rig/down/depth/image_rect_raw"})
    try:
        assert driver.wait(60) == 0, driver.log()
        recorder.wait(45)
    finally:
        driver.stop()
        recorder.stop()
    assert "recorded" in recorder.log(), recorder.log()
    with RigBag(bag_path) as bag:
        summary = bag.topic_summary()
        assert summary["/rig/mid/color/image_raw"][0] == "sensor_msgs/msg/Image"
        assert summary["/tf_static"] == ("tf2_msgs/msg/TFMessage", 1)
        assert bag.rig.camera_names == ("up", "mid", "down")
        frames = list(bag.frames())
    assert len(frames) >= 18, (len(frames), summary)
    assert frames[-1].images["up"].rgb.shape == (48, 64, 3)


def test_the_replay_check_plays_the_sample_bag_through_rig_driver(tmp_path):
    result = subprocess.run([sys.executable, str(REPO / "scripts" / "replay_check.py"), "--out", str(tmp_path)],
                            capture_output=True, text=True, timeout=180, cwd=REPO)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "40 of 40 rig frames arrived complete" in result.stdout
    assert (tmp_path / "last_frame.png").stat().st_size > 1000
