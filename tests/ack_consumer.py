"""A lockstep consumer for tests: acknowledges the first N frames it sees, then goes quiet.

    python tests/ack_consumer.py --ack-first N --out result.json [--duration S]

A frame is counted when the middle camera's colour image arrives; the k-th one (0-based)
is acknowledged with FrameAck(frame_index=k) while k < N.
"""
from __future__ import annotations

import argparse
import json
import time

import rclpy

from gs_core import rosmsg
from rigsplat.rosutil import RELIABLE_QOS, message_type


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--ack-first", type=int, required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--duration", type=float, default=15.0)
    args = parser.parse_args()
    rclpy.init()
    node = rclpy.create_node("ack_consumer")
    acks = node.create_publisher(message_type(rosmsg.FRAME_ACK), "/rig/frame_ack", RELIABLE_QOS)
    seen = []

    def on_image(data: bytes) -> None:
        index = len(seen)
        seen.append(rosmsg.header_ns(rosmsg.deserialize(data, rosmsg.IMAGE).header))
        if index < args.ack_first:
            acks.publish(rosmsg.serialize(rosmsg.frame_ack(index, time.time_ns(), "ack_consumer"),
                                          rosmsg.FRAME_ACK))

    node.create_subscription(message_type(rosmsg.IMAGE), "/rig/mid/color/image_raw", on_image, RELIABLE_QOS,
                             raw=True)
    print("consumer ready", flush=True)
    deadline = time.monotonic() + args.duration
    while time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
    with open(args.out, "w") as handle:
        json.dump({"frames_seen": len(seen), "stamps": seen}, handle)
    node.destroy_node()
    rclpy.shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
