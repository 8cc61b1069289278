"""Publishes a rig's camera topics with deliberate defects, then good frames (for tests).

Sequence: camera_info for every camera; 3 frames with mono8 colour on `up` (wrong
encoding); 3 with `mid` depth one pixel wider than its camera_info; 3 missing `down`;
3 good; 2 stamped before the good ones (stale); then 5 more good frames.
"""
from __future__ import annotations

import sys
import time

import numpy as np
import rclpy
from rclpy.qos import qos_profile_sensor_data

from gs_conversions import names, rosmsg
from gs_conversions.names import RigTopics
from gs_core.rig import default_rig

WIDTH, HEIGHT = 64, 48


def main() -> int:
    rclpy.init()
    node = rclpy.create_node("bad_rig_publisher")
    topics = RigTopics()
    rig = default_rig(WIDTH, HEIGHT)
    from sensor_msgs.msg import CameraInfo, Image, JointState
    pubs = {}
    for cam in rig.cameras:
        pubs[cam.name] = tuple(node.create_publisher(t, topic, qos_profile_sensor_data) for t, topic in (
            (CameraInfo, topics.info(cam.name)), (Image, topics.color(cam.name)), (Image, topics.depth(cam.name))))
    motor = node.create_publisher(JointState, topics.motor, qos_profile_sensor_data)
    wanted = int(sys.argv[1]) if len(sys.argv) > 1 else 1
    deadline = time.monotonic() + 20
    while pubs["down"][2].get_subscription_count() < wanted and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
    time.sleep(0.5)
    rgb = np.full((HEIGHT, WIDTH, 3), 128, np.uint8)
    depth = np.full((HEIGHT, WIDTH), 2.0, np.float32)
    base = 1_700_000_000 * 10**9

    def send(index, defect=None, stamp_ns=None):
        stamp = base + index * 33_333_333 if stamp_ns is None else stamp_ns
        motor.publish(rosmsg.serialize(rosmsg.joint_state(index * 0.05, stamp)))
        for cam in rig.cameras:
            info_pub, color_pub, depth_pub = pubs[cam.name]
            frame_id = names.camera_frame(cam.name)
            info_pub.publish(rosmsg.serialize(rosmsg.camera_info(cam, stamp, frame_id)))
            if defect == "missing_down" and cam.name == "down":
                continue
            color = rosmsg.color_image(rgb, stamp, frame_id)
            if defect == "encoding" and cam.name == "up":
                color.encoding, color.step = "mono8", WIDTH
                color.data = color.data[: WIDTH * HEIGHT]
            d = depth if not (defect == "size" and cam.name == "mid") else np.full((HEIGHT, WIDTH + 1), 2.0,
                                                                                    np.float32)
            color_pub.publish(rosmsg.serialize(color))
            depth_pub.publish(rosmsg.serialize(rosmsg.depth_image(d, stamp, frame_id)))
        time.sleep(0.06)

    index = 0
    for defect in ["encoding"] * 3 + ["size"] * 3 + ["missing_down"] * 3 + [None] * 3:
        send(index, defect)
        index += 1
    for _ in range(2):
        send(0, stamp_ns=base)           # older than frames already published
    for _ in range(5):
        send(index)
        index += 1
    time.sleep(1.0)
    node.destroy_node()
    rclpy.shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
