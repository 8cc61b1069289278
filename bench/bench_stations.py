"""A survey of several stations, one turn each, into one map (`rigsplat run SEQ1 SEQ2 ...`).

    python -m bench.bench_stations [--cases room3 office3] [--size 320x240] [--frames N]

Each case is a simulated survey (CASES: scene, each station's offset from the scene's stand
and its turn about the axis, and the base odometry's drift or none). Each row: whether every station was
registered, and how (overlap, residual, seconds); ATE (mid camera, first pose known) and
rotation error over all stations and per station; keyframe and other-view PSNR; Gaussians
after the first station and at the end; seconds a frame per station; peak RSS. Results go
to bench/results/stations.json (the rows of cases not run are kept from it), each run's
outputs to bench/results/station_runs/<case>/. Each case runs in a process of its own: its
peak RSS is its own.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import resource
import shutil
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from bench.bench_slam import summarise
from bench.common import RESULTS_DIR, add_check_option, finish, write_results
from gs_core.config import SlamConfig
from gs_core.sources import simulated
from gs_core.survey import run_stations

# Stations 1.5 m from the first (the spacing), each turned another way on arrival;
# and the base odometry's drift (None: no odometry).
CASES = {
    "room3": ("room", [(0.0, 0.0, 0.0), (1.2, -0.9, 70.0), (-1.2, -0.9, -110.0)], None),
    "office3": ("office", [(0.0, 0.0, 0.0), (1.5, 0.0, 50.0), (-1.2, -0.9, -100.0)], None),
    # Five stations in one room, for memory: the "five must not cost five times one".
    "room5": ("room", [(0.0, 0.0, 0.0), (1.2, -0.9, 70.0), (-1.2, -0.9, -110.0), (0.2, 0.5, 160.0),
                       (-1.6, 0.6, -30.0)], None),
    # Through two rooms: the living room, its doorway, the office beyond (1.1-2.4 m apart),
    # carried by a base whose odometry is 3 % off on each leg.
    "suite4": ("suite", [(0.0, 0.0, 0.0), (1.2, -0.45, 60.0), (2.25, -0.25, 75.0), (4.6, -0.35, -80.0)], 0.03),
}
STATION_GAP_S = 1000.0          # a survey's turns follow each other; their stamps too


def run_case(name: str, width: int, height: int, frames: int | None) -> dict:
    scene, stations, drift = CASES[name]
    odometry = [{} if drift is None else {"route": tuple(stations[:k]), "odometry_drift": drift}
                for k in range(len(stations))]
    sources = [simulated(scene, 3.0, "n1", frames, width, height, station=station, start_s=STATION_GAP_S * k,
                         **odometry[k]) for k, station in enumerate(stations)]
    out = RESULTS_DIR / "station_runs" / name
    shutil.rmtree(out, ignore_errors=True)
    started = time.perf_counter()
    metrics = run_stations(sources, out, SlamConfig(), progress=False)
    wall = time.perf_counter() - started
    row = summarise(name, "default", metrics, wall)
    per_frame = np.asarray(metrics["timing"]["per_frame_s"])
    row["stations"] = [{key: station.get(key) for key in
                        ("station", "registered", "method", "overlap", "runner_up_overlap", "residual_mm", "seconds",
                         "prior_error_m", "frames", "gaussians_after", "mid_unaligned_rmse_cm", "reason", "fragment")}
                       for station in metrics["stations"]]
    row["stations_registered"] = sum(1 for station in metrics["stations"] if station["registered"])
    row["gaussians_one_station"] = metrics["stations"][0]["gaussians_after"]
    row["gaussians_over_one_station"] = round(row["gaussians"] / max(row["gaussians_one_station"], 1), 3)
    counts = np.cumsum([0] + [station["frames"] for station in metrics["stations"] if station["registered"]])
    row["median_s_per_frame_by_station"] = [round(float(np.median(per_frame[a:b])), 3)
                                            for a, b in zip(counts, counts[1:]) if b > a]
    row["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 0)
    row["scene"], row["station_offsets"], row["odometry_drift"] = scene, stations, drift
    return row


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    parser.add_argument("--size", default="320x240")
    parser.add_argument("--frames", type=int, default=None, help="frames a station (default: the whole turn)")
    add_check_option(parser)
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    rows = [] if args.check else _other_cases(args.cases, [width, height], args.frames)
    for name in args.cases:
        # A process of its own per case, so that its peak RSS is its own.
        with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
            row = pool.submit(run_case, name, width, height, args.frames).result()
        print({k: row[k] for k in ("sequence", "stations_registered", "ate_cm_mid_first_pose_known", "rot_err_deg",
                                   "psnr_db_keyframes", "gaussians_over_one_station", "median_s_per_frame_by_station",
                                   "peak_rss_mb")}, flush=True)
        rows.append(row)
        write_results("stations", {"size": [width, height], "frames": args.frames, "rows": rows}, args.check)
    return finish({"size": [width, height], "frames": args.frames, "rows": rows}, args.check, "stations")


def _other_cases(cases: list[str], size: list[int], frames: int | None) -> list[dict]:
    """The rows of the cases not run now, kept from the results of the same size and frames."""
    path = RESULTS_DIR / "stations.json"
    if not path.exists():
        return []
    results = json.loads(path.read_text())
    if results.get("size") != size or results.get("frames") != frames:
        return []
    return [row for row in results.get("rows", []) if row.get("sequence") not in cases]


if __name__ == "__main__":
    raise SystemExit(main())
