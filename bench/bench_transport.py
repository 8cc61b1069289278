"""Transport of three RGB-D cameras between processes over DDS.

    python -m bench.bench_transport [--frames 150] [--size 640x480] [--repeats 3] [--profile udp]

A publisher process sends 3 x (rgb8 + 16UC1) images at 30 Hz on the rig's best-effort
sensor topics; a subscriber process stamps their arrival. Reports images lost and the
latency p50 / p95 per configuration (rigsplat's Fast DDS profile, with the environment
ros_env.ros_environment gives the nodes, or Fast DDS defaults with localhost-only
discovery), into bench/results/transport.json. --profile udp: rigsplat's profile against
its UDP-only one (config/fastdds_profile_udp.xml, no shared memory, as between two hosts),
into bench/results/checks/transport_udp.json.

Latency is from the publish call to the subscriber's callback: the publisher builds and
serialises each message (build_ms_p50: the six of a frame together, reported beside it),
then writes the wall-clock stamp into its CDR header and publishes it; the messages go out
in the same order and pace as when the stamp was taken before building. The serialiser is
run once before the first frame (rosbags generates its code on the first call: 70-240 ms,
which the first frame's images used to carry). Both processes keep freed message buffers
mapped as the launched nodes do (rosutil.keep_message_buffers), and the subscriber spins a
SingleThreadedExecutor as rosutil.run_node does. Each configuration runs `repeats` times:
a row has the images lost over all its runs and the median over runs of each latency
figure, the first 10 frames (warm-up) and the later ones also apart; `repeat_runs` lists
each run with the 1-minute load average before it.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

CAMERAS = ("up", "mid", "down")
REPO = Path(__file__).resolve().parents[1]
WARMUP_FRAMES = 10          # reported apart as well: the first frames after matching


def topics() -> list[str]:
    return [f"/rig/{c}/{k}" for c in CAMERAS for k in ("color/image_raw", "depth/image_rect_raw")]


def run_subscriber(out: str, expected: int, timeout: float) -> None:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Image
    from gs_conversions import rosmsg
    from gs_node.rosutil import SENSOR_QOS, keep_message_buffers
    keep_message_buffers()
    rclpy.init()
    node = rclpy.create_node("transport_sink")
    arrivals = {t: [] for t in topics()}        # (stamp ns, latency ms) per image
    first_cpu = []

    def callback(data, topic):
        now = time.time_ns()
        stamp = rosmsg.leading_stamp_ns(data)
        arrivals[topic].append((stamp, (now - stamp) * 1e-6))
        if not first_cpu:
            first_cpu.append(resource.getrusage(resource.RUSAGE_SELF))

    for topic in topics():
        node.create_subscription(Image, topic, lambda d, t=topic: callback(d, t), SENSOR_QOS, raw=True)
    executor = SingleThreadedExecutor()         # as rosutil.run_node spins the nodes
    executor.add_node(node)
    print("sink ready", flush=True)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and min(len(v) for v in arrivals.values()) < expected:
        executor.spin_once(timeout_sec=0.1)
    last = resource.getrusage(resource.RUSAGE_SELF)
    cpu = {"user": last.ru_utime - first_cpu[0].ru_utime, "system": last.ru_stime - first_cpu[0].ru_stime} \
        if first_cpu else None
    Path(out).write_text(json.dumps({"arrivals": arrivals, "cpu_s": cpu}))
    executor.shutdown(timeout_sec=1.0)
    node.destroy_node()
    rclpy.shutdown()


def _stamped(cdr: bytearray, stamp_ns: int) -> bytes:
    """The message with its header's stamp (right after the 4-byte CDR header) set."""
    struct.pack_into("<iI", cdr, 4, stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000)
    return bytes(cdr)


def run_publisher(frames: int, width: int, height: int, out: str) -> None:
    import rclpy
    from sensor_msgs.msg import Image
    from gs_conversions import rosmsg
    from gs_node.rosutil import SENSOR_QOS, keep_message_buffers
    keep_message_buffers()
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
    rosmsg.serialize(rosmsg.color_image(rgb, 0, CAMERAS[0]))     # rosbags makes its serialiser here
    build_ms, stamps = [], []
    start = time.monotonic()
    for index in range(frames):
        due = start + index / 30.0
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        building = 0.0
        for cam in CAMERAS:
            for topic, make, image in ((f"/rig/{cam}/color/image_raw", rosmsg.color_image, rgb),
                                       (f"/rig/{cam}/depth/image_rect_raw", rosmsg.depth_image, depth)):
                began = time.perf_counter()
                cdr = bytearray(rosmsg.serialize(make(image, 0, cam)))
                building += time.perf_counter() - began
                stamp = time.time_ns()
                pubs[topic].publish(_stamped(cdr, stamp))
                stamps.append((stamp, index))
        build_ms.append(building * 1e3)
    Path(out).write_text(json.dumps({"build_ms": build_ms, "frame_of_stamp": stamps}))
    time.sleep(1.0)
    node.destroy_node()
    rclpy.shutdown()


def _percentile(values, q: float) -> float | None:
    return round(float(np.percentile(values, q)), 2) if len(values) else None


def _median(values) -> float | None:
    values = [v for v in values if v is not None]
    return round(float(np.median(values)), 2) if values else None


def measure_once(frames: int, width: int, height: int, profile: str | None, domain: int) -> dict:
    """One run. profile: "rigsplat", "udp" (rigsplat's without shared memory) or None (Fast
    DDS defaults). Ours run with the nodes' environment (ros_env.ros_environment: the profile,
    discovery range SYSTEM_DEFAULT); the defaults with rmw's LOCALHOST range."""
    from gs_node.ros_env import ros_environment
    base = {k: v for k, v in os.environ.items() if "PROFILES_FILE" not in k}
    load = round(os.getloadavg()[0], 2)
    with tempfile.TemporaryDirectory() as tmp:
        if profile:
            env = ros_environment(domain, localhost_only=True, ros_home=tmp, base=base,
                                  transport="udp" if profile == "udp" else "shm")
        else:
            env = dict(base, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_HOME=tmp)
        out, sent = Path(tmp) / "arrivals.json", Path(tmp) / "sent.json"
        me = [sys.executable, "-m", "bench.bench_transport"]
        sink = subprocess.Popen(me + ["--role", "sink", "--out", str(out), "--frames", str(frames)], env=env,
                                cwd=REPO, stdout=subprocess.PIPE, text=True)
        sink.stdout.readline()
        source = subprocess.run(me + ["--role", "source", "--frames", str(frames), "--size", f"{width}x{height}",
                                      "--out", str(sent)], env=env, cwd=REPO, timeout=frames / 30 + 60)
        sink.wait(timeout=frames / 30 + 60)
        if source.returncode or not out.exists() or not sent.exists():
            raise RuntimeError("transport run failed")
        received_file, sent_file = json.loads(out.read_text()), json.loads(sent.read_text())
    arrivals = received_file["arrivals"]
    frame_of = dict(map(tuple, sent_file["frame_of_stamp"]))
    received = sum(len(v) for v in arrivals.values())
    latency = np.asarray([ms for v in arrivals.values() for _, ms in v])
    warm = np.asarray([frame_of.get(stamp, -1) < WARMUP_FRAMES for v in arrivals.values() for stamp, _ in v],
                      dtype=bool)
    cpu = received_file["cpu_s"]
    return {
        "load_1min_before": load, "images_received": received, "images_lost": frames * len(topics()) - received,
        "frames_complete_on_every_topic_at_most": min(len(v) for v in arrivals.values()),
        "latency_ms_p50": _percentile(latency, 50), "latency_ms_p95": _percentile(latency, 95),
        "latency_ms_max": round(float(latency.max()), 2) if latency.size else None,
        "latency_ms_p95_first_frames": _percentile(latency[warm], 95),
        "latency_ms_p95_later_frames": _percentile(latency[~warm], 95),
        "build_ms_p50": _percentile(sent_file["build_ms"], 50),
        "sink_cpu_s": {k: round(v, 2) for k, v in cpu.items()} if cpu else None,
    }


def measure(frames: int, width: int, height: int, profile: str | None, domain: int, repeats: int) -> dict:
    """`repeats` runs of one configuration: images lost over all of them, the median of each
    latency figure over them, and each run."""
    runs = [measure_once(frames, width, height, profile, domain) for _ in range(repeats)]
    sent = frames * len(topics()) * repeats
    lost = sum(r["images_lost"] for r in runs)
    return {
        "fastdds_profile": {"rigsplat": "rigsplat (64 MB shared memory)", "udp": "rigsplat UDPv4 only (no shared "
                            "memory)", None: "Fast DDS defaults"}[profile],
        "width": width, "height": height, "frames_sent": frames, "repeats": repeats,
        "images_sent": sent, "images_received": sent - lost, "images_lost": lost,
        "lost_fraction": round(lost / sent, 4),
        "frames_complete_on_every_topic_at_most": min(r["frames_complete_on_every_topic_at_most"] for r in runs),
        **{key: _median([r[key] for r in runs]) for key in (
            "latency_ms_p50", "latency_ms_p95", "latency_ms_p95_first_frames", "latency_ms_p95_later_frames",
            "latency_ms_max", "build_ms_p50")},
        "repeat_runs": runs,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--role", choices=("bench", "sink", "source"), default="bench")
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--size", default="640x480")
    parser.add_argument("--repeats", type=int, default=3, help="runs of each configuration (medians over them)")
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
        run_publisher(args.frames, width, height, args.out)
        return 0
    from gs_node.ros_env import claim_domain_id
    domain = claim_domain_id()          # none a test or another run of this user holds
    other = "udp" if args.profile == "udp" else None
    runs = [measure(args.frames, width, height, profile, domain, args.repeats) for profile in ("rigsplat", other)]
    for run in runs:
        print(json.dumps({k: v for k, v in run.items() if k != "repeat_runs"}))
    figures = {"rate_hz": 30, "cameras": len(CAMERAS), "runs": runs}
    if other == "udp":          # no claim rests on it: never the committed file
        print(f"wrote {write_results('transport_udp', figures, check=True)}")
        return 0
    print(f"wrote {write_results('transport', figures, args.check)}")
    return finish(figures, args.check, "transport")


if __name__ == "__main__":
    raise SystemExit(main())
