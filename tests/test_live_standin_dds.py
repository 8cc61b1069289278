"""A live RealSense rig brought up as a new user would: three realsense2_camera stand-ins on
their default topic names (one namespace a camera, compressed colour and aligned depth, each
driver's own TF tree, tied to the rig by static transforms from rig_base to each camera's
link), a motor controller's JointState, and the suite launched live with no calibration file
and no topic map. Every frame that arrives is tracked or kept and has a pose at the end, TF has
one root, and Ctrl-C ends the run with exit code 0 and the outputs written.

The stand-ins are a bag of those topics played in real time (`rigsplat bag play`); the launch
is `rigsplat.launch.launch` with source live, as `rigsplat launch --live --out OUT` runs it,
but on the loopback profile: a test sends nothing beyond the host."""
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from gs_conversions import rosmsg
from gs_core.geometry import invert
from gs_core.sources import simulated
from tests.ros_processes import REPO, Process
from tests.test_robot_bags import write_robot_bag

FRAMES = 16
LAUNCH = """
import json, sys
from pathlib import Path
from rigsplat.launch import launch
# discovery_timeout_s: rig_driver follows the graph for as long as the drivers take to come up
# here (a loaded test machine), not the 10 s of a robot's bringup.
result = launch({"source": "live"}, Path(sys.argv[1]), lockstep=False, progress=False, timeout_s=900,
                domain_id=int(sys.argv[2]), localhost_only=True, config=sys.argv[3],
                node_parameters={"rig_driver": {"discovery_timeout_s": 300.0}})
print("RESULT " + json.dumps({k: result[k] for k in ("exit_codes", "counts", "killed_at_stop")}), flush=True)
"""


def _static_tree(rig) -> list:
    """rig_base -> <camera>_link (what a user adds for the rig) and the driver's own
    <camera>_link -> <camera>_color_optical_frame (a turn and an offset, as realsense2_camera)."""
    static = []
    for cam in rig.cameras:
        optical = np.eye(4)
        optical[:3, :3] = [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]
        optical[:3, 3] = [0.0, 0.015, 0.0]
        static += [rosmsg.transform_stamped(cam.T_base_cam @ invert(optical), 0, "rig_base", f"cam_{cam.name}_link"),
                   rosmsg.transform_stamped(optical, 0, f"cam_{cam.name}_link", f"cam_{cam.name}_color_optical_frame")]
    return static


def _diagnostics_listener():
    """The latest diagnostic values of each node, from /diagnostics."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    node = rclpy.create_node("standin_watch")
    latest: dict[str, dict[str, str]] = {}

    def on_status(msg):
        for status in msg.status:
            latest[status.name.rsplit("/", 1)[-1]] = {kv.key: kv.value for kv in status.values}
    node.create_subscription(DiagnosticArray, "/diagnostics", on_status,
                             QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))
    return node, latest


def _caught_up(latest: dict) -> bool:
    tracker, mapper = latest.get("gs_tracker", {}), latest.get("gs_mapper", {})
    received = int(tracker.get("frames_received", 0))
    return (received > 0 and tracker.get("frames_waiting") == "0" and mapper.get("frames_waiting") == "0"
            and int(mapper.get("frames_mapped", 0)) >= received)


def test_a_standin_realsense_rig_runs_live_with_no_extra_file(tmp_path, ros, ros_domain_id):
    import rclpy
    from tests.helpers import FAST_SLAM
    source = simulated(frames=FRAMES, width=80, height=60)
    rig, frames = source.rig, list(source.frames())
    bag = tmp_path / "standin"
    write_robot_bag(bag, rig, frames, static=_static_tree(rig))
    config = tmp_path / "fast.yaml"
    config.write_text(json.dumps(FAST_SLAM))
    out = tmp_path / "out"
    launcher = Process("launcher", [sys.executable, "-c", LAUNCH, str(out), str(ros_domain_id), str(config)],
                       tmp_path)
    listener = subprocess.Popen([sys.executable, str(REPO / "tests" / "other_stack.py"), str(tmp_path / "seen.json")],
                                stdout=subprocess.PIPE, text=True)
    player = None
    ros()
    watch, latest = _diagnostics_listener()
    try:
        assert listener.stdout.readline().strip() == "listening"
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and "rig_driver" not in latest:    # the suite is up, the driver too
            rclpy.spin_once(watch, timeout_sec=0.2)
            assert launcher.popen.poll() is None, launcher.log()
        assert "rig_driver" in latest, launcher.log()
        # The drivers come up after the suite, as on a robot; the player waits for rig_driver
        # to follow the graph to their topics and subscribe.
        player = Process("player", [sys.executable, "-m", "rigsplat.cli", "bag", "play", str(bag), "--rate", "0.25",
                                    "--wait-for-subscribers", "1"], tmp_path)
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and (player.popen.poll() is None or not _caught_up(latest)):
            rclpy.spin_once(watch, timeout_sec=0.2)
        assert player.popen.poll() == 0, player.log()
        assert _caught_up(latest), latest
        launcher.popen.send_signal(signal.SIGINT)                     # Ctrl-C
        assert launcher.wait(180) == 0, launcher.log()[-4000:]
    finally:
        watch.destroy_node()
        for process in (player, launcher):
            if process is not None:
                process.stop()
        listener.send_signal(signal.SIGINT)
        listener.wait(30)
    result = json.loads(launcher.log().split("RESULT ", 1)[1].splitlines()[0])
    assert all(code == 0 for code in result["exit_codes"].values()) and not result["killed_at_stop"], result
    live = json.loads((out / "live.json").read_text())
    received = live["frames_received"]
    assert received >= FRAMES - 2, live                    # best effort on loopback: a frame may be lost
    assert live["frames_not_kept"] == 0 and live["frames_waiting_at_stop"] == 0, live
    # Tracked live or afterwards (some of either with the encoder's pose, where health said lost).
    assert live["frames_tracked_live"] + live["frames_tracked_afterwards"] == received, live
    assert live["frames_tracked_live"] > 0
    stamps, poses = _trajectory(out / "trajectory.txt")
    assert len(stamps) == received                         # every frame that arrived has a pose
    # The poses are the turn's: relative to the first frame, as the truth is (no calibration:
    # the extrinsics came from /tf_static, the intrinsics from camera_info).
    truth_stamps = np.array([f.timestamp for f in frames])

    def truth(stamp: float) -> np.ndarray:                # the frame of that stamp (ns rounding apart)
        nearest = int(np.argmin(np.abs(truth_stamps - stamp)))
        assert abs(truth_stamps[nearest] - stamp) < 1e-3, stamp
        return frames[nearest].T_world_rig_gt
    # 2 cm on these 80x60 images (seen: 2.1 mm to 1.1 cm, with the frames tracked live set by
    # the machine's load); the live issue's 1 cm is for 320x240.
    for stamp, T in zip(stamps, poses):
        expected = invert(truth(stamps[0])) @ truth(stamp)
        assert np.linalg.norm((invert(poses[0]) @ T)[:3, 3] - expected[:3, 3]) < 0.02, stamp
    seen = json.loads((tmp_path / "seen.json").read_text())
    parents = {parent for parent, _ in seen["tf_edges"]}
    children = {child for _, child in seen["tf_edges"]}
    assert parents - children == {"map"}, seen["tf_edges"]            # one TF tree
    assert {"cam_mid_color_optical_frame", "rig_base", "odom"} <= children


def _trajectory(path: Path):
    from gs_core.dataset import read_trajectory
    stamps, poses = read_trajectory(path)
    return list(stamps), list(poses)

