"""A stand-alone DDS subscriber for tests: counts what arrives on topics, in its own process.

    python tests/dds_probe.py --out result.json --duration 10 [--until N] TOPIC=TYPE ...

Writes {"counts": {topic: n}, "last": {topic: decoded summary}} when done. Messages are
taken raw (CDR) so that counting keeps up with image streams; summaries decode them.
"""
from __future__ import annotations

import argparse
import json
import signal
import time

import rclpy
from gs_conversions import rosmsg
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

LATCHED = {"/tf_static", "/rig/calibration"}


def message_class(typename: str):
    package, kind, name = typename.split("/")
    return getattr(__import__(f"{package}.{kind}", fromlist=[name]), name)


SUMMARISED = {"diagnostic_msgs/msg/DiagnosticArray", "gs_interfaces/msg/RigFrame", "std_msgs/msg/String"}


def summarise(typename: str, msg) -> dict:
    if typename == "diagnostic_msgs/msg/DiagnosticArray":
        return {status.name: {kv.key: kv.value for kv in status.values} for status in msg.status}
    if typename == "gs_interfaces/msg/RigFrame":
        return {"frame_index": msg.frame_index, "cameras": [c.name for c in msg.cameras]}
    return {"data": msg.data}


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("topics", nargs="+", help="TOPIC=TYPE")
    parser.add_argument("--out", required=True)
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--until", type=int, default=0, help="stop once every topic has this many")
    parser.add_argument("--reliable", action="store_true")
    args = parser.parse_args()
    rclpy.init()
    node = rclpy.create_node("dds_probe")
    counts, last, first_time = {}, {}, {}
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(True))
    for spec in args.topics:
        topic, typename = spec.split("=")
        cls = message_class(typename)
        counts[topic] = 0
        if topic in LATCHED:
            qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        elif args.reliable:
            qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        else:
            qos = qos_profile_sensor_data

        def callback(data, topic=topic, typename=typename):
            counts[topic] += 1
            first_time.setdefault(topic, time.monotonic())
            if typename in SUMMARISED:
                last[topic] = summarise(typename, rosmsg.deserialize(data, typename))

        node.create_subscription(cls, topic, callback, qos, raw=True)
    print("probe ready", flush=True)
    deadline = time.monotonic() + args.duration
    while time.monotonic() < deadline and not stop:
        rclpy.spin_once(node, timeout_sec=0.05)
        if args.until and all(c >= args.until for c in counts.values()):
            break
    with open(args.out, "w") as handle:
        json.dump({"counts": counts, "last": last}, handle)
    node.destroy_node()
    rclpy.shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
