"""What a node exposes on the network: with rigsplat's default profile nothing but loopback
(no UDP socket of a node bound to 0.0.0.0 or to another interface); the live profile, and
what a live launch says about it."""
import os
import sys
import time
import xml.etree.ElementTree as ET

from gs_node.ros_env import FASTDDS_LIVE_PROFILE, FASTDDS_PROFILE, exposure_notice, ros_environment
from tests.ros_processes import REPO, Process

NS = {"f": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}


def _ipv4(hex_address: str) -> str:
    return ".".join(str(int(hex_address[i:i + 2], 16)) for i in (6, 4, 2, 0))


def udp_sockets(pid: int) -> list[str]:
    """The local address:port of each UDP socket the process holds (from /proc)."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[len("socket:["):-1])
    bound = []
    for table in ("udp", "udp6"):
        with open(f"/proc/{pid}/net/{table}") as stream:
            for line in stream.read().splitlines()[1:]:
                fields = line.split()
                if fields[9] in inodes:
                    address, port = fields[1].split(":")
                    host = _ipv4(address) if table == "udp" else f"[{address}]"
                    bound.append(f"{host}:{int(port, 16)}")
    return bound


def test_a_node_with_the_default_profile_binds_udp_to_loopback_only(tmp_path):
    # The session's environment (tests/conftest.py) is what `rigsplat launch` gives its nodes.
    profile = os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"]
    assert profile == str(FASTDDS_PROFILE), profile
    probe = Process("probe", [sys.executable, str(REPO / "tests" / "dds_probe.py"), "--out", str(tmp_path / "p.json"),
                              "--duration", "30", "/rig/frame=gs_interfaces/msg/RigFrame"], tmp_path)
    try:
        deadline = time.monotonic() + 30
        sockets = []
        while time.monotonic() < deadline and len(sockets) < 3:    # discovery, user data, sending
            time.sleep(0.5)
            sockets = udp_sockets(probe.popen.pid)
        time.sleep(2.0)                                              # what discovery opens later
        sockets = udp_sockets(probe.popen.pid)
    finally:
        probe.stop()
    assert len(sockets) >= 3, (sockets, probe.log())
    assert all(s.startswith("127.") for s in sockets), sockets


def test_the_profiles_keep_the_64_mb_segment_and_only_the_live_one_leaves_loopback():
    for path in (FASTDDS_PROFILE, FASTDDS_LIVE_PROFILE):
        root = ET.parse(path).getroot()
        segments = [int(e.text) for e in root.iterfind(".//f:transport_descriptor/f:segment_size", NS)]
        assert segments == [64 * 2 ** 20], (path, segments)
    def allowed(path):
        return [e.text for e in ET.parse(path).getroot().iterfind(".//f:interfaceWhiteList/f:address", NS)]
    assert allowed(FASTDDS_PROFILE) == ["127.0.0.1"]
    assert allowed(FASTDDS_LIVE_PROFILE) == []


def test_the_environment_picks_the_profile_and_the_discovery_range():
    local = ros_environment(domain_id=7, localhost_only=True, base={})
    assert local["FASTRTPS_DEFAULT_PROFILES_FILE"] == local["FASTDDS_DEFAULT_PROFILES_FILE"] == str(FASTDDS_PROFILE)
    # LOCALHOST would make rmw add a 0.0.0.0 discovery locator over the profile's loopback one.
    assert local["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SYSTEM_DEFAULT"
    live = ros_environment(domain_id=7, localhost_only=False,
                           base={"FASTRTPS_DEFAULT_PROFILES_FILE": str(FASTDDS_PROFILE)})
    assert live["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(FASTDDS_LIVE_PROFILE)
    assert live["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET"
    own = ros_environment(localhost_only=True, base={"FASTRTPS_DEFAULT_PROFILES_FILE": "/etc/mine.xml"})
    assert own["FASTRTPS_DEFAULT_PROFILES_FILE"] == "/etc/mine.xml"
    assert own["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"


def test_the_live_exposure_notice_names_domain_interfaces_ports_and_who_can_do_what():
    notice = exposure_notice(ros_environment(domain_id=42, localhost_only=False, base={}))
    assert "ROS_DOMAIN_ID 42" in notice and str(FASTDDS_LIVE_PROFILE) in notice
    assert "every interface" in notice and "lo" in notice
    assert f"239.255.0.1:{7400 + 250 * 42}" in notice and "SUBNET" in notice
    assert "publish on every topic" in notice and "call their services" in notice and "SROS2" in notice
    local = exposure_notice(ros_environment(domain_id=42, localhost_only=True, base={}))
    assert "127.0.0.1 only" in local
