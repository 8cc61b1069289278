"""`rigsplat run` end to end on a tiny simulated sequence: the files a user gets."""
import json

import numpy as np
import pytest

from gs_core.config import SlamConfig
from gs_core.dataset import read_trajectory
from gs_core.runner import run_sequence
from gs_core.sources import simulated

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_run_writes_trajectories_map_metrics_and_report(tmp_path):
    config = SlamConfig()
    config.tracking.iterations, config.tracking.scales = [3], [0.5]
    config.mapping.iterations = config.mapping.iterations_keyframe = 2
    source = simulated("room", 3.0, None, 12, 64, 48, 0)
    metrics = run_sequence(source, tmp_path, config, progress=False, eval_stride=3)
    stamps, poses = read_trajectory(tmp_path / "trajectory.txt")
    assert len(stamps) == 12 and poses.shape == (12, 4, 4)
    for cam in ("up", "mid", "down"):
        assert len(read_trajectory(tmp_path / f"trajectory_{cam}.txt")[0]) == 12
    assert (tmp_path / "keyframes.txt").read_text().split() == ["0", "5", "10"]
    assert (tmp_path / "map.ply").stat().st_size > 1000
    written = json.loads((tmp_path / "metrics.json").read_text())
    assert written["frames_processed"] == 12
    assert written["views"]["summary"]["keyframe"]["views"] > 0
    assert written["views"]["summary"]["non_keyframe"]["views"] > 0
    assert written["trajectory"]["mid_unaligned"]["poses"] == 12
    assert len(written["timing"]["per_frame_s"]) == 12
    for name in ("trajectory_xy", "translation_error", "color_views", "depth_error"):
        assert (tmp_path / "report" / f"{name}.png").stat().st_size > 1000
    assert metrics["gaussians"] == written["gaussians"] > 0


def test_a_short_sequence_tracks_without_the_motor_prior(tmp_path):
    """Constant velocity instead of the encoder: tracking must find every turn itself. A tracker
    that never moves the pose would leave the rig where it started, over 3 cm off on average;
    measured at 160x120 (a pixel is about 1.4 cm at 2 m): 1.09 cm."""
    config = SlamConfig()
    config.tracking.use_motor_prior = False
    config.tracking.iterations = [30, 20, 10]    # the first step starts from standing still
    config.loop.enabled = False
    config.mapping.iterations, config.mapping.iterations_keyframe = 4, 8
    source = simulated("room", 2.0, None, 20, 160, 120, 0)
    metrics = run_sequence(source, tmp_path, config, progress=False)
    ate_cm = 100 * metrics["trajectory"]["mid_unaligned"]["rmse_m"]
    truth = [frame.T_world_rig_gt for frame in source.frames()]
    mid = source.rig.camera("mid").T_base_cam
    standing_still_cm = 100 * np.sqrt(np.mean([np.sum(((truth[0] @ mid)[:3, 3] - (T @ mid)[:3, 3]) ** 2)
                                               for T in truth]))
    assert standing_still_cm > 3.0
    assert ate_cm < 1.5, ate_cm
