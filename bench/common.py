"""Shared by the benchmarks: where results go, the machine facts each file carries, and the
figures the README claims (CLAIMS), which both scripts/readme_figures.py (the README's
tables) and each benchmark's `--check` read.

A claim is a committed bench/results/<name>.json: the README shows its figures, and
`python -m bench.bench_<name> --check` runs the benchmark again, leaves that file alone
(the run goes to bench/results/checks/<name>.json) and exits 1 when a figure misses the
bound its Figure sets against the committed one.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

RESULTS_DIR = Path(__file__).resolve().parent / "results"
CHECKS_DIR = RESULTS_DIR / "checks"


def cpu_facts() -> dict:
    """The CPU's model and its widest vector extension: the compiled rasterizer's tile width
    follows it (16 lanes with AVX-512, 8 elsewhere), so its timings compare only alike."""
    try:
        with open("/proc/cpuinfo") as handle:
            info = handle.read()
    except OSError:
        return {}
    model = re.search(r"^model name\s*:\s*(.+)$", info, re.M)
    flags_line = re.search(r"^flags\s*:\s*(.+)$", info, re.M)
    flags = set(flags_line.group(1).split()) if flags_line else set()
    vector = next((name for name in ("avx512f", "avx2", "sse4_2") if name in flags), None)
    return {"cpu_model": model.group(1).strip() if model else None, "vector_isa": vector}


def machine_facts() -> dict:
    facts = {
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        **cpu_facts(),
    }
    try:
        import torch
        facts["torch"] = torch.__version__
        facts["cuda"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
        facts["torch_threads"] = torch.get_num_threads()
    except ImportError:
        pass
    return facts


def write_results(name: str, figures: dict, check: bool = False) -> Path:
    """Write bench/results/<name>.json with the machine, the date and the figures (under
    --check, bench/results/checks/<name>.json: the claim stays as it was)."""
    folder = CHECKS_DIR if check else RESULTS_DIR
    folder.mkdir(parents=True, exist_ok=True)
    payload = {
        "benchmark": name,
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "machine": machine_facts(),
        **figures,
    }
    path = folder / f"{name}.json"
    path.write_text(json.dumps(payload, indent=2) + "\n")
    return path


# --- the claims ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Figure:
    """One figure the README shows. `key` names it in a results row, or `value` computes it
    from the row. A run under --check may reach at most claimed * at_most[0] + at_most[1],
    and at least claimed * at_least[0] - at_least[1]; a figure with neither is shown only.
    `where` limits the check to the rows whose fields have those values."""
    key: str
    label: str
    digits: int = 2
    at_most: tuple[float, float] | None = None
    at_least: tuple[float, float] | None = None
    value: Callable[[dict], Any] | None = None
    where: tuple[tuple[str, Any], ...] = ()

    def of(self, row: dict) -> Any:
        return self.value(row) if self.value is not None else row.get(self.key)

    def bounds(self) -> str:
        parts = []
        if self.at_most is not None:
            parts.append(_bound("<=", *self.at_most))
        if self.at_least is not None:
            parts.append(_bound(">=", *self.at_least, sign="-"))
        where = ", ".join(f"{k} {v}" for k, v in self.where)
        return " and ".join(parts) + (f" (where {where})" if where else "")


def _bound(op: str, factor: float, slack: float, sign: str = "+") -> str:
    text = "claimed" if factor == 1 else f"{factor:.3g} x claimed"
    return f"{op} {text}" + (f" {sign} {slack:g}" if slack else "")


@dataclass(frozen=True)
class Claims:
    """What the README claims of one results file: a table of `rows` (the file's list of
    rows; None: the file is one row), each named by `keys`, with `figures` as columns.
    `same`: file-level fields (the image size) that a checked run must share with the claim.
    `command`: what runs the check (default python -m bench.bench_<name> --check)."""
    rows: str | None
    keys: tuple[str, ...]
    figures: tuple[Figure, ...]
    same: tuple[str, ...] = ()
    command: str = ""

    def table(self, results: dict) -> list[dict]:
        return results[self.rows] if self.rows else [results]

    def key(self, row: dict) -> tuple:
        return tuple(_hashable(row.get(k)) for k in self.keys)


def _hashable(value: Any) -> Any:
    return tuple(value) if isinstance(value, list) else value


def _accepted_loop_frames(row: dict) -> list[str]:
    return [f"{loop['frame']}-{loop['partner']}" for loop in row.get("loops", []) if loop.get("accepted")]


def _closed_pairs(row: dict) -> list[str]:
    return [f"{i}-{j}" for i, j in row.get("loops_closed", [])]


def _pose_graph_ms(row: dict) -> list[float]:
    return [round(1000 * loop["seconds"]["pose_graph"], 1) for loop in row.get("loops", [])
            if loop.get("accepted") and "pose_graph" in loop.get("seconds", {})]


def _suite(row: dict) -> dict:
    """bench_suite's summary of the nodes at their first thread setting."""
    return row["summary"]["by_node_threads"][row["node_threads"][0]]


def _first_run(row: dict, kind: str) -> dict:
    return next((run for run in row.get("runs", []) if run.get("kind") == kind and run.get("returncode") == 0), {})


# Timings depend on the machine: they are held to 2-3x the claim, which a run on another
# machine of the same kind meets and a regression that loses the kernel's speed does not.
# Trajectory and map figures are held to 1.25x (+ a little) and 1 dB; the encoder-alone
# figures are deterministic (fixed seeds) and held both ways.
ATE = Figure("ate_cm_mid_first_pose_known", "ATE mid (cm)", 3, at_most=(1.25, 0.02))
ROTATION = Figure("rot_err_deg", "rotation RMSE (deg)", 3, at_most=(1.25, 0.02))
PSNR = Figure("psnr_db_keyframes", "PSNR keyframes (dB)", 1, at_least=(1.0, 1.0))
PSNR_MID = Figure("psnr_db_keyframes_mid", "PSNR mid keyframes (dB)", 1, at_least=(1.0, 1.0))
DEPTH_L1 = Figure("depth_l1_cm_keyframes", "depth L1 keyframes (cm)", 2, at_most=(1.5, 0.1))
EXACT = (1.0, 0.002)

CLAIMS: dict[str, Claims] = {
    "slam": Claims("runs", ("sequence", "variant", "frames"), (
        ATE, ROTATION, Figure("rot_err_deg_last_frame", "last frame (deg)", 3, at_most=(1.25, 0.02)),
        Figure("encoder_ate_cm_mid", "encoder alone ATE (cm)", 3),
        PSNR, PSNR_MID, Figure("psnr_db_other", "PSNR other views (dB)", 1, at_least=(1.0, 1.0)),
        Figure("ssim_keyframes", "SSIM keyframes", 3), DEPTH_L1,
        Figure("psnr_db_keyframes_before_refine", "PSNR keyframes before refinement (dB)", 1),
        Figure("refine_end_s", "end-of-scan refinement (s)", 1),
        Figure("loops_closed", "loops closed (F_i-F_j)", value=_closed_pairs),
        Figure("loop_seconds", "closure (s)", 1),
        Figure("gaussians", "Gaussians", 0),
        Figure("median_s_per_frame", "s / frame", 2, at_most=(2.0, 0.0)),
        Figure("median_s_per_frame_by_quarter", "s / frame by quarter", 1),
    ), same=("size",)),
    "encoder_alone": Claims("runs", ("sequence", "frames"), (
        Figure("ate_cm_mid_first_pose_known", "ATE mid (cm)", 3, at_most=EXACT, at_least=EXACT),
        Figure("rot_err_deg", "rotation RMSE (deg)", 3, at_most=EXACT, at_least=EXACT),
        Figure("rot_err_deg_last_frame", "last frame (deg)", 3, at_most=EXACT, at_least=EXACT),
    ), same=("size",), command="python -m bench.bench_slam --encoder-only --sequences SEQ... --check"),
    "tracking": Claims("runs", ("sequence", "variant", "frames"), (
        Figure("ate_cm_mid", "ATE mid (cm)", 3, at_most=(1.25, 0.01)),
        Figure("rotation_deg", "rotation RMSE (deg)", 3, at_most=(1.25, 0.01)),
        Figure("encoder_ate_cm_mid", "encoder alone ATE mid (cm)", 3),
        Figure("nearer_than_encoder", "frames nearer than the encoder's", 2, at_least=(1.0, 0.1)),
        Figure("median_s_per_frame", "s / frame", 3, at_most=(2.0, 0.0)),
    ), command="python -m bench.bench_tracking SEQUENCE_DIR... --check"),
    "ablation": Claims("rows", ("sequence", "variant"), (
        ATE, PSNR, DEPTH_L1,
        Figure("loops", "loops closed (F_j-F_i)", value=_accepted_loop_frames),
        Figure("pose_graph_ms", "pose graph (ms)", 1, value=_pose_graph_ms),
        Figure("loop_closure_s", "closure (s)", 1),
    ), same=("size",)),
    "cameras": Claims("rows", ("sequence",), (
        ATE, ROTATION, PSNR,
        Figure("psnr_aligned_db_keyframes", "PSNR keyframes, exposure aligned (dB)", 1, at_least=(1.0, 1.0)),
        Figure("psnr_aligned_db_clean_all", "PSNR against the noise-free images, aligned (dB)", 1,
               at_least=(1.0, 1.0)),
        Figure("gaussians", "Gaussians", 0, at_most=(1.25, 0.0)),
        Figure("median_s_per_frame", "s / frame", 2, at_most=(2.0, 0.0)),
    ), same=("size",), command="python -m bench.bench_cameras --cases CASE... --check"),
    "stations": Claims("rows", ("sequence",), (
        Figure("stations_registered", "stations registered", 0, at_least=(1.0, 0.0)),
        ATE, ROTATION, PSNR, Figure("psnr_db_other", "PSNR other views (dB)", 1, at_least=(1.0, 1.0)),
        Figure("gaussians_over_one_station", "Gaussians / the first station's", 2, at_most=(1.25, 0.05)),
        Figure("median_s_per_frame", "s / frame", 2, at_most=(2.0, 0.0)),
        Figure("peak_rss_mb", "peak RSS (MB)", 0, at_most=(1.25, 0.0)),
    ), same=("size",), command="python -m bench.bench_stations --cases CASE... --check"),
    "live": Claims("runs", ("sequence",), (
        Figure("live_poses_ate_cm_mid", "live poses ATE mid (cm)", 3, at_most=(1.25, 0.02)),
        Figure("live_poses_worst_cm_mid", "worst live pose (cm)", 3, at_most=(1.5, 0.05)),
        Figure("frames_tracked_live", "tracked live", 0),
        Figure("frames_tracked_afterwards", "afterwards", 0),
        Figure("final_trajectory_frames", "final trajectory frames", 0, at_least=(1.0, 0.0)),
        Figure("final_ate_cm_mid", "final ATE mid (cm)", 3, at_most=(1.25, 0.02)),
        Figure("final_rotation_deg", "final rotation (deg)", 3, at_most=(1.25, 0.02)),
        Figure("final_psnr_db_other", "final PSNR other views (dB)", 1, at_least=(1.0, 1.0)),
        Figure("offline_ate_cm_mid", "offline ATE mid (cm)", 3),
        Figure("offline_psnr_db_other", "offline PSNR other views (dB)", 1),
        Figure("tracker_latency_median_s", "tracker latency median (s)", 2, at_most=(2.0, 0.0)),
        Figure("live_over_offline_wall", "wall, launch / run", 2, at_most=(1.25, 0.0)),
        Figure("offline_median_s_per_frame", "offline s / frame", 2, at_most=(2.0, 0.0)),
    ), command="python -m bench.bench_live SEQUENCE_DIR... --check"),
    "profile": Claims(None, (), (
        Figure("median_s_per_frame", "s / frame", 2, at_most=(2.0, 0.0)),
        Figure("median_s_per_frame_slam", "s / frame of the SLAM alone", 2, at_most=(2.0, 0.0)),
        Figure("peak_rss_mb", "peak RSS (MB)", 0, at_most=(1.25, 0.0)),
        Figure("gaussians_end", "Gaussians at the end", 0),
        Figure("accuracy_ate", "ATE mid (cm)", 3, at_most=(1.25, 0.02),
               value=lambda row: row["accuracy"]["ate_cm_mid_first_pose_known"]),
        Figure("accuracy_psnr", "PSNR keyframes (dB)", 1, at_least=(1.0, 1.0),
               value=lambda row: row["accuracy"]["psnr_db_keyframes"]),
    ), same=("source",), command="python -m bench.bench_profile --frames 0 --check"),
    "suite": Claims(None, (), (
        Figure("offline_wall_s", "rigsplat run (s)", 1, at_most=(2.0, 0.0),
               value=lambda row: row["summary"]["offline_wall_s"]),
        Figure("suite_wall_s", "rigsplat launch --lockstep (s)", 1, at_most=(2.0, 0.0),
               value=lambda row: _suite(row)["suite_wall_s"]),
        Figure("suite_over_offline", "launch / run", 2, at_most=(1.25, 0.0),
               value=lambda row: _suite(row)["suite_over_offline"]),
        Figure("competing_over_suite", "launch beside a competing process / alone", 2, at_most=(1.25, 0.0),
               value=lambda row: _suite(row).get("competing_over_suite")),
        Figure("offline_ate", "ATE mid of the run (cm)", 3, at_most=(1.25, 0.02),
               value=lambda row: _first_run(row, "offline").get("ate_cm_mid_first_pose_known")),
        Figure("suite_ate", "ATE mid of the launch (cm)", 3, at_most=(1.25, 0.02),
               value=lambda row: _first_run(row, "suite").get("ate_cm_mid_first_pose_known")),
    ), same=("bag", "repeats", "node_threads", "offline_threads")),
    "raster": Claims("entries", ("backend", "width", "height", "gaussians"), (
        Figure("fwd_bwd_ms", "fwd+bwd (ms)", 1, at_most=(3.0, 0.0)),
        Figure("fwd_ms", "fwd (ms)", 1, at_most=(3.0, 0.0)),
        Figure("peak_mb", "peak (MB)", 0),
    )),
    "raster_speedup": Claims(None, (), (
        Figure("speedup_vs_reference", "speed-up of the kernel over the reference at 320x240, 50k", 1,
               at_least=(1 / 3, 0.0)),
    )),
    "sim": Claims("variants", ("scene", "noise"), (
        Figure("ms_per_image", "ms per image", 2, at_most=(3.0, 0.0)),
        Figure("seconds_per_sequence", "s per sequence", 2),
        Figure("setup_s", "set-up (s)", 2),
    ), same=("size",)),
    "state": Claims(None, ("gaussians_per_map", "stored_frames"), (
        Figure("state_file_mib", "state file (MiB)", 1, at_most=(1.1, 0.0)),
        Figure("stored_images_mib", "stored images (MiB)", 1, at_most=(1.1, 0.0)),
        Figure("first_save_s", "first save (s)", 3, at_most=(3.0, 0.05)),
        Figure("later_save_median_s", "later saves, median (s)", 3, at_most=(3.0, 0.05)),
        Figure("load_s", "load (s)", 3, at_most=(3.0, 0.05)),
    )),
    "transport": Claims("runs", ("fastdds_profile", "width", "height"), (
        Figure("frames_sent", "frames sent", 0),
        Figure("repeats", "runs", 0),
        Figure("images_lost", "images lost", 0),
        Figure("lost_fraction", "lost fraction", 3, at_most=(1.0, 0.005),
               where=(("fastdds_profile", "rigsplat (64 MB shared memory)"),)),
        Figure("latency_ms_p50", "latency p50 (ms)", 1, at_most=(3.0, 1.0)),
        Figure("latency_ms_p95", "latency p95 (ms)", 1, at_most=(1.0, 15.0),
               where=(("fastdds_profile", "rigsplat (64 MB shared memory)"),)),
        Figure("latency_ms_p95_first_frames", "p95 first 10 frames (ms)", 1),
        Figure("latency_ms_p95_later_frames", "p95 later frames (ms)", 1),
        Figure("build_ms_p50", "building a frame's 6 messages, p50 (ms)", 1),
    )),
}
# The results file each claim is read from (a claim's own name where absent).
CLAIM_FILES = {"raster_speedup": "raster"}


def claimed(claim: str) -> dict:
    """The committed results file behind a claim."""
    return json.loads((RESULTS_DIR / f"{CLAIM_FILES.get(claim, claim)}.json").read_text())


def check_figures(claim: str, figures: dict, against: dict | None = None) -> tuple[list[str], list[str]]:
    """(lines, misses): each checked figure of `figures` (a run's results) against the claim
    (`against`, default the committed file) in the row with the same keys; rows the run did
    not measure are skipped. A run that measured nothing the README claims is a miss."""
    claims = CLAIMS[claim]
    against = claimed(claim) if against is None else against
    lines, misses = [], []
    for field in claims.same:
        if _hashable(figures.get(field)) != _hashable(against.get(field)):
            misses.append(f"{claim}: {field} {figures.get(field)} is not the claim's {against.get(field)}")
            return misses, misses
    by_key = {claims.key(row): row for row in claims.table(against)}
    checked = 0
    for row in claims.table(figures):
        old = by_key.get(claims.key(row))
        if old is None:
            lines.append(f"  --   {claim} {_name(claims, row)}: not claimed in the README, not checked")
            continue
        for figure in claims.figures:
            if figure.at_most is None and figure.at_least is None:
                continue
            if any(row.get(k) != v for k, v in figure.where):
                continue
            new, was = figure.of(row), figure.of(old)
            if not isinstance(was, (int, float)):
                continue
            checked += 1
            ok = isinstance(new, (int, float))
            if ok and figure.at_most is not None:
                ok = new <= was * figure.at_most[0] + figure.at_most[1]
            if ok and figure.at_least is not None:
                ok = new >= was * figure.at_least[0] - figure.at_least[1]
            line = (f"  {'ok  ' if ok else 'MISS'} {claim} {_name(claims, row)} {figure.label}: {new} "
                    f"(claimed {was}; {figure.bounds()})")
            lines.append(line)
            if not ok:
                misses.append(line.strip())
    if not checked:
        misses.append(f"{claim}: the run measured no figure the README claims")
        lines.append("  MISS " + misses[-1])
    return lines, misses


def _name(claims: Claims, row: dict) -> str:
    return "/".join(str(row.get(k)) for k in claims.keys) or "-"


def add_check_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--check", action="store_true",
                        help="compare the figures with those the README claims (the committed "
                             "bench/results/<name>.json, bounds in bench/common.py CLAIMS) and exit 1 on a miss; "
                             "the run goes to bench/results/checks/, the committed file is left alone")


def finish(figures: dict, check: bool, *claims: str) -> int:
    """A benchmark's exit status: 0 without --check; under --check, 1 if a figure of
    `figures` misses one of `claims` (printed figure by figure)."""
    if not check:
        return 0
    misses = []
    for claim in claims:
        lines, missed = check_figures(claim, figures)
        print("\n".join(lines))
        misses += missed
    print(f"--check: {len(misses)} miss{'es' if len(misses) != 1 else ''}")
    return 1 if misses else 0
