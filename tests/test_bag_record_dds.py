"""`rigsplat bag record -a` as `ros2 bag play` needs it: a latched topic seen before its
publisher is still recorded (subscribed transient local once the publisher appears), a
reliable stream is recorded reliably, each connection keeps its publishers' offered QoS, and
`rigsplat bag play` publishes each topic as it was published: the latched one latched again,
for a subscriber that comes late, and the reliable stream reliable."""
import sys
import time

from gs_conversions import names
from gs_conversions.bagio import RigBag
from gs_node.rosutil import LATCHED_QOS, RELIABLE_QOS, message_type
from tests.ros_processes import Process

LATCHED, STREAM = "/probe/latched_config", "/probe/stream"


def _spin_for(rclpy, node, seconds: float, until=lambda: False) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and not until():
        rclpy.spin_once(node, timeout_sec=0.05)


def test_a_recording_of_every_topic_keeps_latched_topics_latched_through_record_and_play(tmp_path, ros):
    import rclpy
    from rosbags.interfaces import QosDurability, QosReliability
    bag = tmp_path / "recording"
    recorder = Process("recorder", [sys.executable, "-m", "rigsplat.cli", "bag", "record", "-a", "-o", str(bag)],
                       tmp_path)
    ros()
    node = rclpy.create_node("record_probe")
    string = message_type(names.STRING_TYPE)
    try:
        assert recorder.wait_for_log("recorder ready", 30), recorder.log()
        # The latched topic exists first through a subscriber only, as the calibration does
        # before rig_driver starts: the recorder must not subscribe to it volatile then.
        node.create_subscription(string, LATCHED, lambda msg: None, LATCHED_QOS)
        _spin_for(rclpy, node, 1.5)
        latched = node.create_publisher(string, LATCHED, LATCHED_QOS)
        latched.publish(string(data="the rig's calibration"))
        stream = node.create_publisher(string, STREAM, RELIABLE_QOS)
        assert recorder.wait_for_log(f"recording {LATCHED}", 20), recorder.log()
        _spin_for(rclpy, node, 20, until=lambda: stream.get_subscription_count() > 0)
        _spin_for(rclpy, node, 1.0)
        for i in range(30):
            stream.publish(string(data=f"message {i}"))
            _spin_for(rclpy, node, 0.02)
        _spin_for(rclpy, node, 1.5)
    finally:
        assert recorder.stop() == 0, recorder.log()
    assert f"recording {LATCHED} (std_msgs/msg/String; reliable, transient_local)" in recorder.log(), recorder.log()
    with RigBag(bag, require_rig=False) as reader:
        counts = {topic: count for topic, (_, count) in reader.topic_summary().items()}
        assert counts[LATCHED] == 1 and counts[STREAM] == 30, counts
        recorded = reader.recorded_qos()
        assert (recorded[LATCHED], recorded[STREAM]) == ((True, True), (True, False)), recorded
        profiles = {c.topic: c.ext.offered_qos_profiles for c in reader._reader.connections}
    assert profiles[LATCHED][0].durability == QosDurability.TRANSIENT_LOCAL
    assert profiles[STREAM][0].reliability == QosReliability.RELIABLE

    # Played back, the latched message reaches a subscriber that joins after it was sent.
    node.destroy_node()
    node = rclpy.create_node("play_probe")
    streamed, late = [], []
    node.create_subscription(string, STREAM, lambda msg: streamed.append(msg.data), RELIABLE_QOS)
    player = Process("player", [sys.executable, "-m", "rigsplat.cli", "bag", "play", str(bag), "--loop"],
                     tmp_path)
    try:
        _spin_for(rclpy, node, 60, until=lambda: len(streamed) >= 3)
        assert streamed, player.log()              # the latched message went out before these
        node.create_subscription(string, LATCHED, lambda msg: late.append(msg.data), LATCHED_QOS)
        _spin_for(rclpy, node, 10, until=lambda: bool(late))
        assert late and set(late) == {"the rig's calibration"}, (late, player.log())
    finally:
        player.stop()
        node.destroy_node()
