"""The `rigsplat` command."""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path


def _size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"size must look like 320x240, got {text!r}") from exc
    if width <= 0 or height <= 0:
        raise argparse.ArgumentTypeError(f"size must be positive, got {text!r}")
    return width, height


def _progress(iterable, total, description):
    from tqdm import tqdm
    return tqdm(iterable, total=total, desc=description, unit="frame", file=sys.stderr,
                disable=None)   # None: no bar when stderr is not a terminal


def cmd_sim(args) -> int:
    from gs_core.dataset import DatasetWriter
    from gs_core.sources import simulated
    width, height = args.size
    source = simulated(args.scene, args.deg, args.noise, args.frames, width, height, args.seed)
    start = time.perf_counter()
    with DatasetWriter(args.out, source.rig) as writer:
        for frame in _progress(source.frames(), source.length, source.description):
            writer.write(frame)
    print(f"wrote {source.length} frames x {len(source.rig.cameras)} cameras to {args.out} "
          f"in {time.perf_counter() - start:.1f} s")
    return 0


def cmd_bag_convert(args) -> int:
    from gs_core.bagio import write_bag
    from gs_core.sources import from_path
    source = from_path(args.sequence)
    count = write_bag(args.bag, source.rig, _progress(source.frames(), source.length, "convert"),
                      storage=args.storage)
    size = sum(p.stat().st_size for p in Path(args.bag).rglob("*") if p.is_file())
    print(f"wrote {count} frames to {args.bag} ({args.storage}, {size / 2**20:.1f} MiB)")
    return 0


def cmd_bag_info(args) -> int:
    from gs_core.bagio import RigBag
    with RigBag(args.bag) as bag:
        print(f"bag:      {args.bag}")
        print(f"duration: {bag.duration_s:.3f} s, {bag.message_count} messages")
        print(f"rig:      {bag.rig.name}: cameras {', '.join(bag.rig.camera_names)}")
        for cam in bag.rig.cameras:
            print(f"  {cam.name}: {cam.width}x{cam.height} fx={cam.fx:.1f} fy={cam.fy:.1f}")
        print("topics:")
        for topic, (typename, count) in sorted(bag.topic_summary().items()):
            print(f"  {topic:<40} {typename:<32} {count}")
        if args.check:
            frames = sum(1 for _ in bag.frames())
            print(f"frames:   {frames} complete" + (f"; dropped {dict(bag.drops)}" if sum(bag.drops.values())
                                                   else ""))
    return 0


def _spin(node_factory) -> int:
    from rigsplat.rosutil import run_node
    return run_node(node_factory, on_ready=lambda node: getattr(node, "start", lambda: None)())


def cmd_bag_play(args) -> int:
    from rigsplat.bag_player import BagPlayer
    return _spin(lambda: BagPlayer(args.bag, rate=args.rate, lockstep=args.lockstep, loop=args.loop,
                                   ack_topic=args.ack_topic, ack_timeout_s=args.ack_timeout,
                                   wait_for_subscribers=args.wait_for_subscribers))


def cmd_bag_record(args) -> int:
    from rigsplat.bag_recorder import BagRecorder
    return _spin(lambda: BagRecorder(args.topics, args.output, storage=args.storage,
                                     max_messages=args.max_messages, duration_s=args.duration))


def cmd_import_tum(args) -> int:
    import numpy as np
    from gs_core.dataset import TUM_DEFAULT_K, import_tum
    K = TUM_DEFAULT_K if args.intrinsics is None else np.array(
        [[args.intrinsics[0], 0, args.intrinsics[2]], [0, args.intrinsics[1], args.intrinsics[3]], [0, 0, 1]])
    dataset = import_tum(args.tum, args.out, K=K, depth_scale=args.depth_scale)
    print(f"imported {len(dataset)} frames as a one-camera rig into {args.out}")
    return 0


def cmd_run(args) -> int:
    import logging
    from gs_core.config import SlamConfig, baseline_splatam_like
    from gs_core.runner import run_sequence
    from gs_core.sources import from_path
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    config = baseline_splatam_like() if args.baseline else SlamConfig()
    if args.config is not None:
        config = SlamConfig.load(args.config, base=config)
    if args.no_loop:
        config.loop.enabled = False
    if args.frames:
        config.max_frames = args.frames
    metrics = run_sequence(from_path(args.sequence), args.out, config)
    trajectory = metrics.get("trajectory") or {}
    summary = metrics["views"]["summary"]
    mid = trajectory.get("mid_unaligned", {})
    print(f"frames {metrics['frames_processed']}, skipped {metrics['frames_skipped'] or 0}, "
          f"Gaussians {metrics['gaussians']}, median {metrics['timing'].get('median_s_per_frame', float('nan')):.2f} "
          f"s/frame")
    if mid:
        print(f"ATE (mid camera, first pose known): {mid['rmse_m'] * 100:.3f} cm")
    psnr = {kind: summary[kind]["psnr_db"] for kind in ("keyframe", "non_keyframe")}
    print("PSNR: " + ", ".join(f"{kind} views {value:.2f} dB" for kind, value in psnr.items() if value is not None)
          + f"; outputs in {args.out}")
    return 0


def cmd_eval(args) -> int:
    from gs_core.report import evaluate_run
    metrics = evaluate_run(args.dataset, args.trajectory, args.map, args.out,
                           keyframes=[int(v) for v in args.keyframes.read_text().split()] if args.keyframes else None,
                           view_stride=args.stride, backend=args.backend, device=args.device)
    print(f"wrote {args.out / 'metrics.json'}")
    trajectory = metrics.get("trajectory") or {}
    for name, values in trajectory.items():
        if isinstance(values, dict) and "rmse_m" in values:
            print(f"ATE {name}: {values['rmse_m'] * 100:.3f} cm")
    return 0


def cmd_launch(args) -> int:
    import json
    from gs_core.dataset import DatasetWriter
    from gs_core.report import evaluate_run
    from gs_core.runner import camera_ate_cm
    from gs_core.sources import from_path, simulated
    from rigsplat.launch import launch
    chosen = [flag for flag, given in (("--bag", args.bag is not None), ("--sim", args.sim), ("--live", args.live))
              if given]
    if len(chosen) != 1:
        raise SystemExit("rigsplat launch: give exactly one source: --bag B, --sim or --live")
    source = None
    if args.bag is not None:
        source = from_path(args.bag)
        parameters = {"source": "bag", "path": str(args.bag)}
    elif args.sim:
        width, height = (int(v) for v in args.size.split("x"))
        source = simulated(args.scene, args.deg, args.noise or None, args.frames or None, width, height)
        parameters = {"source": "sim", "sim_scene": args.scene, "sim_deg": args.deg, "sim_noise": args.noise,
                      "sim_frames": args.frames, "sim_width": width, "sim_height": height}
    else:
        if args.calibration is None:
            raise SystemExit("rigsplat launch --live needs --calibration rig.yaml (extrinsics and motor axis)")
        parameters = {"source": "live", "calibration": str(args.calibration)}
        print("launch: live; the SLAM nodes follow the rig's camera topics until Ctrl-C")
    domain_id = args.domain_id
    if domain_id is None and args.live:          # the robot's domain, where the camera drivers are
        domain_id = int(os.environ.get("ROS_DOMAIN_ID", "0"))
    result = launch(parameters, args.out, lockstep=args.lockstep and not args.live,
                    params_file=str(args.params) if args.params else None,
                    config=str(args.config) if args.config else None,
                    expected_frames=source.length if source is not None else None,
                    domain_id=domain_id, localhost_only=not args.live)
    print(f"launch: {result['frames_acknowledged']} frames mapped in {result['wall_s']:.1f} s; "
          f"exit codes {result['exit_codes']}; restarts {result['restarts']}")
    trajectory = args.out / "trajectory.txt"
    if not trajectory.exists():
        print(f"launch: the mapper wrote no trajectory; see the logs in {args.out}")
        return 1
    if source is not None:          # ground truth and images to score against
        dataset = args.out / "source_dataset"
        with DatasetWriter(dataset, source.rig) as writer:
            for frame in source.frames():
                writer.write(frame)
        keyframes = [int(v) for v in (args.out / "keyframes.txt").read_text().split()]
        metrics = evaluate_run(dataset, trajectory, args.out / "map.ply", args.out, keyframes=keyframes)
        result["ate_cm_mid_first_pose_known"] = camera_ate_cm(source, trajectory, "mid")
        summary = metrics["views"]["summary"]
        if result["ate_cm_mid_first_pose_known"] is not None:
            print(f"ATE (mid camera, first pose known): {result['ate_cm_mid_first_pose_known']:.3f} cm")
        print(f"PSNR keyframes {summary['keyframe']['psnr_db']}, others {summary['non_keyframe']['psnr_db']} dB")
    (args.out / "launch.json").write_text(json.dumps(result, indent=2))
    print(f"outputs in {args.out}")
    return 0 if all(code == 0 for code in result["exit_codes"].values()) else 1


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rigsplat", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("sim", help="render a simulated rig sequence into a dataset folder")
    sim.add_argument("--scene", choices=("room", "office"), default="room")
    sim.add_argument("--deg", type=float, default=3.0, help="motor turn per frame (degrees)")
    sim.add_argument("--noise", choices=("n1",), default=None, help="the paper's noisy variant")
    sim.add_argument("--frames", type=int, default=None, help="default: a little more than one turn")
    sim.add_argument("--size", type=_size, default=(320, 240), help="WIDTHxHEIGHT (default 320x240)")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--out", required=True, type=Path)
    sim.set_defaults(func=cmd_sim)

    bag = sub.add_parser("bag", help="rosbag2 bags: convert, info, play, record")
    bag_sub = bag.add_subparsers(dest="bag_command", required=True)
    convert = bag_sub.add_parser("convert", help="a sequence folder (or bag) into a rosbag2 bag")
    convert.add_argument("sequence", type=Path)
    convert.add_argument("bag", type=Path)
    convert.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    convert.set_defaults(func=cmd_bag_convert)
    info = bag_sub.add_parser("info", help="what a bag holds")
    info.add_argument("bag", type=Path)
    info.add_argument("--check", action="store_true", help="also assemble every frame")
    info.set_defaults(func=cmd_bag_info)
    play = bag_sub.add_parser("play", help="publish a bag over DDS")
    play.add_argument("bag", type=Path)
    play.add_argument("--rate", type=float, default=1.0, help="1 = real time, 0 = as fast as possible")
    play.add_argument("--lockstep", action="store_true", help="wait for a FrameAck after each frame")
    play.add_argument("--loop", action="store_true")
    play.add_argument("--ack-topic", default="/rig/frame_ack")
    play.add_argument("--ack-timeout", type=float, default=30.0, help="seconds to wait for an ack")
    play.add_argument("--wait-for-subscribers", type=int, default=0, metavar="N",
                      help="start once every image topic has N subscribers (at most 30 s)")
    play.set_defaults(func=cmd_bag_play)
    record = bag_sub.add_parser("record", help="record live DDS topics")
    record.add_argument("topics", nargs="+")
    record.add_argument("-o", "--output", required=True, type=Path)
    record.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    record.add_argument("--max-messages", type=int, default=0, help="stop after this many (0: never)")
    record.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0: never)")
    record.set_defaults(func=cmd_bag_record)

    run = sub.add_parser("run", help="the SLAM offline on a sequence folder or bag, with a report")
    run.add_argument("sequence", type=Path)
    run.add_argument("--out", required=True, type=Path)
    run.add_argument("--config", type=Path, help="YAML overriding any SLAM parameter")
    run.add_argument("--no-loop", action="store_true", help="without loop closure")
    launch = sub.add_parser("launch", help="the node suite (rig_driver, gs_tracker, gs_mapper, gs_loop) "
                                           "as separate processes over DDS")
    launch.add_argument("--bag", type=Path, help="replay this bag through rig_driver")
    launch.add_argument("--sim", action="store_true", help="rig_driver renders a simulated sequence "
                        "(--scene, --deg, --noise, --frames, --size)")
    launch.add_argument("--live", action="store_true", help="rig_driver synchronises the rig's camera topics "
                        "(needs --calibration); runs until Ctrl-C")
    launch.add_argument("--scene", choices=("room", "office"), default="room")
    launch.add_argument("--deg", type=float, default=3.0, help="--sim: motor turn per frame (degrees)")
    launch.add_argument("--noise", default="", help="--sim: noise model (n1) or none")
    launch.add_argument("--frames", type=int, default=0, help="--sim: frame count (0: a little over a turn)")
    launch.add_argument("--size", default="320x240", help="--sim: WIDTHxHEIGHT")
    launch.add_argument("--calibration", type=Path, help="--live: rig.yaml")
    launch.add_argument("--domain-id", type=int, help="ROS_DOMAIN_ID (default: a private one; --live: "
                        "$ROS_DOMAIN_ID, and discovery beyond localhost)")
    launch.add_argument("--lockstep", action="store_true", help="each frame waits until the previous is mapped")
    launch.add_argument("--params", type=Path, help="ROS 2 parameter file for the nodes")
    launch.add_argument("--config", type=Path, help="SLAM configuration (YAML) for the SLAM nodes")
    launch.add_argument("--out", type=Path, required=True)
    launch.set_defaults(func=cmd_launch)
    run.add_argument("--baseline", action="store_true", help="SplaTAM-like: middle camera, constant velocity")
    run.add_argument("--frames", type=int, default=0, help="stop after this many frames")
    run.set_defaults(func=cmd_run)

    evaluate = sub.add_parser("eval", help="evaluate a trajectory and map against a sequence's ground truth")
    evaluate.add_argument("dataset", type=Path)
    evaluate.add_argument("trajectory", type=Path)
    evaluate.add_argument("map", type=Path)
    evaluate.add_argument("--out", required=True, type=Path)
    evaluate.add_argument("--keyframes", type=Path, help="keyframes.txt of the run")
    evaluate.add_argument("--stride", type=int, default=10, help="score every n-th frame")
    evaluate.add_argument("--backend", default="auto")
    evaluate.add_argument("--device", default="cpu")
    evaluate.set_defaults(func=cmd_eval)

    tum = sub.add_parser("import-tum", help="a plain TUM RGB-D sequence as a one-camera rig")
    tum.add_argument("tum", type=Path)
    tum.add_argument("--out", required=True, type=Path)
    tum.add_argument("--intrinsics", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"), default=None)
    tum.add_argument("--depth-scale", type=float, default=5000.0, help="depth PNG units per metre")
    tum.set_defaults(func=cmd_import_tum)
    return parser


def main(argv: list[str] | None = None) -> int:
    from gs_core.bagio import BagError
    from gs_core.dataset import DatasetError
    from gs_core.config import ConfigError
    from gs_core.rig import CalibrationError
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (BagError, DatasetError, CalibrationError, ConfigError, FileExistsError) as exc:
        print(f"rigsplat: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
