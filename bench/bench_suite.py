"""The node suite's speed: alone, beside one competing process, and against the offline run.

    python -m bench.bench_suite [--bag bags/sample_room3_160x120] [--repeats 1]
                                [--node-threads default [N ...]] [--offline-threads default [N ...]]
                                [--config YAML] [--no-competing] [--domain-id N] [--keep DIR]
                                [--output FILE] [--note TEXT]

On one bag, each repeat runs, one after the other, as a user runs them (each a process of its
own, `python -m rigsplat.cli ...`, its outputs in a fresh folder under a temporary directory):

- `offline`: `rigsplat run BAG` (the SLAM in one process), for each `--offline-threads`
  setting: `default` as the config has it (0: torch's own count, a thread per core), N with
  `threads: N`;
- `suite`: `rigsplat launch --bag BAG --lockstep` (rig_driver, gs_tracker, gs_mapper, gs_loop
  as separate processes over DDS), on a ROS_DOMAIN_ID of its own (claimed per launch, or
  --domain-id), for each `--node-threads` setting: `default` leaves SlamConfig.threads as the
  config has it (0: each SLAM node starts on half the cores and follows the free ones,
  gs_core/threads.py), N writes `threads: N` into the nodes' config;
- `suite_competing`: the same launch while ONE competing single-threaded CPU-bound process
  runs for the whole of it: a pure-Python busy loop (`while True: pass`, OMP_NUM_THREADS=1; no
  numpy, so no thread pool), started just before the launch and killed just after it, also on
  an error (and by the kernel, PR_SET_PDEATHSIG, should this process die first). Its CPU
  seconds are recorded, so it shows it competed for the whole launch.

Each run: the command's wall time (start-up, the frames, the end-of-scan refinement, the
evaluation and outputs: what a user waits for), the load average before and after,
`other_work_cores` (the CPU that processes other than this benchmark's took during the run,
in cores: on a shared machine, how much of it was busy with other work), ATE (mid camera,
first pose known) and keyframe PSNR from the run's own outputs (metrics.json; the launch's
launch.json). The two reports score different views, so the offline map is also scored on
the launcher's views (`psnr_db_keyframes_as_launch`: `rigsplat eval` on the bag's frames).
Seconds per frame: the offline run's are metrics.json's (RigSlam.process per frame). The
suite's come from the nodes' logs at debug level (`--node-log-level debug`): the tracker's
`frame K tracked in S s`, the mapper's `frame K (...): N Gaussians added, S s` (that includes
the state saved before its ack), and the mapper's log time of each frame (`cycle_s`: from
one mapped frame to the next, what a frame costs in lockstep). The gap a cycle leaves beyond
tracking + mapping is the lockstep protocol's: rig_driver sends frame k+1 on frame k's ack,
and the tracker tracks it only once frame k's map update has arrived (gs_core/lockstep.py),
so the tracker and the mapper never compute at once in lockstep and a frame costs their sum,
not the larger of the two (`per_frame` reports sum, max and cycle). `phases_s` splits the
launch's wall time by the log times: `startup` (to the first frame's tracking), `frames` (to
the last frame mapped), `end` (the rest: final optimisation, refinement, stop, evaluation).
`torch_threads`: the last count each SLAM node logged (with `threads: 0` it logs each
change; the offline run's: its config's, or torch's own count, where it starts).

Summary (`summary`, medians over repeats): the wall times and the ratios suite / offline
(target <= 1.2; against the first --offline-threads setting, and in `suite_over_offline_by_threads`
against each) and suite_competing / suite (target <= 2), per --node-threads setting.

Results: bench/results/suite.json (or --output); see docs/results.md.
"""
from __future__ import annotations

import argparse
import contextlib
import ctypes
import datetime as _dt
import json
import os
import re
import resource
import shlex
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.common import CHECKS_DIR, RESULTS_DIR, add_check_option, finish, machine_facts
from gs_core.threads import machine_and_own_cpu_s

REPO = Path(__file__).resolve().parents[1]
DEFAULT_BAG = REPO / "bags" / "sample_room3_160x120"
COMPETITOR = "while True: pass"
COMPETITOR_KIND = "python busy loop (while True: pass; one thread, OMP_NUM_THREADS=1, no numpy)"
TARGET_SUITE_OVER_OFFLINE = 1.2
TARGET_COMPETING_OVER_SUITE = 2.0
COMMAND_TIMEOUT_S = 3600.0

# The nodes' log lines ("[LEVEL] [epoch seconds] [node]: message", rcutils' default format).
LOG_LINE = re.compile(r"^\[(?P<level>[A-Z]+)\] \[(?P<time>[0-9.]+)\] \[(?P<node>[\w.]+)\]: (?P<message>.*)$")
TRACKED = re.compile(r"^frame (\d+) tracked in ([0-9.]+) s$")
MAPPED = re.compile(r"^frame (\d+) \([^)]*\): \d+ Gaussians added, ([0-9.]+) s$")
THREADS = re.compile(r"^torch threads: (\d+)")
SLAM_NODES = ("gs_tracker", "gs_mapper", "gs_loop")


# --- running a command --------------------------------------------------------------------------
def _load() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


class OtherWork:
    """The CPU other work took while a run ran, in cores: the machine's busy time (/proc/stat)
    less this process's and its reaped descendants' (the command, its nodes, the competing
    process: RUSAGE_CHILDREN), over the wall time. None off Linux."""

    def __enter__(self) -> "OtherWork":
        self._start, self._clock = self._sample(), time.monotonic()
        self.cores: float | None = None
        return self

    def __exit__(self, *exc) -> None:
        end, wall = self._sample(), time.monotonic() - self._clock
        if self._start is not None and end is not None and wall > 0:
            busy, ours = (b - a for a, b in zip(self._start, end))
            self.cores = round(max(0.0, busy - ours) / wall, 2)

    @staticmethod
    def _sample() -> tuple[float, float] | None:
        sample = machine_and_own_cpu_s()
        if sample is None:
            return None
        children = resource.getrusage(resource.RUSAGE_CHILDREN)
        return sample[0], sample[1] + children.ru_utime + children.ru_stime


try:
    _LIBC = ctypes.CDLL(None, use_errno=True)
except OSError:
    _LIBC = None


def _die_with_parent() -> None:
    """In the child, before exec: SIGKILL when the process that started it dies (Linux)."""
    if _LIBC is not None and sys.platform.startswith("linux"):
        _LIBC.prctl(1, signal.SIGKILL)       # PR_SET_PDEATHSIG


def _run(command: list[str], log: Path, env: dict[str, str], timeout_s: float) -> tuple[int, float]:
    """(exit code, wall seconds) of `command`, its output in `log`. Past timeout_s (exit code
    124), or on an interrupt here (raised on), it is asked to stop with SIGINT (the launcher
    then stops its nodes), and its process group is SIGKILLed 120 s later."""
    with open(log, "w") as handle:
        handle.write("$ " + shlex.join(command) + "\n")
        handle.flush()
        started = time.monotonic()
        process = subprocess.Popen(command, cwd=REPO, env=env, stdout=handle, stderr=subprocess.STDOUT,
                                   start_new_session=True)
        try:
            code = process.wait(timeout=timeout_s)
        except BaseException as exc:
            _stop(process)
            if not isinstance(exc, subprocess.TimeoutExpired):
                raise
            code = 124
        return code, time.monotonic() - started


def _stop(process: subprocess.Popen) -> None:
    with contextlib.suppress(ProcessLookupError):
        process.send_signal(signal.SIGINT)
    try:
        process.wait(timeout=120)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
        process.wait()


class Competitor:
    """One single-threaded CPU-bound process, for a `with` block: started on entry, killed
    (and reaped) on exit, whatever ended the block."""

    def __init__(self) -> None:
        self.process: subprocess.Popen | None = None
        self.cpu_s: float | None = None
        self.wall_s = 0.0

    def __enter__(self) -> "Competitor":
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        self.process = subprocess.Popen([sys.executable, "-c", COMPETITOR], env=env, stdin=subprocess.DEVNULL,
                                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                        preexec_fn=_die_with_parent)
        self._started = time.monotonic()
        return self

    def __exit__(self, *exc) -> None:
        process = self.process
        if process is None:
            return
        self.cpu_s = _cpu_seconds(process.pid)
        self.wall_s = time.monotonic() - self._started
        process.kill()
        process.wait()

    def record(self) -> dict[str, Any]:
        alive = self.process is not None and self.process.poll() is None
        return {"kind": COMPETITOR_KIND, "pid": self.process.pid if self.process else None,
                "cpu_s": None if self.cpu_s is None else round(self.cpu_s, 1), "wall_s": round(self.wall_s, 1),
                "cpu_fraction": round(self.cpu_s / self.wall_s, 3) if self.cpu_s is not None and self.wall_s else None,
                "alive_after": alive}


def _cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of a running process (/proc; None elsewhere)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


# --- what a run wrote ---------------------------------------------------------------------------
def _cm(summary: dict | None) -> float | None:
    return None if not summary or summary.get("rmse_m") is None else round(100.0 * summary["rmse_m"], 4)


def _psnr(metrics: dict, kind: str) -> float | None:
    value = ((metrics.get("views") or {}).get("summary") or {}).get(kind, {}).get("psnr_db")
    return None if value is None else round(float(value), 3)


def offline_figures(out: Path) -> dict[str, Any]:
    metrics = json.loads((out / "metrics.json").read_text())
    timing = metrics.get("timing") or {}
    per_frame = timing.get("per_frame_s") or []
    refinement = metrics.get("refinement") or {}
    return {"frames": metrics.get("frames_processed"),
            "ate_cm_mid_first_pose_known": _cm((metrics.get("trajectory") or {}).get("mid_unaligned")),
            "psnr_db_keyframes": _psnr(metrics, "keyframe"), "psnr_db_other": _psnr(metrics, "non_keyframe"),
            "gaussians": metrics.get("gaussians"),
            "median_s_per_frame": _round(timing.get("median_s_per_frame")),
            "mean_s_per_frame": _round(timing.get("mean_s_per_frame")),
            "frames_s": round(sum(per_frame), 2), "refine_end_s": refinement.get("seconds")}


def suite_figures(out: Path, started_at: float, wall_s: float) -> dict[str, Any]:
    """From launch.json, metrics.json and the nodes' logs of a launch; started_at: the
    command's start (epoch seconds, the logs' clock)."""
    launched = json.loads((out / "launch.json").read_text()) if (out / "launch.json").exists() else {}
    metrics = json.loads((out / "metrics.json").read_text()) if (out / "metrics.json").exists() else {}
    logs = {name: parse_log(out / f"{name}.log") for name in SLAM_NODES}
    tracked, mapped = logs["gs_tracker"]["tracked"], logs["gs_mapper"]["mapped"]
    per_frame = per_frame_figures(tracked, mapped)
    phases = None
    frames = sorted(mapped)
    if frames and frames[0] in tracked:
        first = tracked[frames[0]]
        track_start = first["at"] - first["s"]
        phases = {"startup": round(track_start - started_at, 2),
                  "frames": round(mapped[frames[-1]]["at"] - track_start, 2)}
        phases["end"] = round(wall_s - phases["startup"] - phases["frames"], 2)
    return {"frames": launched.get("frames_acknowledged"), "launch_wall_s": _round(launched.get("wall_s")),
            "exit_codes": launched.get("exit_codes"), "restarts": launched.get("restarts"),
            "ate_cm_mid_first_pose_known": _round(launched.get("ate_cm_mid_first_pose_known"), 4),
            "psnr_db_keyframes": _psnr(metrics, "keyframe"), "psnr_db_other": _psnr(metrics, "non_keyframe"),
            "torch_threads": {name: logs[name]["torch_threads"] for name in SLAM_NODES},
            "refinement": (launched.get("final_refinement") or {}).get("message"),
            "phases_s": phases, "per_frame": per_frame}


def parse_log(path: Path) -> dict[str, Any]:
    """A node's log: {"tracked"|"mapped": {frame: {"s": seconds, "at": log time}}, "torch_threads"}.
    A frame logged twice (a resent frame, a restarted node) keeps its last line."""
    found: dict[str, Any] = {"tracked": {}, "mapped": {}, "torch_threads": None}
    if not path.exists():
        return found
    for line in path.read_text(errors="replace").splitlines():
        match = LOG_LINE.match(line)
        if not match:
            continue
        message, at = match["message"], float(match["time"])
        for key, pattern in (("tracked", TRACKED), ("mapped", MAPPED)):
            hit = pattern.match(message)
            if hit:
                found[key][int(hit[1])] = {"s": float(hit[2]), "at": at}
        hit = THREADS.match(message)
        if hit:
            found["torch_threads"] = int(hit[1])
    return found


def per_frame_figures(tracked: dict[int, dict], mapped: dict[int, dict]) -> dict[str, Any] | None:
    """Per frame (both logged it): tracking and mapping seconds, their sum and larger, and the
    cycle (the mapper's log time since the previous frame's); medians and totals over frames."""
    frames = sorted(set(tracked) & set(mapped))
    if not frames:
        return None
    track = [tracked[k]["s"] for k in frames]
    mapping = [mapped[k]["s"] for k in frames]
    cycles = [mapped[b]["at"] - mapped[a]["at"] for a, b in zip(frames, frames[1:]) if b == a + 1]
    both = [t + m for t, m in zip(track, mapping)]
    larger = [max(t, m) for t, m in zip(track, mapping)]
    # The same frames as the cycles (each cycle ends with its frame's mapping).
    cycled = [k for a, k in zip(frames, frames[1:]) if k == a + 1]
    sums_cycled = [tracked[k]["s"] + mapped[k]["s"] for k in cycled]
    result = {"frames": len(frames), "logged_frames": frames[:1] + frames[-1:],
              "median_track_s": _median(track), "median_map_s": _median(mapping),
              "median_sum_s": _median(both), "median_max_s": _median(larger),
              "median_cycle_s": _median(cycles), "mean_cycle_s": _mean(cycles),
              "total_track_s": round(sum(track), 2), "total_map_s": round(sum(mapping), 2),
              "total_cycle_s": round(sum(cycles), 2),
              "total_sum_s_over_cycles": round(sum(sums_cycled), 2),
              "total_max_s_over_cycles": round(sum(max(tracked[k]["s"], mapped[k]["s"]) for k in cycled), 2),
              "per_frame_track_s": track, "per_frame_map_s": mapping,
              "per_frame_cycle_s": [round(c, 3) for c in cycles]}
    cycle_total = result["total_cycle_s"]
    result["cycle_over_sum"] = round(cycle_total / result["total_sum_s_over_cycles"], 3) \
        if result["total_sum_s_over_cycles"] else None
    result["cycle_over_max"] = round(cycle_total / result["total_max_s_over_cycles"], 3) \
        if result["total_max_s_over_cycles"] else None
    return result


def _round(value, digits: int = 3):
    return None if value is None else round(float(value), digits)


def _median(values: list[float]) -> float | None:
    return round(statistics.median(values), 3) if values else None


def _mean(values: list[float]) -> float | None:
    return round(statistics.fmean(values), 3) if values else None


# --- the runs -----------------------------------------------------------------------------------
def _config_for(base: Path | None, threads: str, folder: Path) -> Path | None:
    """The nodes' SLAM config: `base` as given (threads default), or with `threads: N`."""
    if threads == "default":
        return base
    import yaml
    data = yaml.safe_load(base.read_text()) if base is not None else {}
    data = {**(data or {}), "threads": int(threads)}
    path = folder / f"slam_threads{threads}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _child_env() -> dict[str, str]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env.pop("ROS_DOMAIN_ID", None)          # each launch gets --domain-id
    return env


def run_offline(bag: Path, folder: Path, config: Path | None, threads: str, timeout_s: float,
                dataset: Path | None = None) -> dict[str, Any]:
    out = folder / "out"
    command = [sys.executable, "-m", "rigsplat.cli", "run", str(bag), "--out", str(out)]
    if config is not None:
        command += ["--config", str(config)]
    record: dict[str, Any] = {"kind": "offline", "offline_threads": threads, "command": _shown(command),
                              "torch_threads": _offline_torch_threads(config), "load_before": _load()}
    with OtherWork() as other:
        code, wall = _run(command, folder / "command.log", _child_env(), timeout_s)
    record.update(returncode=code, wall_s=round(wall, 2), load_after=_load(), other_work_cores=other.cores)
    if code == 0:
        record.update(offline_figures(out))
        if dataset is not None:
            record["psnr_db_keyframes_as_launch"] = score_as_launch(dataset, out, folder, timeout_s)
    else:
        record["log_tail"] = _tail(folder / "command.log")
    return record


def score_as_launch(dataset: Path, out: Path, folder: Path, timeout_s: float) -> float | None:
    """The offline run's keyframe PSNR on the views `rigsplat launch` scores (evaluate_run on
    the bag's frames: every 10th frame, split by keyframes.txt), not the offline report's own
    (a dozen keyframes and held-out frames): the same views as the suite's figure."""
    command = [sys.executable, "-m", "rigsplat.cli", "eval", str(dataset), str(out / "trajectory.txt"),
               str(out / "map.ply"), "--keyframes", str(out / "keyframes.txt"), "--out", str(folder / "eval")]
    code, _ = _run(command, folder / "eval.log", _child_env(), timeout_s)
    if code != 0:
        return None
    return _psnr(json.loads((folder / "eval" / "metrics.json").read_text()), "keyframe")


def _offline_torch_threads(config: Path | None) -> int:
    """What `rigsplat run` starts torch on (threads.apply_threads without sharing): the
    config's threads, or with 0 torch's own count, which this process has too (same environment)."""
    import torch
    import yaml
    threads = int(((yaml.safe_load(config.read_text()) if config is not None else None) or {}).get("threads", 0))
    return threads if threads > 0 else torch.get_num_threads()


def run_suite(bag: Path, folder: Path, config: Path | None, threads: str, competing: bool, domain_id: int | None,
              timeout_s: float) -> dict[str, Any]:
    from gs_node.ros_env import claim_domain_id, release_domain_id
    out = folder / "out"
    domain = claim_domain_id() if domain_id is None else domain_id
    command = [sys.executable, "-m", "rigsplat.cli", "launch", "--bag", str(bag), "--lockstep", "--out", str(out),
               "--domain-id", str(domain), "--node-log-level", "debug"]
    if config is not None:
        command += ["--config", str(config)]
    record: dict[str, Any] = {"kind": "suite_competing" if competing else "suite", "node_threads": threads,
                              "command": _shown(command), "domain_id": domain, "load_before": _load()}
    try:
        started_at = time.time()
        with OtherWork() as other:
            if competing:
                with Competitor() as competitor:
                    code, wall = _run(command, folder / "command.log", _child_env(), timeout_s)
                record["competitor"] = competitor.record()
            else:
                code, wall = _run(command, folder / "command.log", _child_env(), timeout_s)
    finally:
        if domain_id is None:
            release_domain_id(domain)
    record.update(returncode=code, wall_s=round(wall, 2), load_after=_load(), other_work_cores=other.cores)
    record.update(suite_figures(out, started_at, wall))
    if code != 0:
        record["log_tail"] = _tail(folder / "command.log")
    return record


def _shown(command: list[str]) -> str:
    """The command as a user types it: python -m ..., paths under the repository relative."""
    words = ["python" if word == sys.executable else word for word in command]
    return shlex.join(os.path.relpath(w, REPO) if w.startswith(str(REPO) + os.sep) else w for w in words)


def _tail(path: Path, lines: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


def summarise(runs: list[dict], variants: list[str], offline_variants: list[str] = ("default",)) -> dict[str, Any]:
    """Medians over repeats of the wall times, and the ratios, per node-threads setting;
    suite / offline against the first offline setting (and each, by threads)."""
    def median_wall(kind: str, threads: str, key: str) -> float | None:
        walls = [r["wall_s"] for r in runs if r["kind"] == kind and r.get("returncode") == 0
                 and r.get(key) == threads]
        return round(statistics.median(walls), 2) if walls else None

    offline_by_threads = {t: median_wall("offline", t, "offline_threads") for t in offline_variants}
    offline = offline_by_threads[offline_variants[0]]
    summary: dict[str, Any] = {"offline_wall_s": offline, "offline_threads": offline_variants[0],
                               "offline_wall_s_by_threads": offline_by_threads, "by_node_threads": {},
                               "targets": {"suite_over_offline_at_most": TARGET_SUITE_OVER_OFFLINE,
                                           "competing_over_suite_at_most": TARGET_COMPETING_OVER_SUITE}}
    for threads in variants:
        alone = median_wall("suite", threads, "node_threads")
        competing = median_wall("suite_competing", threads, "node_threads")
        over_offline = round(alone / offline, 3) if alone and offline else None
        over_alone = round(competing / alone, 3) if alone and competing else None
        cycles = [r["per_frame"]["median_cycle_s"] for r in runs if r["kind"] == "suite"
                  and r.get("node_threads") == threads and r.get("per_frame")]
        summary["by_node_threads"][threads] = {
            "suite_wall_s": alone, "suite_competing_wall_s": competing,
            "suite_over_offline": over_offline, "competing_over_suite": over_alone,
            "suite_over_offline_by_threads": {t: round(alone / wall, 3) if alone and wall else None
                                              for t, wall in offline_by_threads.items()},
            "suite_over_offline_met": None if over_offline is None else over_offline <= TARGET_SUITE_OVER_OFFLINE,
            "competing_over_suite_met": None if over_alone is None else over_alone <= TARGET_COMPETING_OVER_SUITE,
            "suite_median_cycle_s": _median(cycles)}
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bag", type=Path, default=DEFAULT_BAG)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--node-threads", nargs="+", default=["default"], metavar="default|N",
                        help="the SLAM nodes' torch threads, each setting measured alone and competing: default "
                             "(the config's; 0 = half the cores per node) or N (threads: N in the nodes' config)")
    parser.add_argument("--offline-threads", nargs="+", default=["default"], metavar="default|N",
                        help="the offline run's torch threads, one run each: default (the config's; 0 = torch's "
                             "own count) or N; the ratios' target is against the first")
    parser.add_argument("--config", type=Path, help="SLAM YAML for both the offline run and the nodes")
    parser.add_argument("--no-competing", action="store_true", help="skip the runs beside a competing process")
    parser.add_argument("--domain-id", type=int, help="every launch on this ROS_DOMAIN_ID (default: one claimed "
                                                      "per launch, that no other rigsplat run here holds)")
    parser.add_argument("--timeout", type=float, default=COMMAND_TIMEOUT_S, help="per command (s)")
    parser.add_argument("--keep", type=Path, help="keep every run's outputs under this folder (default: a "
                                                  "temporary one, removed)")
    parser.add_argument("--output", type=Path, default=RESULTS_DIR / "suite.json")
    parser.add_argument("--note", default="", help="how it was run (the machine's other work, the tree), kept in "
                                                   "the results")
    add_check_option(parser)
    args = parser.parse_args(argv)
    if args.check and args.output == RESULTS_DIR / "suite.json":
        args.output = CHECKS_DIR / "suite.json"          # the committed claim stays as it was
    for option, values in (("--node-threads", args.node_threads), ("--offline-threads", args.offline_threads)):
        for value in values:
            if value != "default" and not (value.isdigit() and int(value) > 0):
                parser.error(f"{option}: 'default' or a positive count, not {value!r}")
    if args.repeats < 1:
        parser.error("--repeats: at least 1")
    bag = args.bag.resolve()
    root = Path(tempfile.mkdtemp(prefix="rigsplat-bench-suite-")) if args.keep is None else args.keep.resolve()
    root.mkdir(parents=True, exist_ok=True)
    words = list(argv if argv is not None else sys.argv[1:])
    if "--note" in words:          # kept as "note"
        del words[words.index("--note"):words.index("--note") + 2]
    command = "python -m bench.bench_suite " + shlex.join(words)
    runs: list[dict] = []
    machine = machine_facts()

    def write(complete: bool) -> dict:
        """The results so far (after each run: an interrupted bench leaves what it measured)."""
        summary = summarise(runs, args.node_threads, args.offline_threads)
        payload = {"benchmark": "suite",
                   "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                   "machine": machine, "command": command, "complete": complete,
                   "bag": os.path.relpath(bag, REPO) if bag.is_relative_to(REPO) else str(bag),
                   "repeats": args.repeats, "node_threads": args.node_threads,
                   "offline_threads": args.offline_threads,
                   "competitor": None if args.no_competing else COMPETITOR_KIND,
                   "lockstep_note": "lockstep: rig_driver sends frame k+1 on frame k's ack and the tracker tracks it "
                                    "once frame k's map update arrived, so tracking and mapping never overlap: a "
                                    "frame costs their sum plus the protocol's messages",
                   "note": args.note, "summary": summary, "runs": runs}
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(json.dumps(payload, indent=2) + "\n")
        return summary

    try:
        # The bag as a dataset folder, for scoring the offline maps as the launcher scores its own.
        dataset = root / "dataset"
        if not (dataset / "rig.yaml").exists():
            shutil.rmtree(dataset, ignore_errors=True)
            code, _ = _run([sys.executable, "-m", "rigsplat.cli", "bag", "convert", str(bag), "--out", str(dataset)],
                           root / "dataset.log", _child_env(), args.timeout)
            if code != 0:
                dataset = None
        for repeat in range(args.repeats):
            plan = [("offline", threads, False) for threads in args.offline_threads] + \
                [("suite", threads, competing) for threads in args.node_threads
                 for competing in ((False,) if args.no_competing else (False, True))]
            for kind, threads, competing in plan:
                name = f"r{repeat}-offline-threads{threads}" if kind == "offline" else \
                    f"r{repeat}-suite-threads{threads}{'-competing' if competing else ''}"
                folder = root / name
                if folder.exists():
                    shutil.rmtree(folder)
                folder.mkdir(parents=True)
                print(f"bench_suite: {name} (load {_load()})", flush=True)
                if kind == "offline":
                    record = run_offline(bag, folder, _config_for(args.config, threads, folder), threads,
                                         args.timeout, dataset)
                else:
                    record = run_suite(bag, folder, _config_for(args.config, threads, folder), threads, competing,
                                       args.domain_id, args.timeout)
                record["repeat"] = repeat
                runs.append(record)
                print(f"bench_suite: {name}: exit {record['returncode']}, {record['wall_s']} s, ATE "
                      f"{record.get('ate_cm_mid_first_pose_known')} cm, PSNR keyframes "
                      f"{record.get('psnr_db_keyframes')} dB", flush=True)
                write(complete=False)
    finally:
        if args.keep is None:
            shutil.rmtree(root, ignore_errors=True)
    summary = write(complete=True)
    print(json.dumps(summary, indent=2))
    print(f"wrote {args.output}")
    if not all(r.get("returncode") == 0 for r in runs):
        return 1
    return finish(json.loads(args.output.read_text()), args.check, "suite")


if __name__ == "__main__":
    sys.exit(main())
