"""The suite with Fast DDS shared memory switched off (`rigsplat launch --transport udp`):
every sample between the nodes goes through UDP, as between two hosts, and a lockstep run
gives the trajectory of the same run over shared memory.

(Not the offline one: rig_driver sends a simulated frame's depth as 16UC1 millimetres, the
offline run takes its float metres; tests/test_slam_suite_dds.py compares a bag's replay with
the offline run.) The UDP run comes first: Fast DDS reads its profile once per process, so
the launcher's own participant in this process is on UDP too."""
import json
import os
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from rigsplat.launch import launch
from gs_node.ros_env import FASTDDS_LIVE_PROFILE, FASTDDS_PROFILE, FASTDDS_UDP_PROFILE, ros_environment
from tests.helpers import FAST_SLAM

NS = {"f": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}
FRAMES, WIDTH, HEIGHT, DEG = 6, 80, 60, 3.0
SHM_MARKS = ("/dev/shm/fastrtps_", "/dev/shm/fast_datasharing")     # Fast DDS's SHM and data-sharing files


def _descriptors(path: Path) -> dict[str, str]:
    return {e.findtext("f:transport_id", namespaces=NS): ET.tostring(e, encoding="unicode")
            for e in ET.parse(path).getroot().iterfind(".//f:transport_descriptor", NS)}


def test_the_udp_profile_is_the_default_one_without_shared_memory():
    udp, default = _descriptors(FASTDDS_UDP_PROFILE), _descriptors(FASTDDS_PROFILE)
    assert list(udp) == ["rigsplat_udp_loopback"], udp
    assert udp["rigsplat_udp_loopback"] == default["rigsplat_udp_loopback"]       # 127.0.0.1, 32 peers
    root = ET.parse(FASTDDS_UDP_PROFILE).getroot()
    assert [e.text for e in root.iterfind(".//f:userTransports/f:transport_id", NS)] == ["rigsplat_udp_loopback"]
    assert root.findtext(".//f:useBuiltinTransports", namespaces=NS) == "false"
    builtin = [ET.tostring(ET.parse(p).getroot().find(".//f:builtin", NS)) for p in (FASTDDS_UDP_PROFILE,
                                                                                     FASTDDS_PROFILE)]
    assert builtin[0] == builtin[1]                        # the same unicast discovery on 127.0.0.1
    assert not list(root.iterfind(".//f:segment_size", NS))


def test_the_environment_picks_the_udp_profile_for_transport_udp_only_on_loopback():
    env = ros_environment(domain_id=7, localhost_only=True, base={}, transport="udp")
    assert env["FASTRTPS_DEFAULT_PROFILES_FILE"] == env["FASTDDS_DEFAULT_PROFILES_FILE"] == str(FASTDDS_UDP_PROFILE)
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SYSTEM_DEFAULT"
    # The Makefile's (or the test session's) default profile is ours: transport picks over it.
    over = ros_environment(localhost_only=True, base={"FASTDDS_DEFAULT_PROFILES_FILE": str(FASTDDS_PROFILE)},
                           transport="udp")
    assert over["FASTDDS_DEFAULT_PROFILES_FILE"] == str(FASTDDS_UDP_PROFILE)
    back = ros_environment(localhost_only=True, base={"FASTDDS_DEFAULT_PROFILES_FILE": str(FASTDDS_UDP_PROFILE)})
    assert back["FASTDDS_DEFAULT_PROFILES_FILE"] == str(FASTDDS_PROFILE)
    with pytest.raises(ValueError, match="loopback"):
        ros_environment(localhost_only=False, base={}, transport="udp")
    with pytest.raises(ValueError, match="transport"):
        ros_environment(base={}, transport="tcp")
    assert ros_environment(localhost_only=False, base={})["FASTDDS_DEFAULT_PROFILES_FILE"] == str(FASTDDS_LIVE_PROFILE)


def _shm_mappings(pid: int) -> set[str]:
    try:
        with open(f"/proc/{pid}/maps") as stream:
            return {line.split()[-1] for line in stream if any(mark in line for mark in SHM_MARKS)}
    except OSError:          # the process has just exited
        return set()


def _profile_of(pid: int) -> str | None:
    try:
        environ = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
    except OSError:
        return None
    values = dict(item.decode().split("=", 1) for item in environ if b"=" in item)
    return values.get("FASTDDS_DEFAULT_PROFILES_FILE"), values.get("FASTRTPS_DEFAULT_PROFILES_FILE")


@pytest.fixture(scope="module")
def udp_run(tmp_path_factory, ros_domain_id):
    root = tmp_path_factory.mktemp("udp")
    config = root / "fast.yaml"
    config.write_text(json.dumps(FAST_SLAM))          # JSON is YAML
    seen = {"samples": 0, "shm": {}, "profiles": {}}

    def inspect(acked: int, processes) -> None:
        # While the nodes run (every one is up from the first frame on): what each has mapped
        # from /dev/shm and which profile its environment names.
        for name, process in processes.items():
            if process.poll() is None:
                seen["shm"].setdefault(name, set()).update(_shm_mappings(process.pid))
                seen["profiles"].setdefault(name, set()).add(_profile_of(process.pid))
        seen["samples"] += 1
    source = {"source": "sim", "sim_scene": "room", "sim_deg": DEG, "sim_frames": FRAMES,
              "sim_width": WIDTH, "sim_height": HEIGHT}
    common = {"lockstep": True, "config": str(config), "expected_frames": FRAMES, "progress": False,
              "timeout_s": 600, "domain_id": ros_domain_id}
    result = launch(source, root / "udp", on_progress=inspect, transport="udp", **common)
    over_shm = launch(source, root / "shm", transport="shm", **common)
    return root, result, over_shm, seen


def test_the_suite_over_udp_alone_gives_the_trajectory_of_shared_memory(udp_run):
    root, result, over_shm, _ = udp_run
    for run in (result, over_shm):
        assert run["frames_acknowledged"] == FRAMES, run
        assert all(code == 0 for code in run["exit_codes"].values()), run["exit_codes"]
        assert sum(run["restarts"].values()) == 0, run["restarts"]
    over_udp, shm = (np.loadtxt(root / name / "trajectory.txt", comments="#")[:, 1:] for name in ("udp", "shm"))
    assert over_udp.shape == shm.shape == (FRAMES, 7)
    np.testing.assert_allclose(over_udp, shm, rtol=0, atol=1e-6)


def test_every_node_ran_on_the_udp_profile_and_mapped_no_shared_memory(udp_run):
    _, result, _, seen = udp_run
    assert seen["samples"] > 0
    assert set(seen["profiles"]) == {"gs_tracker", "gs_mapper", "gs_loop", "rig_driver"}, seen["profiles"]
    for name, profiles in seen["profiles"].items():
        assert profiles <= {(str(FASTDDS_UDP_PROFILE), str(FASTDDS_UDP_PROFILE)), None}, (name, profiles)
    # With the default profile every node maps /dev/shm/fastrtps_<id> and fastrtps_port<N>.
    assert all(not mapped for mapped in seen["shm"].values()), seen["shm"]
    assert "127.0.0.1 only" in result["exposure"]
    assert os.environ["FASTDDS_DEFAULT_PROFILES_FILE"] == str(FASTDDS_PROFILE)      # the launcher put it back


def test_launch_refuses_transport_udp_with_live(tmp_path):
    from rigsplat.cli import main
    calibration = Path(__file__).resolve().parents[1] / "config" / "realsense_rig.yaml"
    with pytest.raises(SystemExit, match="transport udp is the loopback profile"):
        main(["launch", "--live", "--calibration", str(calibration), "--transport", "udp", "--out", str(tmp_path)])
