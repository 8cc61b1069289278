"""`rigsplat run` end to end on a tiny simulated sequence: the files a user gets."""
import json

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
