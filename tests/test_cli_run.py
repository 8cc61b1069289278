"""`rigsplat run` on a recorded bag, with a configuration file over the baseline."""
import json
from pathlib import Path

import pytest

from gs_core.rig import default_rig
from rigsplat.cli import main
from tests.helpers import FAST_SLAM

BAG = Path(__file__).resolve().parents[1] / "bags" / "sample_room3_160x120"
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_run_on_a_bag_with_a_config_file_over_the_baseline(tmp_path, capsys):
    config = tmp_path / "small.yaml"
    config.write_text("mapping:\n  iterations: 2\n  iterations_keyframe: 2\ntracking:\n"
                      "  iterations: [4]\n  scales: [0.5]\n")
    out = tmp_path / "run"
    assert main(["run", str(BAG), "--out", str(out), "--frames", "6", "--baseline", "--config", str(config)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frames_processed"] == 6
    assert metrics["config"]["mapping"]["cameras"] == ["mid"]           # the baseline survives the file
    assert metrics["config"]["mapping"]["iterations"] == 2               # ... and the file applies
    assert metrics["trajectory"]["mid_unaligned"]["poses"] == 6          # the bag carries ground truth
    assert "frames 6" in capsys.readouterr().out


def test_launch_takes_exactly_one_source_and_live_takes_the_extrinsics_from_tf_static_without_a_calibration(
        tmp_path):
    from rigsplat.cli import _launch_source, build_parser
    with pytest.raises(SystemExit, match="exactly one source"):
        main(["launch", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="exactly one source"):
        main(["launch", "--bag", str(BAG), "--sim", "--out", str(tmp_path)])
    # live: rig_driver reads the drivers' /tf_static where no calibration is given
    # (tests/test_live_inputs.py), so the launch hands it none
    source, parameters = _launch_source(build_parser().parse_args(["launch", "--live", "--out", str(tmp_path)]))
    assert source is None and parameters == {"source": "live"}
    default_rig(64, 48).save(tmp_path / "rig.yaml")
    _, parameters = _launch_source(build_parser().parse_args(["launch", "--live", "--calibration",
                                                              str(tmp_path / "rig.yaml"), "--out", str(tmp_path)]))
    assert parameters == {"source": "live", "calibration": str((tmp_path / "rig.yaml").resolve())}


def test_launch_on_a_simulated_sequence_runs_the_suite_and_evaluates_it(tmp_path, ros_domain_id):
    out = tmp_path / "sim"
    config = tmp_path / "fast.yaml"
    config.write_text(json.dumps(FAST_SLAM))
    assert main(["launch", "--sim", "--frames", "6", "--size", "80x60", "--lockstep", "--config", str(config),
                 "--domain-id", str(ros_domain_id), "--out", str(out)]) == 0
    result = json.loads((out / "launch.json").read_text())
    assert result["frames_acknowledged"] == 6 and result["ate_cm_mid_first_pose_known"] < 1.0, result
    assert (out / "metrics.json").exists() and (out / "map.ply").exists()
