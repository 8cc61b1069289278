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
from gs_core.runner import camera_ate_cm, run_sequence
from gs_core.sources import from_path
from rigsplat.launch import launch
from tests.helpers import FAST_SLAM, assert_same_map
from tests.test_cli_run import BAG

FAST = FAST_SLAM


@pytest.fixture(scope="module")
def suite_run(tmp_path_factory, ros_domain_id):
    root = tmp_path_factory.mktemp("suite")
    config = root / "fast.yaml"
    config.write_text(json.dumps(FAST))        # JSON is YAML
    listener = subprocess.Popen([sys.executable, str(Path(__file__).with_name("other_stack.py")),
                                 str(root / "other_stack.json")], stdout=subprocess.PIPE, text=True)
    assert listener.stdout.readline().strip() == "listening"
    # Malformed messages on every SLAM topic while the replay runs (see bad_slam_inputs.py).
    bad = subprocess.Popen([sys.executable, str(Path(__file__).with_name("bad_slam_inputs.py")), str(BAG),
                            str(root / "bad_sent.json")])
    try:
        result = launch({"source": "bag", "path": str(BAG)}, root / "dds", lockstep=True, config=str(config),
                        expected_frames=40, progress=False, timeout_s=900, domain_id=ros_domain_id)
    finally:
        time.sleep(1.0)
        listener.send_signal(signal.SIGINT)
        listener.wait(timeout=30)
        bad.wait(timeout=120)
    offline = run_sequence(from_path(BAG), root / "offline", SlamConfig.from_dict(FAST), progress=False)
    return root, result, offline


def test_a_lockstep_replay_through_the_suite_tracks_like_the_offline_run(suite_run):
    root, result, offline = suite_run
    assert result["frames_acknowledged"] == 40
    assert all(code == 0 for code in result["exit_codes"].values()), result["exit_codes"]
    source = from_path(BAG)
    over_dds = camera_ate_cm(source, root / "dds" / "trajectory.txt", "mid")
    offline_cm = 100 * offline["trajectory"]["mid_unaligned"]["rmse_m"]
    assert over_dds <= 1.2 * offline_cm + 1e-3, (over_dds, offline_cm)


def test_the_trackers_replica_equals_the_mappers_map(suite_run):
    root, _, _ = suite_run
    assert_same_map(root / "dds" / "tracker_replica.ply", root / "dds" / "tracking_map.ply")


def test_another_stack_gets_tf_odometry_path_and_the_map_cloud_with_standard_types(suite_run):
    root, _, _ = suite_run
    seen = json.loads((root / "other_stack.json").read_text())
    assert all(seen["seen"][key] > 0 for key in ("tf", "tf_static", "odometry", "path", "pose", "cloud")), seen["seen"]
    assert seen["path_poses"] == 40
    assert seen["cloud_fields"][:4] == ["x", "y", "z", "rgb"] and seen["cloud_points"] > 1000
    # map -> odom -> rig_base -> cam_mid from /tf and /tf_static is the last pose times the extrinsic.
    expected = np.array(seen["pose"]) @ np.array(seen["rig_base_to_cam_mid"])
    np.testing.assert_allclose(np.array(seen["map_to_cam_mid"]), expected, atol=1e-6)


def test_the_end_of_the_run_asks_the_loop_server_for_a_global_optimisation(suite_run):
    _, result, _ = suite_run
    final = result["final_optimisation"]
    assert final["success"], final
    assert final["loops_proposed"] == 0, final         # 120 degrees never come back
    assert result["counts"]["gs_loop"]["frames_observed"] == 40


def _call(node, client, request, timeout=120.0):
    import rclpy
    assert client.wait_for_service(timeout_sec=30.0), client.srv_name
    future = client.call_async(request)
    rclpy.spin_until_future_complete(node, future, timeout_sec=timeout)
    assert future.done(), client.srv_name
    return future.result()


def test_a_mapper_resumed_from_the_saved_state_serves_save_render_reset_and_load(suite_run, tmp_path):
    """The state the mapper saved at the end of the run, loaded by a new mapper process."""
    import rclpy
    from gs_core import rosmsg
    from rigsplat.rosutil import from_rclpy, message_type, to_rclpy
    from tests.ros_processes import start_node
    root, _, _ = suite_run
    mapper = start_node("gs_mapper.node", tmp_path, {"resume": True, "state_dir": str(root / "dds" / "state"),
                                                     "config": str(root / "fast.yaml")})
    assert mapper.wait_for_log("state loaded", 60), mapper.log()
    source = from_path(BAG)
    frame = next(iter(source.frames()))
    rclpy.init()
    node = rclpy.create_node("service_client")
    try:
        save, load = (node.create_client(message_type("gs_interfaces/srv/MapFile"), f"/gs_mapper/{name}")
                      for name in ("save", "load"))
        reset = node.create_client(message_type("std_srvs/srv/Trigger"), "/gs_mapper/reset")
        render = node.create_client(message_type("gs_interfaces/srv/RenderView"), "/gs_mapper/render")
        view = message_type("gs_interfaces/srv/RenderView").Request(
            camera="mid", pose=to_rclpy(rosmsg.pose_msg(frame.T_world_rig_gt), "geometry_msgs/msg/Pose"))

        def rendered():
            answer = _call(node, render, view)
            assert answer.success, answer.message
            return (rosmsg.color_to_numpy(from_rclpy(answer.color, rosmsg.IMAGE)),
                    rosmsg.depth_to_numpy(from_rclpy(answer.depth, rosmsg.IMAGE)))

        color, depth = rendered()
        observed = frame.images["mid"]
        mse = np.mean((color.astype(float) - observed.rgb.astype(float)) ** 2)
        assert 10 * np.log10(255 ** 2 / mse) > 20.0          # the map seen from frame 0 looks like frame 0
        valid = (observed.depth > 0) & (depth > 0)
        assert valid.mean() > 0.8 and np.median(np.abs(depth[valid] - observed.depth[valid])) < 0.05
        saved = _call(node, save, message_type("gs_interfaces/srv/MapFile").Request(path=str(tmp_path / "copy")))
        assert saved.success and Path(saved.path).exists(), saved.message
        assert _call(node, reset, message_type("std_srvs/srv/Trigger").Request()).success
        _, empty = rendered()
        assert not empty.any()                               # nothing left to render
        loaded = _call(node, load, message_type("gs_interfaces/srv/MapFile").Request(path=str(tmp_path / "copy")))
        assert loaded.success, loaded.message
        again, _ = rendered()
        np.testing.assert_array_equal(again, color)
        missing = _call(node, load, message_type("gs_interfaces/srv/MapFile").Request(path=str(tmp_path / "none")))
        assert not missing.success and "no saved mapper state" in missing.message
    finally:
        node.destroy_node()
        rclpy.shutdown()
        assert mapper.stop() == 0, mapper.log()


def test_malformed_messages_are_counted_by_reason_and_no_node_dies(suite_run):
    root, result, _ = suite_run
    sent = json.loads((root / "bad_sent.json").read_text())
    assert all(code == 0 for code in result["exit_codes"].values()), result["exit_codes"]
    assert all(count == 3 for count in sent.values()), sent
    tracker, mapper, loop = (result["counts"][n] for n in ("gs_tracker", "gs_mapper", "gs_loop"))
    assert tracker["dropped_bad_encoding"] == 3 and tracker["dropped_size_mismatch"] == 3, tracker
    assert tracker["dropped_bad_size"] == 3 and loop["dropped_bad_size"] == 3          # map updates
    assert mapper["dropped_bad_pose"] == 3 + 3 and loop["dropped_bad_pose"] == 3      # frames, loop closures
    assert tracker.get("map_gaps", 0) == 0            # a refused update does not touch the replica
