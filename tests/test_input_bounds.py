"""Validation where data comes in: every case here was accepted before."""
import numpy as np
import pytest
import torch

from gs_conversions import names, rosmsg, rosmsg_map
from gs_core.geometry import rotation_about_axis
from gs_core.loop import LoopClosureResult
from gs_core.loop.plausibility import implausible_correction
from gs_core.map_sync import MAX_GAUSSIANS, GaussianBlock, MapDelta, MapPublisher, MapReplica
from gs_core.gaussian_map import GaussianMap
from gs_core.rig import CalibrationError, Rig, default_rig


def _pose(x=0.0, yaw_deg=0.0):
    T = np.eye(4)
    T[:3, :3] = rotation_about_axis(np.array([0.0, 0.0, 1.0]), np.deg2rad(yaw_deg))
    T[0, 3] = x
    return T


def _parsed_pose(mutate):
    msg = rosmsg.pose_msg(_pose(1.0))
    mutate(msg)
    return rosmsg.pose_from_msg(rosmsg.deserialize(rosmsg.serialize(msg),
                                                    "geometry_msgs/msg/Pose"))


@pytest.mark.parametrize("mutate", [
    lambda m: setattr(m.position, "x", 1e300),
    lambda m: (setattr(m.orientation, "x", 1e-6), setattr(m.orientation, "y", 0.0),
               setattr(m.orientation, "z", 0.0), setattr(m.orientation, "w", 0.0)),
    lambda m: setattr(m.orientation, "w", 2.0),
    lambda m: setattr(m.position, "y", float("inf")),
])
def test_poses_far_away_or_with_a_non_unit_quaternion_are_refused(mutate):
    with pytest.raises(rosmsg.MessageError, match="bad_pose"):
        _parsed_pose(mutate)


def test_a_unit_pose_within_range_is_taken():
    np.testing.assert_allclose(_parsed_pose(lambda m: None), _pose(1.0), atol=1e-12)


def _block(n=3, means=0.0, ids=None):
    return GaussianBlock(np.arange(1, n + 1) if ids is None else np.asarray(ids, np.int64),
                         np.full((n, 3), means, np.float32), np.full(n, -4.0, np.float32),
                         np.full((n, 3), 0.5, np.float32), np.zeros(n, np.float32), np.zeros(n, np.int64),
                         np.zeros(n))


def _roundtrip(delta: MapDelta):
    return rosmsg.deserialize(rosmsg.serialize(rosmsg_map.map_update(delta, 1)),
                              names.MAP_UPDATE_TYPE)


def test_map_update_ids_and_versions_that_would_wrap_are_refused():
    msg = _roundtrip(MapDelta(1, 0, False, _block()))
    msg.added.ids = np.array([1, 2, 2 ** 63 + 5], dtype=np.uint64)
    with pytest.raises(rosmsg.MessageError, match="below 2"):
        rosmsg_map.map_delta_from_msg(msg)
    rogue = _roundtrip(MapDelta(1, 1, True, _block()))
    rogue.version = rogue.base_version = 2 ** 64 - 1
    with pytest.raises(rosmsg.MessageError, match="versions"):
        rosmsg_map.map_delta_from_msg(rogue)


def test_a_map_update_of_more_gaussians_than_a_map_holds_is_refused_before_it_is_read():
    msg = _roundtrip(MapDelta(1, 0, False, _block()))
    msg.added.ids = np.arange(MAX_GAUSSIANS + 1, dtype=np.uint64)
    with pytest.raises(rosmsg.MessageError, match="at most"):
        rosmsg_map.map_delta_from_msg(msg)


def test_a_rogue_snapshot_with_absurd_means_leaves_the_replica_as_it_was():
    gmap = GaussianMap()
    gmap.append(torch.zeros(2, 3), torch.full((2,), -4.0), torch.full((2, 3), 0.5), torch.zeros(2),
                anchor_frame=0, anchor_time=0.0)
    publisher, replica = MapPublisher(), MapReplica()
    publisher.delta(gmap)
    replica.apply(publisher.snapshot(gmap))
    before = replica.map.means.detach().clone()
    with pytest.raises(ValueError, match="means beyond"):
        replica.apply(MapDelta(5, 5, True, _block(means=1e30)))
    with pytest.raises(ValueError, match="versions"):
        replica.apply(MapDelta(2 ** 63, 2 ** 63, True, _block()))
    assert replica.version == 1 and np.array_equal(replica.map.means.detach().numpy(), before.numpy())


def test_loop_closures_that_move_frames_too_far_or_move_the_first_frame_are_implausible():
    old = {0: _pose(), 1: _pose(0.01, 3.0), 2: _pose(0.02, 6.0)}
    assert implausible_correction({1: _pose(0.012, 3.05), 2: _pose(0.023, 6.1)}, old) is None
    assert "would move" in implausible_correction({2: _pose(5.0, 6.0)}, old)
    assert "would move" in implausible_correction({2: _pose(0.02, 26.0)}, old)
    assert "first frame" in implausible_correction({0: _pose(0.005), 1: old[1]}, old)
    assert "never seen" in implausible_correction({7: _pose()}, old)
    skewed = _pose(0.02, 6.0)
    skewed[:3, :3] *= 1.5
    assert "rigid" in implausible_correction({2: skewed}, old)
    nan = _pose(0.02, 6.0)
    nan[1, 3] = np.nan
    assert "finite" in implausible_correction({2: nan}, old)


def test_a_calibration_with_huge_cameras_or_deep_nesting_is_refused():
    data = default_rig(64, 48).to_dict()
    data["rig"]["cameras"][0]["width"] = data["rig"]["cameras"][0]["height"] = 10 ** 9
    with pytest.raises(CalibrationError, match="width"):
        Rig.from_dict(data, "rig.yaml")
    with pytest.raises(CalibrationError, match="nested too deeply"):
        Rig.from_yaml("[" * 50_000 + "]" * 50_000, "calibration topic")
    with pytest.raises(CalibrationError, match="at most"):
        Rig.from_yaml("#" * (2 << 20), "calibration topic")


def test_images_and_camera_info_beyond_any_sensor_are_refused():
    huge = rosmsg.msg_class(names.IMAGE_TYPE)(header=rosmsg.header(1, "cam"), height=10 ** 6, width=10 ** 6,
                                           encoding="rgb8", is_bigendian=0, step=3 * 10 ** 6,
                                           data=np.zeros(3, np.uint8))
    with pytest.raises(rosmsg.MessageError, match="bad_size"):
        rosmsg.color_to_numpy(huge)
    info = rosmsg.camera_info(default_rig(64, 48).camera("mid"), 1, "cam")
    info.width = 10 ** 9
    with pytest.raises(rosmsg.MessageError, match="bad_camera_info"):
        rosmsg.camera_model_from_info(info, "mid", np.eye(4))


def test_a_loop_closure_message_with_wrapping_frame_indices_is_refused():
    msg = rosmsg_map.loop_closure(LoopClosureResult(frame=3, partner=0, accepted=True, poses={1: _pose()}), 1)
    msg.frame_indices = np.array([2 ** 63 + 1], dtype=np.uint64)
    with pytest.raises(rosmsg.MessageError, match="below 2"):
        rosmsg_map.loop_closure_from_msg(rosmsg.deserialize(rosmsg.serialize(msg),
                                                            names.LOOP_CLOSURE_TYPE))


def test_an_acknowledgement_of_a_frame_not_yet_sent_does_not_advance_a_lockstep_replay():
    import threading
    from gs_core.pacing import Pacer
    pacer = Pacer(lockstep=True, ack_timeout_s=0.2)
    pacer.sending(1_000)
    assert pacer.acknowledge(2 ** 62) is False              # forged: ahead of every frame sent
    assert pacer.wait_for_ack(1_000, threading.Event()) is False and pacer.ack_timeouts == 1
    assert pacer.acknowledge(1_000) is True
    assert pacer.wait_for_ack(1_000, threading.Event()) is True
    # A consumer's stamp went through float seconds: 256 ns past the one sent, still an answer.
    sent = rosmsg.stamp_to_ns(1.7e9 + 3 / 30)
    echoed = rosmsg.stamp_to_ns(sent * 1e-9)
    assert echoed - sent == 256
    pacer.sending(sent)
    assert pacer.acknowledge(echoed) is True and pacer.wait_for_ack(sent, threading.Event()) is True
