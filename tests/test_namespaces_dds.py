"""Names and frames over DDS: two rig_driver + gs_tracker pairs in
two namespaces on one domain, each tracking its own stream, with prefixed and renamed TF
frames; a /tf + /tf_static listener in this process composes the chains."""
import json
import re
import time

import numpy as np
import pytest

from tests.helpers import FAST_SLAM
from tests.ros_processes import start_node

FRAMES = {"ra": 4, "rb": 6}          # different counts: a pose on the wrong namespace shows
# Pair ra: every frame renamed; pair rb: the defaults, and the tracker leaves odom -> base to the robot.
FRAME_NAMES = {"ra": {"map_frame": "world", "odom_frame": "odom_a", "base_frame": "mount"},
               "rb": {}}
HEAD = {"ra": "head", "rb": "rig_base"}


def tracker_counts(log: str) -> dict[str, int]:
    """The tracker's last logged counts line."""
    lines = re.findall(r"counts: (.*)", log)
    return {key: int(value) for key, value in re.findall(r"(\w+)=(\d+)", lines[-1])} if lines else {}


def _matrix(transform) -> np.ndarray:
    from gs_core.geometry import make_transform, quaternion_to_matrix
    r, t = transform.rotation, transform.translation
    return make_transform(quaternion_to_matrix(np.array([r.x, r.y, r.z, r.w])), np.array([t.x, t.y, t.z]))


@pytest.fixture(scope="module")
def two_rigs(tmp_path_factory, ros_domain_id):
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from tf2_msgs.msg import TFMessage
    from gs_interfaces.msg import RigFrame
    root = tmp_path_factory.mktemp("namespaces")
    config = root / "fast.json"
    config.write_text(json.dumps(FAST_SLAM))
    rclpy.init()
    node = rclpy.create_node("namespace_listener")
    reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    latched = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    poses = {"/ra/slam/pose": [], "/rb/slam/pose": [], "/slam/pose": []}
    joints = {"/ra/joint_states": [], "/rb/joint_states": []}
    edges: dict[tuple[str, str], np.ndarray] = {}

    def on_tf(msg):
        for t in msg.transforms:
            edges[(t.header.frame_id, t.child_frame_id)] = _matrix(t.transform)

    for topic, seen in poses.items():
        node.create_subscription(PoseStamped, topic, lambda m, s=seen: s.append(
            (m.header.frame_id, np.array([m.pose.position.x, m.pose.position.y, m.pose.position.z]))), reliable)
    for topic, seen in joints.items():
        node.create_subscription(JointState, topic, lambda m, s=seen: s.append(list(m.name)), reliable)
    # Also on the frames: the drivers wait for two subscribers there (the tracker and this
    # listener), so that this listener has matched them before their first frame.
    for ns in FRAMES:
        node.create_subscription(RigFrame, f"/{ns}/rig/frame", lambda m: None, reliable)
    node.create_subscription(TFMessage, "/tf", on_tf, reliable)
    node.create_subscription(TFMessage, "/tf_static", on_tf, latched)
    processes = []
    try:
        for ns, frames in FRAMES.items():
            tracker = {"config": str(config), "input_reliability": "reliable", "frame_prefix": f"{ns}/",
                       **FRAME_NAMES[ns]}
            if ns == "rb":
                tracker["publish_odom_tf"] = False
            processes.append(start_node("gs_tracker.node", root, tracker, remaps={"__ns": f"/{ns}"},
                                        name=f"tracker_{ns}"))
        # The listener must have matched each tracker before the frames come.
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not all(node.count_publishers(f"/{ns}/slam/pose") for ns in FRAMES):
            rclpy.spin_once(node, timeout_sec=0.1)
        for ns, frames in FRAMES.items():
            names = {key: value for key, value in FRAME_NAMES[ns].items() if key != "odom_frame"}
            if ns == "ra":
                names["head_frame"] = HEAD[ns]
            processes.append(start_node("rig_driver.node", root, {
                "source": "sim", "sim_frames": frames, "sim_width": 80, "sim_height": 60, "rate": 0.2,
                "output_reliability": "reliable", "publish_camera_topics": False, "frame_prefix": f"{ns}/",
                "wait_for_subscribers": 2, "wait_for_calibration_subscribers": 1, **names},
                remaps={"__ns": f"/{ns}"}, name=f"driver_{ns}"))
        # A loaded machine can make a tracker jump a frame (tracked afterwards, no live pose):
        # wait until each has logged all its frames tracked, live or afterwards (its counts
        # line comes every few seconds).
        trackers = {ns: process for ns, process in zip(FRAMES, processes)}
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and any(
                tracker_counts(trackers[ns].log()).get("frames_tracked", 0) < n for ns, n in FRAMES.items()):
            for _ in range(5):
                rclpy.spin_once(node, timeout_sec=0.1)
        end = time.monotonic() + 1.0          # anything late (or on the wrong topic) still arrives
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
    finally:
        logs = {}
        for process in processes:
            process.stop()
            logs[process.name] = process.log()[-3000:]
        node.destroy_node()
        rclpy.shutdown()
    return poses, joints, edges, logs


def test_two_namespaces_on_one_domain_each_track_their_own_stream(two_rigs):
    poses, joints, _, logs = two_rigs
    for ns, frames in FRAMES.items():
        frame_ids = {frame_id for frame_id, _ in poses[f"/{ns}/slam/pose"]}
        counts = tracker_counts(logs[f"tracker_{ns}"])
        # each tracker took its own stream, and published a pose of each frame it tracked live
        assert counts.get("frames_received") == frames and counts.get("frames_tracked") == frames, (ns, counts)
        assert len(poses[f"/{ns}/slam/pose"]) == counts.get("frames_tracked_live"), (
            ns, {k: len(v) for k, v in poses.items()}, logs)
        assert frame_ids == {f"{ns}/" + FRAME_NAMES[ns].get("map_frame", "map")}, frame_ids
        # The listener can match a driver's joint_states after its first frame (discovery runs
        # per pair); a namespace that heard the other's would hold more than its own frames.
        heard = joints[f"/{ns}/joint_states"]
        assert 1 <= len(heard) <= frames and all(names == ["rig_motor"] for names in heard), joints
    assert poses["/slam/pose"] == [], "a namespaced node published on the global name"


def _chain(edges, frames):
    T = np.eye(4)
    for parent, child in zip(frames, frames[1:]):
        assert (parent, child) in edges, (f"no transform {parent} -> {child}", sorted(edges))
        T = T @ edges[(parent, child)]
    return T


def test_a_tf_listener_sees_map_odom_mount_head_cameras_connected_with_renamed_frames(two_rigs):
    poses, _, edges, _ = two_rigs
    chain = ["ra/world", "ra/odom_a", "ra/mount", "ra/head"]
    for camera in ("up", "mid", "down"):
        _chain(edges, [*chain, f"ra/cam_{camera}"])
    # The pose topic is the mount's: map -> odom -> mount on /tf is the last pose.
    np.testing.assert_allclose(_chain(edges, chain[:3])[:3, 3], poses["/ra/slam/pose"][-1][1], atol=1e-6)
    # The mount -> head transform is the motor's turn: a rotation about the rig's motor axis.
    from gs_core.rig import default_rig
    axis = default_rig().axis_direction
    head = edges[("ra/mount", "ra/head")]
    np.testing.assert_allclose(head[:3, :3] @ axis, axis, atol=1e-9)
    assert not np.allclose(head[:3, :3], np.eye(3)), "the head has turned by the last frame"


def test_publish_odom_tf_false_publishes_no_odom_to_base_transform(two_rigs):
    _, _, edges, _ = two_rigs
    assert ("rb/map", "rb/odom") in edges
    assert not [edge for edge in edges if edge[0] == "rb/odom"], sorted(edges)
    _chain(edges, ["rb/rig_mount", "rb/rig_base", "rb/cam_mid"])      # the driver's part is there
    assert not [edge for edge in edges if not edge[0].startswith(("ra/", "rb/"))], sorted(edges)
