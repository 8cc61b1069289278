"""`make bench-suite` on a tiny bag (4 frames, 64x48): the offline run, the suite alone and the
suite beside a competing process, with the fields of suite.json, wall times and ratios that
agree, per-frame seconds from the nodes' logs, and the competing process gone afterwards."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from bench import bench_suite
from tests.helpers import FAST_SLAM
from tests.ros_processes import REPO

FRAMES = 4


def _gone(pid: int) -> bool:
    return not Path(f"/proc/{pid}").exists() if Path("/proc/self").exists() else True


@pytest.fixture(scope="module")
def tiny_bag(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("suite_bag")
    for argv in (["sim", "--frames", str(FRAMES), "--size", "64x48", "--out", str(root / "sim")],
                 ["bag", "convert", str(root / "sim"), str(root / "bag")]):
        subprocess.run([sys.executable, "-m", "rigsplat.cli", *argv], cwd=REPO, check=True, capture_output=True,
                       timeout=120)
    return root / "bag"


def test_the_suite_bench_on_a_tiny_bag(tiny_bag, tmp_path, own_domain_id):
    config = tmp_path / "fast.yaml"
    config.write_text(json.dumps(FAST_SLAM))          # JSON is YAML
    output = tmp_path / "suite.json"
    code = bench_suite.main(["--bag", str(tiny_bag), "--config", str(config), "--domain-id", str(own_domain_id),
                             "--keep", str(tmp_path / "runs"), "--output", str(output), "--timeout", "300"])
    result = json.loads(output.read_text())
    assert code == 0, json.dumps([{k: r.get(k) for k in ("kind", "returncode", "log_tail")} for r in result["runs"]])

    assert result["benchmark"] == "suite" and result["complete"] and result["machine"]["cpu_count"] >= 1
    assert result["command"].startswith("python -m bench.bench_suite --bag ")
    assert result["competitor"] == bench_suite.COMPETITOR_KIND and result["node_threads"] == ["default"]
    runs = {r["kind"]: r for r in result["runs"]}
    assert sorted(runs) == ["offline", "suite", "suite_competing"]
    for run in runs.values():
        assert run["returncode"] == 0 and run["wall_s"] > 0, run
        assert len(run["load_before"]) == 3 and len(run["load_after"]) == 3
        assert run["other_work_cores"] is None or run["other_work_cores"] >= 0
        assert run["frames"] == FRAMES, run
        assert run["ate_cm_mid_first_pose_known"] is not None and run["ate_cm_mid_first_pose_known"] >= 0
        assert run["psnr_db_keyframes"] is not None and run["psnr_db_keyframes"] > 10
    assert runs["offline"]["median_s_per_frame"] > 0 and runs["offline"]["offline_threads"] == "default"
    assert runs["offline"]["torch_threads"] == 1          # FAST_SLAM's threads
    assert runs["offline"]["psnr_db_keyframes_as_launch"] > 10
    for kind in ("suite", "suite_competing"):
        run = runs[kind]
        assert run["domain_id"] == own_domain_id and "--lockstep" in run["command"]
        assert run["exit_codes"] and all(c == 0 for c in run["exit_codes"].values()), run["exit_codes"]
        # FAST_SLAM sets threads: 1, which each SLAM node logs.
        assert run["torch_threads"] == {"gs_tracker": 1, "gs_mapper": 1, "gs_loop": 1}
        frames = run["per_frame"]
        assert frames["frames"] == FRAMES and len(frames["per_frame_cycle_s"]) == FRAMES - 1
        assert frames["median_sum_s"] >= frames["median_max_s"] > 0
        assert frames["median_cycle_s"] > 0
        phases = run["phases_s"]
        assert phases["startup"] > 0 and phases["frames"] > 0
        assert sum(phases.values()) == pytest.approx(run["wall_s"], abs=0.05)
    competitor = runs["suite_competing"]["competitor"]
    assert competitor["alive_after"] is False and _gone(competitor["pid"])
    assert competitor["wall_s"] >= runs["suite_competing"]["wall_s"] - 0.5
    assert competitor["cpu_s"] is None or competitor["cpu_s"] > 0
    # The summary is the runs' (one repeat: the medians are the runs).
    summary = result["summary"]
    assert summary["offline_wall_s"] == runs["offline"]["wall_s"] == summary["offline_wall_s_by_threads"]["default"]
    default = summary["by_node_threads"]["default"]
    assert default["suite_wall_s"] == runs["suite"]["wall_s"]
    assert default["suite_competing_wall_s"] == runs["suite_competing"]["wall_s"]
    assert default["suite_over_offline"] == pytest.approx(runs["suite"]["wall_s"] / runs["offline"]["wall_s"], abs=1e-3)
    assert default["competing_over_suite"] == pytest.approx(
        runs["suite_competing"]["wall_s"] / runs["suite"]["wall_s"], abs=1e-3)
    assert default["suite_over_offline_by_threads"] == {"default": default["suite_over_offline"]}
    assert default["suite_over_offline_met"] == (default["suite_over_offline"] <= 1.2)
    assert default["competing_over_suite_met"] == (default["competing_over_suite"] <= 2.0)


def test_the_competing_process_is_killed_when_the_block_fails():
    with pytest.raises(RuntimeError, match="inside"):
        with bench_suite.Competitor() as competitor:
            pid = competitor.process.pid
            assert competitor.process.poll() is None
            raise RuntimeError("inside")
    assert competitor.process.returncode is not None and _gone(pid)
    assert competitor.record()["alive_after"] is False


def test_per_frame_seconds_from_the_node_logs(tmp_path):
    (tmp_path / "gs_tracker.log").write_text(
        "[INFO] [100.0] [gs_tracker]: torch threads: 1 (threads 0 in the config)\n"
        "[DEBUG] [101.0] [gs_tracker]: frame 0 tracked in 0.50 s\n"
        "[DEBUG] [102.6] [gs_tracker]: frame 1 tracked in 0.40 s\n"
        "[INFO] [103.0] [gs_tracker]: counts: frames_tracked=2\n")
    (tmp_path / "gs_mapper.log").write_text(
        "[DEBUG] [102.0] [gs_mapper]: frame 0 (keyframe): 900 Gaussians added, 0.90 s\n"
        "[DEBUG] [103.5] [gs_mapper]: frame 1 (plain): 10 Gaussians added, 0.80 s\n")
    tracker, mapper = (bench_suite.parse_log(tmp_path / f"{n}.log") for n in ("gs_tracker", "gs_mapper"))
    assert tracker["torch_threads"] == 1 and mapper["torch_threads"] is None
    frames = bench_suite.per_frame_figures(tracker["tracked"], mapper["mapped"])
    assert frames["per_frame_track_s"] == [0.5, 0.4] and frames["per_frame_map_s"] == [0.9, 0.8]
    assert frames["median_sum_s"] == pytest.approx(1.3) and frames["median_max_s"] == pytest.approx(0.85)
    assert frames["per_frame_cycle_s"] == [1.5]
    assert frames["total_sum_s_over_cycles"] == pytest.approx(1.2)
    assert frames["cycle_over_sum"] == pytest.approx(1.25) and frames["cycle_over_max"] == pytest.approx(1.875)
    assert os.path.basename(bench_suite.DEFAULT_BAG) == "sample_room3_160x120"


def test_the_node_log_level_names_the_node_logger():
    from rigsplat.launch import node_command
    plain = node_command("gs_tracker", {}, None, None, "debug")
    assert plain[plain.index("--log-level") + 1] == "gs_tracker:=debug"
    spaced = node_command("gs_mapper", {}, None, "/a/b", "debug")
    assert spaced[spaced.index("--log-level") + 1] == "a.b.gs_mapper:=debug"
    assert "--log-level" not in node_command("gs_mapper", {}, None, None)
