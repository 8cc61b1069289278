"""Transport of three RGB-D cameras between processes over DDS.

    python -m bench.bench_transport [--frames 150] [--size 640x480] [--profile udp]

A publisher process sends 3 x (rgb8 + 16UC1) images at 30 Hz on the rig's best-effort
sensor topics; a subscriber process stamps their arrival. Reports frames lost and the
latency p50 / p95 per configuration (rigsplat's Fast DDS profile or Fast DDS defaults, with
localhost-only discovery as in the tests), into bench/results/transport.json. --profile udp:
rigsplat's profile against its UDP-only one (config/fastdds_profile_udp.xml, no shared
memory, as between two hosts), into bench/results/checks/transport_udp.json.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

CAMERAS = ("up", "mid", "down")
REPO = Path(__file__).resolve().parents[1]


def topics() -> list[str]:
    return [f"/rig/{c}/{k}" for c in CAMERAS for k in ("color/image_raw", "depth/image_rect_raw")]


def run_subscriber(out: str, expected: int, timeout: float) -> None:
    import rclpy
    from sensor_msgs.msg import Image
    from gs_conversions import rosmsg
    from rigsplat.rosutil import SENSOR_QOS
    rclpy.init()
    node = rclpy.create_node("transport_sink")
    arrivals = {t: [] for t in topics()}

    def callback(data, topic):
        arrivals[topic].append((time.time_ns() - rosmsg.leading_stamp_ns(data)) * 1e-6)

    for topic in topics():
        node.create_subscription(Image, topic, lambda d, t=topic: callback(d, t), SENSOR_QOS, raw=True)
    print("sink ready", flush=True)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and min(len(v) for v in arrivals.values()) < expected:
        rclpy.spin_once(node, timeout_sec=0.05)
    Path(out).write_text(json.dumps(arrivals))
    node.destroy_node()
    rclpy.shutdown()


def run_publisher(frames: int, width: int, height: int) -> None:
    import rclpy
    from sensor_msgs.msg import Image
    from gs_conversions import rosmsg
    from rigsplat.rosutil import SENSOR_QOS
    rclpy.init()
    node = rclpy.create_node("transport_source")
    pubs = {t: node.create_publisher(Image, t, SENSOR_QOS) for t in topics()}
    deadline = time.monotonic() + 20
    while any(p.get_subscription_count() == 0 for p in pubs.values()) and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(1.0)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 5.0, (height, width)).astype(np.float32)
    start = time.monotonic()
    for index in range(frames):
        due = start + index / 30.0
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        for cam in CAMERAS:
            stamp = time.time_ns()
            pubs[f"/rig/{cam}/color/image_raw"].publish(
                rosmsg.serialize(rosmsg.color_image(rgb, stamp, cam)))
            pubs[f"/rig/{cam}/depth/image_rect_raw"].publish(
                rosmsg.serialize(rosmsg.depth_image(depth, stamp, cam)))
    time.sleep(1.0)
    node.destroy_node()
    rclpy.shutdown()


def measure(frames: int, width: int, height: int, profile: str | None, domain: int) -> dict:
    """profile: "rigsplat", "udp" (rigsplat's without shared memory) or None (Fast DDS defaults)."""
    from rigsplat.ros_env import FASTDDS_PROFILE, FASTDDS_UDP_PROFILE
    env = {k: v for k, v in os.environ.items() if "PROFILES_FILE" not in k}
    env.update(ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    if profile:
        path = FASTDDS_UDP_PROFILE if profile == "udp" else FASTDDS_PROFILE
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = env["FASTDDS_DEFAULT_PROFILES_FILE"] = str(path)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "arrivals.json"
        env["ROS_HOME"] = tmp
        me = [sys.executable, "-m", "bench.bench_transport"]
        sink = subprocess.Popen(me + ["--role", "sink", "--out", str(out), "--frames", str(frames)], env=env,
                                cwd=REPO, stdout=subprocess.PIPE, text=True)
        sink.stdout.readline()
        source = subprocess.run(me + ["--role", "source", "--frames", str(frames), "--size", f"{width}x{height}"],
                                env=env, cwd=REPO, timeout=frames / 30 + 60)
        sink.wait(timeout=frames / 30 + 60)
        if source.returncode or not out.exists():
            raise RuntimeError("transport run failed")
        arrivals = json.loads(out.read_text())
    received = {t: len(v) for t, v in arrivals.items()}
    latencies = np.concatenate([np.asarray(v) for v in arrivals.values() if v]) if any(arrivals.values()) \
        else np.zeros(0)
    complete_frames = min(received.values())
    return {
        "fastdds_profile": {"rigsplat": "rigsplat (64 MB shared memory)", "udp": "rigsplat UDPv4 only (no shared "
                            "memory)", None: "Fast DDS defaults"}[profile],
        "width": width, "height": height, "frames_sent": frames,
        "images_sent": frames * len(topics()), "images_received": int(sum(received.values())),
        "images_lost": int(frames * len(topics()) - sum(received.values())),
        "lost_fraction": round(1 - sum(received.values()) / (frames * len(topics())), 4),
        "frames_complete_on_every_topic_at_most": complete_frames,
        "latency_ms_p50": round(float(np.percentile(latencies, 50)), 2) if latencies.size else None,
        "latency_ms_p95": round(float(np.percentile(latencies, 95)), 2) if latencies.size else None,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--role", choices=("bench", "sink", "source"), default="bench")
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--size", default="640x480")
    parser.add_argument("--out")
    parser.add_argument("--profile", choices=("defaults", "udp"), default="defaults",
                        help="what rigsplat's profile is compared with: Fast DDS defaults (the committed figures) "
                             "or udp, its UDP-only profile (written to bench/results/checks/transport_udp.json)")
    from bench.common import add_check_option, finish, write_results
    add_check_option(parser)
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    if args.role == "sink":
        run_subscriber(args.out, args.frames, timeout=args.frames / 30 + 30)
        return 0
    if args.role == "source":
        run_publisher(args.frames, width, height)
        return 0
    domain = 90 + os.getpid() % 10
    other = "udp" if args.profile == "udp" else None
    runs = [measure(args.frames, width, height, profile, domain) for profile in ("rigsplat", other)]
    for run in runs:
        print(json.dumps(run))
    figures = {"rate_hz": 30, "cameras": len(CAMERAS), "runs": runs}
    if other == "udp":          # no claim rests on it: never the committed file
        print(f"wrote {write_results('transport_udp', figures, check=True)}")
        return 0
    print(f"wrote {write_results('transport', figures, args.check)}")
    return finish(figures, args.check, "transport")


if __name__ == "__main__":
    raise SystemExit(main())
