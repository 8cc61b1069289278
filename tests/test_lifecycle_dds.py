"""Lifecycle nodes, ~/pause and ~/set_pose over DDS.

A lifecycle node (`lifecycle:=true`) starts unconfigured, reads its parameters and creates its
topics on configure, publishes only while active, and lets go of its topics on cleanup; the
launcher drives configure and activate (`rigsplat launch --lifecycle`) and names a node that
refuses; a paused tracker drops frames (counted, on /diagnostics) and ~/set_pose re-bases it.

Each test is on a ROS_DOMAIN_ID of its own (the own_domain_id fixture): nothing an earlier
test left (a latched calibration, a service of a node not yet undiscovered) can answer here.
The in-process tests spin every node on one executor and shut all of it down after."""
from __future__ import annotations

import json
import time

import numpy as np
import pytest

from gs_conversions import names
from rigsplat.launch import LaunchError, launch
from gs_node.ros_env import claim_domain_id, release_domain_id
from tests.helpers import FAST_SLAM

# rig_driver's simulator, small, looped, at half its 30 Hz: frames keep coming for as long as a test needs.
SIM = {"source": "sim", "sim_width": 80, "sim_height": 60, "sim_deg": 3.0, "loop": True, "rate": 0.5}


class Graph:
    """rclpy in this process on its own domain: nodes added to one executor, all of it shut
    down by close() (nodes closed and destroyed, the executor, the context)."""

    def __init__(self, domain_id: int, params: dict[str, dict] | None = None, tmp_path=None):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        self.rclpy = rclpy
        args = ["test", "--ros-args"]
        if params:          # per node, as a params file: a node refuses what it does not declare
            path = tmp_path / "params.yaml"
            path.write_text(json.dumps({node: {"ros__parameters": values} for node, values in params.items()}))
            args += ["--params-file", str(path)]
        rclpy.init(args=args, domain_id=domain_id)
        self.executor = SingleThreadedExecutor()
        self.nodes: list = []
        self.probe = self.add(rclpy.create_node("lifecycle_probe"))

    def add(self, node):
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def spin(self, seconds: float, until=lambda: False) -> bool:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if until():
                return True
            self.executor.spin_once(timeout_sec=0.05)
        return bool(until())

    def call(self, srv_type: str, service: str, request=None, timeout_s: float = 30.0):
        from gs_node.rosutil import message_type
        kind = message_type(srv_type)
        client = self.probe.create_client(kind, service)
        try:
            assert self.spin(timeout_s, client.service_is_ready), f"no service {service}"
            future = client.call_async(request if request is not None else kind.Request())
            assert self.spin(timeout_s, future.done), f"no answer from {service}"
            return future.result()
        finally:
            self.probe.destroy_client(client)

    def state(self, node: str) -> str:
        return self.call(names.GET_STATE_TYPE, f"{node}/get_state").current_state.label

    def change(self, node: str, transition: str) -> bool:
        from lifecycle_msgs.msg import Transition
        from gs_node.rosutil import message_type
        # By label: 'shutdown' is a transition of every primary state (each with its own id).
        request = message_type(names.CHANGE_STATE_TYPE).Request(transition=Transition(label=transition))
        return self.call(names.CHANGE_STATE_TYPE, f"{node}/change_state", request).success

    def services(self) -> set[str]:
        return {name for name, _ in self.probe.get_service_names_and_types()}

    def listen(self, topic: str, typename: str, qos=None) -> list:
        from gs_node.rosutil import RELIABLE_QOS, message_type
        seen: list = []
        self.probe.create_subscription(message_type(typename), topic, seen.append, qos or RELIABLE_QOS)
        return seen

    def close(self) -> None:
        for node in reversed(self.nodes):
            close = getattr(node, "close", None)
            if close is not None:
                close()          # rig_driver: joins its replay thread before its publishers go
        self.executor.shutdown(timeout_sec=2.0)
        for node in reversed(self.nodes):
            node.destroy_node()
        if self.rclpy.ok():
            self.rclpy.shutdown()


@pytest.fixture
def graph(own_domain_id, tmp_path):
    made: list[Graph] = []

    def start(params: dict[str, dict] | None = None) -> Graph:
        made.append(Graph(own_domain_id, params, tmp_path))
        return made[-1]
    yield start
    for g in made:
        g.close()


def test_a_lifecycle_rig_driver_reads_its_parameters_on_configure_and_publishes_only_while_active(graph):
    from rclpy.parameter import Parameter
    from rig_driver.node import RigDriver
    from gs_node.rosutil import LATCHED_QOS
    g = graph({"rig_driver": {**SIM, "lifecycle": True}})
    driver = g.add(RigDriver())
    assert g.state("rig_driver") == "unconfigured"
    # Set while unconfigured, read by configure: the frames go where it now says.
    assert driver.set_parameters([Parameter("topic_prefix", value="rig2")])[0].successful
    assert not driver.set_parameters([Parameter("output_reliability", value="sometimes")])[0].successful
    frames = g.listen("rig2/frame", names.RIG_FRAME_TYPE)
    calibration = g.listen("rig2/calibration", names.STRING_TYPE, LATCHED_QOS)
    diagnostics = g.listen(names.DIAGNOSTICS_TOPIC, names.DIAGNOSTIC_ARRAY_TYPE)

    def said(words: str) -> bool:
        return any(s.name == "/rig_driver" and words in s.message for m in diagnostics for s in m.status)
    g.spin(2.0)
    assert "/rig_driver/get_state" in g.services() and "/rig_driver/pause" not in g.services()
    assert g.probe.count_publishers("rig2/frame") == 0 and not frames

    assert g.change("rig_driver", "configure") and g.state("rig_driver") == "inactive"
    assert g.spin(10.0, lambda: g.probe.count_publishers("rig2/frame") == 1)
    assert not driver.set_parameters([Parameter("rate", value=5.0)])[0].successful      # configured: read
    g.spin(2.0)
    assert not frames and not calibration, "an inactive node published"
    assert "/rig_driver/pause" in g.services()
    assert g.spin(10.0, lambda: said("inactive (lifecycle)")), [s.message for m in diagnostics for s in m.status]

    assert g.change("rig_driver", "activate") and g.state("rig_driver") == "active"
    assert g.spin(60.0, lambda: len(frames) >= 3), driver.counts
    assert len(calibration) == 1

    assert g.change("rig_driver", "deactivate") and g.state("rig_driver") == "inactive"
    g.spin(1.0)          # a frame already on its way
    held = len(frames)
    g.spin(2.0)
    assert len(frames) == held, "the replay went on while inactive"
    assert g.change("rig_driver", "activate")
    assert g.spin(30.0, lambda: len(frames) >= held + 2), "the replay did not go on once active again"
    # Paused, a replay holds its next frame; resumed, it goes on.
    assert g.call(names.SET_BOOL_TYPE, "rig_driver/pause", _set_bool(True)).success
    g.spin(1.0)
    held = len(frames)
    assert g.spin(10.0, lambda: said("paused"))
    assert len(frames) == held, "a paused replay went on"
    assert g.call(names.SET_BOOL_TYPE, "rig_driver/pause", _set_bool(False)).success
    assert g.spin(30.0, lambda: len(frames) >= held + 2), "the replay did not go on once resumed"

    assert g.change("rig_driver", "deactivate") and g.change("rig_driver", "cleanup")
    assert g.state("rig_driver") == "unconfigured"
    assert g.spin(10.0, lambda: g.probe.count_publishers("rig2/frame") == 0), "cleanup left its publishers"
    assert driver._thread is None or not driver._thread.is_alive()
    assert g.change("rig_driver", "shutdown") and driver.finished


def test_a_lifecycle_node_that_cannot_configure_says_why_and_stays_unconfigured(graph, tmp_path):
    from gs_mapper.node import GsMapper
    g = graph({"gs_mapper": {"lifecycle": True, "config": str(tmp_path / "missing.yaml")}})
    mapper = g.add(GsMapper())
    assert not g.change("gs_mapper", "configure")
    assert g.state("gs_mapper") == "unconfigured"
    assert not mapper.configured and mapper._entities is None          # what it had made, destroyed


def test_a_plain_node_is_active_at_once_and_has_no_lifecycle_services(graph):
    from gs_loop.node import GsLoop
    g = graph()
    node = g.add(GsLoop())
    assert node.active and node.configured and not node.lifecycle
    assert g.spin(20.0, lambda: "/gs_loop/describe_parameters" in g.services())
    assert "/gs_loop/get_state" not in g.services() and "/gs_loop/change_state" not in g.services()
    assert node.describe_parameters(["config"])[0].read_only


def _mount_pose(msg) -> np.ndarray:
    from gs_core.geometry import make_transform, quaternion_to_matrix
    p, q = msg.pose.position, msg.pose.orientation
    return make_transform(quaternion_to_matrix(np.array([q.x, q.y, q.z, q.w])), np.array([p.x, p.y, p.z]))


def _pose_request(T: np.ndarray, frame_id: str = "map", force: bool = False):
    from gs_core.geometry import matrix_to_quaternion
    from gs_node.rosutil import message_type
    request = message_type(names.SET_POSE_TYPE).Request()
    request.pose.header.frame_id = frame_id
    request.force = force
    q = matrix_to_quaternion(T[:3, :3])
    p = request.pose.pose
    p.position.x, p.position.y, p.position.z = (float(v) for v in T[:3, 3])
    p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = (float(v) for v in q)
    return request


def _rotation_deg(A: np.ndarray, B: np.ndarray) -> float:
    R = A[:3, :3].T @ B[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def test_a_paused_tracker_drops_frames_and_set_pose_rebases_it(graph, tmp_path, one_torch_thread):
    """No mapper: the geometric tracker aligns each frame to its own last ones. Paused, the
    frames are dropped_paused (and /diagnostics says so); set_pose puts the mount where it
    is told, map -> odom takes the jump (odom -> mount does not move), and the next frames
    are tracked from there: the mount of the simulated rig stands still, so their mount
    poses stay at the pose set."""
    from gs_tracker.node import GsTracker
    from rig_driver.node import RigDriver
    config = tmp_path / "fast.yaml"
    # The absolute encoder prior (T_world_base Rot(axis, angle)): a tracker re-based without
    # its encoder anchor is pulled back to the old pose by it (1.4 m here), not only biased.
    config.write_text(json.dumps({**FAST_SLAM, "tracking": {**FAST_SLAM["tracking"], "encoder_prior": "absolute"}}))
    g = graph({"rig_driver": SIM, "gs_tracker": {"config": str(config)}})
    g.add(RigDriver())
    tracker = g.add(GsTracker())
    poses = g.listen(names.POSE_TOPIC, names.POSE_STAMPED_TYPE)
    odometry = g.listen(names.ODOMETRY_TOPIC, names.ODOMETRY_TYPE)
    diagnostics = g.listen(names.DIAGNOSTICS_TOPIC, names.DIAGNOSTIC_ARRAY_TYPE)

    def tracked() -> int:
        return tracker.counts["frames_tracked"]
    assert g.spin(120.0, lambda: tracked() >= 3), dict(tracker.counts)
    assert tracker.counts["frames_failed"] == 0, dict(tracker.counts)

    assert g.call(names.SET_BOOL_TYPE, "gs_tracker/pause", _set_bool(True)).success
    before = tracked()
    assert g.spin(30.0, lambda: tracker.counts["dropped_paused"] >= 3), dict(tracker.counts)
    assert tracked() == before

    def paused_status() -> bool:
        return any(s.name == "/gs_tracker" and "paused" in s.message and
                   any(v.key == "dropped_paused" and int(v.value) > 0 for v in s.values)
                   for m in diagnostics for s in m.status)
    assert g.spin(10.0, paused_status), [s.message for m in diagnostics for s in m.status]
    assert g.call(names.SET_BOOL_TYPE, "gs_tracker/pause", _set_bool(False)).success
    dropped = tracker.counts["dropped_paused"]
    assert g.spin(60.0, lambda: tracked() >= before + 2), dict(tracker.counts)
    assert tracker.counts["dropped_paused"] == dropped

    refused = g.call(names.SET_POSE_TYPE, "gs_tracker/set_pose", _pose_request(np.eye(4), frame_id="odom"))
    assert not refused.success and "'odom'" in refused.message
    # Where the mount is said to be: 1.2 m away and turned 40 degrees about the vertical.
    turn = np.radians(40.0)
    T_set = np.eye(4)
    T_set[:3, :3] = [[np.cos(turn), -np.sin(turn), 0.0], [np.sin(turn), np.cos(turn), 0.0], [0.0, 0.0, 1.0]]
    T_set[:3, 3] = [1.0, -0.6, 0.3]
    # that far from the tracked pose only with force: anyone on the domain may call the service
    refused = g.call(names.SET_POSE_TYPE, "gs_tracker/set_pose", _pose_request(T_set))
    assert not refused.success and "set force" in refused.message, refused.message
    seen = len(poses)
    answer = g.call(names.SET_POSE_TYPE, "gs_tracker/set_pose", _pose_request(T_set, force=True))
    assert answer.success, answer.message
    assert g.spin(10.0, lambda: any(np.allclose(_mount_pose(m), T_set, atol=1e-6) for m in poses[seen:])), \
        "set_pose did not publish the pose it was given"
    first = next(i for i in range(seen, len(poses)) if np.allclose(_mount_pose(poses[i]), T_set, atol=1e-6))
    # odom -> mount is continuous: the frame re-based has the odometry it had, the jump went into map -> odom.
    def same_frame() -> list:
        return [m for m in odometry if m.header.stamp == poses[first].header.stamp]
    assert g.spin(10.0, lambda: len(same_frame()) == 2), len(same_frame())          # as tracked, and re-based
    same_frame = same_frame()
    np.testing.assert_allclose(_mount_pose(same_frame[1].pose), _mount_pose(same_frame[0].pose), atol=1e-6)
    assert not np.allclose(_mount_pose(poses[first - 1]), T_set, atol=0.1)          # it did move the pose
    after = tracked()
    assert g.spin(60.0, lambda: tracked() >= after + 4), dict(tracker.counts)
    g.spin(0.5)
    later = [_mount_pose(m) for m in poses[first + 1:]]
    assert len(later) >= 4
    for T in later:
        assert np.linalg.norm(T[:3, 3] - T_set[:3, 3]) < 0.03, (T[:3, 3], T_set[:3, 3])
        assert _rotation_deg(T, T_set) < 1.0, _rotation_deg(T, T_set)
    assert tracker.counts["poses_set"] == 1 and tracker.counts["frames_failed"] == 0


def test_set_pose_before_the_first_frame_is_the_first_frames_pose(graph, tmp_path, one_torch_thread):
    from gs_tracker.node import GsTracker
    from rig_driver.node import RigDriver
    config = tmp_path / "fast.yaml"
    config.write_text(json.dumps(FAST_SLAM))
    g = graph({"rig_driver": SIM, "gs_tracker": {"config": str(config)}})
    tracker = g.add(GsTracker())
    poses = g.listen(names.POSE_TOPIC, names.POSE_STAMPED_TYPE)
    T_set = np.eye(4)
    T_set[:3, 3] = [-2.0, 0.5, 0.8]
    answer = g.call(names.SET_POSE_TYPE, "gs_tracker/set_pose", _pose_request(T_set))
    assert answer.success and "first frame" in answer.message, answer.message
    g.add(RigDriver())          # the frames (and the calibration) only now
    assert g.spin(120.0, lambda: len(poses) >= 3), dict(tracker.counts)
    np.testing.assert_allclose(_mount_pose(poses[0]), T_set, atol=1e-6)
    for msg in poses[1:]:
        assert np.linalg.norm(_mount_pose(msg)[:3, 3] - T_set[:3, 3]) < 0.03


def _set_bool(value: bool):
    from gs_node.rosutil import message_type
    return message_type(names.SET_BOOL_TYPE).Request(data=value)


FRAMES = 6
SOURCE = {"source": "sim", "sim_scene": "room", "sim_deg": 3.0, "sim_frames": FRAMES, "sim_width": 80,
          "sim_height": 60}


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    """The same lockstep run launched with lifecycle nodes and with plain ones, each on a domain of its own."""
    root = tmp_path_factory.mktemp("lifecycle")
    config = root / "fast.yaml"
    config.write_text(json.dumps(FAST_SLAM))
    runs = {}
    for name, lifecycle in (("lifecycle", True), ("plain", False)):
        domain = claim_domain_id()
        try:
            runs[name] = launch(SOURCE, root / name, lifecycle=lifecycle, lockstep=True, config=str(config),
                                expected_frames=FRAMES, progress=False, timeout_s=600, domain_id=domain)
        finally:
            release_domain_id(domain)
    return root, runs


def test_a_lifecycle_launch_configures_and_activates_every_node_and_gives_the_plain_trajectory(two_runs):
    root, runs = two_runs
    for run in runs.values():
        assert run["frames_acknowledged"] == FRAMES, run
        assert all(code == 0 for code in run["exit_codes"].values()), run["exit_codes"]
    for name in ("gs_tracker", "gs_mapper", "gs_loop", "rig_driver"):
        log = (root / "lifecycle" / f"{name}.log").read_text()
        assert "lifecycle: configure done" in log and "lifecycle: activate done" in log, (name, log[-2000:])
        assert "lifecycle:" not in (root / "plain" / f"{name}.log").read_text(), name
    a, b = (np.loadtxt(root / name / "trajectory.txt", comments="#")[:, 1:] for name in ("lifecycle", "plain"))
    assert a.shape == b.shape == (FRAMES, 7)
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)


def test_a_lifecycle_launch_names_the_node_that_refuses_to_configure(tmp_path, own_domain_id):
    with pytest.raises(LaunchError) as refused:
        launch(SOURCE, tmp_path / "out", lifecycle=True, lockstep=True, progress=False, timeout_s=300,
               domain_id=own_domain_id, node_parameters={"gs_mapper": {"config": str(tmp_path / "missing.yaml")}})
    message = str(refused.value)
    assert "gs_mapper" in message and "'configure' refused" in message, message
    assert "missing.yaml" in message, message          # from the mapper's log
