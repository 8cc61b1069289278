"""The node suite over DDS, separate processes on this session's domain: a lockstep replay
of the sample bag through rig_driver, gs_tracker, gs_mapper and gs_loop."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from gs_conversions.authentication import KEY_ENV, new_key
from gs_core.config import SlamConfig
from gs_core.runner import camera_ate_cm, run_sequence
from gs_conversions.sources import from_path
from rigsplat.launch import launch
from tests.helpers import FAST_SLAM, assert_same_map
from tests.test_cli_run import BAG

FAST = FAST_SLAM


@pytest.fixture(scope="module")
def suite_run(tmp_path_factory, ros_domain_id):
    root = tmp_path_factory.mktemp("suite")
    # The run's key, shared with the fuzzers below: insiders, whose garbage reaches the parsers
    # (test_authentication_dds.py has an outsider's).
    os.environ[KEY_ENV] = new_key()
    try:
        yield _suite_run(root, ros_domain_id)
    finally:
        os.environ.pop(KEY_ENV, None)


def _suite_run(root: Path, ros_domain_id: int):
    config = root / "fast.yaml"
    config.write_text(json.dumps(FAST))        # JSON is YAML
    listener = subprocess.Popen([sys.executable, str(Path(__file__).with_name("other_stack.py")),
                                 str(root / "other_stack.json")], stdout=subprocess.PIPE, text=True)
    assert listener.stdout.readline().strip() == "listening"
    # Malformed messages on every SLAM topic while the replay runs (see bad_slam_inputs.py).
    bad = subprocess.Popen([sys.executable, str(Path(__file__).with_name("bad_slam_inputs.py")), str(BAG),
                            str(root / "bad_sent.json")])
    try:
        small = {"max_message_mb": 8.0}            # the fuzzer's oversized copies are 12 MB
        nodes = {"gs_tracker": small, "gs_loop": small, "rig_driver": small,
                 "gs_mapper": {**small, "allow_reset": False, "allow_load": False}}
        fuzzed = []

        def fuzz_once_tracking_runs(acked: int, _processes) -> None:
            # Blocks the launcher (not the nodes, which go on in lockstep), so every node is
            # still up while the fuzzer sends and calls.
            if acked >= 3 and not fuzzed:
                fuzzed.append(subprocess.run([sys.executable, str(Path(__file__).with_name("fuzz_slam_inputs.py")),
                                              str(BAG), str(root / "fuzz.json")], timeout=600).returncode)
        result = launch({"source": "bag", "path": str(BAG)}, root / "dds", lockstep=True, config=str(config),
                        expected_frames=40, progress=False, timeout_s=900, domain_id=ros_domain_id,
                        node_parameters=nodes, on_progress=fuzz_once_tracking_runs)
        assert fuzzed == [0], fuzzed
    finally:
        time.sleep(1.0)
        listener.send_signal(signal.SIGINT)
        listener.wait(timeout=30)
        bad.wait(timeout=120)
    offline = run_sequence(from_path(BAG), root / "offline", SlamConfig.from_dict(FAST), progress=False)
    return root, result, offline


def _poses(path: Path) -> np.ndarray:
    return np.loadtxt(path, comments="#")[:, 1:]


def test_a_lockstep_replay_through_the_suite_is_the_offline_run(suite_run):
    """The same frames, the same poses: malformed input and fuzzing during the run changed nothing."""
    root, result, offline = suite_run
    assert result["frames_acknowledged"] == 40
    assert all(code == 0 for code in result["exit_codes"].values()), result["exit_codes"]
    assert sum(result["restarts"].values()) == 0, result["restarts"]
    over_dds, alone = _poses(root / "dds" / "trajectory.txt"), _poses(root / "offline" / "trajectory.txt")
    assert over_dds.shape == alone.shape == (40, 7)
    np.testing.assert_allclose(over_dds, alone, rtol=0, atol=1e-6)
    source = from_path(BAG)
    offline_cm = 100 * offline["trajectory"]["mid_unaligned"]["rmse_m"]
    assert abs(camera_ate_cm(source, root / "dds" / "trajectory.txt", "mid") - offline_cm) < 1e-4


def test_the_trackers_replica_equals_the_mappers_map(suite_run):
    root, _, _ = suite_run
    assert_same_map(root / "dds" / "tracker_replica.ply", root / "dds" / "tracking_map.ply")


def test_another_stack_gets_tf_odometry_path_the_map_cloud_grid_and_render_with_standard_types(suite_run):
    root, _, _ = suite_run
    seen = json.loads((root / "other_stack.json").read_text())
    assert all(seen["seen"][key] > 0 for key in ("tf", "tf_static", "odometry", "path", "pose", "cloud", "grid",
                                                 "render")), seen["seen"]
    assert seen["path_poses"] == 40
    assert seen["cloud_fields"][:4] == ["x", "y", "z", "rgb"] and seen["cloud_points"] > 1000
    grid = seen["grid"]
    assert grid["frame"] == "map" and grid["occupied"] > 10 and grid["free"] > grid["occupied"], grid
    # A replay is in the bag's time (use_sim_time, rig_driver's /clock): no stamp from the wall
    # clock on any topic, the static transforms and the diagnostics included (a zero stamp is
    # a node's before the first /clock).
    first, last = (f.timestamp for f in _first_and_last(from_path(BAG)))
    for topic, (low, high, _) in seen["stamps"].items():
        assert first - 1e-6 <= low and high <= last + 1e-6, (topic, low, high, first, last)
    assert {"/tf", "/tf_static", "/diagnostics", "/map/grid", "/map/render/image"} <= set(seen["stamps"])
    assert seen["render"] == {"encoding": "rgb8", "width": 160, "height": 120, "frame": "cam_mid"}, seen["render"]
    # map -> odom -> rig_mount -> rig_base -> cam_mid from /tf and /tf_static is the last pose (the
    # mount's) times the motor turn and the extrinsic.
    expected = np.array(seen["pose"]) @ np.array(seen["mount_to_cam_mid"])
    np.testing.assert_allclose(np.array(seen["map_to_cam_mid"]), expected, atol=1e-6)


def test_the_end_of_the_run_asks_the_loop_server_for_a_global_optimisation(suite_run):
    _, result, _ = suite_run
    final = result["final_optimisation"]
    assert final["success"], final
    assert final["loops_proposed"] == 0, final         # 120 degrees never come back
    assert result["counts"]["gs_loop"]["frames_observed"] == 40


def test_the_suite_refines_the_map_at_the_end_as_the_offline_run_does(suite_run):
    """The mapper's ~/refine, called by the launcher at the end of the scan, spends the same
    steps as `rigsplat run`: the two maps render the keyframes within 0.3 dB."""
    from gs_core.gaussian_map import GaussianMap
    from gs_core.view_eval import evaluate_views
    root, result, offline = suite_run
    steps = FAST["mapping"]["refine_end_iterations"]
    assert result["final_refinement"]["success"], result["final_refinement"]
    assert result["counts"]["gs_mapper"]["refinement_steps"] == steps == offline["refinement"]["steps"]
    source = from_path(BAG)
    keyframes = [f for f in source.frames() if f.index % 5 == 0]
    psnr = {}
    for run in ("dds", "offline"):
        poses = dict(zip(range(40), _pose_matrices(root / run / "trajectory.txt")))
        views = evaluate_views(GaussianMap.load_ply(root / run / "map.ply"), source.rig, keyframes,
                               [poses[f.index] for f in keyframes])
        psnr[run] = views.summary()["all"]["psnr_db"]
    assert abs(psnr["dds"] - psnr["offline"]) < 0.3, psnr


def _first_and_last(source):
    frames = list(source.frames())
    return frames[0], frames[-1]


def _pose_matrices(path: Path) -> list[np.ndarray]:
    from gs_core.dataset import read_trajectory
    return list(read_trajectory(path)[1])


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
    from gs_conversions import rosmsg
    from gs_node.rosutil import from_rclpy, message_type, to_rclpy
    from tests.ros_processes import start_node
    root, _, _ = suite_run
    mapper = start_node("gs_mapper.node", tmp_path, {"resume": True, "state_dir": str(root / "dds" / "state"),
                                                     "state_root": str(tmp_path / "states"),
                                                     "config": str(root / "fast.yaml"),
                                                     "idle_refine_s": 0.0})   # the map stays as loaded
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
            camera="mid", pose=to_rclpy(rosmsg.pose_msg(frame.T_world_rig_gt)))

        def rendered():
            answer = _call(node, render, view)
            assert answer.success, answer.message
            assert answer.depth.encoding == "32FC1"              # metres, as RenderView.srv says
            return (rosmsg.color_to_numpy(from_rclpy(answer.color)),
                    rosmsg.depth_to_numpy(from_rclpy(answer.depth)))

        color, depth = rendered()
        observed = frame.images["mid"]
        mse = np.mean((color.astype(float) - observed.rgb.astype(float)) ** 2)
        assert 10 * np.log10(255 ** 2 / mse) > 20.0          # the map seen from frame 0 looks like frame 0
        valid = (observed.depth > 0) & (depth > 0)
        assert valid.mean() > 0.8 and np.median(np.abs(depth[valid] - observed.depth[valid])) < 0.05
        request = message_type("gs_interfaces/srv/MapFile").Request
        for outside in (str(tmp_path / "copy"), "../copy", "a/../../copy"):
            refused = _call(node, save, request(path=outside))
            assert not refused.success and not (tmp_path / "copy").exists(), (outside, refused.message)
        saved = _call(node, save, request(path="copy"))
        assert saved.success and Path(saved.path) == tmp_path / "states" / "copy" / "mapper_state.pt", saved.message
        assert _call(node, reset, message_type("std_srvs/srv/Trigger").Request()).success
        _, empty = rendered()
        assert not empty.any()                               # nothing left to render
        loaded = _call(node, load, request(path="copy"))
        assert loaded.success, loaded.message
        again, _ = rendered()
        np.testing.assert_array_equal(again, color)
        missing = _call(node, load, request(path="none"))
        assert not missing.success and "no saved mapper state" in missing.message
    finally:
        node.destroy_node()
        rclpy.shutdown()
        assert mapper.stop() == 0, mapper.log()


def test_malformed_messages_are_counted_by_reason_and_no_node_dies(suite_run):
    root, result, _ = suite_run
    assert all(code == 0 for code in result["exit_codes"].values()), result["exit_codes"]
    tracker, mapper, loop = (result["counts"][n] for n in ("gs_tracker", "gs_mapper", "gs_loop"))
    # bad_slam_inputs sent 3 of each; the fuzzer's mutations can land under the same reasons.
    assert tracker["dropped_bad_encoding"] >= 3 and tracker["dropped_size_mismatch"] >= 3, tracker
    assert tracker["dropped_bad_size"] >= 3 and loop["dropped_bad_size"] >= 3          # map updates
    assert mapper["dropped_bad_pose"] >= 3 + 3 and loop["dropped_bad_pose"] >= 3      # frames, loop closures
    assert tracker.get("map_gaps", 0) == 0            # a refused update does not touch the replica


def _dropped(counts: dict) -> int:
    return sum(v for k, v in counts.items() if k.startswith("dropped_"))


def test_fuzzed_cdr_on_every_topic_is_dropped_and_counted_and_no_node_dies(suite_run):
    root, result, _ = suite_run
    fuzzed = json.loads((root / "fuzz.json").read_text())["fuzzed"]
    topics_fuzzed = {key.split("/")[0] for key in fuzzed}
    assert topics_fuzzed == {"rig_frame", "tracked_frame", "map_update", "loop_proposal", "loop_applied",
                             "frame_ack", "map_resync", "calibration"}, fuzzed
    assert {key.split("/")[1] for key in fuzzed} == {"truncated", "bit_flipped", "oversized"}, fuzzed
    assert all(code == 0 for code in result["exit_codes"].values()), result["exit_codes"]
    counts = result["counts"]
    # Each node subscribes to some of the fuzzed topics: at least those messages were dropped.
    # Not the calibration's: it is latched with a history of one, so a burst of them reaches a
    # busy node as its last one only (test_node_boundary.py feeds the callback directly).
    per_node = {"gs_tracker": ("rig_frame", "map_update", "loop_applied"),
                "gs_mapper": ("tracked_frame", "loop_proposal", "map_resync"),
                "gs_loop": ("tracked_frame", "map_update", "loop_applied")}
    for node, names in per_node.items():
        expected = sum(n for key, n in fuzzed.items() if key.split("/")[0] in names)
        assert _dropped(counts[node]) >= expected, (node, expected, counts[node])
        assert counts[node].get("dropped_oversized", 0) >= len(names), (node, counts[node])
    assert counts["gs_mapper"].get("dropped_calibration_changed", 0) == 0      # no valid rival got through
    assert counts["gs_tracker"].get("map_gaps", 0) == 0


def test_the_mappers_services_refuse_paths_outside_its_root_a_switched_off_reset_and_bad_poses(suite_run):
    root, _, _ = suite_run
    answers = json.loads((root / "fuzz.json").read_text())["services"]
    assert len(answers) == 8
    for label, (success, message) in answers.items():
        assert success is False, (label, message)
    assert "outside" in answers["save_parent"][1] or "relative" in answers["save_parent"][1]
    assert "relative" in answers["save_absolute"][1] and "switched off" in answers["load_absolute"][1]
    assert "switched off" in answers["reset_switched_off"][1]
    assert "no camera" in answers["render_unknown_camera"][1]
    assert "bad_pose" in answers["render_nan_pose"][1] and "bad_pose" in answers["render_tiny_quaternion"][1]
    assert not Path("/tmp/rigsplat-fuzz-escaped").exists() and not (root / "dds" / "escaped").exists()


def test_the_mapper_answers_parameter_save_and_render_requests_and_publishes_diagnostics_while_it_refines(
        suite_run, tmp_path):
    """Refinement holds the mapper's work for refine_end_seconds; rclpy's parameter services
    and the diagnostics run beside it (a multi-threaded executor, the work in one group), and
    ~/save and ~/render are answered between two of its steps."""
    import copy

    import rclpy
    from gs_node.rosutil import RELIABLE_QOS, message_type
    from tests.ros_processes import start_node
    root, _, _ = suite_run
    long_refinement = copy.deepcopy(FAST)
    long_refinement.setdefault("mapping", {}).update(refine_end_seconds=25.0, refine_end_iterations=0)
    config = tmp_path / "long_refinement.yaml"
    config.write_text(json.dumps(long_refinement))
    mapper = start_node("gs_mapper.node", tmp_path, {"resume": True, "state_dir": str(root / "dds" / "state"),
                                                     "state_root": str(tmp_path / "states"), "config": str(config),
                                                     "idle_refine_s": 0.0, "autosave_every": 0,
                                                     "diagnostics_period_s": 0.5})
    assert mapper.wait_for_log("state loaded", 60), mapper.log()
    rclpy.init()
    node = rclpy.create_node("refine_probe")
    diagnostics = []
    node.create_subscription(message_type("diagnostic_msgs/msg/DiagnosticArray"), "/diagnostics",
                             lambda msg: diagnostics.append(time.monotonic()), RELIABLE_QOS)
    try:
        refine = node.create_client(message_type("std_srvs/srv/Trigger"), "/gs_mapper/refine")
        parameters = node.create_client(message_type("rcl_interfaces/srv/GetParameters"), "/gs_mapper/get_parameters")
        assert refine.wait_for_service(timeout_sec=30.0) and parameters.wait_for_service(timeout_sec=30.0)
        refined = refine.call_async(message_type("std_srvs/srv/Trigger").Request())
        assert mapper.wait_for_log("map refinement: up to", 30), mapper.log()
        asked = time.monotonic()
        answered = parameters.call_async(message_type("rcl_interfaces/srv/GetParameters").Request(
            names=["grid_period_s", "autosave_every"]))
        rclpy.spin_until_future_complete(node, answered, timeout_sec=60.0)
        answer_s = time.monotonic() - asked
        assert answered.done() and not refined.done(), (answer_s, mapper.log())
        assert [v.double_value for v in answered.result().values][:1] == [5.0]
        timings = {}
        map_file, render_view = message_type("gs_interfaces/srv/MapFile"), message_type("gs_interfaces/srv/RenderView")
        for name, srv_type, request in (("save", map_file, map_file.Request(path="during_refine", format="ply")),
                                        ("render", render_view, render_view.Request(camera="mid"))):
            client = node.create_client(srv_type, f"/gs_mapper/{name}")
            assert client.wait_for_service(timeout_sec=30.0)
            asked = time.monotonic()
            future = client.call_async(request)
            rclpy.spin_until_future_complete(node, future, timeout_sec=60.0)
            timings[name] = time.monotonic() - asked
            assert future.done() and future.result().success, (name, mapper.log())
            assert not refined.done(), (name, timings, mapper.log())      # answered during the refinement
        assert (tmp_path / "states" / "during_refine" / "map.ply").stat().st_size > 0
        during = len(diagnostics)
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and not refined.done():
            rclpy.spin_once(node, timeout_sec=0.1)
        assert not refined.done() and len(diagnostics) > during, (len(diagnostics), during)
        rclpy.spin_until_future_complete(node, refined, timeout_sec=120.0)
        assert refined.done() and refined.result().success, mapper.log()
        print(f"get_parameters answered in {answer_s:.2f} s, ~/save (ply) in {timings['save']:.2f} s, ~/render in "
              f"{timings['render']:.2f} s during a 25 s refinement")
    finally:
        node.destroy_node()
        rclpy.shutdown()
        assert mapper.stop() == 0, mapper.log()


def test_no_node_log_holds_a_traceback_or_an_unretrieved_exception(suite_run):
    """Every node stopped cleanly: no callback raised past its boundary, and none finished on
    an entity destroyed under it (rclpy logs that as 'exception was never retrieved')."""
    root, _, _ = suite_run
    for name in ("rig_driver", "gs_tracker", "gs_mapper", "gs_loop"):
        log = (root / "dds" / f"{name}.log").read_text()
        assert "Traceback" not in log and "never retrieved" not in log, (name, log[-3000:])
