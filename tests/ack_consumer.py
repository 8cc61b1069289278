"""A lockstep consumer for tests: acknowledges the first N frames it sees, then goes quiet.

    python tests/ack_consumer.py --ack-first N --out result.json [--duration S] [--ack-ahead]

A frame is counted when the middle camera's colour image arrives; the k-th one (0-based)
is acknowledged (FrameAck stamped with the image's stamp) while k < N. --ack-ahead: at the
first frame, also an acknowledgement stamped 2^31 s (of a frame not yet played).
"""
from __future__ import annotations

import argparse
import json
import time

import rclpy

from gs_conversions import names, rosmsg
from gs_node.rosutil import RELIABLE_QOS, message_type


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--ack-first", type=int, required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--duration", type=float, default=15.0)
    parser.add_argument("--ack-ahead", action="store_true")
    args = parser.parse_args()
    rclpy.init()
    node = rclpy.create_node("ack_consumer")
    acks = node.create_publisher(message_type(names.FRAME_ACK_TYPE), names.FRAME_ACK_TOPIC, RELIABLE_QOS)
    seen = []

    def on_image(data: bytes) -> None:
        index = len(seen)
        stamp = rosmsg.leading_stamp_ns(data)
        seen.append(stamp)
        if index == 0 and args.ack_ahead:
            acks.publish(rosmsg.serialize(rosmsg.frame_ack(10 ** 6, (2 ** 31 - 1) * 10 ** 9, "ack_consumer")))
        if index < args.ack_first:
            acks.publish(rosmsg.serialize(rosmsg.frame_ack(index, stamp, "ack_consumer")))

    # Every image topic is subscribed, so that a player waiting for subscribers starts.
    for camera in ("up", "mid", "down"):
        for stream in ("color/image_raw", "depth/image_rect_raw"):
            callback = on_image if (camera, stream) == ("mid", "color/image_raw") else (lambda data: None)
            node.create_subscription(message_type(names.IMAGE_TYPE), f"/rig/{camera}/{stream}", callback, RELIABLE_QOS,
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
