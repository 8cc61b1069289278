"""The forgetting schedule (stalest-first revisits) and map refinement within a budget."""

import time
from collections import defaultdict

import numpy as np
import pytest

from gs_core.config import SlamConfig
from gs_core.refinement import RefineBudget, revisits_per_frame
from gs_core.slam import RigSlam
from gs_core.sources import simulated
from gs_core.view_eval import evaluate_views

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_revisits_per_frame_cover_the_stored_frames_within_the_bound():
    assert revisits_per_frame(0, 25, 2) == 0
    assert revisits_per_frame(1, 25, 2) == 1            # never more than there are
    assert revisits_per_frame(40, 25, 2) == 2
    assert revisits_per_frame(60, 25, 2) == 3           # ceil(60 / 25)
    assert revisits_per_frame(60, 10, 0) == 6


def _mapped_slam(frames: int, mapping: dict) -> tuple[RigSlam, dict[int, list[int]]]:
    """A short room turn at 96x72, with each stored frame's visits (the frames it was mapped at)."""
    source = simulated("room", 3.0, None, frames, 96, 72, 0)
    config = SlamConfig.from_dict({"loop": {"enabled": False},
                                   "mapping": {"iterations": 1, "iterations_keyframe": 1,
                                               "refine_end_seconds": 0, **mapping}})
    slam = RigSlam(source.rig, config)
    visits: dict[int, list[int]] = defaultdict(list)
    database = slam.keyframes
    original = database.mark_mapped

    def recording(stored, at_frame):
        visits[stored.index].append(at_frame)
        original(stored, at_frame)

    database.mark_mapped = recording
    for frame in source.frames():
        slam.process(frame, frame.T_world_rig_gt if not slam.poses else None)
    return slam, visits


def _longest_unseen(visits: dict[int, list[int]], last_frame: int) -> int:
    """The most frames any stored frame went without a visit, up to the last frame."""
    return max(int(np.max(np.diff(frames + [last_frame]))) for frames in visits.values())


def test_stalest_revisits_bound_how_long_a_stored_frame_goes_unseen():
    frames = 30
    slam, visits = _mapped_slam(frames, {"revisit": "stalest", "max_unseen_frames": 4, "revisits_min": 0})
    stored = {s.index for s in slam.keyframes.all_frames()}
    assert len(stored) == 12 and set(visits) == stored
    assert _longest_unseen(visits, frames - 1) <= 4, dict(visits)
    # The paper's random draw (one keyframe, one rand-list frame, non-overlapping only) leaves
    # some stored frame unseen for far longer on the same turn.
    _, random_visits = _mapped_slam(frames, {"revisit": "random"})
    assert _longest_unseen(random_visits, frames - 1) > 8, dict(random_visits)


def test_refinement_keeps_to_its_step_and_time_budget_and_improves_the_map():
    slam, _ = _mapped_slam(12, {"revisit": "stalest"})
    builder = slam.builder
    assert builder.refine(RefineBudget()).steps == 0            # no budget: nothing to do

    only = {0, 5}
    report = builder.refine(RefineBudget(iterations=6), only=only)
    assert report.steps == 6 and set(report.visited) == only
    assert report.visited[:2] in ([0, 5], [5, 0]) and report.visited[2:4] == report.visited[:2]  # round-robin

    keyframes = [k.frame for k in slam.keyframes.keyframes]

    def keyframe_psnr():
        views = evaluate_views(slam.map, slam.rig, keyframes, [slam.poses[f.index] for f in keyframes])
        return views.summary()["all"]["psnr_db"]

    before = keyframe_psnr()
    one_step = time.perf_counter()
    builder.refine(RefineBudget(iterations=1))
    one_step = time.perf_counter() - one_step
    started = time.perf_counter()
    timed = builder.refine(RefineBudget(seconds=max(0.3, 5 * one_step)))
    elapsed = time.perf_counter() - started
    assert timed.steps >= 2
    assert elapsed <= max(0.3, 5 * one_step) + 3 * one_step + 0.5      # stops after the step that crosses it
    assert keyframe_psnr() > before + 0.2


def test_refinement_steps_fall_to_lr_final_and_mapping_gets_its_step_sizes_back():
    slam, _ = _mapped_slam(6, {"revisit": "stalest"})
    mapper = slam.builder.mapper
    groups = mapper.optimizer.param_groups
    base = [group["lr"] for group in groups]
    factors = []
    original = mapper.optimise

    def recording(gmap, targets, iterations):
        factors.append([group["lr"] / lr for group, lr in zip(groups, base)])
        return original(gmap, targets, iterations)

    mapper.optimise = recording
    assert slam.builder.refine(RefineBudget(iterations=5, lr_final=0.01)).steps == 5
    np.testing.assert_allclose(np.array(factors), np.repeat(0.01 ** (np.arange(5) / 5)[:, None], len(groups), 1))
    assert [group["lr"] for group in groups] == base
    factors.clear()
    slam.builder.refine(RefineBudget(iterations=3))            # lr_final 1: the mapping rates
    assert np.array(factors).tolist() == [[1.0] * len(groups)] * 3

    # Whichever bound is nearer sets the pace.
    assert RefineBudget(seconds=10, iterations=100).spent(10, 5.0) == 0.5
    assert RefineBudget(seconds=10, iterations=100).spent(80, 5.0) == 0.8
    assert RefineBudget(iterations=4).spent(8, 1e9) == 1.0
    mapping = SlamConfig.from_dict({"mapping": {"refine_end_lr_final": 0.2, "refine_end_seconds": 7}}).mapping
    assert RefineBudget.end_of_scan(mapping) == RefineBudget(7, mapping.refine_end_iterations, 0.2, densify=True)


def test_only_a_densifying_budget_first_adds_splats_where_the_stored_views_miss_their_texture():
    slam, _ = _mapped_slam(6, {"revisit": "stalest"})
    builder, densify = slam.builder, slam.config.densify
    densify.residual_threshold, densify.residual_max_fraction = 0.05, 0.5
    size = len(builder.map)
    assert builder.refine(RefineBudget(iterations=1)).added == 0 and len(builder.map) == size
    report = builder.refine(RefineBudget(iterations=1, densify=True))
    assert 0 < report.added <= 0.5 * size and len(builder.map) == size + report.added
    assert set(builder.map.anchor_frame[size:].tolist()) <= {s.index for s in slam.keyframes.all_frames()}
    size = len(builder.map)
    densify.residual_max_fraction = 0.001                   # fewer than any one view's pixels
    assert builder.refine(RefineBudget(iterations=1, densify=True)).added == 0
    densify.residual_max_fraction, densify.residual_threshold = 0.5, 0.0      # switched off
    assert builder.refine(RefineBudget(iterations=1, densify=True)).added == 0 and len(builder.map) == size


def test_rigsplat_run_refines_at_the_end_and_reports_what_it_bought(tmp_path):
    from gs_core.runner import run_sequence
    source = simulated("room", 3.0, None, 10, 96, 72, 0)
    config = SlamConfig.from_dict({"loop": {"enabled": False},
                                   "mapping": {"refine_end_seconds": 60, "refine_end_iterations": 20}})
    metrics = run_sequence(source, tmp_path, config, progress=False)
    refinement = metrics["refinement"]
    assert refinement["steps"] == 20 and refinement["frames"] == 4      # keyframes 0, 5; rand-list 2, 7
    before = refinement["views_before"]["keyframe"]["psnr_db"]
    assert metrics["views"]["summary"]["keyframe"]["psnr_db"] > before


def test_after_a_loop_closure_the_map_is_refined_over_the_frames_the_correction_moved():
    from gs_core.loop import LoopClosureResult
    from gs_core.pipeline import moved_frames
    slam, _ = _mapped_slam(12, {"revisit": "stalest"})
    builder = slam.builder
    builder.config.loop.refine_iterations = 6
    shifted = {i: T.copy() for i, T in builder.poses.items()}
    for i in shifted:
        if i >= 5:                                    # the correction moved frames 5.. by 2 cm
            shifted[i][0, 3] += 0.02
    assert moved_frames(builder.poses, shifted, 0.0005) == set(range(5, 12))
    builder.loop_applier.apply = lambda proposal, *args: proposal        # the correction as given
    visited = []
    refine = builder.revisits.refine

    def recording(*args, **kwargs):
        report = refine(*args, **kwargs)
        visited.extend(report.visited)
        return report

    builder.revisits.refine = recording
    result = builder.apply_loop(LoopClosureResult(11, 0, True, poses=shifted))
    assert len(visited) == 6 and set(visited) == {5, 7, 10}           # the stored frames that moved
    assert result.seconds["refine_map"] > 0
    np.testing.assert_allclose(builder.poses[7], shifted[7])


def test_a_fixed_refinement_count_follows_every_frame_so_a_replay_stays_deterministic():
    source = simulated("room", 3.0, None, 6, 96, 72, 0)
    config = SlamConfig.from_dict({"loop": {"enabled": False}, "mapping": {
        "iterations": 1, "iterations_keyframe": 1, "refine_end_seconds": 0, "refine_per_frame": 3}})
    slam = RigSlam(source.rig, config)
    steps = []
    refine = slam.builder.revisits.refine

    def recording(*args, **kwargs):
        report = refine(*args, **kwargs)
        steps.append(report.steps)
        return report

    slam.builder.revisits.refine = recording
    for frame in source.frames():
        slam.process(frame, frame.T_world_rig_gt if not slam.poses else None)
    assert steps == [3] * 6
