"""Publishes malformed inputs to the SLAM nodes' topics (for tests), then exits.

    python bad_slam_inputs.py <bag> <report.json>

Once the tracker, the mapper and the loop server have subscribed and rig_driver has
published the calibration: rig frames with a mono8
colour image and with a depth image one pixel wider than its camera; tracked frames and
loop closures with NaN poses; map updates whose arrays disagree with their ids. Writes how many of each it sent
(fuzz_slam_inputs.py sends malformed CDR). Signed under RIGSPLAT_AUTH_KEY where it has one.
"""
from __future__ import annotations

import copy
import json
import sys
import time

import numpy as np
import rclpy

from gs_conversions import names, rosmsg, rosmsg_map
from gs_conversions.authentication import SIGNED_TYPES, Authenticator
from gs_core.loop import LoopClosureResult
from gs_core.map_sync import GaussianBlock, MapDelta
from gs_conversions.sources import from_path
from gs_node.rosutil import LATCHED_QOS, MAP_QOS, RELIABLE_QOS, message_type

REPEAT = 3


def main() -> int:
    bag, report = sys.argv[1], sys.argv[2]
    source = from_path(bag)
    frame = next(iter(source.frames()))
    good = rosmsg.rig_frame(frame, source.rig)
    rclpy.init()
    node = rclpy.create_node("bad_slam_inputs")
    pubs = {
        "frame": node.create_publisher(message_type(names.RIG_FRAME_TYPE), "/rig/frame", RELIABLE_QOS),
        "tracked": node.create_publisher(message_type(names.TRACKED_FRAME_TYPE), names.TRACKED_FRAME_TOPIC, MAP_QOS),
        "update": node.create_publisher(message_type(names.MAP_UPDATE_TYPE), names.MAP_UPDATES_TOPIC, MAP_QOS),
        "loop": node.create_publisher(message_type(names.LOOP_CLOSURE_TYPE), names.LOOP_PROPOSAL_TOPIC, MAP_QOS),
    }
    calibrated = []
    node.create_subscription(message_type(names.STRING_TYPE), "/rig/calibration", calibrated.append, LATCHED_QOS,
                             raw=True)
    wanted = {"frame": 1, "tracked": 2, "update": 2, "loop": 1}
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (
            not calibrated or any(pubs[k].get_subscription_count() < n for k, n in wanted.items())):
        rclpy.spin_once(node, timeout_sec=0.05)
    time.sleep(1.0)         # the nodes take the calibration too
    print("publishing", flush=True)
    sent = {}

    # An insider: with the run's key (RIGSPLAT_AUTH_KEY) its messages reach the nodes' parsers.
    auth = Authenticator.from_environment()

    def send(kind: str, label: str, message) -> None:
        data = rosmsg.serialize(message)
        typename = message.__msgtype__
        pubs[kind].publish(auth.sign(typename, data) if typename in SIGNED_TYPES else data)
        sent[label] = sent.get(label, 0) + 1

    for _ in range(REPEAT):
        wrong_encoding = copy.deepcopy(good)
        camera = wrong_encoding.cameras[0]
        camera.color.encoding, camera.color.step = "mono8", camera.color.width
        camera.color.data = camera.color.data[: camera.color.width * camera.color.height]
        send("frame", "rig_frame_wrong_encoding", wrong_encoding)
        wrong_size = copy.deepcopy(good)
        depth = wrong_size.cameras[1].depth
        wider = np.full((depth.height, depth.width + 1), 2.0, np.float32)
        wrong_size.cameras[1].depth = rosmsg.depth_image(wider, rosmsg.header_ns(depth.header), depth.header.frame_id)
        send("frame", "rig_frame_wrong_size", wrong_size)
        nan_pose = rosmsg_map.tracked_frame(good, frame.T_world_rig_gt, "keyframe", 1)
        nan_pose.pose.position.x = float("nan")
        send("tracked", "tracked_frame_nan_pose", nan_pose)
        block = GaussianBlock(np.arange(1, 4), np.zeros((3, 3), np.float32), np.zeros(3, np.float32),
                              np.zeros((3, 3), np.float32), np.zeros(3, np.float32), np.zeros(3, np.int64),
                              np.zeros(3))
        update = rosmsg_map.map_update(MapDelta(10**6, 10**6 - 1, False, block), 1)
        update.added.means = update.added.means[:4]          # 3 ids need 9 values
        send("update", "map_update_wrong_size", update)
        loop = rosmsg_map.loop_closure(LoopClosureResult(frame=1, partner=0, accepted=True,
                                                         poses={0: frame.T_world_rig_gt}), 1)
        loop.poses[0].orientation.w = float("nan")
        send("loop", "loop_closure_nan_pose", loop)
        time.sleep(0.2)
    time.sleep(1.0)
    with open(report, "w") as handle:
        json.dump(sent, handle)
    node.destroy_node()
    rclpy.shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
