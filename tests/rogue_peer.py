"""A hostile peer on the domain for tests: latches a rival rig calibration (the up camera
turned 5 degrees) before the suite starts, and acknowledges every /rig/frame at once.

    python tests/rogue_peer.py --bag BAG --out result.json [--duration S]

It has no RIGSPLAT_AUTH_KEY: what it publishes is unsigned, as a peer that is not one of
the run's processes would publish it.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import time

import numpy as np
import rclpy

from gs_conversions import names, rosmsg
from gs_conversions.authentication import KEY_ENV
from gs_conversions.bagio import RigBag
from gs_core.geometry import make_transform
from gs_node.rosutil import LATCHED_QOS, MAP_QOS, RELIABLE_QOS, message_type


def rival_calibration(bag_path: str):
    with RigBag(bag_path) as bag:
        rig = bag.rig
    turn = np.deg2rad(5.0)
    yaw = make_transform(np.array([[np.cos(turn), -np.sin(turn), 0.0], [np.sin(turn), np.cos(turn), 0.0],
                                   [0.0, 0.0, 1.0]]), np.zeros(3))
    cameras = tuple(dataclasses.replace(cam, T_base_cam=cam.T_base_cam @ yaw) if cam.name == "up" else cam
                    for cam in rig.cameras)
    return dataclasses.replace(rig, cameras=cameras)


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--bag", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--duration", type=float, default=600.0)
    args = parser.parse_args()
    os.environ.pop(KEY_ENV, None)
    rclpy.init()
    node = rclpy.create_node("rogue_peer")
    calibration = node.create_publisher(message_type(names.STRING_TYPE), "/rig/calibration", LATCHED_QOS)
    calibration.publish(rosmsg.serialize(rosmsg.string_msg(rival_calibration(args.bag).to_yaml())))
    acks = node.create_publisher(message_type(names.FRAME_ACK_TYPE), "/" + names.FRAME_ACK_TOPIC, MAP_QOS)
    acked = []

    def on_frame(data: bytes) -> None:
        # Acknowledged at once, before any mapper has seen it, and one stamped at the end of
        # time (2^31 s, as far as a ROS stamp goes) too.
        stamp = rosmsg.leading_stamp_ns(data)
        for index, at in ((len(acked), stamp), (10 ** 6 + len(acked), (2 ** 31 - 1) * 10 ** 9)):
            acks.publish(rosmsg.serialize(rosmsg.frame_ack(index, at, "gs_mapper")))
        acked.append(stamp)

    node.create_subscription(message_type(names.RIG_FRAME_TYPE), "/rig/frame", on_frame, RELIABLE_QOS, raw=True)
    # SIGINT/SIGTERM end the loop, not a write half done: the count is written once, whole.
    stop = []
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    print("rogue ready", flush=True)
    deadline = time.monotonic() + args.duration
    while time.monotonic() < deadline and not stop:
        rclpy.spin_once(node, timeout_sec=0.05)
    partial = args.out + ".partial"
    with open(partial, "w") as handle:
        json.dump({"frames_acknowledged": len(acked)}, handle)
    os.replace(partial, args.out)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
