"""The launcher when nodes fail or take long to stop: a node still writing is not SIGKILLed
after a fixed time, a node is not restarted into the same failure, a run that cannot go on
ends with the node and its log named; and a live launch closes gs_mapper's reset/load."""
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from rigsplat import launch as launch_module
from rigsplat.cli import main
from rigsplat.launch import (LIVE_CLOSED_SERVICES, LaunchError, file_signature, launch, live_service_parameters,
                             node_command, stop_processes)
from tests.helpers import FAST_SLAM
from tests.test_cli_run import BAG

# A child that ignores SIGINT and needs `seconds` to stop, writing a line to its log every
# `every` seconds meanwhile (every 0: silent): a mapper saving a large map, or a hung one.
# It dumps its stacks on the launcher's request, as a node does.
SLOW_STOPPER = """
import signal, sys, time
from gs_node.teardown import dump_stacks_on_signal
dump_stacks_on_signal()
signal.signal(signal.SIGINT, lambda *_: None)
print("ready", flush=True)
seconds, every = float(sys.argv[1]), float(sys.argv[2])
end = time.monotonic() + seconds
while time.monotonic() < end:
    time.sleep(every or 0.1)
    if every:
        print("saving...", flush=True)
"""


def _slow_stopper(tmp_path, name, seconds, every):
    log = open(tmp_path / f"{name}.log", "w")
    process = subprocess.Popen([sys.executable, "-c", SLOW_STOPPER, str(seconds), str(every)], stdout=log,
                               stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 20
    while "ready" not in (tmp_path / f"{name}.log").read_text() and time.monotonic() < deadline:
        time.sleep(0.05)
    return process


def test_a_node_still_writing_when_asked_to_stop_is_not_killed(tmp_path):
    writer = _slow_stopper(tmp_path, "writer", seconds=4.0, every=0.3)
    started = time.monotonic()
    killed = stop_processes({"writer": writer}, lambda name: file_signature([tmp_path / f"{name}.log"]),
                            grace_s=1.5, limit_s=60.0, poll_s=0.2)
    assert killed == {} and writer.returncode == 0
    assert time.monotonic() - started >= 3.5            # it was given the time it needed


def test_a_silent_node_is_killed_after_the_grace_period_and_one_past_the_limit(tmp_path):
    silent = _slow_stopper(tmp_path, "silent", seconds=60.0, every=0)
    chatty = _slow_stopper(tmp_path, "chatty", seconds=60.0, every=0.2)
    started = time.monotonic()
    killed = stop_processes({"silent": silent, "chatty": chatty},
                            lambda name: file_signature([tmp_path / f"{name}.log"]), grace_s=1.0, limit_s=4.0,
                            poll_s=0.2)
    assert silent.returncode == chatty.returncode == -signal.SIGKILL
    assert "no progress" in killed["silent"] and "still running 4 s" in killed["chatty"], killed
    assert time.monotonic() - started < 14
    # Before the SIGKILL, each was asked for its stacks: where it hung is in its log.
    for name in ("silent", "chatty"):
        log = (tmp_path / f"{name}.log").read_text()
        assert "Current thread" in log and 'File "<string>"' in log, log[-2000:]


def test_live_closes_the_services_that_change_the_run_unless_allowed(tmp_path, monkeypatch, capsys):
    from gs_mapper.node import PARAMETERS as MAPPER
    from gs_tracker.node import PARAMETERS as TRACKER
    from rig_driver.parameters import PARAMETERS as DRIVER
    closed = live_service_parameters(localhost_only=False, allow_remote_services=None)
    assert closed == {"gs_mapper": {"allow_reset": False, "allow_load": False, "allow_save": False,
                                    "allow_refine": False},
                      "gs_tracker": {"allow_set_pose": False, "allow_pause": False},
                      "rig_driver": {"allow_pause": False}}
    declared = {"gs_mapper": MAPPER, "gs_tracker": TRACKER, "rig_driver": DRIVER}
    assert all(set(switches) <= set(declared[node]) for node, switches in LIVE_CLOSED_SERVICES.items())
    assert live_service_parameters(localhost_only=False, allow_remote_services=True) == {}
    assert live_service_parameters(localhost_only=True, allow_remote_services=None) == {}
    command = node_command("gs_mapper", closed["gs_mapper"], None)
    assert ["-p", "allow_reset:=false", "-p", "allow_load:=false", "-p", "allow_save:=false",
            "-p", "allow_refine:=false"] == command[-8:]
    calls = []

    def fake_launch(parameters, out, **kwargs):
        calls.append(kwargs)
        raise LaunchError("gs_tracker exited (code 1) during the run; see /x/gs_tracker.log")

    monkeypatch.setattr(launch_module, "launch", fake_launch)
    calibration = tmp_path / "rig.yaml"
    calibration.write_text("{}")
    live = ["launch", "--live", "--calibration", str(calibration), "--out", str(tmp_path / "out")]
    assert main(live) == 2
    assert main([*live, "--allow-remote-services"]) == 2
    assert [(c["localhost_only"], c["allow_remote_services"]) for c in calls] == [(False, False), (False, True)]
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == "rigsplat launch: error: gs_tracker exited (code 1) during the run; see /x/gs_tracker.log"


def test_a_mapper_with_an_unreadable_config_ends_the_run_naming_it_and_its_log(tmp_path, ros_domain_id):
    out = tmp_path / "dds"
    started = time.monotonic()
    with pytest.raises(LaunchError) as error:
        launch({"source": "bag", "path": str(BAG)}, out, lockstep=True, progress=False, timeout_s=300,
               domain_id=ros_domain_id, node_parameters={"gs_mapper": {"config": str(tmp_path / "missing.yaml")}})
    message = str(error.value)
    assert message.startswith("gs_mapper exited during start-up (code 1)"), message
    assert str(out / "gs_mapper.log") in message and "missing.yaml" in message, message
    assert "\n" not in message and time.monotonic() - started < 120


def test_a_mapper_that_dies_again_right_after_its_restart_is_not_restarted_again(tmp_path, ros_domain_id):
    """gs_mapper killed after 3 mapped frames, its configuration file broken meanwhile (a disk
    that filled, a file someone edited): the restarted mapper exits at start."""
    out = tmp_path / "dds"
    config = tmp_path / "slam.yaml"
    config.write_text(json.dumps(FAST_SLAM))
    done = []

    def kill_and_break_the_config(acked: int, processes: dict) -> None:
        if acked >= 3 and not done:
            config.unlink()
            os.kill(processes["gs_mapper"].pid, signal.SIGKILL)
            done.append(acked)

    with pytest.raises(LaunchError) as error:
        launch({"source": "bag", "path": str(BAG)}, out, lockstep=True, config=str(config), expected_frames=40,
               progress=False, timeout_s=600, domain_id=ros_domain_id, on_progress=kill_and_break_the_config,
               node_parameters={"gs_mapper": {"autosave_every": 1}})
    message = str(error.value)
    assert done and message.startswith("gs_mapper exited again (code 1)"), message
    assert "after restart 1" in message and "not restarting it" in message, message
    assert str(out / "gs_mapper.log") in message and "slam.yaml" in message, message
    log = (out / "gs_mapper.log").read_text()
    assert log.count("--- rigsplat launch: gs_mapper exited") == 1, log[-2000:]      # one restart, not three
