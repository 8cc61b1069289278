"""The paper's ablation of loop closure, side by side in one run.

    python -m bench.bench_ablation [--sequences room3n1 office3n1] [--size 320x240]
                                   [--refine-iterations 300]

Sequence names as in bench_slam (room3n2, workshop3n1-kinect-wide, ...); each row carries
ATE and rotation error (RMSE and last frame), and the encoder-alone poses' errors.

Rows (the paper's Tables on room3n1 / office3n1), plus the run without loop closure that
the targets compare against:
    no_timestamp_no_pose_graph      tracking aligns to any earlier frame / renders the whole map,
                                    no loop closure
    timestamp_no_loop               novel-set tracking, no loop closure
    timestamp_pose_graph            + loop detection and the pose graph, Gaussians left in place
    timestamp_pose_graph_iterative  + map refinement after the pose graph (paper: 3000 iterations)
    timestamp_pose_graph_update     + Gaussian updating (the default system)
    timestamp_pose_graph_update_ba  + bin-wise bundle adjustment and a last pose graph (the paper's)

The rows share their past: one run goes through the sequence and is copied into the
other rows where they start to differ (at frame tau_t for the first, at the first loop
candidate for the rest), so a row costs only the frames after its fork.
Results: bench/results/ablation.json; each row's outputs in bench/results/ablation_runs/.
"""
from __future__ import annotations

import argparse
import copy
import shutil
import time

from bench.bench_slam import parse_sequence, source_for, summarise
from bench.common import RESULTS_DIR, add_check_option, finish, write_results
from gs_core.config import SlamConfig
from gs_core.pipeline import reference_age_limit
from gs_core.runner import SequenceRun

FULL = "timestamp_pose_graph_update"
BUNDLE_ADJUSTED = "timestamp_pose_graph_update_ba"


def configure(row: str, config: SlamConfig, refine_iterations: int) -> None:
    loop = config.loop
    if row == "no_timestamp_no_pose_graph":
        loop.enabled, loop.timestamps = False, False
        config.tracking.icp_references = "all"
    elif row == BUNDLE_ADJUSTED:
        loop.bundle_adjustment = True
    elif row == "timestamp_no_loop":
        loop.enabled = False
    elif row in ("timestamp_pose_graph", "timestamp_pose_graph_iterative"):
        loop.gaussian_update, loop.bundle_adjustment = False, False
        loop.refine_iterations = refine_iterations if row.endswith("iterative") else 0
        loop.refine_views = "all"
    elif row != FULL:
        raise ValueError(row)


def run_sequence_rows(name: str, width: int, height: int, refine_iterations: int, frames: int | None,
                      tau_t: int | None = None, threads: int = 0) -> list[dict]:
    spec = parse_sequence(name)
    source = source_for(spec, frames, width, height)
    config = SlamConfig()
    config.threads = threads
    if tau_t:
        config.loop.tau_t = tau_t
    base = SequenceRun(source.rig, config)
    runs: dict[str, SequenceRun] = {FULL: base}
    forked_at: dict[str, int] = {FULL: 0}
    started = {FULL: time.perf_counter()}
    tau_t = base.config.loop.tau_t
    for frame in source.frames():
        if frame.index == tau_t:
            _fork(runs, forked_at, started, "no_timestamp_no_pose_graph", frame.index, refine_iterations)
        for run in runs.values():
            run.step(frame)
        if base.slam.loop_detector.pending and not base.slam.loops and "timestamp_pose_graph" not in runs:
            # The first candidate: every row with timestamps is identical up to here.
            for row in ("timestamp_no_loop", "timestamp_pose_graph", "timestamp_pose_graph_iterative", BUNDLE_ADJUSTED):
                _fork(runs, forked_at, started, row, frame.index + 1, refine_iterations)
        print(f"{name} frame {frame.index}: {len(runs)} rows, {len(base.slam.map)} Gaussians", flush=True)
    rows = []
    for row, run in runs.items():
        out = RESULTS_DIR / "ablation_runs" / f"{name}_{row}"
        shutil.rmtree(out, ignore_errors=True)
        metrics = run.finish(source, out)
        summary = summarise(name, row, metrics, time.perf_counter() - started[row])
        summary["forked_at_frame"] = forked_at[row]
        summary["loops"] = metrics["loops"]
        summary["loop_closure_s"] = [round(sum(loop["seconds"].values()), 2) for loop in metrics["loops"]]
        rows.append(summary)
        print(summary, flush=True)
    return rows


def _fork(runs, forked_at, started, row, index, refine_iterations) -> None:
    fork = copy.deepcopy(runs[FULL])
    configure(row, fork.config, refine_iterations)
    # The tracker's reference set took its age limit from the config it was built with.
    fork.slam.frontend.references.max_age = reference_age_limit(fork.config)
    runs[row] = fork
    forked_at[row] = index
    started[row] = time.perf_counter()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sequences", nargs="+", default=["room3n1", "office3n1"])
    parser.add_argument("--size", default="320x240")
    parser.add_argument("--frames", type=int, default=0, help="0: the whole turn")
    parser.add_argument("--refine-iterations", type=int, default=300,
                        help="the iterative-optimisation row's map refinement (paper: 3000; CPU-bound here)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--name", default="ablation", help="results file bench/results/<name>.json (one per "
                                                           "process when sequences run side by side)")
    parser.add_argument("--tau-t", type=int, default=0, help="override tau_t (frames), for quick looks at "
                                                             "coarser turns; 0: the paper's 60")
    add_check_option(parser)
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    rows: list[dict] = []
    for name in args.sequences:
        rows += run_sequence_rows(name, width, height, args.refine_iterations, args.frames or None,
                                  args.tau_t or None, args.threads)
        write_results(args.name, {"size": [width, height], "refine_iterations": args.refine_iterations,
                                   "rows": rows}, args.check)
    return finish({"size": [width, height], "rows": rows}, args.check, "ablation")


if __name__ == "__main__":
    raise SystemExit(main())
