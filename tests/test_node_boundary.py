"""The nodes' boundary, in one process: no callback, service or timer ends a node;
the calibration is latched; the mapper's services stay inside their root; a failed save is
counted and costs neither the map nor the outputs."""
from __future__ import annotations

import pytest

from gs_conversions import names, rosmsg
from gs_core.rig import default_rig
from gs_node.rosutil import RELIABLE_QOS, message_type

TRIGGER = "std_srvs/srv/Trigger"


def test_a_raising_callback_service_or_timer_is_counted_and_the_node_goes_on(ros):
    from gs_node.node_base import CountingNode
    from gs_node.parameters import Param
    ros()
    node = CountingNode("boundary_test", {"max_message_mb": Param(1.0, "a small limit to cross")})
    try:
        handled = []

        def decoder_that_fails(data: bytes):
            handled.append(len(data))
            raise RuntimeError("unpack_from requires a buffer of at least 4 bytes")
        sub = node.create_subscription(message_type(names.STRING_TYPE), "boundary_in", decoder_that_fails,
                                       RELIABLE_QOS, raw=True)
        sub.callback(b"abc")
        sub.callback(bytes(2 * 2 ** 20))            # over max_message_mb: never reaches the decoder
        assert handled == [3]
        assert node.counts["dropped_error_RuntimeError"] == 1 and node.counts["dropped_oversized"] == 1
        trigger = message_type(TRIGGER)
        srv = node.create_service(trigger, "~/boom", lambda request, response: 1 / 0)
        answer = srv.callback(trigger.Request(), trigger.Response())
        assert answer.success is False and "ZeroDivisionError" in answer.message
        timer = node.create_timer(1000.0, lambda: [][1])
        timer.callback()
        assert node.counts["dropped_error_ZeroDivisionError"] == 1 and node.counts["dropped_error_IndexError"] == 1
    finally:
        node.destroy_node()


@pytest.fixture
def slam_node(ros):
    """A bare SlamNode, made when the test asks (after it has set the environment)."""
    from gs_node.node_base import SlamNode
    made = []

    def make(name: str):
        ros()
        made.append(SlamNode(name, {}))
        return made[-1]
    yield make
    for node in made:
        node.destroy_node()


def _send_calibration(node, text: str) -> None:
    node._on_calibration(rosmsg.serialize(rosmsg.string_msg(text)))


def test_the_first_calibration_is_latched_and_a_rival_or_a_deeply_nested_one_is_refused(slam_node):
    node = slam_node("latch_test")
    first, rival = default_rig(64, 48), default_rig(80, 60)
    _send_calibration(node, first.to_yaml())
    _send_calibration(node, rival.to_yaml())
    _send_calibration(node, "[" * 50_000 + "]" * 50_000)
    _send_calibration(node, first.to_yaml())               # the same again (a restarted driver): fine
    assert node.rig.to_yaml() == first.to_yaml()
    assert node.counts["dropped_calibration_changed"] == 1 and node.counts["dropped_bad_calibration"] == 1
    assert sum(v for k, v in node.counts.items() if k.startswith("dropped_")) == 2


def test_with_the_runs_key_a_rival_calibration_latched_first_is_refused_and_the_signed_one_taken(slam_node,
                                                                                                 monkeypatch):
    from gs_conversions.authentication import KEY_ENV, Authenticator, new_key
    key = new_key()
    monkeypatch.setenv(KEY_ENV, key)
    node = slam_node("latch_signed_test")
    ours, rival = default_rig(64, 48), default_rig(80, 60)
    _send_calibration(node, rival.to_yaml())                               # a peer's, latched before the run
    _send_calibration(node, Authenticator(bytes.fromhex(new_key())).sign_text(rival.to_yaml()))  # another key's
    assert node.rig is None
    _send_calibration(node, Authenticator(bytes.fromhex(key)).sign_text(ours.to_yaml()))        # rig_driver's
    assert node.rig is not None and node.rig.to_yaml() == ours.to_yaml()
    assert node.counts["dropped_unauthenticated"] == 2, node.counts


@pytest.fixture
def mapper(ros, tmp_path):
    from gs_mapper.node import GsMapper
    ros(["-p", f"out_dir:={tmp_path / 'out'}", "-p", "allow_reset:=false", "-p", "allow_load:=false"])
    node = GsMapper()
    node.on_rig(default_rig(64, 48))
    yield node
    node.destroy_node()


def test_the_mappers_service_paths_stay_inside_the_state_root(mapper, tmp_path):
    root = tmp_path / "out" / "state"
    assert mapper._service_folder("") == str(root)
    assert mapper._service_folder("copy/a") == str(root / "copy" / "a")
    for outside in ("/etc", "../escaped", "copy/../../x", "a\\..\\b"):
        with pytest.raises(ValueError):
            mapper._service_folder(outside)


def test_reset_and_load_can_be_switched_off(mapper):
    trigger, map_file = message_type(TRIGGER), message_type("gs_interfaces/srv/MapFile")
    assert not mapper._reset_service(trigger.Request(), trigger.Response()).success
    assert not mapper._load_service(map_file.Request(path=""), map_file.Response()).success
    assert mapper.counts["service_refused"] == 2


def test_save_and_refine_can_be_switched_off(mapper, tmp_path):
    trigger, map_file = message_type(TRIGGER), message_type("gs_interfaces/srv/MapFile")
    _mapped_frames(mapper, 2)
    mapper.params["allow_save"] = mapper.params["allow_refine"] = False
    saved = mapper._save_service(map_file.Request(path="copy"), map_file.Response())
    refined = mapper._refine_service(trigger.Request(), trigger.Response())
    assert not saved.success and "allow_save" in saved.message
    assert not refined.success and "allow_refine" in refined.message
    assert mapper.counts["service_refused"] == 2 and mapper.counts["refinement_steps"] == 0
    assert not (tmp_path / "out" / "state" / "copy").exists()


def test_set_pose_and_pause_can_be_switched_off(ros):
    from gs_tracker.node import GsTracker
    ros(["-p", "allow_set_pose:=false", "-p", "allow_pause:=false"])
    tracker = GsTracker()
    try:
        set_pose, set_bool = message_type(names.SET_POSE_TYPE), message_type(names.SET_BOOL_TYPE)
        moved = tracker._set_pose_service(set_pose.Request(force=True), set_pose.Response())
        paused = tracker._on_pause(set_bool.Request(data=True), set_bool.Response())
        assert not moved.success and "allow_set_pose" in moved.message
        assert not paused.success and "allow_pause" in paused.message and not tracker.paused
        assert tracker.counts["service_refused"] == 2
    finally:
        tracker.destroy_node()


def test_a_failed_save_is_counted_and_the_outputs_are_written_all_the_same(mapper, tmp_path, monkeypatch):
    import gs_mapper.node as node_module
    from gs_core.sources import simulated
    source = simulated("room", 3.0, None, 2, 64, 48)
    frame = next(iter(source.frames()))
    mapper.builder.add(frame, frame.T_world_rig_gt)

    def disk_full(*_args, **_kwargs):
        raise RuntimeError("PytorchStreamWriter failed writing file data/0: file write failed")
    monkeypatch.setattr(node_module, "save_state", disk_full)
    assert mapper._save(str(tmp_path / "out" / "state")) is None
    mapper.close()                                   # outputs first, then the state (fails again)
    assert mapper.counts["state_save_failed"] == 2
    out = tmp_path / "out"
    assert (out / "trajectory.txt").read_text().count("\n") == 2 and (out / "map.ply").stat().st_size > 1000


def test_a_folder_that_cannot_be_written_stops_the_mapper_at_start_with_a_clear_message(ros, tmp_path):
    from gs_mapper.node import GsMapper
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    ros(["-p", f"out_dir:={blocked / 'out'}"])
    with pytest.raises(SystemExit, match="not writable"):
        GsMapper()


def test_partials_left_by_a_killed_save_are_removed_at_start(ros, tmp_path):
    from gs_mapper.node import GsMapper
    state = tmp_path / "out" / "state"
    state.mkdir(parents=True)
    (state / "mapper_state.pt.partial").write_bytes(b"half")
    ros(["-p", f"out_dir:={tmp_path / 'out'}"])
    node = GsMapper()
    try:
        assert not (state / "mapper_state.pt.partial").exists()
    finally:
        node.destroy_node()


def test_resync_requests_get_at_most_one_snapshot_per_interval(mapper):
    snapshots = []
    mapper._publish_snapshot = lambda: snapshots.append(1)
    request = rosmsg.serialize(rosmsg.string_msg("anyone"))
    for _ in range(50):                              # a flood from anyone on the domain
        mapper._on_resync(request)
    assert len(snapshots) == 1 and mapper.counts["resyncs_throttled"] == 49
    mapper._on_resync(b"\x00")                       # not a request at all: a counted drop
    assert mapper.counts["dropped_undecodable"] == 1 and mapper.counts["resyncs_throttled"] == 49


def test_a_slam_node_takes_half_the_cores_unless_the_config_says_how_many(ros, tmp_path):
    """Tracker and mapper compute side by side: torch's default (a thread per core) in each
    oversubscribes the cores."""
    import os
    import rclpy
    import torch
    from gs_node.node_base import SlamNode
    before = torch.get_num_threads()
    config = tmp_path / "slam.yaml"
    config.write_text("threads: 3\n")
    try:
        ros()
        node = SlamNode("threads_default", {})
        assert node.torch_threads == torch.get_num_threads() == max(1, (os.cpu_count() or 1) // 2)
        node.destroy_node()
        rclpy.shutdown()
        ros(["-p", f"config:={config}"])
        node = SlamNode("threads_set", {})
        assert node.torch_threads == torch.get_num_threads() == 3
        node.destroy_node()
    finally:
        torch.set_num_threads(before)


def _mapped_frames(mapper, count: int) -> None:
    from gs_core.sources import simulated
    source = simulated("room", 3.0, None, count, 64, 48)
    for frame in source.frames():
        mapper.builder.add(frame, frame.T_world_rig_gt)


def test_the_mapper_refines_only_once_no_frame_came_for_a_while(mapper):
    import time
    _mapped_frames(mapper, 3)
    before = mapper.builder.map.colors.detach().clone()
    mapper._last_frame_at = time.monotonic()         # as _on_frame sets it
    mapper._refine_when_idle()
    assert mapper.counts["idle_refinement_steps"] == 0
    mapper._last_frame_at -= mapper.params["idle_after_s"] + 0.1
    mapper._refine_when_idle()
    assert mapper.counts["idle_refinement_steps"] >= 1
    assert not bool((mapper.builder.map.colors.detach() == before).all())
    mapper.config.mapping.refine_end_iterations = mapper._idle_steps + 2     # two steps left this idle spell
    for _ in range(3):
        mapper._refine_when_idle()
    assert mapper._idle_steps == mapper.config.mapping.refine_end_iterations


def test_the_refine_service_spends_the_end_of_scan_budget_and_says_what_it_did(mapper):
    trigger = message_type(TRIGGER)
    assert not mapper._refine_service(trigger.Request(), trigger.Response()).success     # no map yet
    _mapped_frames(mapper, 3)
    mapper.config.mapping.refine_end_iterations = 7
    answer = mapper._refine_service(trigger.Request(), trigger.Response())
    assert answer.success and answer.message.startswith("7 steps over 2 stored frames"), answer.message
    assert mapper.counts["refinement_steps"] == 7


def test_a_frame_is_acknowledged_only_once_a_saved_state_holds_it(mapper, monkeypatch):
    import types

    import gs_mapper.node as node_module
    from gs_conversions import rosmsg
    from gs_core.sources import simulated
    frames = list(simulated("room", 3.0, None, 3, 64, 48).frames())
    acks = []
    mapper._acknowledge = lambda index, stamp: acks.append(index)
    saving = node_module.save_state

    def disk_full(*_args, **_kwargs):
        raise RuntimeError("PytorchStreamWriter failed writing file data/0: file write failed")

    def map_frame(frame):
        msg = types.SimpleNamespace(header=rosmsg.header(rosmsg.stamp_to_ns(frame.timestamp), "map"))
        mapper._map_frame(msg, frame, frame.T_world_rig_gt)
        return msg

    monkeypatch.setattr(node_module, "save_state", disk_full)
    first = map_frame(frames[0])
    map_frame(frames[1])
    assert acks == [] and mapper.counts["state_save_failed"] == 2
    # a resend of an unsaved frame is not acknowledged either
    mapper.parse_tracked_frame = lambda *_args, **_kwargs: (first, frames[0], frames[0].T_world_rig_gt)
    mapper._on_frame(b"")
    assert acks == [] and mapper.counts["resends_not_yet_saved"] == 1
    monkeypatch.setattr(node_module, "save_state", saving)      # the disk has room again
    map_frame(frames[2])
    assert acks == [0, 1, 2] and mapper.counts["states_saved"] == 1
    mapper._on_frame(b"")                                       # now durable: acknowledged again
    assert acks == [0, 1, 2, 0]


def test_a_forged_frame_under_a_far_index_is_dropped_and_the_sequence_maps_on(mapper):
    import types

    from gs_conversions import rosmsg
    from gs_core.sources import simulated
    frames = list(simulated("room", 3.0, None, 6, 64, 48).frames())
    for frame in frames[:5]:
        mapper.builder.add(frame, frame.T_world_rig_gt)
    parsed = {}
    mapper.parse_tracked_frame = lambda *_args, **_kwargs: parsed["next"]

    def receive(frame):
        msg = types.SimpleNamespace(header=rosmsg.header(rosmsg.stamp_to_ns(frame.timestamp), "map"))
        parsed["next"] = (msg, frame, frame.T_world_rig_gt)
        mapper._on_frame(b"")

    forged = types.SimpleNamespace(**vars(frames[4]))
    forged.index = 10**6                                   # frame 4's content under a far index
    receive(forged)
    assert mapper.counts["dropped_implausible_frame"] == 1 and 10**6 not in mapper._waiting
    receive(frames[5])
    assert list(mapper._waiting) == [5]


def test_a_loop_closure_is_decoded_and_held_to_the_poses_the_node_has(mapper):
    import numpy as np

    from gs_conversions import rosmsg_map
    from gs_core.loop import LoopClosureResult
    poses = {i: np.eye(4) for i in range(3)}

    def message(moved: dict, accepted: bool = True) -> bytes:
        result = LoopClosureResult(2, 0, accepted, poses={**poses, **moved})
        return rosmsg.serialize(rosmsg_map.loop_closure(result, 0))

    far = np.eye(4)
    far[0, 3] = 5.0
    assert mapper.vetted_loop_closure(message({}), poses, strict=True).poses.keys() == poses.keys()
    assert mapper.vetted_loop_closure(message({2: far}), poses) is None                # 5 m: no drift
    assert mapper.vetted_loop_closure(message({7: far}), poses, strict=True) is None   # a frame never seen
    assert mapper.vetted_loop_closure(message({7: far}), poses) is not None            # left out, not owned
    assert mapper.vetted_loop_closure(message({2: far}, accepted=False), poses) is None
    assert mapper.vetted_loop_closure(message({2**62: far}), poses) is None            # an index that would wrap
    assert mapper.counts["dropped_bad_value"] == 1
    assert mapper.counts["dropped_implausible_loop"] == 2
    assert sum(v for k, v in mapper.counts.items() if k.startswith("dropped_")) == 3     # the refused one: uncounted


def test_a_state_that_cannot_be_sent_to_the_replicas_is_not_half_loaded(mapper, tmp_path, monkeypatch):
    from gs_core.map_sync import MapPublisher
    from gs_core.pipeline import MapBuilder
    from gs_core.sources import simulated
    from gs_core.state import StateError, save_state
    frame = next(iter(simulated("room", 3.0, None, 1, 64, 48).frames()))
    saved = MapBuilder(mapper.builder.rig, mapper.config, mapper.device)
    saved.add(frame, frame.T_world_rig_gt)
    save_state(tmp_path / "other", saved, MapPublisher())
    before = mapper.builder, mapper.publisher

    def cannot_send():
        raise OverflowError("a version no message holds")
    monkeypatch.setattr(mapper, "_publish_snapshot", cannot_send)
    with pytest.raises(StateError, match="the map is as it was"):
        mapper._load(str(tmp_path / "other"))
    assert (mapper.builder, mapper.publisher) == before and mapper.counts["states_loaded"] == 0


def test_the_mapper_provides_what_its_services_mixin_takes(mapper):
    from gs_mapper.services import MapperServicesHost
    assert isinstance(mapper, MapperServicesHost)


def test_the_rig_driver_provides_what_its_live_inputs_mixin_takes(ros, tmp_path):
    from rig_driver.live import LiveInputsHost
    from rig_driver.node import RigDriver
    default_rig(64, 48).save(tmp_path / "rig.yaml")
    ros(["-p", "source:=live", "-p", f"calibration:={tmp_path / 'rig.yaml'}"])
    driver = RigDriver()
    try:
        assert isinstance(driver, LiveInputsHost)
    finally:
        driver.destroy_node()


def test_a_loop_closure_naming_frames_not_yet_mapped_waits_for_its_ends_and_moves_the_waiting(mapper):
    """A live mapper is behind the loop server: the closure is not refused, it is applied once
    both ends of its edge are mapped (they are mapped first), and the frames still waiting
    move with it."""
    import types

    import numpy as np

    from gs_conversions import rosmsg_map
    from gs_core.geometry import invert, make_transform, rotation_about_axis
    from gs_core.loop import LoopClosureResult
    from gs_core.loop.pose_graph import Edge
    from gs_core.sources import simulated
    frames = list(simulated("room", 3.0, None, 9, 64, 48).frames())
    for frame in frames[:5]:
        mapper.builder.add(frame, frame.T_world_rig_gt)
    for frame in frames[5:]:                   # tracked, sent, not mapped yet
        msg = types.SimpleNamespace(header=rosmsg.header(rosmsg.stamp_to_ns(frame.timestamp), "map"))
        mapper._waiting[frame.index] = (msg, frame, frame.T_world_rig_gt)
    truth = {frame.index: frame.T_world_rig_gt for frame in frames}
    nudge = make_transform(rotation_about_axis(np.array([0.0, 0.0, 1.0]), np.radians(0.05)),
                           np.array([0.002, 0.0, 0.0]))
    corrected = {i: T if i == 0 else nudge @ T for i, T in truth.items()}
    edge = Edge(0, 7, invert(corrected[0]) @ corrected[7], "loop")
    proposal = LoopClosureResult(7, 0, True, loop_edge=edge, poses=corrected)
    mapper._on_proposal(rosmsg.serialize(rosmsg_map.loop_closure(proposal, 0)))
    assert mapper.counts["loops_deferred"] == 1 and mapper.counts["loops_applied"] == 0
    assert mapper.counts.get("dropped_implausible_loop", 0) == 0
    mapper._map_next()                          # the edge's end first, not the coverage order
    assert 7 in mapper.builder.poses and mapper.counts["frames_mapped"] == 1
    mapper._map_next()                          # both ends mapped: applied before the next frame
    assert mapper.counts["loops_applied"] == 1 and mapper.counts["frames_mapped"] == 1
    assert sorted(mapper._waiting) == [5, 6, 8] and mapper.counts["waiting_frames_corrected"] == 3
    for index in (5, 6, 8):                     # moved as their nearest mapped frame moved
        near = min(mapper.builder.poses, key=lambda i: (abs(i - index), -i))
        expected = mapper.builder.poses[near] @ invert(truth[near]) @ truth[index]
        np.testing.assert_allclose(mapper._waiting[index][2], expected, atol=1e-9)
        assert not np.allclose(mapper._waiting[index][2], truth[index], atol=1e-6)


def test_a_between_steps_service_is_answered_by_long_work_between_two_of_its_steps(ros):
    """~/save and ~/render during a 60 s ~/refine: the call is handed to the work, which runs
    it between two steps under its lock; with no work running the caller runs it itself."""
    import threading
    import time

    from gs_node.node_base import CountingNode
    ros()
    node = CountingNode("handoff_test", {})
    try:
        trigger = message_type(TRIGGER)
        ran_in = []

        def answer(request, response):
            assert node.work_lock.locked()            # as any work: under the lock
            ran_in.append(threading.current_thread().name)
            response.success, response.message = True, "answered"
            return response
        service = node.create_service(trigger, "~/between", answer, between_steps=True)
        assert service.callback(trigger.Request(), trigger.Response()).success
        assert ran_in == [threading.current_thread().name]
        stop, steps = threading.Event(), []

        def long_work():
            with node.work_lock:
                while not stop.is_set():
                    time.sleep(0.05)                  # one step
                    steps.append(1)
                    node.serve_between_steps()
        worker = threading.Thread(target=long_work, name="long_work")
        worker.start()
        try:
            while not steps:
                time.sleep(0.01)
            answered = service.callback(trigger.Request(), trigger.Response())
            assert answered.success and ran_in[-1] == "long_work"
            assert worker.is_alive() and not stop.is_set()      # answered while the work went on
        finally:
            stop.set()
            worker.join()
        assert node._handoffs == []
    finally:
        node.destroy_node()
