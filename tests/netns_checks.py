"""gs_mapper in a network namespace of its own (`launch(..., mapper_netns=NAME)`), the other
nodes and the launcher in this one, a veth pair with two private addresses between them: the
suite as on two hosts, every sample between the mapper and the rest crossing that link over
UDP (shared memory cannot: the launcher's profile for the run, written to the run's folder,
is UDPv4 only, on the two addresses). A lockstep run gives the trajectory of the same run
over shared memory.

Creating a network namespace and a veth pair needs root (CAP_NET_ADMIN) and iproute2's `ip`:
where either is missing the tests skip and say which. That is the only skip, and it depends
on the privileges the tests run with, not on the code; tests/test_transport_udp_dds.py is the
UDP check that needs neither.

This file runs in a pytest process of its own (tests/test_transport_netns_dds.py starts it;
it is not named test_*, so the suite does not collect it): Fast DDS reads its profile once
per process, and the launcher's own participant must be on the run's profile.
The run over shared memory is made in a child process for the same reason."""
import json
import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from rigsplat.launch import LaunchError, launch, netns_addresses
from tests.helpers import FAST_SLAM

NS = {"f": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}
FRAMES, WIDTH, HEIGHT, DEG = 6, 80, 60, 3.0          # the run of tests/test_transport_udp_dds.py
SHM_MARKS = ("/dev/shm/fastrtps_", "/dev/shm/fast_datasharing")
PID = os.getpid()
NETNS, HOST_IF, PEER_IF = f"rsmap{PID}", f"rsh{PID}", f"rsp{PID}"      # unique per test run
_BASE = f"10.213.{PID // 64 % 256}"                                     # a private /30 of this run's
HOST_ADDR, PEER_ADDR = f"{_BASE}.{PID % 64 * 4 + 1}", f"{_BASE}.{PID % 64 * 4 + 2}"


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


def _netns_missing() -> str | None:
    if shutil.which("ip") is None:
        return "iproute2's `ip` is not installed"
    if os.geteuid() != 0:
        return f"creating a network namespace and a veth pair needs root (CAP_NET_ADMIN); running as uid {os.geteuid()}"
    return None


@pytest.fixture(scope="module")
def mapper_netns():
    missing = _netns_missing()
    if missing:
        pytest.skip(f"no network namespace: {missing}")
    try:
        _ip("netns", "add", NETNS)
    except subprocess.CalledProcessError as exc:
        pytest.skip(f"no network namespace: `ip netns add` failed: {exc.stderr.strip()}")
    try:
        _ip("link", "add", HOST_IF, "type", "veth", "peer", "name", PEER_IF)
        _ip("link", "set", PEER_IF, "netns", NETNS)
        _ip("addr", "add", f"{HOST_ADDR}/30", "dev", HOST_IF)
        _ip("link", "set", HOST_IF, "up")
        _ip("-n", NETNS, "addr", "add", f"{PEER_ADDR}/30", "dev", PEER_IF)
        _ip("-n", NETNS, "link", "set", PEER_IF, "up")
        _ip("-n", NETNS, "link", "set", "lo", "up")
        yield NETNS
    finally:
        subprocess.run(["ip", "link", "del", HOST_IF], capture_output=True)      # takes its peer with it
        subprocess.run(["ip", "netns", "del", NETNS], capture_output=True)


def _netns_of(pid: int) -> str | None:
    try:
        return os.readlink(f"/proc/{pid}/ns/net")
    except OSError:          # the process has just exited
        return None


def _shm_mappings(pid: int) -> set[str]:
    try:
        with open(f"/proc/{pid}/maps") as stream:
            return {line.split()[-1] for line in stream if any(mark in line for mark in SHM_MARKS)}
    except OSError:
        return set()


@pytest.fixture(scope="module")
def netns_run(tmp_path_factory, ros_domain_id, mapper_netns):
    root = tmp_path_factory.mktemp("netns")
    config = root / "fast.yaml"
    config.write_text(json.dumps(FAST_SLAM))          # JSON is YAML
    seen = {"netns": {}, "shm": {}, "argv": {}}

    def inspect(acked: int, processes) -> None:
        for name, process in processes.items():
            if process.poll() is None:
                seen["netns"].setdefault(name, set()).add(_netns_of(process.pid))
                seen["shm"].setdefault(name, set()).update(_shm_mappings(process.pid))
                seen["argv"][name] = Path(f"/proc/{process.pid}/cmdline").read_bytes().split(b"\0")[:3]
    source = {"source": "sim", "sim_scene": "room", "sim_deg": DEG, "sim_frames": FRAMES,
              "sim_width": WIDTH, "sim_height": HEIGHT}
    common = {"lockstep": True, "config": str(config), "expected_frames": FRAMES, "progress": False,
              "timeout_s": 600, "domain_id": ros_domain_id}
    result = launch(source, root / "netns", on_progress=inspect, mapper_netns=mapper_netns, **common)
    # Over shared memory, in a child process (this one's participant is on the run's profile now).
    script = ("import json, sys; from pathlib import Path; from rigsplat.launch import launch; "
              "s, c = json.loads(sys.argv[1]), json.loads(sys.argv[2]); "
              "print(json.dumps(launch(s, Path(sys.argv[3]), transport='shm', **c)['exit_codes']))")
    child = subprocess.run([sys.executable, "-c", script, json.dumps(source), json.dumps(common), str(root / "shm")],
                           capture_output=True, text=True, timeout=900, cwd=Path(__file__).resolve().parents[1])
    assert child.returncode == 0, child.stderr[-2000:]
    return root, result, seen


def test_the_mapper_in_another_network_namespace_gives_the_trajectory_of_shared_memory(netns_run):
    root, result, _ = netns_run
    assert result["frames_acknowledged"] == FRAMES, result
    assert all(code == 0 for code in result["exit_codes"].values()), result["exit_codes"]
    assert sum(result["restarts"].values()) == 0, result["restarts"]
    over_link, shm = (np.loadtxt(root / name / "trajectory.txt", comments="#")[:, 1:] for name in ("netns", "shm"))
    assert over_link.shape == shm.shape == (FRAMES, 7)
    np.testing.assert_allclose(over_link, shm, rtol=0, atol=1e-6)


def test_only_the_mapper_ran_in_the_other_namespace_and_nothing_went_through_shared_memory(netns_run):
    _, _, seen = netns_run
    here = _netns_of(os.getpid())
    assert set(seen["netns"]) == {"gs_tracker", "gs_mapper", "gs_loop", "rig_driver"}, seen["netns"]
    namespaces = {name: values - {None} for name, values in seen["netns"].items()}
    assert namespaces["gs_mapper"] and here not in namespaces["gs_mapper"], (here, namespaces)
    assert len(namespaces["gs_mapper"]) == 1, namespaces
    for name in ("gs_tracker", "gs_loop", "rig_driver"):
        assert namespaces[name] == {here}, (name, namespaces)
    assert seen["argv"]["gs_mapper"][1:3] == [b"-m", b"gs_mapper.node"], seen["argv"]      # the node, not `ip`
    assert all(not mapped for mapped in seen["shm"].values()), seen["shm"]


def test_the_runs_profile_is_udp_only_on_the_two_addresses_of_the_link(netns_run):
    root, _, _ = netns_run
    profile = ET.parse(root / "netns" / "fastdds_profile_netns.xml").getroot()
    assert profile.findtext(".//f:useBuiltinTransports", namespaces=NS) == "false"
    assert [e.text for e in profile.iterfind(".//f:transport_descriptor/f:type", NS)] == ["UDPv4"]
    assert [e.text for e in profile.iterfind(".//f:interfaceWhiteList/f:address", NS)] == [HOST_ADDR, PEER_ADDR]
    assert [e.text for e in profile.iterfind(".//f:initialPeersList//f:address", NS)] == [HOST_ADDR, PEER_ADDR]


def test_netns_addresses_refuses_a_namespace_that_does_not_exist():
    if _netns_missing():
        pytest.skip(f"no network namespace: {_netns_missing()}")
    with pytest.raises(LaunchError, match="network namespace rs-none"):
        netns_addresses(f"rs-none-{PID}")


def test_the_peer_profile_names_each_address_for_the_transport_and_for_discovery(tmp_path):
    from gs_node.ros_env import write_peer_profile
    profile = ET.parse(write_peer_profile(tmp_path / "p.xml", ["192.0.2.1", "192.0.2.7"])).getroot()
    assert [e.text for e in profile.iterfind(".//f:interfaceWhiteList/f:address", NS)] == ["192.0.2.1", "192.0.2.7"]
    assert [e.text for e in profile.iterfind(".//f:initialPeersList//f:address", NS)] == ["192.0.2.1", "192.0.2.7"]
    assert profile.find(".//f:participant", NS).get("is_default_profile") == "true"
    assert not list(profile.iterfind(".//f:metatrafficUnicastLocatorList", NS))   # each uses the address it has
