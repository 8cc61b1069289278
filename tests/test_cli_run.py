"""`rigsplat run` on a recorded bag, with a configuration file over the baseline."""
import json
from pathlib import Path

import pytest

from rigsplat.cli import main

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
