"""The `rigsplat` command."""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path

# The simulator's names alone: parsing a command does not import the renderer.
from gs_core.sim.choices import DEPTH_NOISE_NAMES, NOISE_NAMES, SCENE_NAMES
from rigsplat.launch import BACKGROUND_NICE


class UsageError(SystemExit):
    """A bad argument: exit code 2, the message already on stderr. Its text is the message
    (not the code), for whoever catches it in-process."""

    def __init__(self, message: str):
        super().__init__(2)
        self.message = message

    def __str__(self) -> str:
        return self.message


class _Parser(argparse.ArgumentParser):
    """argparse, but every error one line (argparse's own prints the whole usage first, a
    screenful for `sim`), and each command's parser left in args.command_parser so that a
    command can refuse arguments that depend on each other in the same words."""

    def error(self, message: str):
        print(f"{self.prog}: error: {message} (see {self.prog} --help)", file=sys.stderr)
        raise UsageError(message)

    def parse_known_args(self, args=None, namespace=None):
        namespace, extras = super().parse_known_args(args, namespace)
        if getattr(namespace, "command_parser", None) is None:    # the innermost (sub)command's
            namespace.command_parser = self
        return namespace, extras


def _number(kind: type, low=None, high=None, above=None):
    """An argparse type: kind(text) within [low, high], and > above if given."""
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, "
                                             f"got {text!r}") from None
        if value != value or (low is not None and value < low) or (high is not None and value > high) \
                or (above is not None and value <= above):
            bounds = " and ".join(([f"> {above}"] if above is not None else []) +
                                  ([f">= {low}"] if low is not None else []) +
                                  ([f"<= {high}"] if high is not None else []))
            raise argparse.ArgumentTypeError(f"must be {bounds}, got {text!r}")
        return value
    parse.__name__ = kind.__name__
    return parse


# Fast DDS maps a domain to ports 7400 + 250 * id: above 232 they leave the 16-bit range.
MAX_DOMAIN_ID = 232
_count = _number(int, low=0)
_positive_int = _number(int, low=1)
_seconds = _number(float, low=0.0)
_positive = _number(float, above=0.0)


def _bag_like(path: Path) -> bool:
    """A rosbag2 bag, or what a killed recorder left (which the readers refuse with a hint)."""
    return path.is_file() or (path / "metadata.yaml").exists() or any(path.glob("*.mcap")) \
        or any(path.glob("*.db3"))


def _sequence(text: str) -> Path:
    """An argparse type: a dataset folder (rig.yaml) or a rosbag2 bag."""
    path = Path(text)
    if not path.exists():
        raise argparse.ArgumentTypeError(f"{text}: no such file or folder")
    if path.is_dir() and not (path / "rig.yaml").exists() and not _bag_like(path):
        raise argparse.ArgumentTypeError(f"{text}: neither a dataset (no rig.yaml) nor a rosbag2 bag "
                                         f"(no metadata.yaml)")
    return path


def _bag(text: str) -> Path:
    """An argparse type: a rosbag2 bag."""
    path = Path(text)
    if not path.exists():
        raise argparse.ArgumentTypeError(f"{text}: no such file or folder")
    if not _bag_like(path):
        raise argparse.ArgumentTypeError(f"{text}: not a rosbag2 bag (no metadata.yaml)"
                                         + (" but a dataset: `rigsplat bag convert` makes a bag of it"
                                            if (path / "rig.yaml").exists() else ""))
    return path


def _existing_file(text: str) -> Path:
    path = Path(text)
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{text}: no such file")
    return path


def _size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"size must look like 320x240, got {text!r}") from exc
    if width <= 0 or height <= 0:
        raise argparse.ArgumentTypeError(f"size must be positive, got {text!r}")
    return width, height


def _pair(kind: type, names: str):
    """An argparse type for 'A:B' (e.g. FRAME:DEG), parsed as (kind(A), float(B))."""
    def parse(text: str):
        try:
            first, second = text.split(":")
            return kind(first), float(second)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"expected {names}, got {text!r}") from exc
    parse.__name__ = names
    return parse


def _floats(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from exc


# `rigsplat sim` flag -> SimConfig field; a flag left out leaves the field at its default.
SIM_OPTIONS = {"depth_noise": "depth_noise", "encoder_scale": "encoder_scale", "encoder_slip": "encoder_slip",
               "base_creep": "base_creep", "rig_spacing": "rig_spacing", "rig_pitch": "rig_pitch_deg",
               "rig_arm": "rig_arm", "fps": "fps", "station": "station", "start_s": "start_s",
               "odometry_drift": "odometry_drift", "route": "route"}


def _progress(iterable, total, description):
    from tqdm import tqdm
    return tqdm(iterable, total=total, desc=description, unit="frame", file=sys.stderr,
                disable=None)   # None: no bar when stderr is not a terminal


# `rigsplat sim` flag -> CameraEffects field (gs_core.sim.effects), on top of the variant's.
EFFECT_OPTIONS = {"color_offsets": "color_offsets_ms", "depth_offsets": "depth_offsets_ms",
                  "clock_offsets": "clock_offsets_ms", "exposure": "exposure",
                  "vignetting": "vignetting", "blur": "blur_px", "full_well": "full_well",
                  "read_noise": "read_noise_dn", "jpeg": "jpeg_quality", "depth_max": "depth_max_m",
                  "depth_shift": "depth_shift_px"}


def _sim_options(args) -> dict:
    """SimConfig fields from `rigsplat sim`'s flags; camera-effect flags change the variant's effects."""
    options = {field: getattr(args, flag) for flag, field in SIM_OPTIONS.items() if getattr(args, flag) is not None}
    if "route" in options:
        options["route"] = tuple(options["route"])
    effects = {field: getattr(args, flag) for flag, field in EFFECT_OPTIONS.items() if getattr(args, flag) is not None}
    if effects:
        import dataclasses
        from gs_core.sim.simulator import NOISE_VARIANTS
        try:
            options["effects"] = dataclasses.replace(NOISE_VARIANTS[args.noise].effects, **effects)
        except ValueError as exc:
            args.command_parser.error(str(exc))
    return options


def cmd_sim(args) -> int:
    from gs_core.dataset import DatasetWriter
    width, height = args.size
    options = _sim_options(args)
    source = _simulated(args, args.scene, args.deg, args.noise, args.frames, width, height, args.seed, **options)
    _clear_output(args, args.out)
    start = time.perf_counter()
    with DatasetWriter(args.out, source.rig, source.T_odom_base) as writer:
        for frame in _progress(source.frames(), source.length, source.description):
            writer.write(frame)
    print(f"wrote {source.length} frames x {len(source.rig.cameras)} cameras to {args.out} "
          f"in {time.perf_counter() - start:.1f} s")
    return 0


def _simulated(args, *parameters, **options):
    """gs_core's simulated source; what SimConfig refuses is a bad argument."""
    from gs_core.sources import simulated
    try:
        return simulated(*parameters, **options)
    except ValueError as exc:
        args.command_parser.error(str(exc))


# The arguments that name what a command reads: an output that would remove one is refused.
INPUT_ARGUMENTS = ("sequence", "calibration", "topics", "config", "params", "tum", "dataset", "trajectory", "map",
                   "keyframes")


def _psnr_summary(summary: dict) -> str:
    """The views' PSNR as the summary lines of `run` and `launch` show it."""
    def decibels(value) -> str:
        return f"{value:.2f} dB" if isinstance(value, (int, float)) else "none scored"
    return "PSNR: " + ", ".join(f"{label} {decibels(summary.get(key, {}).get('psnr_db'))}"
                                for label, key in (("keyframes", "keyframe"), ("other views", "non_keyframe")))


def _clear_output(args, path: Path, *inputs: Path | None) -> None:
    """Refuse an output that holds anything (old and new files would mix) unless --overwrite,
    which removes it first, but never an output that is, holds or lies inside an input (the
    command's INPUT_ARGUMENTS and `inputs`)."""
    if not path.exists() or (path.is_dir() and not any(path.iterdir())):
        return
    if not args.overwrite:
        what = "a file" if not path.is_dir() else f"not empty ({sum(1 for _ in path.iterdir())} entries)"
        args.command_parser.error(f"{path} is {what}; give --overwrite to replace it, or another path")
    resolved = path.resolve()
    if resolved in (Path.cwd().resolve(), *Path.cwd().resolve().parents, Path.home().resolve()):
        args.command_parser.error(f"{path} holds the current folder or is the home folder: not removing it")
    named = [getattr(args, name, None) for name in INPUT_ARGUMENTS] + list(inputs)
    named = [p for value in named for p in (value if isinstance(value, list) else [value])]
    for source in (Path(p) for p in named if p is not None and not isinstance(p, bool)):
        source_resolved = source.resolve()
        if source_resolved == resolved or resolved in source_resolved.parents or source_resolved in resolved.parents:
            args.command_parser.error(f"{path} is, holds or lies inside the input {source}: not removing it "
                                      "(give another output path)")
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink()


def _open_sequence(args, path: Path):
    """A dataset or bag, with the bag's --calibration and --topics."""
    from gs_conversions.sources import from_path
    return from_path(path, calibration=getattr(args, "calibration", None), topics=getattr(args, "topics", None))


def cmd_bag_convert(args) -> int:
    if (args.bag is None) == (args.out is None):
        args.command_parser.error("give either BAG (write a bag) or --out DIR (write a dataset folder)")
    source = _open_sequence(args, args.sequence)
    if args.out is not None:
        from gs_core.dataset import DatasetWriter
        _clear_output(args, args.out)
        count = 0
        with DatasetWriter(args.out, source.rig, source.T_odom_base) as writer:
            for frame in _progress(source.frames(), source.length, "convert"):
                writer.write(frame)
                count += 1
        print(f"wrote {count} frames x {len(source.rig.cameras)} cameras to {args.out} (a dataset folder)")
        return 0
    from gs_conversions.bagio import write_bag
    _clear_output(args, args.bag)
    count = write_bag(args.bag, source.rig, _progress(source.frames(), source.length, "convert"),
                      storage=args.storage, encoder_readings=args.encoder_readings, T_odom_mount=source.T_odom_base)
    size = sum(p.stat().st_size for p in Path(args.bag).rglob("*") if p.is_file())
    print(f"wrote {count} frames to {args.bag} ({args.storage}, {size / 2**20:.1f} MiB)")
    return 0


def cmd_bag_info(args) -> int:
    from gs_conversions.bagio import RigBag
    from gs_conversions.topic_map import TopicMap
    from gs_core.rig import Rig
    calibration = Rig.load(args.calibration) if args.calibration else None
    topic_map = TopicMap.load(args.topics) if args.topics else None
    with RigBag(args.bag, calibration=calibration, topic_map=topic_map, require_rig=args.check) as bag:
        print(f"bag:      {args.bag}")
        print(f"duration: {bag.duration_s:.3f} s, {bag.message_count} messages")
        if bag.rig is None:
            print(f"rig:      unknown: {bag.rig_error}")
        else:
            print(f"rig:      {bag.rig.name}: cameras {', '.join(bag.rig.camera_names)} "
                  f"({bag.topic_map.layout} topics, motor {bag.topic_map.motor or 'none'})")
            for cam in bag.rig.cameras:
                topics = bag.topic_map.cameras[cam.name]
                print(f"  {cam.name}: {cam.width}x{cam.height} fx={cam.fx:.1f} fy={cam.fy:.1f}  "
                      f"{topics.color}  {topics.depth}")
        print("topics:")
        for topic, (typename, count) in sorted(bag.topic_summary().items()):
            print(f"  {topic:<40} {typename:<32} {count}")
        if args.check:
            frames = sum(1 for _ in bag.frames())
            print(f"frames:   {frames} complete" + (f"; dropped {dict(bag.drops)}" if sum(bag.drops.values())
                                                   else ""))
    return 0


def _spin(node_factory) -> int:
    from gs_node.rosutil import run_node
    return run_node(node_factory, on_ready=lambda node: getattr(node, "start", lambda: None)())


def _namespace(text: str) -> str:
    from rigsplat.launch import namespaced
    try:
        return namespaced(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def cmd_bag_play(args) -> int:
    from rigsplat.bag_player import BagPlayer
    return _spin(lambda: BagPlayer(args.bag, rate=args.rate, lockstep=args.lockstep, loop=args.loop,
                                   ack_topic=args.ack_topic, ack_timeout_s=args.ack_timeout,
                                   wait_for_subscribers=args.wait_for_subscribers, clock=args.clock))


def cmd_bag_record(args) -> int:
    from rigsplat.bag_recorder import BagRecorder
    if not args.topics and not args.all_topics:
        args.command_parser.error("name the topics to record, or -a for all")
    return _spin(lambda: BagRecorder(args.topics, args.output, storage=args.storage,
                                     max_messages=args.max_messages, duration_s=args.duration,
                                     all_topics=args.all_topics))


def cmd_bag_reindex(args) -> int:
    from gs_conversions.bag_repair import reindex
    try:
        report = reindex(args.bag, args.output)
    except OSError as exc:           # a folder it may not rename or write: say so in one line
        print(f"rigsplat: error: {args.bag}: {exc}", file=sys.stderr)
        return 2
    print(report.summary())
    return 0


def cmd_import_tum(args) -> int:
    import numpy as np
    from gs_core.dataset import TUM_DEFAULT_K, import_tum
    K = TUM_DEFAULT_K if args.intrinsics is None else np.array(
        [[args.intrinsics[0], 0, args.intrinsics[2]], [0, args.intrinsics[1], args.intrinsics[3]], [0, 0, 1]])
    _clear_output(args, args.out)
    dataset = import_tum(args.tum, args.out, K=K, depth_scale=args.depth_scale)
    print(f"imported {len(dataset)} frames as a one-camera rig into {args.out}")
    return 0


def cmd_urdf(args) -> int:
    from gs_conversions.urdf import rig_urdf
    from gs_core.durable import atomic_write_text
    from gs_core.rig import Rig
    text = rig_urdf(Rig.load(args.calibration), frame_prefix=args.frame_prefix)
    if args.out is None:
        sys.stdout.write(text)
    else:
        atomic_write_text(args.out, text)
        print(f"URDF of {args.calibration} written to {args.out}", file=sys.stderr)
    return 0


def cmd_run(args) -> int:
    import logging
    from gs_core.config import SlamConfig, baseline_splatam_like
    from gs_core.runner import run_sequence
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    config = baseline_splatam_like() if args.baseline else SlamConfig()
    if args.config is not None:
        config = SlamConfig.load(args.config, base=config)
    if args.no_loop:
        config.loop.enabled = False
    if args.frames:
        config.max_frames = args.frames
    sources = [_open_sequence(args, sequence) for sequence in args.sequence]
    _clear_output(args, args.out)
    if len(sources) == 1:
        metrics = run_sequence(sources[0], args.out, config)
    else:
        from gs_core.survey import StationsError, run_stations
        try:
            metrics = run_stations(sources, args.out, config)
        except StationsError as exc:
            args.command_parser.error(str(exc))
        for station in metrics["stations"]:
            how = (f"registered ({station['method']}, overlap {100 * station['overlap']:.0f} %)"
                   if station["registered"] else f"not registered: {station['reason']}; "
                   f"mapped on its own in {args.out / station['fragment']}")
            print(f"station {station['station']}: {station['frames']} frames, {how}")
    trajectory = metrics.get("trajectory") or {}
    summary = metrics["views"]["summary"]
    mid = trajectory.get("mid_unaligned", {})
    print(f"frames {metrics['frames_processed']}, skipped {metrics['frames_skipped'] or 0}, "
          f"Gaussians {metrics['gaussians']}, median {metrics['timing'].get('median_s_per_frame', float('nan')):.2f} "
          f"s/frame")
    if mid:
        print(f"ATE (mid camera, first pose known): {mid['rmse_m'] * 100:.3f} cm")
    for line in metrics["clock_offsets"].get("advice", []):
        print(f"clock: {line}")
    print(f"{_psnr_summary(summary)}; outputs in {args.out}")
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
    rotation = trajectory.get("rotation")
    if rotation:
        print(f"rotation error (first poses aligned): RMSE {rotation['rmse_deg']:.3f} deg, "
              f"last frame {rotation['last_deg']:.3f} deg")
    return 0


def _launch_source(args):
    """(the sequence to score against or None, rig_driver's parameters) of a launch."""
    source = None
    if args.sim:
        width, height = args.size
        source = _simulated(args, args.scene, args.deg, args.noise, args.frames or None, width, height)
        return source, {"source": "sim", "sim_scene": args.scene, "sim_deg": args.deg, "sim_noise": args.noise or "",
                        "sim_frames": args.frames, "sim_width": width, "sim_height": height}
    if args.bag is not None:
        from gs_core.sources import survey_source
        stations = [_open_sequence(args, bag) for bag in args.bag]
        try:
            source = survey_source(stations) if len(stations) > 1 else stations[0]
        except ValueError as exc:
            args.command_parser.error(str(exc))
        parameters = {"source": "bag", "path": str(args.bag[0])}
        if len(args.bag) > 1:
            from gs_core.config import SlamConfig
            config = SlamConfig.load(args.config) if args.config else SlamConfig()
            parameters.update(station_paths=";".join(str(bag) for bag in args.bag[1:]),
                              station_head_deg=config.stations.register_span_deg)
    else:
        parameters = {"source": "live"}
        print("launch: live; the SLAM nodes follow the rig's camera topics until Ctrl-C" +
              ("" if args.calibration is not None else "; no --calibration: the extrinsics come from the "
               "camera drivers' /tf_static (rig_driver's extrinsics_timeout_s), the motor axis vertical "
               "through the head frame"))
    if args.calibration is not None:
        parameters["calibration"] = str(Path(args.calibration).resolve())
    if args.topics is not None:
        parameters["topic_map"] = str(Path(args.topics).resolve())
    return source, parameters


def cmd_launch(args) -> int:
    import json
    from gs_core.dataset import DatasetWriter
    from gs_core.report import evaluate_run, write_metrics_json
    from gs_core.rig import MIDDLE_CAMERA
    from gs_core.runner import camera_ate_cm, evaluation_indices
    from rigsplat.launch import LaunchError, exit_causes, launch
    from gs_node.ros_env import DomainLockError
    chosen = [flag for flag, given in (("--bag", args.bag is not None), ("--sim", args.sim), ("--live", args.live))
              if given]
    if len(chosen) != 1:
        args.command_parser.error("give exactly one source: --bag B, --sim or --live")
    if args.sim and (args.calibration is not None or args.topics is not None):
        args.command_parser.error("--calibration and --topics are for --bag and --live")
    if args.live and args.transport == "udp":
        args.command_parser.error("--transport udp is the loopback profile; for a live rig on several hosts see "
                                  "docs/slam_nodes.md, \"Running the mapper on a second machine\"")
    domain_id = args.domain_id          # given, or $ROS_DOMAIN_ID
    if domain_id is None and args.live:          # ROS's default, where a robot's camera drivers are
        domain_id = 0
    source, parameters = _launch_source(args)
    _clear_output(args, args.out, *(args.bag or []))
    try:
        result = launch(parameters, args.out, lockstep=args.lockstep and not args.live,
                        params_file=str(args.params) if args.params else None,
                        config=str(args.config) if args.config else None,
                        expected_frames=source.length if source is not None else None,
                        domain_id=domain_id, localhost_only=not args.live,
                        allow_remote_services=args.allow_remote_services or not args.live,
                        stop_grace_s=args.stop_grace, namespace=args.namespace, transport=args.transport,
                        mapper_netns=args.mapper_netns, lifecycle=args.lifecycle,
                        node_log_level=args.node_log_level, background_nice=args.background_nice)
    except (LaunchError, DomainLockError) as exc:
        print(f"rigsplat launch: error: {exc}", file=sys.stderr)
        return 2
    print(f"launch: {result['frames_acknowledged']} frames mapped in {result['wall_s']:.1f} s; "
          f"exit codes {result['exit_codes']}; restarts {result['restarts']}")
    for line in exit_causes(result["exit_codes"], args.out):
        print(f"launch: {line}")
    if result["unauthenticated"]:
        print(f"launch: {result['unauthenticated']} acknowledgements or loop closures on the domain were not "
              f"signed by this run's nodes and were not counted (see RIGSPLAT_AUTH_KEY in docs/setup.md)")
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
        # the views `rigsplat run` scores: a dozen keyframes and every tenth other frame
        scored = evaluation_indices(keyframes, [f.index for f in source.frames()])
        metrics = evaluate_run(dataset, trajectory, args.out / "map.ply", args.out, keyframes=keyframes,
                               scored_frames=scored)
        result["ate_cm_mid_first_pose_known"] = camera_ate_cm(source, trajectory, MIDDLE_CAMERA)
        summary = metrics["views"]["summary"]
        if result["ate_cm_mid_first_pose_known"] is not None:
            print(f"ATE (mid camera, first pose known): {result['ate_cm_mid_first_pose_known']:.3f} cm")
        print(_psnr_summary(summary))
        result["live"] = live_report(source, args.out, result)
        metrics["live"] = result["live"]
        write_metrics_json(args.out / "metrics.json", metrics)
    (args.out / "launch.json").write_text(json.dumps(result, indent=2))
    print(f"outputs in {args.out}")
    return 0 if all(code == 0 for code in result["exit_codes"].values()) else 1


def live_report(source, out: Path, result: dict) -> dict:
    """What the tracker published while the frames came (its live.json and
    trajectory_live.txt) against the truth and the final trajectory; printed and returned."""
    import json
    from gs_core.dataset import read_trajectory
    from gs_core.rig import MIDDLE_CAMERA
    from gs_core.runner import camera_ate_cm, camera_errors_cm
    live_json, live_trajectory = out / "live.json", out / "trajectory_live.txt"
    if not live_json.exists() or not live_trajectory.exists():
        print("launch: the tracker wrote no live poses")
        return {}
    report = {k: v for k, v in json.loads(live_json.read_text()).items() if k != "live_indices"}
    errors = camera_errors_cm(source, live_trajectory, MIDDLE_CAMERA)
    report["live_ate_cm_mid"] = camera_ate_cm(source, live_trajectory, MIDDLE_CAMERA)
    report["live_max_error_cm_mid"] = float(errors.max()) if errors.size else None
    report["final_trajectory_frames"] = len(read_trajectory(out / "trajectory.txt")[0])
    report["source_frames"] = source.length
    report["last_frame_to_final_map_s"] = result.get("last_frame_to_final_map_s")
    print(f"live: {report['frames_received']} frames received, {report['frames_tracked_live']} tracked live, "
          f"{report['frames_tracked_afterwards']} afterwards, {report['frames_encoder_pose']} from the encoder; "
          f"latency median {report['latency_median_s']:.2f} s; live poses ATE {report['live_ate_cm_mid']:.3f} cm, "
          f"worst {report['live_max_error_cm_mid']:.3f} cm; final trajectory {report['final_trajectory_frames']} of "
          f"{source.length} frames")
    return report


def _overwrite_option(command: argparse.ArgumentParser, output: str = "--out") -> None:
    command.add_argument("--overwrite", action="store_true",
                         help=f"replace {output} if it exists and holds anything (default: refuse; old and new "
                              f"files would mix)")


def _bag_input_options(command: argparse.ArgumentParser) -> None:
    command.add_argument("--calibration", type=_existing_file, default=None, metavar="RIG_YAML",
                         help="a bag's rig calibration (extrinsics and motor axis) where the bag has none, as "
                              "a real rig's recording")
    command.add_argument("--topics", type=_existing_file, default=None, metavar="FILE",
                         help="which topic is which camera (a rig_driver parameters file; default: rigsplat's "
                              "or realsense2_camera's layout, found in the bag)")


def build_parser() -> argparse.ArgumentParser:
    from importlib.metadata import version
    from gs_conversions.names import FRAME_ACK_TOPIC
    parser = _Parser(prog="rigsplat", description=__doc__)
    parser.add_argument("--version", action="version", version=f"rigsplat {version('rigsplat')}")
    sub = parser.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("sim", help="render a simulated rig sequence into a dataset folder")
    sim.add_argument("--scene", choices=SCENE_NAMES, default="room")
    sim.add_argument("--deg", type=float, default=3.0, help="motor turn per frame (degrees)")
    sim.add_argument("--noise", choices=NOISE_NAMES, default=None,
                     help="n1: the paper's noisy variant; n2: n1 + 0.5%% encoder scale error + 5 mm / 0.2 deg "
                          "base creep per turn; r1: n1 through real cameras (own clocks, auto-exposure, "
                          "vignetting, blur, shot noise, JPEG 80, depth to 3.5 m, 1 px registration)")
    sim.add_argument("--depth-noise", choices=DEPTH_NOISE_NAMES, default=None,
                     help="depth model (default: the --noise variant's; n1 and n2 use n1's)")
    sim.add_argument("--encoder-scale", type=float, default=None, metavar="K",
                     help="the encoder reports K x the angle turned (e.g. 1.005)")
    sim.add_argument("--encoder-slip", type=_pair(int, "FRAME:DEG"), default=None, metavar="FRAME:DEG",
                     help="from frame FRAME on the encoder reads DEG degrees more")
    sim.add_argument("--base-creep", type=_pair(float, "MM:DEG"), default=None, metavar="MM:DEG",
                     help="the mount shifts MM mm and tilts DEG degrees per turn (ground truth follows it)")
    sim.add_argument("--rig-spacing", type=float, default=None, metavar="M",
                     help="vertical distance between neighbouring cameras (default 0.10 m)")
    sim.add_argument("--rig-pitch", type=float, default=None, metavar="DEG",
                     help="pitch of the up and down cameras (default 35 degrees)")
    sim.add_argument("--rig-arm", type=float, default=None, metavar="M",
                     help="distance of the cameras from the motor axis (default 0.08 m)")
    sim.add_argument("--fps", type=_positive, default=None, metavar="HZ",
                     help="frames a second (default 30): the rig turns DEG x HZ degrees a second, and a bag "
                          "of it replays at that rate")
    sim.add_argument("--station", type=_floats, default=None, metavar="DX,DY,DEG",
                     help="the rig stands DX, DY metres from the scene's stand, turned DEG degrees about its axis "
                          "(the next station of a multi-station survey)")
    sim.add_argument("--start-s", type=float, default=None, metavar="S",
                     help="the turn starts S seconds after the first station's (its stamps follow)")
    sim.add_argument("--odometry-drift", type=float, default=None, metavar="F",
                     help="write the base odometry's reading at this station (odometry.txt), each leg between "
                          "stations F x its length off (e.g. 0.03)")
    sim.add_argument("--route", type=_floats, nargs="+", default=None, metavar="DX,DY,DEG",
                     help="the stations the base stood at before this one, in order, as --station gives them "
                          "(the odometry starts at the first)")
    sim.add_argument("--frames", type=_positive_int, default=None, help="default: a little more than one turn")
    sim.add_argument("--size", type=_size, default=(320, 240), help="WIDTHxHEIGHT (default 320x240)")
    sim.add_argument("--seed", type=_count, default=0)
    cameras = sim.add_argument_group("real cameras (each 0 = off; r1 sets all, these override it)")
    cameras.add_argument("--color-offsets", type=_floats, default=None, metavar="MS,MS,MS",
                         help="each camera's colour exposes this long after the trigger (up,mid,down; the mid "
                              "colour is the frame's stamp)")
    cameras.add_argument("--depth-offsets", type=_floats, default=None, metavar="MS,MS,MS",
                         help="each camera's depth exposes this long after its colour (RGB off the depth trigger)")
    cameras.add_argument("--clock-offsets", type=_floats, default=None, metavar="MS,MS,MS",
                         help="each camera's images were exposed this long after their stamps (up,0,down; "
                              "rig.yaml's time_offset_s corrects it)")
    cameras.add_argument("--exposure", type=float, default=None, metavar="F",
                         help="auto-exposure: each image's gain in 1 +- F")
    cameras.add_argument("--vignetting", type=float, default=None, metavar="F", help="brightness lost at the corners")
    cameras.add_argument("--blur", type=float, default=None, metavar="PX", help="lens blur sigma")
    cameras.add_argument("--full-well", type=float, default=None, metavar="E", help="shot noise: electrons at white")
    cameras.add_argument("--read-noise", type=float, default=None, metavar="DN", help="read noise in 8-bit levels")
    cameras.add_argument("--jpeg", type=int, default=None, metavar="Q", help="JPEG round trip at quality Q")
    cameras.add_argument("--depth-max", type=float, default=None, metavar="M", help="depth lost beyond M metres")
    cameras.add_argument("--depth-shift", type=float, default=None, metavar="PX",
                         help="depth registered PX pixels off its colour")
    sim.add_argument("--out", required=True, type=Path)
    _overwrite_option(sim)
    sim.set_defaults(func=cmd_sim)

    bag = sub.add_parser("bag", help="rosbag2 bags: convert, info, play, record, reindex")
    bag_sub = bag.add_subparsers(dest="bag_command", required=True)
    convert = bag_sub.add_parser("convert", help="a sequence folder or bag into a rosbag2 bag (BAG) or a "
                                 "dataset folder (--out DIR)")
    convert.add_argument("sequence", type=_sequence)
    convert.add_argument("bag", type=Path, nargs="?", default=None, help="write a rosbag2 bag here")
    convert.add_argument("--out", type=Path, default=None, help="write a dataset folder here instead")
    _overwrite_option(convert, "BAG or --out")
    convert.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    convert.add_argument("--encoder-readings", type=_count, default=0, metavar="N",
                         help="0: one motor JointState per frame at its stamp; N: N a frame period between the "
                              "frames' stamps (a free-running encoder)")
    _bag_input_options(convert)
    convert.set_defaults(func=cmd_bag_convert)
    info = bag_sub.add_parser("info", help="what a bag holds")
    info.add_argument("bag", type=_bag)
    info.add_argument("--check", action="store_true", help="also assemble every frame")
    _bag_input_options(info)
    info.set_defaults(func=cmd_bag_info)
    play = bag_sub.add_parser("play", help="publish a bag over DDS")
    play.add_argument("bag", type=_bag)
    play.add_argument("--rate", type=_seconds, default=1.0, help="1 = real time, 0 = as fast as possible")
    play.add_argument("--lockstep", action="store_true", help="wait for a FrameAck after each frame")
    play.add_argument("--loop", action="store_true")
    play.add_argument("--clock", action="store_true", help="publish the messages' recorded times on /clock "
                      "(for nodes with use_sim_time)")
    play.add_argument("--ack-topic", default=FRAME_ACK_TOPIC)
    play.add_argument("--ack-timeout", type=_positive, default=30.0, help="seconds to wait for an ack")
    play.add_argument("--wait-for-subscribers", type=_count, default=0, metavar="N",
                      help="start once every image topic has N subscribers (at most 30 s)")
    play.set_defaults(func=cmd_bag_play)
    record = bag_sub.add_parser("record", help="record live DDS topics")
    record.add_argument("topics", nargs="*", help="the topics (or -a)")
    record.add_argument("-a", "--all", action="store_true", dest="all_topics",
                        help="every topic that appears while recording")
    record.add_argument("-o", "--output", required=True, type=Path)
    record.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    record.add_argument("--max-messages", type=_count, default=0, help="stop after this many (0: never)")
    record.add_argument("--duration", type=_seconds, default=0.0, help="stop after this many seconds (0: never)")
    record.set_defaults(func=cmd_bag_record)
    repair = bag_sub.add_parser("reindex", help="make a readable bag of what a killed recorder left (an mcap "
                                "without metadata.yaml or summary, its last chunk possibly cut)")
    repair.add_argument("bag", type=Path, help="the recording's folder (or one .mcap file, with -o)")
    repair.add_argument("-o", "--output", type=Path, default=None,
                        help="write the bag here (default: in place; the recorder's files go to BAG.unindexed)")
    repair.set_defaults(func=cmd_bag_reindex)

    run = sub.add_parser("run", help="the SLAM offline on a sequence folder or bag, with a report")
    run.add_argument("sequence", type=_sequence, nargs="+",
                     help="a sequence folder or bag; several: the stations of a survey, one turn each, in one map")
    run.add_argument("--out", required=True, type=Path)
    _overwrite_option(run)
    run.add_argument("--config", type=_existing_file, help="YAML overriding any SLAM parameter")
    run.add_argument("--no-loop", action="store_true", help="without loop closure")
    _bag_input_options(run)
    launch = sub.add_parser("launch", help="the node suite (rig_driver, gs_tracker, gs_mapper, gs_loop) "
                                           "as separate processes over DDS")
    launch.add_argument("--bag", type=_bag, nargs="+", metavar="BAG",
                        help="replay this bag through rig_driver (several: a survey's stations, one bag each, "
                             "in order, into one map)")
    launch.add_argument("--sim", action="store_true", help="rig_driver renders a simulated sequence "
                        "(--scene, --deg, --noise, --frames, --size)")
    launch.add_argument("--live", action="store_true", help="rig_driver synchronises the rig's camera topics "
                        "(extrinsics from --calibration, else the drivers' /tf_static); runs until Ctrl-C")
    launch.add_argument("--scene", choices=SCENE_NAMES, default="room")
    launch.add_argument("--deg", type=float, default=3.0, help="--sim: motor turn per frame (degrees)")
    launch.add_argument("--noise", choices=NOISE_NAMES, default=None, help="--sim: noise model (default: none)")
    launch.add_argument("--frames", type=_count, default=0, help="--sim: frame count (0: a little over a turn)")
    launch.add_argument("--size", type=_size, default=(320, 240), help="--sim: WIDTHxHEIGHT (default 320x240)")
    launch.add_argument("--calibration", type=_existing_file, help="--live, --bag: rig.yaml (extrinsics and motor "
                        "axis; for a rig or bag whose /tf_static lacks them)")
    launch.add_argument("--topics", type=_existing_file, help="--live, --bag: a topic map (rig_driver parameters "
                        "file: camera_names, camera_namespaces, ...)")
    # A string default goes through `type`: a bad $ROS_DOMAIN_ID is refused as the flag would be.
    launch.add_argument("--domain-id", type=_number(int, 0, MAX_DOMAIN_ID), default=os.environ.get("ROS_DOMAIN_ID"),
                        help="ROS_DOMAIN_ID (default: $ROS_DOMAIN_ID where set, else a private one; --live: "
                        "$ROS_DOMAIN_ID, and discovery beyond localhost)")
    launch.add_argument("--lockstep", action="store_true", help="each frame waits until the previous is mapped")
    launch.add_argument("--params", type=_existing_file, help="ROS 2 parameter file for the nodes")
    launch.add_argument("--config", type=_existing_file, help="SLAM configuration (YAML) for the SLAM nodes")
    launch.add_argument("--allow-remote-services", "--allow-remote-reset", action="store_true",
                        help="--live: leave the services that change the run (gs_mapper's reset, load, save and "
                             "refine, gs_tracker's set_pose, every ~/pause) open to everyone on the domain "
                             "(default: closed)")
    launch.add_argument("--namespace", type=_namespace, metavar="NS",
                        help="run the nodes in /NS (-r __ns:=/NS) with their TF frames prefixed NS/, so that "
                             "several rigs share a domain")
    launch.add_argument("--mapper-netns", metavar="NAME",
                        help="run gs_mapper in this network namespace (ip netns exec, root only; a veth link to "
                             "it must exist), every process on a UDP profile naming the link's two addresses")
    launch.add_argument("--transport", choices=("shm", "udp"), default="shm",
                        help="DDS between the processes: shared memory and UDPv4 (default), or udp: UDPv4 alone "
                             "on 127.0.0.1 (config/fastdds_profile_udp.xml), as between two hosts; not with --live")
    launch.add_argument("--lifecycle", action="store_true",
                        help="the nodes as lifecycle (managed) nodes, configured and activated by the launcher "
                             "through their ~/change_state (lifecycle_msgs), rig_driver last")
    launch.add_argument("--stop-grace", type=_seconds, default=60.0, metavar="S",
                        help="at the end, SIGKILL a node only after S seconds without progress in its log or "
                             "(the mapper) its outputs (default 60; a large map takes longer to save)")
    launch.add_argument("--background-nice", type=int, choices=range(0, 20), default=BACKGROUND_NICE, metavar="N",
                        help="without --lockstep, gs_mapper and gs_loop run N steps nicer than the tracker, so that "
                             f"the live poses get the CPU first (0-19; default {BACKGROUND_NICE}: equal; see "
                             "docs/slam_nodes.md for what it cost)")
    launch.add_argument("--node-log-level", choices=("debug", "info", "warn", "error"), default=None,
                        help="each node's own logger at this level (debug: the tracker's and the mapper's seconds "
                             "per frame in their logs); default: the nodes' (info)")
    launch.add_argument("--out", type=Path, required=True)
    _overwrite_option(launch)
    launch.set_defaults(func=cmd_launch)
    run.add_argument("--baseline", action="store_true", help="SplaTAM-like: middle camera, constant velocity")
    run.add_argument("--frames", type=_count, default=0, help="stop after this many frames (0: all)")
    run.set_defaults(func=cmd_run)

    evaluate = sub.add_parser("eval", help="evaluate a trajectory and map against a sequence's ground truth")
    evaluate.add_argument("dataset", type=Path)
    evaluate.add_argument("trajectory", type=Path)
    evaluate.add_argument("map", type=Path)
    evaluate.add_argument("--out", required=True, type=Path)
    evaluate.add_argument("--keyframes", type=Path, help="keyframes.txt of the run")
    evaluate.add_argument("--stride", type=_positive_int, default=10, help="score every n-th frame")
    evaluate.add_argument("--backend", default="auto")
    evaluate.add_argument("--device", default="cpu")
    evaluate.set_defaults(func=cmd_eval)

    tum = sub.add_parser("import-tum", help="a plain TUM RGB-D sequence as a one-camera rig")
    tum.add_argument("tum", type=Path)
    tum.add_argument("--out", required=True, type=Path)
    _overwrite_option(tum)
    tum.add_argument("--intrinsics", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"), default=None)
    tum.add_argument("--depth-scale", type=_positive, default=5000.0, help="depth PNG units per metre")
    tum.set_defaults(func=cmd_import_tum)

    urdf = sub.add_parser("urdf", help="the rig as a URDF (for robot_state_publisher and RViz's RobotModel), "
                                       "from its calibration")
    urdf.add_argument("calibration", type=Path, help="rig.yaml")
    urdf.add_argument("--out", type=Path, default=None, help="write it here (default: stdout)")
    urdf.add_argument("--frame-prefix", default="", help="prefix of every link name (as launch --namespace)")
    urdf.set_defaults(func=cmd_urdf)
    return parser


def main(argv: list[str] | None = None) -> int:
    from gs_conversions.bagio import BagError
    from gs_core.dataset import DatasetError
    from gs_core.config import ConfigError
    from gs_core.rig import CalibrationError
    from gs_conversions.topic_map import TopicMapError
    from gs_core.runner import NoFramesError
    from gs_core.ply import PlyError
    from gs_core.state import StateError
    from gs_conversions.rosmsg import MessageError
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    # OSError: an output it may not write, a disk full: the user's to fix, not a traceback.
    except (BagError, DatasetError, CalibrationError, ConfigError, TopicMapError, NoFramesError, PlyError, StateError,
            MessageError, OSError) as exc:
        print(f"rigsplat: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
