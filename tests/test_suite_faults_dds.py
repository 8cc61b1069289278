"""The node suite over DDS when things go wrong: nodes killed mid-run, replay faster than
the machine can track, malformed messages; and a loop closed through the nodes."""
import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest

from gs_core.config import SlamConfig
from gs_core.dataset import read_trajectory
from gs_core.gaussian_map import GaussianMap
from gs_core.runner import camera_ate_cm, camera_errors_cm, run_sequence
from gs_core.sources import simulated
from gs_conversions.bag_repair import reindex
from gs_conversions.sources import from_path
from rigsplat.launch import LaunchError, launch
from tests.helpers import FAST_SLAM, anchor_depth_errors_m, assert_same_map
from tests.test_cli_run import BAG

FRAMES = 40


def _config(root: Path, settings: dict) -> str:
    path = root / "slam.yaml"
    path.write_text(json.dumps(settings))        # JSON is YAML
    return str(path)


# --- nodes killed mid-run ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def killed_run(tmp_path_factory, ros_domain_id):
    """gs_mapper killed (SIGKILL) after 12 mapped frames, gs_loop after 24; the launcher
    restarts both, the mapper from the state it saves after every frame."""
    root = tmp_path_factory.mktemp("killed")
    kills = {"gs_mapper": 12, "gs_loop": 24}
    killed = []

    def kill_on_schedule(acked: int, processes: dict) -> None:
        for name, after in kills.items():
            if acked >= after and name not in killed:
                os.kill(processes[name].pid, signal.SIGKILL)
                killed.append(name)

    result = launch({"source": "bag", "path": str(BAG)}, root / "dds", lockstep=True,
                    config=_config(root, FAST_SLAM), expected_frames=FRAMES, progress=False, timeout_s=900,
                    domain_id=ros_domain_id, on_progress=kill_on_schedule,
                    node_parameters={"gs_mapper": {"autosave_every": 1}, "gs_tracker": {"lockstep_timeout_s": 5.0}})
    return root, result, killed


def test_a_killed_mapper_is_restarted_and_resumes_its_map(killed_run):
    root, result, killed = killed_run
    assert killed == ["gs_mapper", "gs_loop"]
    assert result["restarts"]["gs_mapper"] == 1
    assert all(code == 0 for code in result["exit_codes"].values()), result["exit_codes"]
    mapper = result["counts"]["gs_mapper"]          # of the restarted process
    assert mapper["states_loaded"] == 1
    stamps, _ = read_trajectory(root / "dds" / "trajectory.txt")
    assert len(stamps) == FRAMES                      # no frame lost from the trajectory
    # The restarted mapper went on with the saved map, not from an empty one (a fresh mapper
    # would anchor all its Gaussians at frame 12 or later), and tracks as well as without the kill.
    final = GaussianMap.load_ply(root / "dds" / "map.ply")
    assert int(final.anchor_frame.min()) == 0 and mapper["frames_mapped"] <= FRAMES - 12
    offline = run_sequence(from_path(BAG), root / "offline", SlamConfig.from_dict(FAST_SLAM), progress=False)
    over_dds = camera_ate_cm(from_path(BAG), root / "dds" / "trajectory.txt", "mid")
    assert over_dds <= 1.5 * 100 * offline["trajectory"]["mid_unaligned"]["rmse_m"] + 1e-3


def test_a_restarted_loop_server_catches_up_with_a_snapshot_and_its_replica_ends_equal(killed_run):
    root, result, _ = killed_run
    assert result["restarts"]["gs_loop"] == 1
    loop = result["counts"]["gs_loop"]             # of the restarted process
    # A new replica takes only a snapshot or a delta from version 0: it asks for one at its
    # first update (or gets the one another replica asked for).
    assert loop["map_snapshots"] >= 1 and loop["frames_observed"] > 0, loop
    for replica in ("loop_replica.ply", "tracker_replica.ply"):
        assert_same_map(root / "dds" / replica, root / "dds" / "tracking_map.ply")


# --- real-time replay -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def realtime_run(tmp_path_factory, ros_domain_id):
    """The sample bag (30 frames a second) in real time: far faster than tracking, so the
    tracker must skip frames live; the mapper is killed after 10 frames and restarted."""
    root = tmp_path_factory.mktemp("realtime")
    killed = []

    def kill_mapper(acked: int, processes: dict) -> None:
        # while frames are still unacknowledged (a kill after the last ack would leave nothing to resend)
        if 10 <= acked <= FRAMES - 10 and not killed:
            os.kill(processes["gs_mapper"].pid, signal.SIGKILL)
            killed.append(acked)

    result = launch({"source": "bag", "path": str(BAG), "rate": 1.0}, root / "dds", lockstep=False,
                    config=_config(root, FAST_SLAM), progress=False, timeout_s=900, domain_id=ros_domain_id,
                    on_progress=kill_mapper, node_parameters={"gs_mapper": {"autosave_every": 1}})
    return root, result, killed


def test_real_time_replay_skips_frames_live_and_tracks_them_afterwards(realtime_run):
    root, result, _ = realtime_run
    assert all(code == 0 for code in result["exit_codes"].values()), result["exit_codes"]
    tracker = result["counts"]["gs_tracker"]
    assert tracker["frames_received"] == FRAMES, tracker
    # 30 frames a second cannot be tracked live: some were tracked only afterwards, each once
    assert tracker["frames_tracked_afterwards"] > 0 and tracker["frames_tracked_live"] < FRAMES, tracker
    assert tracker["frames_tracked"] == FRAMES, tracker
    live = json.loads((root / "dds" / "live.json").read_text())
    assert live["frames_tracked_live"] == tracker["frames_tracked_live"] and live["latency_median_s"] > 0
    # no pose published live was far off (the frames between live ones are 0.1-1 degree apart
    # at 30 Hz, the encoder exact on this clean bag)
    errors = camera_errors_cm(from_path(BAG), root / "dds" / "trajectory_live.txt", "mid")
    assert len(errors) == tracker["frames_tracked_live"] and errors.max() < 1.0, errors


def test_real_time_replay_loses_no_received_frame_to_a_killed_mapper(realtime_run):
    root, result, killed = realtime_run
    assert killed and result["restarts"]["gs_mapper"] == 1, result["restarts"]
    # the restarted mapper resumed from its state and was sent what it had not acknowledged
    assert result["counts"]["gs_tracker"]["frames_resent"] > 0, result["counts"]["gs_tracker"]
    stamps, _ = read_trajectory(root / "dds" / "trajectory.txt")
    assert len(stamps) == FRAMES                      # every frame is in the final trajectory
    # The resumed map is the one the dead mapper had, and it keeps the poses the tracker gave
    # it: no frame far off, and the whole trajectory no worse than the poses published live
    # (every other frame was tracked afterwards from those). How good the live poses are
    # depends on the live timing, not on the kill: a live frame 15 frames after the last one
    # was tracked 0.55 cm off (health: degraded), and every frame after it inherited that
    # (final 0.458 cm, live 0.49); with 6 of 40 live the final trajectory gave 0.08 cm.
    over_dds = camera_ate_cm(from_path(BAG), root / "dds" / "trajectory.txt", "mid")
    live_poses = camera_ate_cm(from_path(BAG), root / "dds" / "trajectory_live.txt", "mid")
    errors = camera_errors_cm(from_path(BAG), root / "dds" / "trajectory.txt", "mid")
    assert errors.max() < 1.0, errors
    assert over_dds <= 1.25 * live_poses + 0.02, (over_dds, live_poses)
    print(f"killed mapper: final ATE {over_dds:.3f} cm, live poses {live_poses:.3f} cm")
    # and every received frame is on disk, readable as a sequence
    spooled = from_path(root / "dds" / "received")
    assert [f.index for f in spooled.frames()] == list(range(FRAMES))


# --- a loop closed through the nodes ----------------------------------------------------------
@pytest.fixture(scope="module")
def loop_run(tmp_path_factory, ros_domain_id):
    """A simulated 375-degree turn at 15 degrees a frame (80x60), tau_t half a turn. The loop
    edge is the paper's rendered one and every loop is closed: on this clean turn geometric
    tracking leaves nothing for a geometric edge to correct (the loop would rightly not be
    closed), and what is tested here is that a correction travels through the nodes."""
    root = tmp_path_factory.mktemp("loop")
    config = _config(root, {"loop": {"tau_t": 12, "min_history_hits": 200, "edge_method": "render",
                                     "min_correction_sigmas": 0.0},
                            "mapping": {"iterations": 3, "iterations_keyframe": 5}})
    source = {"source": "sim", "sim_deg": 15.0, "sim_frames": 26, "sim_width": 80, "sim_height": 60}
    result = launch(source, root / "dds", lockstep=True, config=config, expected_frames=26, progress=False,
                    timeout_s=900, domain_id=ros_domain_id)
    return root, result


def test_a_full_turn_closes_a_loop_over_dds_and_the_mappers_gaussians_move(loop_run):
    root, result = loop_run
    assert all(code == 0 for code in result["exit_codes"].values()), result["exit_codes"]
    assert result["loops_applied"], (result["final_optimisation"], result["counts"]["gs_loop"])
    loop = result["loops_applied"][0]
    assert loop["frame_j"] >= 20 and loop["frame_i"] <= 3, loop        # 300+ degrees back to the start
    assert loop["correction_m"] > 1e-3 and result["counts"]["gs_mapper"]["loops_applied"] >= 1, loop
    # The mapper's Gaussians moved with the corrected poses: its tracking map still lies on the
    # depth each frame measured, seen from the final trajectory. A map left behind by its poses
    # is off by the correction (the same run offline: 90th percentile 3 mm; 15 mm with the
    # Gaussian updating switched off).
    source = simulated("room", 15.0, None, 26, 80, 60)
    frames = list(source.frames())
    stamps, poses = read_trajectory(root / "dds" / "trajectory.txt")
    frame_stamps = np.array([frame.timestamp for frame in frames])      # 1/30 s apart
    nearest = [int(np.abs(frame_stamps - t).argmin()) for t in stamps]
    assert all(abs(frame_stamps[k] - t) < 1e-3 for k, t in zip(nearest, stamps))
    final = {frames[k].index: T for k, T in zip(nearest, poses)}
    errors = anchor_depth_errors_m(GaussianMap.load_ply(root / "dds" / "tracking_map.ply"), source.rig, frames, final)
    assert np.isfinite(errors).mean() > 0.95 and np.percentile(errors, 90) < 0.005, np.percentile(errors, 90)
    assert result["counts"]["gs_tracker"]["loops_applied"] >= 1        # re-based its pose
    assert_same_map(root / "dds" / "tracker_replica.ply", root / "dds" / "tracking_map.ply", min_gaussians=100)


def test_a_killed_tracker_ends_the_run_and_every_frame_it_received_is_on_disk(tmp_path, ros_domain_id):
    """The tracker is not restarted (its pose would start again from nothing); what it had
    received is in its spool, which the launcher names, and `rigsplat run` takes once indexed."""
    killed = []

    def kill_tracker(acked: int, processes: dict) -> None:
        if acked >= 5 and not killed:
            os.kill(processes["gs_tracker"].pid, signal.SIGKILL)
            killed.append(acked)

    with pytest.raises(LaunchError, match="gs_tracker exited .*rigsplat bag reindex") as raised:
        launch({"source": "bag", "path": str(BAG), "rate": 0.5}, tmp_path / "dds", lockstep=False,
               config=_config(tmp_path, FAST_SLAM), progress=False, timeout_s=600, domain_id=ros_domain_id,
               on_progress=kill_tracker)
    assert killed, str(raised.value)
    spool = tmp_path / "dds" / "received"
    reindex(spool)
    indices = [f.index for f in from_path(spool).frames()]
    # every frame the mapper acknowledged passed through the tracker, so it was spooled first
    assert indices == list(range(len(indices))) and len(indices) >= killed[0], (indices, killed)
