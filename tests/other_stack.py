"""Stands for another robot stack: plain rclpy, standard message types only. Listens to the
SLAM's outputs until SIGINT/SIGTERM, then writes what it saw as JSON (argv[1]): message
counts, the last map -> cam_mid transform composed from /tf and /tf_static, the last
/slam/pose (the mount's), the map cloud's field names, the occupancy grid's size and the
render's encoding, and per topic the range of the header stamps it saw. Each subscription
has the QoS RViz's display for that type starts with."""
import json
import signal
import sys

import numpy as np
import rclpy
from geometry_msgs.msg import PoseStamped
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import OccupancyGrid, Odometry, Path
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image, PointCloud2
from tf2_msgs.msg import TFMessage


def matrix(translation, rotation) -> np.ndarray:
    x, y, z, w = rotation.x, rotation.y, rotation.z, rotation.w
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [translation.x, translation.y, translation.z]
    return T


def main() -> int:
    out = sys.argv[1]
    rclpy.init()
    node = rclpy.create_node("other_stack")
    seen = {"tf": 0, "tf_static": 0, "odometry": 0, "path": 0, "pose": 0, "cloud": 0, "grid": 0, "render": 0}
    edges: dict[tuple[str, str], np.ndarray] = {}
    state: dict = {}
    stamps: dict[str, list] = {}          # topic -> [smallest, largest] header stamp (s), zeros counted apart

    def stamped(topic, header):
        t = header.stamp.sec + header.stamp.nanosec * 1e-9
        low, high, zeros = stamps.setdefault(topic, [float("inf"), 0.0, 0])
        stamps[topic] = [min(low, t), max(high, t), zeros] if t > 0 else [low, high, zeros + 1]

    reliable = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)

    def on_tf(msg, key):
        seen[key] += 1
        for t in msg.transforms:
            stamped("/" + key, t.header)
            edges[(t.header.frame_id, t.child_frame_id)] = matrix(t.transform.translation, t.transform.rotation)

    def on_pose(msg):
        seen["pose"] += 1
        state["pose"] = matrix(msg.pose.position, msg.pose.orientation).tolist()

    def on_cloud(msg):
        seen["cloud"] += 1
        state["cloud_fields"] = [f.name for f in msg.fields]
        state["cloud_points"] = msg.width * msg.height

    def on_grid(msg):
        seen["grid"] += 1
        stamped("/map/grid", msg.header)
        state["grid"] = {"width": msg.info.width, "height": msg.info.height, "frame": msg.header.frame_id,
                         "occupied": sum(1 for v in msg.data if v == 100), "free": sum(1 for v in msg.data if v == 0)}

    def on_render(msg):
        seen["render"] += 1
        stamped("/map/render/image", msg.header)
        state["render"] = {"encoding": msg.encoding, "width": msg.width, "height": msg.height,
                           "frame": msg.header.frame_id}

    node.create_subscription(OccupancyGrid, "/map/grid", on_grid, latched)          # RViz Map: transient local
    node.create_subscription(Image, "/map/render/image", on_render, QoSProfile(depth=5))   # RViz Image: reliable
    node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: stamped("/diagnostics", m.header), reliable)
    node.create_subscription(TFMessage, "/tf", lambda m: on_tf(m, "tf"), reliable)
    node.create_subscription(TFMessage, "/tf_static", lambda m: on_tf(m, "tf_static"), latched)
    node.create_subscription(Odometry, "/slam/odometry", lambda m: seen.__setitem__("odometry", seen["odometry"] + 1),
                             reliable)
    node.create_subscription(Path, "/slam/path", lambda m: state.__setitem__("path_poses", len(m.poses)) or
                             seen.__setitem__("path", seen["path"] + 1), reliable)
    node.create_subscription(PoseStamped, "/slam/pose", on_pose, reliable)
    node.create_subscription(PointCloud2, "/map/cloud", on_cloud, latched)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    print("listening", flush=True)
    while not stop:
        rclpy.spin_once(node, timeout_sec=0.1)
    # REP-105: map -> odom -> rig_mount (gs_tracker), rig_mount -> rig_base (the head, through the
    # motor joint) and rig_base -> cam_mid (rig_driver).
    chain = [("map", "odom"), ("odom", "rig_mount"), ("rig_mount", "rig_base"), ("rig_base", "cam_mid")]
    if all(link in edges for link in chain):
        state["map_to_cam_mid"] = (edges[chain[0]] @ edges[chain[1]] @ edges[chain[2]] @ edges[chain[3]]).tolist()
        state["mount_to_cam_mid"] = (edges[chain[2]] @ edges[chain[3]]).tolist()
    state["seen"] = seen
    state["stamps"] = stamps
    state["tf_edges"] = sorted(edges)
    with open(out, "w") as handle:
        json.dump(state, handle)
    node.destroy_node()
    rclpy.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
