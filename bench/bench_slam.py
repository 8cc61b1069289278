"""The SLAM on simulated sequences, side by side: rigsplat and the SplaTAM-like baseline.

    python -m bench.bench_slam [--sequences room3 room3n1 office3 office3n1] [--size 320x240]
                               [--frames N] [--loop on|off|both] [--no-baseline] [--baseline-frames 40]
                               [--encoder-only] [--results NAME] [--check]

A sequence name is <scene><degrees per frame>[n1|n2][-kinect][-wide|-compact]: room3n2,
office3n1, workshop3n1-kinect-wide (`kinect`: the Kinect-style disparity depth model;
`wide` / `compact`: other rig geometries, RIG_PRESETS). For each sequence (the whole
370-degree turn unless --frames) it runs `run_sequence` (with loop closure; `--loop off`
or `both` for the runs without it) and records
ATE (mid camera, first pose known, and aligned), rotation error (first poses aligned; RMSE
and last frame), the same for the encoder-alone poses, PSNR / SSIM / depth L1 on keyframe
and other views, seconds per frame (median, and the median of each quarter of the run, to
show that time per frame stays flat). --encoder-only skips the SLAM and records the
encoder-alone rows only (bench/results/encoder_alone.json). The SplaTAM-like
baseline runs on the first --baseline-frames frames of the clean sequences, with rigsplat
on the same frames beside it. Results go to bench/results/slam.json; each run's outputs to
bench/results/slam_runs/<name>_<variant>[_<frames>]/. --check compares the rows run with the
rows of the same sequence, variant and frame count in the committed file and exits 1 on a
miss (see bench/common.py); `--encoder-only --sequences room3n1 --check` is what `make test`
runs.
"""
from __future__ import annotations

import argparse
import re
import shutil
import time
from pathlib import Path

from bench.common import RESULTS_DIR, add_check_option, finish, write_results
import numpy as np

from gs_core.config import SlamConfig, baseline_splatam_like
from gs_core.runner import encoder_alone_metrics, run_sequence
from gs_core.sources import simulated

SEQUENCE = re.compile(r"^(room|office|workshop)(\d+)(n1|n2)?((?:-[a-z]+)*)$")
# Rig geometries unlike the default (10 cm spacing, 35 degree pitch, 8 cm arm).
RIG_PRESETS = {
    "wide": {"rig_spacing": 0.15, "rig_pitch_deg": 42.0, "rig_arm": 0.12},
    "compact": {"rig_spacing": 0.06, "rig_pitch_deg": 28.0, "rig_arm": 0.04},
}
# A closure's top-level steps (the bundle_level_* and bundle_views entries are parts of BA).
CLOSURE_PARTS = ("relative_pose", "pose_graph", "gaussian_update", "refine_map", "bundle_adjustment", "pose_graph_2")
SUFFIXES = {"kinect": {"depth_noise": "kinect-disparity"}, **RIG_PRESETS}


def parse_sequence(name: str) -> dict:
    """{scene, deg, noise, options}: `options` are the other SimConfig fields the name sets."""
    match = SEQUENCE.match(name)
    suffixes = match.group(4).split("-")[1:] if match else []
    if not match or any(suffix not in SUFFIXES for suffix in suffixes):
        raise SystemExit(f"sequence names look like room3, office3n2, workshop3n1-kinect-wide (suffixes: "
                         f"{', '.join(SUFFIXES)}); got {name!r}")
    scene, deg, noise, _ = match.groups()
    options = {}
    for suffix in suffixes:
        options.update(SUFFIXES[suffix])
    return {"scene": scene, "deg": float(deg), "noise": noise, "options": options}


def source_for(spec: dict, frames: int | None, width: int, height: int):
    return simulated(spec["scene"], spec["deg"], spec["noise"], frames, width, height, **spec["options"])


def encoder_alone_row(name: str, frames: int | None, width: int, height: int) -> dict:
    """The poses the encoder and calibration alone give (first pose known), against ground truth."""
    source = source_for(parse_sequence(name), frames, width, height)
    angles, truth = [], []
    for frame in source.frames():
        angles.append(frame.motor_angle)
        truth.append(frame.T_world_rig_gt)
    metrics = encoder_alone_metrics(source.rig, np.stack(truth), angles, "mid")
    return {"sequence": name, "variant": "encoder_alone", "frames": len(angles),
            "ate_cm_mid_first_pose_known": _cm(metrics["mid_unaligned"]),
            "ate_cm_rig_first_pose_known": _cm(metrics["rig_unaligned"]),
            "rot_err_deg": round(metrics["rotation"]["rmse_deg"], 4),
            "rot_err_deg_last_frame": round(metrics["last_frame_rotation_error_deg"], 4)}


def summarise(name: str, variant: str, metrics: dict, wall_s: float) -> dict:
    trajectory = metrics.get("trajectory") or {}
    views = metrics["views"]["summary"]
    timing = metrics["timing"]
    return {
        "sequence": name, "variant": variant, "frames": metrics["frames_processed"],
        "gaussians": metrics["gaussians"], "wall_s": round(wall_s, 1),
        "ate_cm_mid_first_pose_known": _cm(trajectory.get("mid_unaligned")),
        "ate_cm_mid_aligned": _cm(trajectory.get("mid_aligned")),
        "rot_err_deg": _round((trajectory.get("rotation") or {}).get("rmse_deg")),
        "rot_err_deg_last_frame": _round(trajectory.get("last_frame_rotation_error_deg")),
        "encoder_ate_cm_mid": _cm((trajectory.get("encoder_alone") or {}).get("mid_unaligned")),
        "encoder_rot_err_deg": _round(((trajectory.get("encoder_alone") or {}).get("rotation") or {}).get("rmse_deg")),
        "psnr_db_keyframes": views["keyframe"]["psnr_db"], "psnr_db_other": views["non_keyframe"]["psnr_db"],
        "psnr_db_keyframes_mid": (views.get("keyframe_mid") or {}).get("psnr_db"),
        "ssim_keyframes": views["keyframe"]["ssim"],
        "depth_l1_cm_keyframes": views["keyframe"]["depth_l1_cm"],
        "refine_end_s": (metrics.get("refinement") or {}).get("seconds"),
        "refine_end_steps": (metrics.get("refinement") or {}).get("steps"),
        "psnr_db_keyframes_before_refine": _before(metrics, "keyframe", "psnr_db"),
        "psnr_db_other_before_refine": _before(metrics, "non_keyframe", "psnr_db"),
        "depth_l1_cm_keyframes_before_refine": _before(metrics, "keyframe", "depth_l1_cm"),
        "median_s_per_frame": timing.get("median_s_per_frame"),
        "median_s_per_frame_by_quarter": timing.get("median_s_per_frame_by_quarter"),
        "loops_closed": [[loop["partner"], loop["frame"]] for loop in metrics.get("loops", []) if loop["accepted"]],
        "loop_seconds": [round(sum(loop["seconds"].get(part, 0.0) for part in CLOSURE_PARTS), 2)
                         for loop in metrics.get("loops", []) if loop["accepted"]],
    }


def _before(metrics: dict, group: str, key: str) -> float | None:
    """A view score before the end-of-scan refinement (None without one)."""
    before = (metrics.get("refinement") or {}).get("views_before") or {}
    return (before.get(group) or {}).get(key)


def _cm(entry: dict | None) -> float | None:
    return None if not entry else round(entry["rmse_m"] * 100, 4)


def _round(value: float | None) -> float | None:
    return None if value is None else round(value, 4)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sequences", nargs="+", default=["room3", "office3", "room3n1", "office3n1"])
    parser.add_argument("--size", default="320x240")
    parser.add_argument("--frames", type=int, default=0, help="0: the whole turn")
    parser.add_argument("--no-baseline", action="store_true")
    parser.add_argument("--baseline-only", action="store_true",
                        help="only the baseline comparison (rigsplat and the baseline on --baseline-frames)")
    parser.add_argument("--baseline-frames", type=int, default=40,
                        help="the baseline (and rigsplat beside it) on the first N frames of the clean sequences: "
                             "it loses track on this rig after about 30 frames and its map then grows without "
                             "bound (457k Gaussians and 44 s a frame by frame 62 of room3)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--loop", choices=("on", "off", "both"), default="on",
                        help="the whole-turn rows with loop closure (variant rigsplat), without it "
                             "(rigsplat_no_loop: what the loop-closure targets compare against), or both")
    parser.add_argument("--results", default="slam",
                        help="results name: bench/results/<name>.json (runs in parallel each write their own)")
    parser.add_argument("--encoder-only", action="store_true",
                        help="no SLAM: the encoder-alone poses' errors only, into bench/results/encoder_alone.json")
    add_check_option(parser)
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    if args.encoder_only:
        rows = []
        for name in args.sequences:
            rows.append(encoder_alone_row(name, args.frames or None, width, height))
            print(rows[-1], flush=True)
            write_results("encoder_alone", {"size": [width, height], "runs": rows}, args.check)
        return finish({"size": [width, height], "runs": rows}, args.check, "encoder_alone")
    runs_dir = RESULTS_DIR / "slam_runs"
    rows = []
    # (variant, config, sequences, frames): every whole-turn rigsplat row first, results
    # written after each run, so a run cut short still holds the main figures.
    variants = {"on": ["rigsplat"], "off": ["rigsplat_no_loop"], "both": ["rigsplat", "rigsplat_no_loop"]}
    runs = [] if args.baseline_only else [(variant, SlamConfig, args.sequences, args.frames or None)
                                          for variant in variants[args.loop]]
    if not args.no_baseline:
        clean = [name for name in args.sequences if not parse_sequence(name)["noise"]]
        runs += [("rigsplat", SlamConfig, clean, args.baseline_frames),
                 ("splatam_like", baseline_splatam_like, clean, args.baseline_frames)]
    for variant, make_config, sequences, frames in runs:
        for name in sequences:
            spec = parse_sequence(name)
            config = make_config()
            config.threads = args.threads
            # The system as it runs (loop closure on); the SplaTAM-like baseline has none.
            config.loop.enabled = variant == "rigsplat"
            source = source_for(spec, frames, width, height)
            out = runs_dir / (f"{name}_{variant}" + (f"_{frames}" if frames else ""))
            shutil.rmtree(out, ignore_errors=True)
            started = time.perf_counter()
            metrics = run_sequence(source, Path(out), config, progress=True)
            row = summarise(name, variant, metrics, time.perf_counter() - started)
            print(row, flush=True)
            rows.append(row)
            write_results(args.results, {"size": [width, height], "runs": rows}, args.check)
    return finish({"size": [width, height], "runs": rows}, args.check, "slam")


if __name__ == "__main__":
    raise SystemExit(main())
