"""`make bench-profile` on tiny runs: the fields of profile.json, a split that adds up to the
wall time, render counts that show the render wrapper was reached, and the core left as it was."""
from __future__ import annotations

import json

import pytest

from bench import bench_profile
from tests.ros_processes import REPO

pytestmark = pytest.mark.usefixtures("one_torch_thread")

TOLERANCE_S = 2e-3     # rounding (4 digits a figure) over a handful of categories
FAST = ["--threads", "1", "--loop", "off", "--set", "mapping.iterations=2", "--set", "mapping.iterations_keyframe=3",
        "--set", "mapping.refine_end_iterations=2"]


def profile(tmp_path, *args) -> dict:
    output = tmp_path / "profile.json"
    assert bench_profile.main([*args, *FAST, "--output", str(output)]) == 0
    return json.loads(output.read_text())


def top_level(seconds: dict) -> dict:
    return {k: v for k, v in seconds.items() if "." not in k}


def check_split(seconds: dict, wall: float, where: str) -> None:
    """Non-negative; the top-level categories fit in the wall time and "other" is the rest."""
    assert all(v >= -1e-9 for v in seconds.values()), (where, seconds)
    measured = sum(v for k, v in top_level(seconds).items() if k != "other")
    assert measured <= wall + TOLERANCE_S, (where, measured, wall)
    assert abs(measured + seconds["other"] - wall) <= TOLERANCE_S, (where, seconds, wall)
    for parent, value in seconds.items():
        children = [v for k, v in seconds.items() if k.startswith(parent + ".") and "." not in k[len(parent) + 1:]]
        assert sum(children) <= value + TOLERANCE_S, (where, parent, seconds)


def test_the_profile_of_a_tiny_simulated_run(tmp_path):
    from gs_core import mapping, runner
    from gs_core.raster import render
    before = (render, mapping.render, mapping.Mapper.optimise, runner.SequenceRun.step, runner.evaluation_views)

    result = profile(tmp_path, "--sequence", "room3", "--size", "64x48", "--frames", "4")

    assert result["benchmark"] == "profile" and result["machine"]["cpu_count"] >= 1
    assert result["command"].startswith("python -m bench.bench_profile --sequence room3 --size 64x48 --frames 4")
    assert result["source"] | {"description": None} == {"sequence": "room3", "kind": "sim", "description": None,
                                                         "size": [64, 48], "cameras": 3, "frames": 4}
    assert result["config"]["loop"] is False and result["config"]["threads"] == 1
    assert result["instrumentation"]["missing"] == []
    # Every frame's split, the end of the run's and the whole run's add up.
    frames = result["per_frame"]
    assert frames["index"] == [0, 1, 2, 3] and len(frames["wall_s"]) == 4
    for k, wall in enumerate(frames["wall_s"]):
        check_split({key: column[k] for key, column in frames["seconds"].items()}, wall, f"frame {k}")
    check_split(result["end_of_run_s"], result["end_wall_s"], "end of run")
    check_split(result["totals_s"], result["wall_s"], "whole run")
    assert abs(result["setup_s"] + result["frames_wall_s"] + result["end_wall_s"] - result["wall_s"]) < 0.01
    # The stages were reached, each under its own name.
    split = result["split_s_per_frame"]
    for key in ("data_loading", "tracking", "mapping", "mapping.densify", "mapping.optimise",
                "mapping.revisit_targets", "other"):
        assert set(split[key]) == {"median", "mean", "max"}, key
    for key in ("data_loading", "tracking", "mapping", "mapping.optimise"):
        assert split[key]["mean"] > 0, key
    assert split["mapping.optimise"]["median"] <= split["mapping"]["median"]
    assert "loop" not in split or split["loop"]["max"] == 0
    assert result["end_of_run_s"]["refine_end"] > 0 and result["end_of_run_s"]["view_eval"] > 0
    assert result["end_of_run_s_per_frame"]["refine_end"] == pytest.approx(result["end_of_run_s"]["refine_end"] / 4,
                                                                          abs=1e-4)
    # Renders: counted per frame and by caller, with the map's size; the CPU kernel both ways.
    renders = result["renders"]
    assert renders["per_frame"]["calls"]["median"] > 0 and all(calls > 0 for calls in frames["render_calls"])
    by_caller = renders["by_caller"]
    assert by_caller["mapping"]["calls"] > 0 and by_caller["view_eval"]["calls"] > 0
    assert "mapping.optimise" in renders["by_path"] and "mapping.densify" in renders["by_path"]
    assert 0 < renders["all"]["gaussians_per_render"]["median"] <= renders["all"]["gaussians_per_render"]["max"]
    assert renders["all"]["gaussians_per_render"]["max"] <= max(frames["gaussians_map"]) + 5000
    assert renders["all"]["pixels_per_camera_median"] == 64 * 48
    assert renders["all"]["pixels_per_render"]["max"] == 3 * 64 * 48
    if result["config"]["backend"] == "cpu":
        assert renders["all"]["forward_kernel_calls"] == renders["all"]["camera_renders"]
        assert renders["all"]["backward_kernel_calls"] > 0 and renders["all"]["backward_kernel_s"] > 0
    assert result["peak_rss_mb"] > 100 and result["gaussians_end"] == frames["gaussians_map"][-1] > 0
    assert max(frames["peak_rss_mb"]) <= result["peak_rss_mb"]
    accuracy = result["accuracy"]       # the speed comes with the same run's accuracy
    assert accuracy["ate_cm_mid_first_pose_known"] is not None and accuracy["psnr_db_keyframes"] > 10
    # Nothing patched is left behind.
    after = (render, mapping.render, mapping.Mapper.optimise, runner.SequenceRun.step, runner.evaluation_views)
    assert all(a is b for a, b in zip(before, after))
    assert not hasattr(mapping.render, "__profiled__")


def test_the_profile_of_a_bag_counts_its_decoding(tmp_path):
    result = profile(tmp_path, "--sequence", str(REPO / "bags" / "sample_room3_160x120"), "--frames", "4")
    assert result["source"]["kind"] == "bag" and result["source"]["size"] == [160, 120]
    assert result["source"]["frames"] == 4 and result["per_frame"]["index"] == [0, 1, 2, 3]
    assert result["instrumentation"]["missing"] == []
    assert result["totals_s"]["data_loading.decode"] > 0
    assert result["totals_s"]["data_loading.decode"] <= result["totals_s"]["data_loading"]
    check_split(result["totals_s"], result["wall_s"], "whole run")
