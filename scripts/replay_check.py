"""The transport path alone: replay the demo bag over DDS through rig_driver and report what arrived.

    bags/sample_room3_160x120  --rigsplat bag play (lockstep)-->  per-camera topics
        --> rig_driver (source: live, synchronising the three cameras) --> /rig/frame
        --> this script: counts frames, checks them, acknowledges each (lockstep), and
            writes the last frame's images to <out>/last_frame.png

Separate processes, talking over Fast DDS on a private domain on localhost; the live
rig_driver path a real rig takes. `make demo` runs the whole SLAM node suite instead.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from gs_node.ros_env import claim_domain_id, ros_environment  # noqa: E402

DEMO_BAG = REPO / "bags" / "sample_room3_160x120"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bag", type=Path, default=DEMO_BAG)
    parser.add_argument("--out", type=Path, default=REPO / "out" / "demo")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    os.environ.update(ros_environment(domain_id=claim_domain_id(), localhost_only=True,
                                      ros_home=tempfile.mkdtemp(prefix="rigsplat-demo-")))
    from gs_conversions.bagio import RigBag
    with RigBag(args.bag) as bag:
        expected = bag.topic_summary()[bag.topics.color(bag.rig.camera_names[0])][1]
    print(f"demo: replaying {args.bag.name} ({expected} frames) over DDS, domain {os.environ['ROS_DOMAIN_ID']}")
    logs = {name: open(args.out / f"{name}.log", "w") for name in ("rig_driver", "bag_play")}
    driver = subprocess.Popen([sys.executable, "-m", "rig_driver.node", "--ros-args", "-p", "source:=live",
                               "-p", "output_reliability:=reliable", "-p", "input_reliability:=reliable"],
                              stdout=logs["rig_driver"],
                              stderr=subprocess.STDOUT, cwd=REPO)
    started = time.monotonic()
    try:
        received = receive(expected, args.out, lambda: subprocess.Popen(
            [sys.executable, "-m", "rigsplat.cli", "bag", "play", str(args.bag), "--lockstep",
             "--ack-timeout", "5", "--wait-for-subscribers", "1"], stdout=logs["bag_play"], stderr=subprocess.STDOUT,
            cwd=REPO))
    finally:
        driver.terminate()
        driver.wait(timeout=10)
    elapsed = time.monotonic() - started
    print(f"demo: {received['frames']} of {expected} rig frames arrived complete "
          f"({', '.join(received['cameras'])}; {received['width']}x{received['height']}), "
          f"motor {np.rad2deg(received['angles'][0]):.1f} -> {np.rad2deg(received['angles'][-1]):.1f} deg, "
          f"in {elapsed:.1f} s")
    print(f"demo: last frame's colour and depth: {args.out / 'last_frame.png'}; logs in {args.out}")
    return 0 if received["frames"] == expected else 1


def receive(expected: int, out: Path, start_player) -> dict:
    import cv2
    import rclpy
    from gs_conversions import names, rosmsg
    from gs_node.rosutil import RELIABLE_QOS, message_type
    rclpy.init()
    node = rclpy.create_node("rigsplat_demo")
    ack_pub = node.create_publisher(message_type(names.FRAME_ACK_TYPE), names.FRAME_ACK_TOPIC, RELIABLE_QOS)
    state = {"frames": 0, "angles": [], "last": None}

    def on_frame(data: bytes) -> None:
        frame, rig = rosmsg.rig_frame_from_msg(rosmsg.deserialize(data, names.RIG_FRAME_TYPE))
        state["frames"] += 1
        state["angles"].append(frame.motor_angle)
        state["last"] = (frame, rig)
        ack_pub.publish(rosmsg.serialize(rosmsg.frame_ack(frame.index, rosmsg.stamp_to_ns(frame.timestamp),
                                                          "demo")))

    node.create_subscription(message_type(names.RIG_FRAME_TYPE), "/rig/frame", on_frame, RELIABLE_QOS, raw=True)
    deadline = time.monotonic() + 30
    while node.count_publishers("/rig/frame") == 0 and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.1)
    player = start_player()
    deadline = time.monotonic() + 120 + expected
    while state["frames"] < expected and time.monotonic() < deadline and player.poll() is None:
        rclpy.spin_once(node, timeout_sec=0.1)
    end = time.monotonic() + 2
    while time.monotonic() < end and state["frames"] < expected:   # the last frames in flight
        rclpy.spin_once(node, timeout_sec=0.1)
    player.terminate()
    player.wait(timeout=10)
    node.destroy_node()
    rclpy.shutdown()
    if state["last"] is None:
        raise SystemExit("demo: no rig frame arrived; see the logs")
    frame, rig = state["last"]
    tiles = []
    for name in rig.camera_names:
        image = frame.images[name]
        depth = np.clip(image.depth / max(float(image.depth.max()), 1e-6) * 255, 0, 255).astype(np.uint8)
        tiles.append(np.hstack([image.rgb[:, :, ::-1], cv2.applyColorMap(depth, cv2.COLORMAP_TURBO)]))
    cv2.imwrite(str(out / "last_frame.png"), np.vstack(tiles))
    first = rig.cameras[0]
    return {"frames": state["frames"], "angles": state["angles"], "cameras": list(rig.camera_names),
            "width": first.width, "height": first.height}


if __name__ == "__main__":
    sys.exit(main())
