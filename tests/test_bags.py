import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader

from gs_conversions.bagio import BagError, RigBag, write_bag
from gs_conversions.names import RigTopics
from tests.helpers import small_rig, synthetic_frames


@pytest.fixture(params=["mcap", "sqlite3"])
def bag(tmp_path, request):
    rig = small_rig()
    frames = synthetic_frames(rig, 5)
    path = tmp_path / f"seq_{request.param}"
    assert write_bag(path, rig, frames, storage=request.param) == 5
    return path, rig, frames, request.param


def test_bag_reads_back_frames_rig_and_truth(bag):
    path, rig, frames, _ = bag
    with RigBag(path) as reader:
        assert reader.rig.camera_names == rig.camera_names
        np.testing.assert_allclose(reader.rig.camera("down").T_base_cam, rig.camera("down").T_base_cam, atol=1e-9)
        out = list(reader.frames())
        assert not sum(reader.drops.values())
    assert len(out) == len(frames)
    for original, read in zip(frames, out):
        assert read.timestamp == pytest.approx(original.timestamp, abs=1e-6)
        assert read.motor_angle == pytest.approx(original.motor_angle)
        np.testing.assert_allclose(read.T_world_rig_gt, original.T_world_rig_gt, atol=1e-9)
        for name in rig.camera_names:
            assert np.array_equal(read.images[name].rgb, original.images[name].rgb)
            assert np.abs(read.images[name].depth - original.images[name].depth).max() <= 0.0005 + 1e-6


def test_bag_uses_standard_types_readable_by_rosbags_anyreader(bag):
    path, rig, _, _ = bag
    with AnyReader([path]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        assert types[RigTopics().color("mid")] == "sensor_msgs/msg/Image"
        assert types[RigTopics().info("up")] == "sensor_msgs/msg/CameraInfo"
        assert types[RigTopics().motor] == "sensor_msgs/msg/JointState"
        assert types["/tf_static"] == "tf2_msgs/msg/TFMessage"
        connection = next(c for c in reader.connections if c.topic == RigTopics().depth("mid"))
        _, _, raw = next(reader.messages(connections=[connection]))
        msg = reader.deserialize(raw, connection.msgtype)
        assert (msg.encoding, msg.width, msg.height) == ("16UC1", rig.camera("mid").width, rig.camera("mid").height)


def test_mcap_bag_decodes_with_mcap_ros2_support(tmp_path):
    rig = small_rig()
    frames = synthetic_frames(rig, 5)
    write_bag(tmp_path / "seq", rig, frames, storage="mcap")
    (mcap_file,) = (tmp_path / "seq").glob("*.mcap")
    by_topic = {}
    with open(mcap_file, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _, channel, _, decoded in reader.iter_decoded_messages():
            by_topic.setdefault(channel.topic, []).append(decoded)
    colour = by_topic[RigTopics().color("up")]
    assert len(colour) == len(frames)
    pixels = np.frombuffer(bytes(colour[3].data), np.uint8).reshape(colour[3].height, colour[3].width, 3)
    assert np.array_equal(pixels, frames[3].images["up"].rgb)
    tf = by_topic["/tf_static"][0]
    assert {t.child_frame_id for t in tf.transforms} == {"cam_up", "cam_mid", "cam_down"}


def test_bag_without_calibration_topic_takes_rig_from_camera_info_and_tf(tmp_path):
    rig = small_rig()
    full = tmp_path / "full"
    write_bag(full, rig, synthetic_frames(rig, 2))
    stripped = tmp_path / "stripped"
    from rosbags.rosbag2 import Reader, Writer
    from gs_conversions.rosmsg import typestore
    with Reader(full) as reader, Writer(stripped, version=9) as writer:
        connections = {}
        for connection in reader.connections:
            if connection.topic != RigTopics().calibration:
                connections[connection.id] = writer.add_connection(connection.topic, connection.msgtype,
                                                                   typestore=typestore())
        for connection, stamp, data in reader.messages():
            if connection.id in connections:
                writer.write(connections[connection.id], stamp, data)
    with RigBag(stripped) as reader:
        assert set(reader.rig.camera_names) == {"up", "mid", "down"}
        np.testing.assert_allclose(reader.rig.camera("up").K, rig.camera("up").K)
        np.testing.assert_allclose(reader.rig.camera("up").T_base_cam, rig.camera("up").T_base_cam, atol=1e-9)
        assert len(list(reader.frames())) == 2


def test_truncated_bag_gets_a_clear_error(tmp_path):
    rig = small_rig()
    path = tmp_path / "seq"
    write_bag(path, rig, synthetic_frames(rig, 3))
    (mcap_file,) = path.glob("*.mcap")
    data = mcap_file.read_bytes()
    mcap_file.write_bytes(data[: len(data) // 2])
    with pytest.raises(BagError, match=str(path)):
        with RigBag(path) as reader:
            list(reader.frames())


def test_garbage_and_missing_bags(tmp_path):
    with pytest.raises(BagError, match="no such bag"):
        RigBag(tmp_path / "nothing")
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "metadata.yaml").write_text("not: [a bag")
    with pytest.raises(BagError, match=str(junk)):
        RigBag(junk)


def test_refuses_to_overwrite(tmp_path):
    rig = small_rig()
    (tmp_path / "exists").mkdir()
    with pytest.raises(BagError, match="already exists"):
        write_bag(tmp_path / "exists", rig, synthetic_frames(rig, 1))


def _bag_with_a_cut_image(tmp_path, rig, frames=3):
    """A bag whose mid colour image of the second frame is cut to half its CDR bytes."""
    from rosbags.rosbag2 import Reader, Writer
    from gs_conversions.rosmsg import typestore
    full = tmp_path / "full"
    write_bag(full, rig, synthetic_frames(rig, frames))
    damaged = tmp_path / "damaged"
    topic = RigTopics().color("mid")
    cut_stamp = None
    with Reader(full) as reader, Writer(damaged, version=9) as writer:
        connections = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=typestore())
                       for c in reader.connections}
        seen = 0
        for connection, stamp, data in reader.messages():
            if connection.topic == topic:
                seen += 1
                if seen == 2:
                    data, cut_stamp = data[: len(data) // 2], stamp
            writer.write(connections[connection.id], stamp, data)
    return damaged, topic, cut_stamp


def test_a_truncated_image_cdr_gets_an_error_naming_the_bag_topic_and_time(tmp_path):
    damaged, topic, stamp = _bag_with_a_cut_image(tmp_path, small_rig())
    with pytest.raises(BagError) as error:
        with RigBag(damaged) as reader:
            list(reader.frames())
    message = str(error.value)
    assert str(damaged) in message and topic in message and f"{stamp * 1e-9:.6f}" in message, message
    assert "sensor_msgs/msg/Image" in message


def test_the_cli_reports_a_truncated_image_in_one_line(tmp_path, capsys):
    from rigsplat.cli import main
    damaged, topic, _ = _bag_with_a_cut_image(tmp_path, small_rig())
    assert main(["bag", "info", str(damaged), "--check"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rigsplat: error: ") and str(damaged) in err and topic in err and "\n" not in err, err
    assert main(["run", str(damaged), "--out", str(tmp_path / "run"), "--frames", "3"]) == 2
    err = capsys.readouterr().err
    errors = [line.split("rigsplat: error: ", 1)[1] for line in err.replace("\r", "\n").splitlines()
              if "rigsplat: error: " in line]        # after the progress bar, on its line
    assert len(errors) == 1 and str(damaged) in errors[0] and topic in errors[0], err
    assert "Traceback" not in err


def test_rig_driver_replaying_a_truncated_image_names_the_bag_in_its_log(tmp_path):
    from tests.ros_processes import start_node
    damaged, topic, _ = _bag_with_a_cut_image(tmp_path, small_rig())
    driver = start_node("rig_driver.node", tmp_path, {"source": "bag", "path": str(damaged), "rate": 0.0})
    try:
        code = driver.wait(60)
    finally:
        driver.stop()
    log = driver.log()
    assert code == 1, log
    stopped = next(line for line in log.splitlines() if "replay stopped" in line)
    assert str(damaged) in stopped and topic in stopped and "does not decode" in stopped, log


def test_the_lens_distortion_of_a_rigsplat_bags_own_calibration_is_undone(tmp_path):
    import dataclasses
    rig = small_rig()
    distorted = dataclasses.replace(rig, cameras=tuple(dataclasses.replace(c, D=(-0.08, 0.02, 0.0, 0.0, 0.0))
                                                       for c in rig.cameras))
    frames = synthetic_frames(rig, 2)
    write_bag(tmp_path / "bag", distorted, frames)
    with RigBag(tmp_path / "bag") as bag:
        assert all(not any(cam.D) for cam in bag.rig.cameras)          # the images are undistorted to pinhole
        read = list(bag.frames())
    assert len(read) == 2
    assert not np.array_equal(read[0].images["mid"].rgb, frames[0].images["mid"].rgb)
