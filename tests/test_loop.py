"""Loop closure: the pose graph, detection by history/novel Gaussians, and a closed loop."""

import logging

import cv2
import numpy as np
import pytest
import torch

from gs_core.config import LoopConfig
from gs_core.gaussian_map import GaussianMap
from gs_core.geometry import invert, make_transform, rotation_about_axis
from gs_core.loop import Edge, LoopDetector, PoseGraph, odometry_edges
from gs_core.rig import default_rig
from gs_core.views import View

pytestmark = pytest.mark.usefixtures("one_torch_thread")
Z = np.array([0.0, 0.0, 1.0])


def _turn(n: int, step: float, yaw_error: float = 0.0) -> dict[int, np.ndarray]:
    """A rig turning about z on a 10 cm lever arm; yaw_error adds a slow drift per frame."""
    poses = {}
    for k in range(n):
        angle = k * (step + yaw_error)
        R = rotation_about_axis(Z, angle)
        poses[k] = make_transform(R, R @ np.array([0.1, 0.0, 0.0]))
    return poses


def _yaw_errors(a: dict[int, np.ndarray], b: dict[int, np.ndarray]) -> np.ndarray:
    return np.array([abs(np.arctan2((invert(a[k]) @ b[k])[1, 0], (invert(a[k]) @ b[k])[0, 0])) for k in a])


def _graph() -> PoseGraph:
    config = LoopConfig()
    return PoseGraph((config.odometry_sigma_rotation, config.odometry_sigma_translation),
                     (config.loop_sigma_rotation, config.loop_sigma_translation),
                     config.huber_scale, config.reject_sigma)


def test_pose_graph_removes_an_injected_yaw_drift_once_a_loop_edge_is_added():
    truth = _turn(40, np.radians(9.0))
    drifted = _turn(40, np.radians(9.0), yaw_error=np.radians(0.05))
    loop = Edge(0, 39, invert(truth[0]) @ truth[39], "loop")
    result = _graph().optimise(drifted, odometry_edges(drifted) + [loop])
    before, after = _yaw_errors(truth, drifted), _yaw_errors(truth, result.poses)
    assert before.max() > np.radians(1.9)
    assert after.max() < 0.1 * before.max()
    assert not result.rejected and result.error_after < result.error_before
    np.testing.assert_array_equal(result.poses[0], drifted[0])   # the first pose is the gauge: held exactly


def test_a_loop_edge_that_contradicts_the_odometry_is_rejected_and_logged(caplog):
    poses = _turn(40, np.radians(9.0), yaw_error=np.radians(0.01))
    wrong = invert(poses[0]) @ poses[39] @ make_transform(np.eye(3), np.array([0.3, 0.0, 0.0]))
    bad = Edge(0, 39, wrong, "loop")
    with caplog.at_level(logging.WARNING, logger="rigsplat.loop"):
        result = _graph().optimise(poses, odometry_edges(poses) + [bad])
    assert result.rejected == [bad]
    assert "rejected" in caplog.text
    for k in poses:
        np.testing.assert_allclose(result.poses[k], poses[k], atol=1e-5)


# --- detection ---------------------------------------------------------------------------
def _scene(rig, T_world_rig, rng):
    """Views of a textured wall 2 m in front of every camera, and a map made from them."""
    views = {}
    for cam in rig.cameras:
        coarse = rng.random((cam.height // 8 + 1, cam.width // 8 + 1, 3)).astype(np.float32)
        colour = cv2.resize(coarse, (cam.width, cam.height), interpolation=cv2.INTER_CUBIC).clip(0, 1)
        views[cam.name] = View(cam, torch.tensor(colour, dtype=torch.float32),
                               torch.full((cam.height, cam.width), 2.0))
    return views


def _map_from(views, T_world_rig, anchor):
    gmap = GaussianMap()
    for view in views.values():
        gmap.add_from_depth(view.depth.numpy(), view.color.numpy(), view.camera, T_world_rig @ view.camera.T_base_cam,
                            anchor, float(anchor), radius_factor=1.0, opacity=0.99)
    return gmap


def test_detection_fires_on_a_revisit_and_not_before_tau_t_nor_facing_away():
    rig = default_rig(64, 48)
    views = _scene(rig, np.eye(4), np.random.default_rng(0))
    gmap = _map_from(views, np.eye(4), anchor=0)
    config = LoopConfig(tau_t=60, min_history_hits=50)
    detector = LoopDetector(config, backend="cpu")
    assert detector.evaluate(gmap, views, np.eye(4), 59, 0.0) is None          # still novel
    away = make_transform(rotation_about_axis(Z, np.pi), np.zeros(3))
    assert detector.evaluate(gmap, views, away, 70, 0.0) is None               # history behind the rig
    candidate = detector.evaluate(gmap, views, np.eye(4), 70, 0.0)
    assert candidate is not None and candidate.partner == 0
    assert candidate.history_hits > 1000 and candidate.novel_hits == 0 and candidate.ssim > 0.6


def test_the_best_aligned_candidate_is_chosen_by_ssim():
    rig = default_rig(64, 48)
    views = _scene(rig, np.eye(4), np.random.default_rng(1))
    gmap = _map_from(views, np.eye(4), anchor=0)
    detector = LoopDetector(LoopConfig(tau_t=60, min_history_hits=50, tau_ssim=0.0, window=5), backend="cpu")
    shifted = make_transform(np.eye(3), np.array([0.0, 0.12, 0.0]))
    first = detector.evaluate(gmap, views, shifted, 70, 0.0)
    second = detector.evaluate(gmap, views, np.eye(4), 71, 0.0)
    assert first is not None and second is not None and second.ssim > first.ssim + 0.1
    assert detector.offer(first, 70) is None and detector.offer(second, 71) is None    # the run goes on
    chosen = detector.offer(None, 72)                                                  # ... and ends
    assert chosen is second
    assert detector.evaluate(gmap, views, np.eye(4), 75, 0.0) is None   # within min_interval of the last


def test_a_candidate_among_frames_tracked_afterwards_is_held_and_closes_with_the_next_run_or_the_end():
    rig = default_rig(64, 48)
    views = _scene(rig, np.eye(4), np.random.default_rng(2))
    gmap = _map_from(views, np.eye(4), anchor=0)
    detector = LoopDetector(LoopConfig(tau_t=60, min_history_hits=50, tau_ssim=0.0, window=2), backend="cpu")
    shifted = make_transform(np.eye(3), np.array([0.0, 0.12, 0.0]))
    held = [detector.evaluate(gmap, views, T, index, 0.0)
            for index, T in ((71, shifted), (72, np.eye(4)), (73, shifted))]
    for candidate in held:            # frames 71-73, tracked after the live frame 80
        detector.hold(candidate)
    assert detector.offer(None, 81) is None            # no live run ends: they stay held
    assert len(detector.held) == 2 and detector.held[0] is held[1]       # the best `window` by SSIM
    assert detector.flush(81) is held[1]
    assert detector.held == [] and detector.evaluate(gmap, views, np.eye(4), 75, 0.0) is None  # |75 - 81| < 10
    # ... and a live run that ends takes the held candidates into its ranking.
    late = detector.evaluate(gmap, views, np.eye(4), 95, 0.0)
    detector.hold(late)
    live = detector.evaluate(gmap, views, shifted, 100, 0.0)
    assert detector.offer(live, 100) is None
    assert detector.offer(None, 101) is late and detector.ranked == [late, live]


def test_the_loop_server_proposes_at_the_end_a_loop_only_a_frame_tracked_afterwards_saw():
    from gs_core.config import SlamConfig
    from gs_core.pipeline import LoopServer
    rig = default_rig(64, 48)
    views = _scene(rig, np.eye(4), np.random.default_rng(3))
    gmap = _map_from(views, np.eye(4), anchor=0)
    config = SlamConfig.from_dict({"loop": {"tau_t": 60, "min_history_hits": 50, "tau_ssim": 0.0}})
    server = LoopServer(rig, config)
    away = make_transform(rotation_about_axis(Z, np.pi), np.zeros(3))
    proposed = []
    server._propose = lambda candidate, _: proposed.append(candidate) or candidate
    for index in (0, 40, 80):                       # live: facing away from the wall at 40 and 80
        assert server.observe(index, views, np.eye(4) if index == 0 else away, 0.0, gmap) is None
    server.observe_afterwards(70, views, np.eye(4), 0.0, gmap)     # skipped live, facing it
    assert proposed == [] and set(server.poses) == {0, 40, 70, 80}
    assert server.finish(gmap).frame_index == 70 and len(proposed) == 1


# --- a closed loop on a simulated turn --------------------------------------------------------
def _run_turn(degrees: float):
    from gs_core.config import SlamConfig
    from gs_core.runner import SequenceRun
    from gs_core.sources import simulated
    step = 15.0
    frames = int(round(degrees / step)) + 1
    source = simulated("room", step, None, frames, 80, 60)
    # tau_t as half a turn, as the paper's 60 frames are at 3 degrees a frame.
    config = SlamConfig.from_dict({"loop": {"tau_t": 12, "min_history_hits": 200},
                                   "mapping": {"iterations": 3, "iterations_keyframe": 5}})
    run = SequenceRun(source.rig, config)
    builder, before = run.slam.builder, []
    apply_loop = builder.apply_loop

    def keeping_the_poses_before(proposal):
        before.append(dict(builder.poses))
        return apply_loop(proposal)

    builder.apply_loop = keeping_the_poses_before
    for frame in source.frames():
        run.step(frame)
    run.slam.finish()
    return run.slam, run.truth, list(source.frames()), before


def test_a_full_turn_closes_a_loop_and_half_a_turn_does_not():
    from tests.helpers import anchor_depth_errors_m
    slam, truth, frames, before = _run_turn(370.0)
    accepted = [loop for loop in slam.loops if loop.accepted]
    assert accepted, [loop.reason for loop in slam.loops]
    loop, j = accepted[0], accepted[0].frame
    assert j >= 20 and loop.partner <= 3          # at 300+ degrees, back to the start
    assert loop.loop_edge.i == loop.partner and loop.seconds["pose_graph"] < 1.0
    assert len(loop.graph) == 1                   # the pose graph (no bundle adjustment by default)
    # The closure is the trajectory: every pose it returned, and F_j moved by its correction...
    assert len(before) == 1 and loop.poses.keys() == before[0].keys()
    for k, T in loop.poses.items():
        np.testing.assert_array_equal(slam.poses[k], T)
    moved = np.linalg.norm(slam.poses[j][:3, 3] - before[0][j][:3, 3])
    assert moved == pytest.approx(loop.correction_m, abs=1e-9) and moved > 1e-3
    # ... towards the truth (measured: 0.99 cm off before, 0.14 cm after) ...
    off = [np.linalg.norm(poses[j][:3, 3] - truth[j][:3, 3]) for poses in (before[0], slam.poses)]
    assert off[1] < 0.5 * off[0], off
    # ... and the Gaussians moved with their anchor frames: the tracking map still lies on the
    # depth each frame measured, seen from the corrected poses (measured p90 3 mm; left
    # behind by its poses, 15 mm).
    errors = anchor_depth_errors_m(slam.tracking_map, slam.rig, frames, slam.poses)
    assert np.isfinite(errors).mean() > 0.95 and np.percentile(errors, 90) < 0.005, np.percentile(errors, 90)
    half, *_ = _run_turn(180.0)
    assert half.loops == [] and half.loop_detector.pending == []


# --- closing a drifted loop -------------------------------------------------------------------
class _Caught(Exception):
    pass


@pytest.fixture(scope="module")
def at_the_loop():
    """An n2 full turn at 80x60 run up to its loop candidate (the state just before closing).
    The simulated n2 drift is all absorbed by geometric tracking at 15 degrees a frame (its
    last frame is 0.02 degrees off), so the tests inject a drift of their own."""
    from gs_core.config import SlamConfig
    from gs_core.runner import SequenceRun
    from gs_core.sources import simulated
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    source = simulated("room", 15.0, "n2", 26, 80, 60)
    config = SlamConfig.from_dict({"loop": {"tau_t": 12, "min_history_hits": 200},
                                   "mapping": {"iterations": 3, "iterations_keyframe": 5}})
    run = SequenceRun(source.rig, config)
    server = run.slam.loop_server

    def catch(candidate, gmap):
        server.caught = candidate
        raise _Caught

    server._propose = catch
    with pytest.raises(_Caught):
        for frame in source.frames():
            run.step(frame)
        run.slam.finish()
    del server._propose
    torch.set_num_threads(previous)
    return run, server.caught


def _drifted(at_the_loop, deg_per_frame: float = 0.05, **loop):
    """A copy of the state with a yaw drift about the first frame's position injected into
    every pose and, with its anchor frame, every Gaussian (as a drifting tracker leaves them)."""
    import copy
    run, candidate = copy.deepcopy(at_the_loop)
    for key, value in loop.items():
        setattr(run.config.loop, key, value)
    builder, server = run.slam.builder, run.slam.loop_server
    old = dict(builder.poses)
    p0 = old[min(old)][:3, 3]

    def drift(k):
        R = rotation_about_axis(Z, np.radians(deg_per_frame * k))
        return make_transform(R, p0 - R @ p0)

    new = {k: drift(k) @ T for k, T in old.items()}
    builder.loop_applier.update_gaussians([builder.map, builder.tracking_map], old, new)
    builder.poses.update(new)
    builder.keyframes.update_poses(new)
    server.poses.update(new)
    candidate.T_world_rig = new[candidate.frame_index]
    return run, candidate


def _close(run, candidate):
    builder, server = run.slam.builder, run.slam.loop_server
    before = dict(builder.poses)
    proposal = server.proposer.propose(candidate, server.poses, builder.tracking_map, server.edge_references)
    assert proposal.accepted, proposal.reason
    return before, builder.apply_loop(proposal)


def _yaw_deg(a: np.ndarray, b: np.ndarray) -> float:
    R = (invert(a) @ b)[:3, :3]
    return abs(float(np.degrees(np.arctan2(R[1, 0], R[0, 0]))))


@pytest.mark.parametrize("bundle_adjustment", [False, True])
def test_a_loop_closure_removes_most_of_an_injected_drift_and_keeps_the_first_pose(at_the_loop,
                                                                                    bundle_adjustment):
    run, candidate = _drifted(at_the_loop, bundle_adjustment=bundle_adjustment)
    before, result = _close(run, candidate)
    truth, after, j = run.truth, run.slam.builder.poses, candidate.frame_index
    drift_before = _yaw_deg(truth[j], before[j])
    assert drift_before > 1.0
    # Measured 1.12 -> 0.26 degrees with the rendered edge and BA; BA pulled to the (0.5 %
    # scaled) encoder poses left 0.45.
    assert _yaw_deg(truth[j], after[j]) < 0.35 * drift_before
    assert np.abs(after[0] - before[0]).max() <= 1e-9            # the gauge: through PG, BA and the last PG
    if bundle_adjustment:
        assert [g.error_before for g in result.graph][1] < 1e4  # the last pass starts where BA left off
        for key in ("relative_pose", "pose_graph", "bundle_adjustment", "pose_graph_2"):
            assert key in result.summary()["seconds"]


def test_the_bin_size_changes_the_bundle_adjustment(at_the_loop):
    adjusted = []
    for size in (1, 5):
        run, candidate = _drifted(at_the_loop, bin_size=size)
        builder = run.slam.builder
        adjusted.append(builder.loop_applier.bundle_adjust(builder.tracking_map, builder.keyframes, builder.poses,
                                                     builder.device))
    assert adjusted[0].keys() == adjusted[1].keys()
    moved = max(np.linalg.norm(adjusted[0][k][:3, 3] - adjusted[1][k][:3, 3]) for k in adjusted[0])
    assert moved > 1e-5      # one bin of five couples its neighbours; bins of one are each alone


def test_the_geometric_loop_edge_measures_the_true_relative_pose_under_an_injected_drift(at_the_loop):
    def error_deg(method):
        run, candidate = _drifted(at_the_loop, edge_method=method)
        builder, server = run.slam.builder, run.slam.loop_server
        edge = server.proposer.loop_edge(candidate, server.poses, builder.tracking_map, server.edge_references)
        true_edge = invert(run.truth[edge.i]) @ run.truth[edge.j]
        odometry_edge = invert(server.poses[edge.i]) @ server.poses[edge.j]
        assert _yaw_deg(true_edge, odometry_edge) > 1.0          # the injected drift
        return candidate.frame_index - edge.i, _yaw_deg(true_edge, edge.T_ij)

    age, geometric = error_deg("geometric")
    assert age >= 12                           # a stored frame tau_t frames older at least
    _, rendered = error_deg("render")
    # Measured at 80x60: geometric 0.03 degrees, the paper's render edge 0.31.
    assert geometric < 0.05 and geometric < 0.5 * rendered


def test_a_loop_that_agrees_with_the_odometry_is_not_closed(at_the_loop):
    import copy
    from gs_core.loop.closure import NOTHING_TO_CORRECT
    run, candidate = copy.deepcopy(at_the_loop)
    builder, server = run.slam.builder, run.slam.loop_server
    first = min(server.poses)
    exact = {k: server.poses[first] @ invert(run.truth[first]) @ run.truth[k] for k in server.poses}
    proposal = server.proposer.propose(candidate, exact, builder.tracking_map, server.edge_references)
    assert not proposal.accepted and proposal.reason == NOTHING_TO_CORRECT, proposal.reason
    run.config.loop.min_correction_sigmas = 0.0
    assert server.proposer.propose(candidate, exact, builder.tracking_map, server.edge_references).accepted


def test_the_loop_server_takes_a_closure_from_another_process_and_moves_the_frames_it_left_out():
    """gs_loop's poses after the mapper's /loop/applied: the mapper names the frames it has
    mapped; the others (tracked, not mapped yet) move as their nearest named frame did, so the
    next pose graph's odometry edges hold no step. The edge joins the server's own list."""
    from gs_core.config import SlamConfig
    from gs_core.loop import LoopClosureResult
    from gs_core.pipeline import LoopServer
    server = LoopServer(default_rig(64, 48), SlamConfig())
    step = make_transform(rotation_about_axis(np.array([0.0, 0.0, 1.0]), np.radians(3.0)), np.zeros(3))
    for i in range(6):
        server.poses[i] = np.linalg.matrix_power(step, i)
    before = {i: T.copy() for i, T in server.poses.items()}
    shift = make_transform(np.eye(3), np.array([0.003, 0.0, 0.0]))
    edge = Edge(0, 4, invert(before[0]) @ shift @ before[4], "loop")
    named = {0: before[0], 2: shift @ before[2], 4: shift @ before[4]}
    server.applied(LoopClosureResult(4, 0, True, loop_edge=edge, poses=named))
    for i in (0, 2, 4):
        np.testing.assert_allclose(server.poses[i], named[i], atol=1e-12)
    for i in (1, 3, 5):                  # 1 ties between 0 and 2: the newer moves it
        np.testing.assert_allclose(server.poses[i], shift @ before[i], atol=1e-12)
    assert server.proposer.edges == [edge]
