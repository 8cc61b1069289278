"""Names, frames and pacing without DDS: relative topics, the
launcher's namespace, prefixed frames, and a looped replay paced at its rate."""
import pytest

from gs_conversions import names, rosmsg
from gs_core.pacing import Pacer
from gs_core.rig import default_rig
from rigsplat.launch import frame_prefix, namespaced, node_command

GLOBAL = {"TF_TOPIC", "TF_STATIC_TOPIC", "CLOCK_TOPIC", "DIAGNOSTICS_TOPIC"}


def test_topics_are_relative_but_the_global_ones():
    topics = {key: value for key, value in vars(names).items() if key.endswith("_TOPIC")}
    assert {key for key, value in topics.items() if value.startswith("/")} == GLOBAL
    assert not names.RigTopics(names.NODE_PREFIX).frame.startswith("/")


def test_launch_namespace_remaps_every_node_and_prefixes_frames():
    command = node_command("gs_tracker", {"frame_prefix": frame_prefix("robot1")}, None, namespaced("robot1/"))
    assert command[command.index("-r") + 1] == "__ns:=/robot1"
    assert "frame_prefix:=robot1/" in command
    assert frame_prefix("/a/b") == "a/b/" and frame_prefix(None) == ""
    for bad in ("", "1robot", "a b", "a//b"):
        with pytest.raises(ValueError):
            namespaced(bad)


def test_camera_frames_hang_from_the_head_with_the_prefix():
    tf = rosmsg.rig_static_tf(default_rig(), 0, "head", "r1/")
    assert {(t.header.frame_id, t.child_frame_id) for t in tf.transforms} == \
        {("r1/head", f"r1/cam_{name}") for name in ("up", "mid", "down")}


def test_a_looped_replay_is_paced_pass_after_pass():
    now = [0.0]
    pacer = Pacer(rate=2.0, clock=lambda: now[0], sleep=lambda s: now.__setitem__(0, now[0] + s))
    for _ in range(3):
        for i in range(30):
            pacer.wait_until_due(100 + i / 30)
        pacer.next_pass()
    assert now[0] == pytest.approx((3 * 30 - 1) / 30 / 2.0)      # 90 frames at 30 Hz, half speed


def test_the_viewer_line_names_the_variable_the_wheels_fast_dds_reads_and_what_to_open():
    from rigsplat.launch import watch_notice
    notice = watch_notice({"ROS_DOMAIN_ID": "37", "FASTRTPS_DEFAULT_PROFILES_FILE": "/p.xml",
                           "FASTDDS_DEFAULT_PROFILES_FILE": "/p.xml", "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"})
    assert "ROS_DOMAIN_ID=37 FASTRTPS_DEFAULT_PROFILES_FILE=/p.xml ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET" in notice
    assert "FASTDDS_" not in notice and "fixed frame 'map'" in notice and "/map/cloud" in notice
    assert "/map/grid" in notice and "/map/render/image" in notice
    from rigsplat.launch import RVIZ_CONFIG
    assert f"rviz2 -d {RVIZ_CONFIG}" in notice and RVIZ_CONFIG.is_file()
