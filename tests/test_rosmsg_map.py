"""The SLAM's messages survive CDR: map updates, loop closures, tracked frames, the map cloud."""
import numpy as np
import pytest
import torch

from gs_conversions import names, rosmsg, rosmsg_map
from gs_core.gaussian_map import GaussianMap
from gs_core.geometry import make_transform, rotation_about_axis
from gs_core.loop import Edge, LoopClosureResult
from gs_core.map_sync import MapPublisher, MapReplica
from gs_core.rig import default_rig
from tests.helpers import synthetic_frames


def _roundtrip(message, typename):
    return rosmsg.deserialize(rosmsg.serialize(message), typename)


def _map(count=30):
    gmap = GaussianMap()
    rng = np.random.default_rng(0)
    gmap.append(torch.tensor(rng.normal(size=(count, 3)), dtype=torch.float32), torch.full((count,), -3.0),
                torch.tensor(rng.random((count, 3)), dtype=torch.float32), torch.zeros(count), 4, 12.5)
    return gmap


def test_a_replica_fed_through_cdr_equals_the_owner():
    owner, publisher, replica = _map(), MapPublisher(), MapReplica()
    for step in range(2):
        delta = publisher.delta(owner)
        replica.apply(rosmsg_map.map_delta_from_msg(_roundtrip(rosmsg_map.map_update(delta, 10**9),
                                                               names.MAP_UPDATE_TYPE)))
        with torch.no_grad():
            owner.means[:5] += 0.01
        owner.keep(torch.arange(len(owner)) != 7 + step)
    replica.apply(rosmsg_map.map_delta_from_msg(_roundtrip(rosmsg_map.map_update(publisher.delta(owner), 10**9),
                                                           names.MAP_UPDATE_TYPE)))
    assert torch.equal(replica.map.ids, owner.ids)
    torch.testing.assert_close(replica.map.means.detach(), owner.means.detach())


def test_malformed_map_updates_are_refused_with_a_reason():
    owner, publisher = _map(4), MapPublisher()
    msg = _roundtrip(rosmsg_map.map_update(publisher.delta(owner), 1), names.MAP_UPDATE_TYPE)
    msg.added.log_scales = msg.added.log_scales[:3]
    with pytest.raises(rosmsg.MessageError, match="log_scales") as caught:
        rosmsg_map.map_delta_from_msg(msg)
    assert caught.value.reason == "bad_size"
    msg = _roundtrip(rosmsg_map.map_update(publisher.snapshot(owner), 1), names.MAP_UPDATE_TYPE)
    msg.added.means = msg.added.means.copy()     # parsed arrays are read-only views
    msg.added.means[0] = np.nan
    with pytest.raises(rosmsg.MessageError) as caught:
        rosmsg_map.map_delta_from_msg(msg)
    assert caught.value.reason == "bad_value"


def test_loop_closures_carry_the_edge_and_the_corrected_poses():
    poses = {k: make_transform(rotation_about_axis(np.array([0, 0, 1.0]), 0.1 * k), np.array([0.01 * k, 0, 0]))
             for k in range(5)}
    result = LoopClosureResult(frame=4, partner=0, accepted=True, loop_edge=Edge(0, 4, poses[4], "loop"),
                               correction_m=0.002, poses=poses)
    accepted, parsed = rosmsg_map.loop_closure_from_msg(
        _roundtrip(rosmsg_map.loop_closure(result, 5), names.LOOP_CLOSURE_TYPE))
    assert accepted and sorted(parsed) == list(range(5))
    for k in poses:
        np.testing.assert_allclose(parsed[k], poses[k], atol=1e-9)


def test_a_tracked_frame_keeps_the_frame_and_its_pose():
    rig = default_rig(16, 12)
    frame = synthetic_frames(rig, 1)[0]
    T = make_transform(np.eye(3), np.array([1.0, 2.0, 3.0]))
    msg = _roundtrip(rosmsg_map.tracked_frame(rosmsg.rig_frame(frame, rig), T, "keyframe", 7),
                     names.TRACKED_FRAME_TYPE)
    parsed, _ = rosmsg.rig_frame_from_msg(msg.frame, rig)
    np.testing.assert_array_equal(parsed.images["mid"].rgb, frame.images["mid"].rgb)
    np.testing.assert_allclose(rosmsg.pose_from_msg(msg.pose), T)
    assert msg.kind == "keyframe"


def test_the_map_cloud_has_named_float_fields_for_viewers():
    from gs_core.map_sync import GaussianBlock
    block = GaussianBlock.of(_map(6))
    msg = _roundtrip(rosmsg_map.map_cloud(block, 3), names.POINT_CLOUD2_TYPE)
    points = rosmsg_map.cloud_points(msg)
    assert list(points) == list(rosmsg_map.CLOUD_FIELDS) and msg.width == 6
    np.testing.assert_allclose(points["x"], block.means[:, 0])
    np.testing.assert_allclose(points["opacity"], 0.5)
    np.testing.assert_allclose(points["scale"], np.exp(-3.0), rtol=1e-6)
    rgb = points["rgb"].view(np.uint32)
    np.testing.assert_array_equal((rgb >> 16) & 255, np.round(block.colors[:, 0] * 255).astype(np.uint32))
