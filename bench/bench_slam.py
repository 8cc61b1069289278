"""The SLAM on simulated sequences, side by side: rigsplat and the SplaTAM-like baseline.

    python -m bench.bench_slam [--sequences room3 room3n1 office3 office3n1] [--size 320x240]
                               [--frames N] [--no-baseline] [--baseline-frames 40]

For each sequence (the whole 370-degree turn unless --frames) it runs `run_sequence`
without loop closure and records ATE (mid camera, first pose known, and aligned), PSNR /
SSIM / depth L1 on keyframe and other views, seconds per frame (median, and the median of
each quarter of the run, to show that time per frame stays flat). The SplaTAM-like
baseline runs on the first --baseline-frames frames of the clean sequences, with rigsplat
on the same frames beside it. Results go to bench/results/slam.json; each run's outputs to
bench/results/slam_runs/<name>_<variant>[_<frames>]/.
"""
from __future__ import annotations

import argparse
import re
import shutil
import time
from pathlib import Path

from bench.common import RESULTS_DIR, write_results
from gs_core.config import SlamConfig, baseline_splatam_like
from gs_core.runner import run_sequence
from gs_core.sources import simulated

SEQUENCE = re.compile(r"^(room|office)(\d+)(n1)?$")


def parse_sequence(name: str) -> dict:
    match = SEQUENCE.match(name)
    if not match:
        raise SystemExit(f"sequence names look like room3, office3n1; got {name!r}")
    scene, deg, noise = match.groups()
    return {"scene": scene, "deg": float(deg), "noise": noise}


def summarise(name: str, variant: str, metrics: dict, wall_s: float) -> dict:
    trajectory = metrics.get("trajectory") or {}
    views = metrics["views"]["summary"]
    timing = metrics["timing"]
    return {
        "sequence": name, "variant": variant, "frames": metrics["frames_processed"],
        "gaussians": metrics["gaussians"], "wall_s": round(wall_s, 1),
        "ate_cm_mid_first_pose_known": _cm(trajectory.get("mid_unaligned")),
        "ate_cm_mid_aligned": _cm(trajectory.get("mid_aligned")),
        "psnr_db_keyframes": views["keyframe"]["psnr_db"], "psnr_db_other": views["non_keyframe"]["psnr_db"],
        "psnr_db_keyframes_mid": (views.get("keyframe_mid") or {}).get("psnr_db"),
        "ssim_keyframes": views["keyframe"]["ssim"],
        "depth_l1_cm_keyframes": views["keyframe"]["depth_l1_cm"],
        "median_s_per_frame": timing.get("median_s_per_frame"),
        "median_s_per_frame_by_quarter": timing.get("median_s_per_frame_by_quarter"),
    }


def _cm(entry: dict | None) -> float | None:
    return None if not entry else round(entry["rmse_m"] * 100, 4)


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
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    runs_dir = RESULTS_DIR / "slam_runs"
    rows = []
    # (variant, config, sequences, frames): every whole-turn rigsplat row first, results
    # written after each run, so a run cut short still holds the main figures.
    runs = [] if args.baseline_only else [("rigsplat", SlamConfig, args.sequences, args.frames or None)]
    if not args.no_baseline:
        clean = [name for name in args.sequences if not parse_sequence(name)["noise"]]
        runs += [("rigsplat", SlamConfig, clean, args.baseline_frames),
                 ("splatam_like", baseline_splatam_like, clean, args.baseline_frames)]
    for variant, make_config, sequences, frames in runs:
        for name in sequences:
            spec = parse_sequence(name)
            config = make_config()
            config.threads = args.threads
            config.loop.enabled = False          # before loop closure, as the issue asks
            source = simulated(spec["scene"], spec["deg"], spec["noise"], frames, width, height)
            out = runs_dir / (f"{name}_{variant}" + (f"_{frames}" if frames else ""))
            shutil.rmtree(out, ignore_errors=True)
            started = time.perf_counter()
            metrics = run_sequence(source, Path(out), config, progress=True)
            row = summarise(name, variant, metrics, time.perf_counter() - started)
            print(row, flush=True)
            rows.append(row)
            write_results("slam", {"size": [width, height], "runs": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
