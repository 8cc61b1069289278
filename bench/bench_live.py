"""Real time against offline: the node suite on a bag replayed at its own rate (nothing waits
for the SLAM), beside `rigsplat run` on the same frames.

    python -m bench.bench_live SEQUENCE_DIR [...] [--encoder-readings 1] [--save | --check]

Each SEQUENCE_DIR (a `rigsplat sim` folder; stamps 1/fps apart) is converted to a bag with
`--encoder-readings` motor readings a frame period between the image stamps (none at an
image's stamp: a free-running encoder), then run twice on this machine, one after the other:
`rigsplat launch --bag` without --lockstep, and `rigsplat run`. Per sequence: the live poses
(ATE and worst error of the middle camera, first pose known), the frames received, tracked
live, tracked afterwards and given the encoder's pose, the tracker's median latency, the
final trajectory's frames, ATE and rotation error, keyframe and other-view PSNR, the wall
times and their ratio, the time from the last frame to the final map, and the offline
seconds a frame. Writes bench/results/live.json with --save.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import RESULTS_DIR, add_check_option, finish, write_results  # noqa: E402

RIGSPLAT = [sys.executable, "-m", "rigsplat.cli"]


def _run(command: list[str], log: Path) -> float:
    start = time.monotonic()
    with open(log, "w") as handle:
        subprocess.run(command, stdout=handle, stderr=subprocess.STDOUT, check=True)
    return time.monotonic() - start


def _views(metrics: dict) -> tuple[float | None, float | None]:
    summary = metrics["views"]["summary"]
    return summary["keyframe"]["psnr_db"], summary["non_keyframe"]["psnr_db"]


def bench_sequence(sequence: Path, work: Path, encoder_readings: int) -> dict:
    bag = work / "bag"
    subprocess.run([*RIGSPLAT, "bag", "convert", str(sequence), str(bag), "--encoder-readings",
                    str(encoder_readings)], check=True, capture_output=True)
    live_wall = _run([*RIGSPLAT, "launch", "--bag", str(bag), "--out", str(work / "live")], work / "live.log")
    launch = json.loads((work / "live" / "launch.json").read_text())
    live_metrics = json.loads((work / "live" / "metrics.json").read_text())
    offline_wall = _run([*RIGSPLAT, "run", str(sequence), "--out", str(work / "offline")], work / "offline.log")
    offline = json.loads((work / "offline" / "metrics.json").read_text())
    live = launch.get("live", {})
    live_kf, live_other = _views(live_metrics)
    offline_kf, offline_other = _views(offline)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=Path(__file__).resolve().parents[1]).stdout.strip()
    return {
        "sequence": sequence.name, "commit": commit, "encoder_readings_per_frame": encoder_readings,
        "live_poses_ate_cm_mid": live.get("live_ate_cm_mid"),
        "live_poses_worst_cm_mid": live.get("live_max_error_cm_mid"),
        "frames": live.get("source_frames"), "frames_received": live.get("frames_received"),
        "frames_tracked_live": live.get("frames_tracked_live"),
        "frames_tracked_afterwards": live.get("frames_tracked_afterwards"),
        "frames_encoder_pose": live.get("frames_encoder_pose"),
        "tracker_latency_median_s": live.get("latency_median_s"),
        "final_trajectory_frames": live.get("final_trajectory_frames"),
        "final_ate_cm_mid": launch.get("ate_cm_mid_first_pose_known"),
        "final_rotation_deg": round(live_metrics["trajectory"]["rotation"]["rmse_deg"], 4),
        "final_psnr_db_keyframes": live_kf, "final_psnr_db_other": live_other,
        "last_frame_to_final_map_s": launch.get("last_frame_to_final_map_s"),
        "live_wall_s": round(live_wall, 1),
        "offline_ate_cm_mid": round(100 * offline["trajectory"]["mid_unaligned"]["rmse_m"], 4),
        "offline_rotation_deg": round(offline["trajectory"]["rotation"]["rmse_deg"], 4),
        "offline_psnr_db_keyframes": offline_kf, "offline_psnr_db_other": offline_other,
        "offline_median_s_per_frame": round(offline["timing"]["median_s_per_frame"], 3),
        "offline_wall_s": round(offline_wall, 1),
        "live_over_offline_wall": round(live_wall / offline_wall, 3),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sequences", nargs="+", type=Path)
    parser.add_argument("--encoder-readings", type=int, default=1)
    parser.add_argument("--save", action="store_true", help="write bench/results/live.json")
    parser.add_argument("--merge", action="store_true", help="with --save: keep live.json's rows of other sequences")
    add_check_option(parser)
    args = parser.parse_args()
    runs = []
    for sequence in args.sequences:
        with tempfile.TemporaryDirectory(prefix="rigsplat-bench-live-") as work:
            runs.append(bench_sequence(sequence, Path(work), args.encoder_readings))
        print(json.dumps(runs[-1]), flush=True)
    if args.save and not args.check:
        if args.merge and (RESULTS_DIR / "live.json").exists():
            names = {run["sequence"] for run in runs}
            kept = [run for run in json.loads((RESULTS_DIR / "live.json").read_text())["runs"]
                    if run["sequence"] not in names]
            runs = kept + runs
    if args.save or args.check:
        write_results("live", {"runs": runs}, check=args.check)
    return finish({"runs": runs}, args.check, "live")


if __name__ == "__main__":
    sys.exit(main())
