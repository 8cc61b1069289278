"""A hostile peer on the run's domain, without the run's key: its calibration (latched before
the launch) and its acknowledgements (of every frame at once, and of frames far ahead) are
refused by every node and by the launcher, and the lockstep run is the offline run."""
import json
import sys

import numpy as np
import pytest

from gs_core.config import SlamConfig
from gs_core.runner import run_sequence
from gs_conversions.sources import from_path
from rigsplat.launch import launch
from tests.helpers import FAST_SLAM
from tests.ros_processes import REPO, Process
from tests.test_cli_run import BAG

FRAMES = 40


@pytest.fixture(scope="module")
def rogue_run(tmp_path_factory, ros_domain_id):
    root = tmp_path_factory.mktemp("rogue")
    config = root / "fast.yaml"
    config.write_text(json.dumps(FAST_SLAM))        # JSON is YAML
    rogue = Process("rogue", [sys.executable, str(REPO / "tests" / "rogue_peer.py"), "--bag", str(BAG),
                              "--out", str(root / "rogue.json")], root)
    try:
        assert rogue.wait_for_log("rogue ready", 60), rogue.log()
        result = launch({"source": "bag", "path": str(BAG)}, root / "dds", lockstep=True, config=str(config),
                        expected_frames=FRAMES, progress=False, timeout_s=900, domain_id=ros_domain_id)
    finally:
        rogue.stop()
    run_sequence(from_path(BAG), root / "offline", SlamConfig.from_dict(FAST_SLAM), progress=False)
    return root, result, json.loads((root / "rogue.json").read_text())


def test_a_peers_acknowledgements_count_for_nothing_and_every_frame_is_mapped(rogue_run):
    root, result, rogue = rogue_run
    assert rogue["frames_acknowledged"] > 0                          # it was there, acking
    assert all(code == 0 for code in result["exit_codes"].values()), result["exit_codes"]
    assert result["frames_acknowledged"] == FRAMES                   # not FRAMES + the peer's
    assert result["unauthenticated"] >= rogue["frames_acknowledged"], result["unauthenticated"]
    mapper, tracker = result["counts"]["gs_mapper"], result["counts"]["gs_tracker"]
    assert mapper["frames_mapped"] == FRAMES, mapper
    assert tracker["dropped_unauthenticated"] >= rogue["frames_acknowledged"], tracker


def test_a_rival_calibration_latched_before_the_run_is_refused_by_every_slam_node(rogue_run):
    root, result, _ = rogue_run
    for name in ("gs_tracker", "gs_mapper", "gs_loop"):
        assert result["counts"][name]["dropped_unauthenticated"] >= 1, (name, result["counts"][name])
        assert result["counts"][name].get("dropped_calibration_changed", 0) == 0, result["counts"][name]
    # The run used rig_driver's calibration and was paced by the mapper alone: the lockstep
    # replay is the offline run (with the rival's up camera it was 2.26 cm off).
    over_dds = np.loadtxt(root / "dds" / "trajectory.txt", comments="#")[:, 1:]
    alone = np.loadtxt(root / "offline" / "trajectory.txt", comments="#")[:, 1:]
    assert over_dds.shape == alone.shape == (FRAMES, 7)
    np.testing.assert_allclose(over_dds, alone, rtol=0, atol=1e-6)
