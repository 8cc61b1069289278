"""A bag as robots record it (realsense2_camera topics, compressed transports, no rig
transforms) replayed through rig_driver's bag source over DDS, with --calibration's file:
the same reader as `rigsplat run`, republished as rigsplat's rig frames and camera topics."""
from __future__ import annotations

from gs_core.sources import simulated
from tests.ros_processes import drive_into_probe
from tests.test_robot_bags import write_robot_bag

RIG_FRAME = "gs_interfaces/msg/RigFrame"


def test_rig_driver_replays_a_robot_recorded_bag_with_a_calibration_file(tmp_path):
    source = simulated(frames=4, width=80, height=60)
    bag, calibration = tmp_path / "robot_bag", tmp_path / "rig.yaml"
    write_robot_bag(bag, source.rig, list(source.frames()))
    source.rig.save(calibration)
    result, log = drive_into_probe(tmp_path, {"/rig/frame": RIG_FRAME}, {
        "source": "bag", "path": str(bag), "calibration": str(calibration), "rate": 1.0,
        "wait_for_subscribers": 1}, until=4, reliable=True)
    assert result["counts"]["/rig/frame"] == 4, (result["counts"], log)
    assert result["last"]["/rig/frame"]["cameras"] == ["up", "mid", "down"]


def test_bag_play_waits_for_subscribers_on_compressed_image_topics_too(tmp_path, ros):
    """`rigsplat bag play --wait-for-subscribers` holds the first message until each image
    topic has a subscriber: a robot bag's images are image_transport's compressed topics."""
    import time
    from rigsplat.bag_player import BagPlayer
    source = simulated(frames=2, width=80, height=60)
    bag = tmp_path / "robot_bag"
    write_robot_bag(bag, source.rig, list(source.frames()))
    ros()
    player = BagPlayer(str(bag), wait_for_subscribers=1, wait_timeout_s=0.3)
    try:
        images = player._image_topics
        assert len(images) == 6 and all(t.endswith(("/compressed", "/compressedDepth")) for t in images), images
        started = time.monotonic()
        player._wait_for_subscribers()              # nobody subscribes: it waits out its timeout
        assert time.monotonic() - started >= 0.3
    finally:
        player.destroy_node()
