"""Fuzzes a running suite (for tests), then exits.

    python fuzz_slam_inputs.py <bag> <report.json>

Truncated, bit-flipped and oversized CDR on every topic a SLAM node or rig_driver subscribes
to (fuzz_cdr.py), then requests the mapper's services must refuse: paths outside its state
root, a switched-off reset and load, an unknown camera, NaN and non-unit poses. Run it while
tracking is under way (a sample frame 0 is then stale). Writes how many mutations went out
per topic and kind, and what each service answered. Signed under RIGSPLAT_AUTH_KEY where it
has one (an insider's garbage, which reaches the parsers).
"""
from __future__ import annotations

import json
import sys
import time

import numpy as np
import rclpy
from rclpy.duration import Duration

import fuzz_cdr          # beside this script
from gs_conversions import rosmsg
from gs_conversions.authentication import SIGNED_TYPES, TAG_BYTES, Authenticator
from gs_conversions.sources import from_path
from gs_node.rosutil import LATCHED_QOS, RELIABLE_QOS, message_type, to_rclpy

MATCH_TIMEOUT_S = 60.0
ACK_TIMEOUT_S = 60.0


def main() -> int:
    bag, report = sys.argv[1], sys.argv[2]
    source = from_path(bag)
    frame = next(iter(source.frames()))
    rclpy.init()
    node = rclpy.create_node("fuzz_slam_inputs")
    try:
        fuzzed = fuzz(node, frame, source.rig)
        answers = refused_services(node, frame)
    finally:
        node.destroy_node()
        rclpy.shutdown()
    with open(report, "w") as handle:
        json.dump({"fuzzed": fuzzed, "services": answers}, handle)
    return 0


def fuzz(node, frame, rig) -> dict[str, int]:
    """Every mutation of every sample, on its topic; returns how many went out per topic and kind."""
    rng = np.random.default_rng(7)
    auth = Authenticator.from_environment()
    counts: dict[str, int] = {}
    for name, (topic, typename, data) in fuzz_cdr.samples(frame, rig).items():
        qos = LATCHED_QOS if name == "calibration" else RELIABLE_QOS
        publisher = node.create_publisher(message_type(typename), topic, qos)
        wait_for_readers(node, publisher, topic)
        for kind, payload in fuzz_cdr.mutations(data, typename, rig, rng):
            # An insider (the run's key, where it has one): the mutation reaches the parser.
            signed = typename in SIGNED_TYPES and len(payload) > TAG_BYTES + 4
            publisher.publish(auth.sign(typename, payload) if signed else payload)
            counts[f"{name}/{kind}"] = counts.get(f"{name}/{kind}", 0) + 1
            time.sleep(0.05)
        # Destroyed with samples unacknowledged, a reliable writer takes them back from a busy
        # reader's queue: the count would then depend on the machine's load.
        if not publisher.wait_for_all_acked(Duration(seconds=ACK_TIMEOUT_S)):
            raise SystemExit(f"fuzz_slam_inputs: {topic}: not acknowledged within {ACK_TIMEOUT_S} s")
        # Latched: a node started later must not get the fuzzer's last calibration.
        node.destroy_publisher(publisher)
    return counts


def wait_for_readers(node, publisher, topic: str) -> None:
    """Until every node subscribed to the topic has matched the new writer: on a loaded
    machine discovery takes longer than any fixed sleep, and what goes out before a reader
    matched never reaches it."""
    deadline = time.monotonic() + MATCH_TIMEOUT_S
    seen, since = -1, time.monotonic()
    while time.monotonic() < deadline:
        readers = node.count_subscribers(topic)
        if readers != seen:                 # the graph is still learning of readers
            seen, since = readers, time.monotonic()
        if readers and publisher.get_subscription_count() >= readers and time.monotonic() - since > 1.0:
            return
        time.sleep(0.05)
    raise SystemExit(f"fuzz_slam_inputs: {topic}: {publisher.get_subscription_count()} of "
                     f"{node.count_subscribers(topic)} readers matched within {MATCH_TIMEOUT_S} s")


def refused_services(node, frame) -> dict[str, list]:
    """(success, message) of each request the mapper must refuse."""
    map_file = message_type("gs_interfaces/srv/MapFile")
    trigger = message_type("std_srvs/srv/Trigger")
    render = message_type("gs_interfaces/srv/RenderView")
    clients = {name: node.create_client(kind, f"/gs_mapper/{name}")
               for name, kind in (("save", map_file), ("load", map_file), ("reset", trigger), ("render", render))}
    nan_pose = rosmsg.pose_msg(frame.T_world_rig_gt)
    nan_pose.position.x = float("nan")
    tiny_quaternion = rosmsg.pose_msg(frame.T_world_rig_gt)
    tiny_quaternion.orientation.x, tiny_quaternion.orientation.y = 1e-6, 0.0
    tiny_quaternion.orientation.z, tiny_quaternion.orientation.w = 0.0, 0.0
    good_pose = to_rclpy(rosmsg.pose_msg(frame.T_world_rig_gt))
    requests = {
        "save_parent": ("save", map_file.Request(path="../escaped")),
        "save_absolute": ("save", map_file.Request(path="/tmp/rigsplat-fuzz-escaped")),
        "load_absolute": ("load", map_file.Request(path="/etc")),
        "load_parent": ("load", map_file.Request(path="../../etc")),
        "reset_switched_off": ("reset", trigger.Request()),
        "render_unknown_camera": ("render", render.Request(camera="nope", pose=good_pose)),
        "render_nan_pose": ("render", render.Request(camera="mid",
                                                     pose=to_rclpy(nan_pose))),
        "render_tiny_quaternion": ("render", render.Request(camera="mid", pose=to_rclpy(
            tiny_quaternion))),
    }
    answers = {}
    for label, (service, request) in requests.items():
        client = clients[service]
        if not client.wait_for_service(timeout_sec=30.0):
            answers[label] = [None, "service not found"]
            continue
        future = client.call_async(request)
        rclpy.spin_until_future_complete(node, future, timeout_sec=120.0)
        answer = future.result()
        answers[label] = [None, "no answer"] if answer is None else [bool(answer.success), str(answer.message)]
    return answers


if __name__ == "__main__":
    raise SystemExit(main())
