import numpy as np
import pytest

from gs_conversions import names, rosmsg
from tests.helpers import small_rig, synthetic_frames


def test_rig_frame_round_trip_through_cdr():
    rig = small_rig()
    frame = synthetic_frames(rig, 2)[1]
    data = rosmsg.serialize(rosmsg.rig_frame(frame, rig))
    back, back_rig = rosmsg.rig_frame_from_msg(rosmsg.deserialize(data, names.RIG_FRAME_TYPE), rig)
    assert back.index == 1 and back.timestamp == pytest.approx(frame.timestamp, abs=1e-6)
    np.testing.assert_allclose(back.T_world_rig_gt, frame.T_world_rig_gt, atol=1e-12)
    for cam in rig.cameras:
        assert np.array_equal(back.images[cam.name].rgb, frame.images[cam.name].rgb)
        np.testing.assert_allclose(back_rig.camera(cam.name).T_base_cam, cam.T_base_cam, atol=1e-12)
        np.testing.assert_allclose(back_rig.camera(cam.name).K, cam.K)


def test_cdr_is_understood_by_rclpy_both_ways():
    from rclpy.serialization import deserialize_message, serialize_message
    from gs_interfaces.msg import RigFrame
    rig = small_rig()
    frame = synthetic_frames(rig, 2)[1]
    data = rosmsg.serialize(rosmsg.rig_frame(frame, rig))
    theirs = deserialize_message(data, RigFrame)
    assert theirs.frame_index == 1 and [c.name for c in theirs.cameras] == list(rig.camera_names)
    assert bytes(theirs.cameras[2].color.data) == frame.images["down"].rgb.tobytes()
    assert theirs.cameras[0].depth.encoding == "16UC1"
    back, _ = rosmsg.rig_frame_from_msg(rosmsg.deserialize(serialize_message(theirs), names.RIG_FRAME_TYPE), rig)
    assert np.array_equal(back.images["mid"].rgb, frame.images["mid"].rgb)
    np.testing.assert_allclose(back.T_world_rig_gt, frame.T_world_rig_gt, atol=1e-12)
    assert back.station == 0 and back.T_odom_base is None


def test_a_frame_keeps_its_station_and_base_odometry_through_cdr():
    from gs_core.geometry import make_transform
    rig = small_rig()
    frame = synthetic_frames(rig, 1)[0]
    frame.station, frame.T_odom_base = 3, make_transform(np.eye(3), [1.5, -0.25, 0.0])
    data = rosmsg.serialize(rosmsg.rig_frame(frame, rig))
    back, _ = rosmsg.rig_frame_from_msg(rosmsg.deserialize(data, names.RIG_FRAME_TYPE), rig)
    assert back.station == 3
    np.testing.assert_allclose(back.T_odom_base, frame.T_odom_base, atol=1e-12)


def _image(encoding, width=4, height=3, step=None, payload=None, big_endian=0):
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "16UC1": 2, "32FC1": 4, "mono8": 1}[encoding]
    step = step or width * channels
    data = np.arange(step * height, dtype=np.uint8) if payload is None else payload
    return rosmsg.msg_class(names.IMAGE_TYPE)(header=rosmsg.header(0, "x"), height=height, width=width,
                                          encoding=encoding, is_bigendian=big_endian, step=step, data=data)


def test_colour_encodings_and_padding():
    rgb = rosmsg.color_to_numpy(_image("rgb8"))
    bgr = rosmsg.color_to_numpy(_image("bgr8"))
    assert np.array_equal(rgb, bgr[:, :, ::-1])
    padded = rosmsg.color_to_numpy(_image("rgb8", step=16))           # rows padded to 16 bytes
    assert padded.shape == (3, 4, 3) and padded[1, 0, 0] == 16
    assert rosmsg.color_to_numpy(_image("rgba8")).shape == (3, 4, 3)


def test_depth_encodings():
    millimetres = np.array([[0, 1000], [2500, 65535]], dtype="<u2")
    msg = _image("16UC1", 2, 2, payload=millimetres.view(np.uint8).reshape(-1))
    np.testing.assert_allclose(rosmsg.depth_to_numpy(msg), [[0, 1.0], [2.5, 65.535]], rtol=1e-6)
    metres = np.array([[np.nan, 1.5], [-1.0, np.inf]], dtype="<f4")
    msg = _image("32FC1", 2, 2, payload=metres.view(np.uint8).reshape(-1))
    np.testing.assert_allclose(rosmsg.depth_to_numpy(msg), [[0, 1.5], [0, 0]])


@pytest.mark.parametrize("make, reason", [
    (lambda: rosmsg.color_to_numpy(_image("mono8")), "bad_encoding"),
    (lambda: rosmsg.depth_to_numpy(_image("rgb8")), "bad_encoding"),
    (lambda: rosmsg.color_to_numpy(_image("rgb8", payload=np.zeros(5, np.uint8))), "bad_size"),
    (lambda: rosmsg.color_to_numpy(_image("rgb8", step=5)), "bad_size"),
    (lambda: rosmsg.color_to_numpy(_image("rgb8", width=0)), "bad_size"),
])
def test_malformed_images_raise_message_error_with_reason(make, reason):
    with pytest.raises(rosmsg.MessageError) as info:
        make()
    assert info.value.reason == reason


def test_nan_pose_and_size_mismatch_are_rejected():
    rig = small_rig()
    frame = synthetic_frames(rig, 1)[0]
    msg = rosmsg.rig_frame(frame, rig)
    msg.ground_truth.orientation.w = float("nan")
    with pytest.raises(rosmsg.MessageError) as info:
        rosmsg.rig_frame_from_msg(msg, rig)
    assert info.value.reason == "bad_pose"
    msg = rosmsg.rig_frame(frame, rig)
    msg.cameras[0].info.width = 10
    with pytest.raises(rosmsg.MessageError) as info:
        rosmsg.rig_frame_from_msg(msg, rig)
    assert info.value.reason == "size_mismatch"
    msg = rosmsg.rig_frame(frame, rig)
    msg.cameras = msg.cameras[:2]
    with pytest.raises(rosmsg.MessageError) as info:
        rosmsg.rig_frame_from_msg(msg, rig)
    assert info.value.reason == "missing_camera"


def test_a_32fc1_depth_image_keeps_metres_beyond_millimetres_and_past_65_m():
    depth = np.array([[0.0, 1.2345678, 70.25], [np.nan, -1.0, 2.0]], dtype=np.float32)
    msg = rosmsg.depth_image(depth, 0, "cam", "32FC1")
    assert msg.encoding == "32FC1" and msg.step == 3 * 4
    expected = np.array([[0.0, 1.2345678, 70.25], [0.0, 0.0, 2.0]], np.float32)
    np.testing.assert_array_equal(rosmsg.depth_to_numpy(msg), expected)
    rounded = rosmsg.depth_to_numpy(rosmsg.depth_image(depth, 0, "cam"))     # a driver's 16UC1
    np.testing.assert_allclose(rounded, [[0.0, 1.235, 0.0], [0.0, 0.0, 2.0]], atol=1e-6)
