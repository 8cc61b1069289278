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
