"""The node suite over DDS, separate processes on this session's domain: a lockstep replay
of the sample bag through rig_driver, gs_tracker, gs_mapper and gs_loop."""
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from gs_core.config import SlamConfig
from gs_core.dataset import read_trajectory
from gs_core.gaussian_map import GaussianMap
from gs_core.runner import run_sequence
from gs_core.sources import from_path
from gs_core.trajectory import ate
from rigsplat.launch import launch
from tests.test_cli_run import BAG

FAST = {"threads": 1, "mapping": {"iterations": 2, "iterations_keyframe": 4},
        "tracking": {"iterations": [10, 6], "scales": [0.5, 1.0]}}


def _mid_ate_cm(source, trajectory_path) -> float:
    stamps, poses = read_trajectory(trajectory_path)
    truth = {round(f.timestamp, 6): f.T_world_rig_gt for f in source.frames()}
    mid = source.rig.camera("mid").T_base_cam
    gt = np.stack([truth[round(t, 6)] @ mid for t in stamps])
    return 100 * ate(gt, poses @ mid, align=False).summary()["rmse_m"]


@pytest.fixture(scope="module")
def suite_run(tmp_path_factory, ros_domain_id):
    root = tmp_path_factory.mktemp("suite")
    config = root / "fast.yaml"
    config.write_text(json.dumps(FAST))        # JSON is YAML
    listener = subprocess.Popen([sys.executable, str(Path(__file__).with_name("other_stack.py")),
                                 str(root / "other_stack.json")], stdout=subprocess.PIPE, text=True)
    assert listener.stdout.readline().strip() == "listening"
    try:
        result = launch({"source": "bag", "path": str(BAG)}, root / "dds", lockstep=True, config=str(config),
                        expected_frames=40, progress=False, timeout_s=900, domain_id=ros_domain_id)
    finally:
        time.sleep(1.0)
        listener.send_signal(signal.SIGINT)
        listener.wait(timeout=30)
    offline = run_sequence(from_path(BAG), root / "offline", SlamConfig.from_dict(FAST), progress=False)
    return root, result, offline


def test_a_lockstep_replay_through_the_suite_tracks_like_the_offline_run(suite_run):
    root, result, offline = suite_run
    assert result["frames_acknowledged"] == 40
    assert all(code == 0 for code in result["exit_codes"].values()), result["exit_codes"]
    source = from_path(BAG)
    over_dds = _mid_ate_cm(source, root / "dds" / "trajectory.txt")
    offline_cm = 100 * offline["trajectory"]["mid_unaligned"]["rmse_m"]
    assert over_dds <= 1.2 * offline_cm + 1e-3, (over_dds, offline_cm)


def test_the_trackers_replica_equals_the_mappers_map(suite_run):
    root, _, _ = suite_run
    replica = GaussianMap.load_ply(root / "dds" / "tracker_replica.ply")
    owner = GaussianMap.load_ply(root / "dds" / "tracking_map.ply")
    assert len(replica) == len(owner) > 1000
    for name in ("means", "log_scales", "colors", "opacity_logits"):
        np.testing.assert_allclose(getattr(replica, name).detach().numpy(), getattr(owner, name).detach().numpy(),
                                   atol=1e-6)
    np.testing.assert_array_equal(replica.anchor_frame.numpy(), owner.anchor_frame.numpy())


def test_another_stack_gets_tf_odometry_path_and_the_map_cloud_with_standard_types(suite_run):
    root, _, _ = suite_run
    seen = json.loads((root / "other_stack.json").read_text())
    assert all(seen["seen"][key] > 0 for key in ("tf", "tf_static", "odometry", "path", "pose", "cloud")), seen["seen"]
    assert seen["path_poses"] == 40
    assert seen["cloud_fields"][:4] == ["x", "y", "z", "rgb"] and seen["cloud_points"] > 1000
    # map -> odom -> rig_base -> cam_mid from /tf and /tf_static is the last pose times the extrinsic.
    expected = np.array(seen["pose"]) @ np.array(seen["rig_base_to_cam_mid"])
    np.testing.assert_allclose(np.array(seen["map_to_cam_mid"]), expected, atol=1e-6)
