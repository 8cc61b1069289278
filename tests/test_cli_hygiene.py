"""The `rigsplat` command's manners: a bad argument is one line and exit code 2,
never a traceback; an output that holds anything is refused without --overwrite; a folder
that is neither a dataset nor a bag is called that; `--version`; `launch` on
$ROS_DOMAIN_ID where set, and it says how to watch the run."""
from __future__ import annotations

from pathlib import Path

import pytest

import rigsplat.launch
from rigsplat.cli import main

BAG = Path(__file__).resolve().parents[1] / "bags" / "sample_room3_160x120"


def run_cli(argv: list[str], capsys) -> tuple[int, str, str]:
    """main's exit code (returned, or from the SystemExit argparse ends with), stdout, stderr."""
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def refused(argv: list[str], capsys, *words: str) -> str:
    code, _, err = run_cli(argv, capsys)
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert " error: " in err
    for word in words:
        assert word in err, err
    return err


# "OUT": a folder that does not exist (and must not, after the refusal).
BAD_ARGUMENTS = [
    (["sim", "--frames", "0", "--out", "OUT"], ["rigsplat sim: error:", "--frames"]),
    (["sim", "--frames", "many", "--out", "OUT"], ["--frames", "'many'"]),
    (["sim", "--size", "0x240", "--out", "OUT"], ["--size", "positive"]),
    (["sim", "--size", "-320x240", "--out", "OUT"], ["--size"]),
    (["sim", "--seed", "-1", "--out", "OUT"], ["--seed"]),
    (["launch", "--sim", "--size", "abc", "--out", "OUT"], ["rigsplat launch: error:", "--size", "'abc'"]),
    (["launch", "--sim", "--size", "320x0", "--out", "OUT"], ["--size", "positive"]),
    (["launch", "--sim", "--frames", "-1", "--out", "OUT"], ["--frames", ">= 0"]),
    (["launch", "--sim", "--deg", "0", "--out", "OUT"], ["rigsplat launch: error:", "deg"]),
    (["launch", "--sim", "--noise", "n3", "--out", "OUT"], ["--noise", "'n3'"]),
    (["launch", "--sim", "--domain-id", "300", "--out", "OUT"], ["--domain-id", "<= 232"]),
    (["launch", "--sim", "--stop-grace", "-5", "--out", "OUT"], ["--stop-grace"]),
    (["launch", "--sim", "--config", "/no/such/config.yaml", "--out", "OUT"], ["--config", "no such file"]),
    (["launch", "--out", "OUT"], ["exactly one source"]),
    (["launch", "--live", "--transport", "udp", "--out", "OUT"], ["--transport udp is the loopback profile"]),
    (["run", str(BAG), "--frames", "-2", "--out", "OUT"], ["--frames"]),
    (["bag", "play", str(BAG), "--rate", "-1"], ["--rate"]),
    (["bag", "play", str(BAG), "--ack-timeout", "0"], ["--ack-timeout", "> 0"]),
    (["bag", "record", "/rig/frame", "-o", "x", "--duration", "-1"], ["--duration"]),
    (["eval", "d", "t", "m", "--stride", "0", "--out", "OUT"], ["--stride"]),
    (["import-tum", "t", "--depth-scale", "0", "--out", "OUT"], ["--depth-scale"]),
]


@pytest.mark.parametrize("argv, words", BAD_ARGUMENTS,
                         ids=[" ".join(Path(arg).name for arg in argv) for argv, _ in BAD_ARGUMENTS])
def test_a_bad_argument_is_one_line_and_exit_code_2(tmp_path, capsys, argv, words):
    refused([str(tmp_path / "out") if arg == "OUT" else arg for arg in argv], capsys, *words)
    assert not (tmp_path / "out").exists()


def test_a_folder_that_is_neither_a_dataset_nor_a_bag_is_called_that(tmp_path, capsys):
    folder = tmp_path / "holiday_photos"
    folder.mkdir()
    (folder / "IMG_0001.jpg").write_bytes(b"\xff\xd8")
    for argv in (["run", str(folder), "--out", str(tmp_path / "out")],
                 ["bag", "convert", str(folder), str(tmp_path / "bag")]):
        refused(argv, capsys, f"{folder}: neither a dataset (no rig.yaml) nor a rosbag2 bag")
    refused(["launch", "--bag", str(folder), "--out", str(tmp_path / "out")], capsys,
            f"{folder}: not a rosbag2 bag")
    refused(["run", str(tmp_path / "nothing"), "--out", str(tmp_path / "out")], capsys, "no such file or folder")


def test_sim_into_a_folder_with_files_is_refused_unless_overwrite(tmp_path, capsys):
    out = tmp_path / "seq"
    out.mkdir()
    (out / "left_over.txt").write_text("an older run")
    argv = ["sim", "--frames", "1", "--size", "32x24", "--out", str(out)]
    refused(argv, capsys, str(out), "not empty", "--overwrite")
    assert (out / "left_over.txt").exists()
    code, _, err = run_cli(argv + ["--overwrite"], capsys)
    assert code == 0, err
    assert not (out / "left_over.txt").exists() and (out / "rig.yaml").exists()
    code, _, err = run_cli(["sim", "--frames", "1", "--size", "32x24", "--out", str(tmp_path / "empty")], capsys)
    assert code == 0, err                                          # a new or empty folder needs nothing


def test_every_command_with_an_output_refuses_one_that_holds_anything(tmp_path, capsys):
    full = tmp_path / "full"
    full.mkdir()
    (full / "old").write_text("")
    for argv in (["run", str(BAG), "--out", str(full)],
                 ["launch", "--bag", str(BAG), "--out", str(full)],
                 ["launch", "--sim", "--frames", "2", "--size", "32x24", "--out", str(full)],
                 ["bag", "convert", str(BAG), str(full)],
                 ["import-tum", str(tmp_path), "--out", str(full)]):
        refused(argv, capsys, "--overwrite")
        assert (full / "old").exists()


def test_overwrite_never_removes_the_current_folder_or_one_above_it(tmp_path, capsys, monkeypatch):
    inner = tmp_path / "work"
    inner.mkdir()
    monkeypatch.chdir(inner)
    refused(["sim", "--frames", "1", "--size", "32x24", "--out", str(tmp_path), "--overwrite"], capsys,
            "not removing it")
    assert inner.exists()


def test_overwrite_never_removes_an_input(tmp_path, capsys):
    import shutil
    bag = tmp_path / "recordings" / "turn"
    shutil.copytree(BAG, bag)
    calibration = tmp_path / "rig.yaml"
    code, _, err = run_cli(["bag", "convert", str(bag), "--out", str(tmp_path / "dataset")], capsys)
    assert code == 0, err
    (tmp_path / "dataset" / "rig.yaml").rename(calibration)
    for argv in (["bag", "convert", str(bag), "--out", str(bag), "--overwrite"],           # the input itself
                 ["bag", "convert", str(bag), "--out", str(bag.parent), "--overwrite"],    # the folder holding it
                 ["bag", "convert", str(bag), "--out", str(bag / "metadata.yaml"), "--overwrite"],   # inside it
                 ["run", str(bag), "--out", str(tmp_path), "--overwrite"],
                 ["launch", "--bag", str(bag), "--out", str(bag.parent), "--overwrite"]):
        refused(argv, capsys, "lies inside the input", "not removing it")
        assert sorted(p.name for p in bag.iterdir()) == sorted(p.name for p in BAG.iterdir())
    # an input named by an option: the calibration
    (tmp_path / "calibrations").mkdir()
    moved = tmp_path / "calibrations" / "rig.yaml"
    calibration.rename(moved)
    refused(["bag", "convert", str(bag), "--calibration", str(moved), "--out", str(moved.parent), "--overwrite"],
            capsys, str(moved), "lies inside the input")
    assert moved.exists()


def test_version(capsys):
    from importlib.metadata import version
    code, out, _ = run_cli(["--version"], capsys)
    assert code == 0 and out.strip() == f"rigsplat {version('rigsplat')}"


@pytest.fixture
def launched(monkeypatch):
    """`rigsplat launch` up to the launcher: the keyword arguments it was called with."""
    calls = []

    def fake_launch(parameters, out, **kwargs):
        calls.append(kwargs)
        raise rigsplat.launch.LaunchError("stopped by the test")
    monkeypatch.setattr(rigsplat.launch, "launch", fake_launch)
    return calls


def test_launch_runs_on_ros_domain_id_where_it_is_set(tmp_path, capsys, monkeypatch, launched):
    argv = ["launch", "--sim", "--frames", "2", "--size", "32x24", "--out", str(tmp_path / "out")]
    monkeypatch.setenv("ROS_DOMAIN_ID", "42")
    assert run_cli(argv, capsys)[0] == 2
    assert run_cli(argv + ["--domain-id", "7"], capsys)[0] == 2
    monkeypatch.delenv("ROS_DOMAIN_ID")
    assert run_cli(argv, capsys)[0] == 2
    assert [call["domain_id"] for call in launched] == [42, 7, None]          # None: a private one
    monkeypatch.setenv("ROS_DOMAIN_ID", "abc")
    refused(argv, capsys, "--domain-id", "'abc'")


def test_launch_lifecycle_asks_the_launcher_for_lifecycle_nodes(tmp_path, capsys, launched):
    argv = ["launch", "--sim", "--frames", "2", "--size", "32x24", "--out", str(tmp_path / "out")]
    assert run_cli(argv, capsys)[0] == 2
    assert run_cli(argv + ["--lifecycle"], capsys)[0] == 2
    assert [call["lifecycle"] for call in launched] == [False, True]


def test_launch_says_which_domain_and_how_to_watch_it_before_it_starts_a_node(tmp_path, capsys, monkeypatch):
    class Stop(Exception):
        pass

    def stop_here(*_):
        raise Stop
    # exposure_notice comes next; everything that starts a process comes after it.
    monkeypatch.setattr(rigsplat.launch, "exposure_notice", stop_here)
    with pytest.raises(Stop):
        rigsplat.launch.launch({"source": "sim"}, tmp_path, domain_id=37)
    err = capsys.readouterr().err
    assert "ROS_DOMAIN_ID 37" in err and "ROS_DOMAIN_ID=37 " in err and "fastdds_profile.xml" in err
    assert "RViz" in err and "Foxglove" in err


def test_bad_files_given_to_a_command_are_one_line_each(tmp_path, capsys):
    deep, binary = tmp_path / "deep.yaml", tmp_path / "binary.yaml"
    deep.write_text("a: " + "[" * 50000)
    binary.write_bytes(b"a: \xff\xfe\xfa")
    for option, words in (("--config", "configuration"), ("--topics", "topic map")):
        refused(["run", str(BAG), "--out", str(tmp_path / "out"), option, str(deep)], capsys, "nested too deeply",
                words)
        refused(["run", str(BAG), "--out", str(tmp_path / "out"), option, str(binary)], capsys, "codec", words)
    # an image topic of another type (here the calibration's String)
    topics = tmp_path / "topics.yaml"
    topics.write_text("camera_names: [up, mid, down]\n"
                      "color_topics: [/rig/calibration, /rig/mid/color/image_raw, /rig/down/color/image_raw]\n"
                      "depth_topics: [/rig/up/depth/image_rect_raw, /rig/mid/depth/image_rect_raw, "
                      "/rig/down/depth/image_rect_raw]\n"
                      "info_topics: [/rig/up/color/camera_info, /rig/mid/color/camera_info, "
                      "/rig/down/color/camera_info]\n"
                      "motor_topic: /rig/motor/joint_states\n")
    refused(["run", str(BAG), "--out", str(tmp_path / "out"), "--topics", str(topics)], capsys,
            "/rig/calibration is std_msgs/msg/String, not sensor_msgs/msg/Image")
    assert not (tmp_path / "out").exists()


def test_the_summary_line_shows_psnr_to_two_decimals_and_says_when_none_was_scored():
    from rigsplat.cli import _psnr_summary
    line = _psnr_summary({"keyframe": {"psnr_db": 33.93759934107462}, "non_keyframe": {"psnr_db": None}})
    assert line == "PSNR: keyframes 33.94 dB, other views none scored"
