"""Bags as robots record them: realsense2_camera's topics under a
per-camera namespace, image_transport's `compressed` colour (jpeg, png) and `compressedDepth`
depth, the motor controller's JointState, and a /tf_static without the rig's transforms,
written here with rosbags alone. `rigsplat run` and `bag convert` take the calibration from
--calibration and give the source's images back."""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Writer

from gs_conversions import rosmsg
from gs_conversions.bagio import BagError, RigBag
from gs_conversions.image_transport import (COMPRESSED_IMAGE_TYPE, compressed_color, compressed_depth,
                                            compressed_depth_to_numpy)
from gs_conversions.names import CAMERA_INFO_TYPE, JOINT_STATE_TYPE, TF_MESSAGE_TYPE
from gs_conversions.topic_map import TopicMap, TopicMapError
from gs_core.dataset import Dataset
from gs_core.rig import Rig
from rigsplat.cli import main
from tests.helpers import FAST_SLAM

pytestmark = pytest.mark.usefixtures("one_torch_thread")
CODECS = {"up": "jpeg", "mid": "jpeg", "down": "png"}
MOTOR_TOPIC = "/motor_controller/joint_states"
JPEG_MEAN_ABS_ERROR = 5.0           # grey levels: jpeg at quality 95, 4:2:0 chroma, on 80x60 images (seen: 3.2)


def realsense_topics(cam: str) -> dict[str, str]:
    ns = f"/cam_{cam}"
    return {"color": f"{ns}/color/image_raw/compressed",
            "depth": f"{ns}/aligned_depth_to_color/image_raw/compressedDepth",
            "info": f"{ns}/color/camera_info"}


def write_robot_bag(path: Path, rig: Rig, frames, joint: str = "rig_motor", static: list | None = None,
                    distortion: dict | None = None) -> None:
    """What `ros2 bag record` of three realsense2_camera nodes (compressed transports) and a
    motor controller leaves, written with rosbags alone: no rigsplat topic, no rig transform."""
    store = rosmsg.typestore()
    with Writer(path, version=9) as writer:
        def connect(topic, typename):
            return writer.add_connection(topic, typename, typestore=store)
        tf = connect("/tf_static", TF_MESSAGE_TYPE)
        motor = connect(MOTOR_TOPIC, JOINT_STATE_TYPE)
        cams = {}
        for cam in rig.cameras:
            topics = realsense_topics(cam.name)
            cams[cam.name] = (connect(topics["info"], CAMERA_INFO_TYPE),
                              connect(topics["color"], COMPRESSED_IMAGE_TYPE),
                              connect(topics["depth"], COMPRESSED_IMAGE_TYPE))
        for index, frame in enumerate(frames):
            stamp = rosmsg.stamp_to_ns(frame.timestamp)
            if index == 0:
                writer.write(tf, stamp, rosmsg.serialize(rosmsg.tf_message(static or [])))
            state = rosmsg.msg_class(JOINT_STATE_TYPE)(header=rosmsg.header(stamp, ""), name=[joint],
                                                       position=np.array([frame.motor_angle]),
                                                       velocity=np.zeros(1), effort=np.zeros(1))
            writer.write(motor, stamp, rosmsg.serialize(state))
            for cam in rig.cameras:
                optical = f"cam_{cam.name}_color_optical_frame"
                model = replace(cam, D=distortion[cam.name]) if distortion and cam.name in distortion else cam
                info_c, color_c, depth_c = cams[cam.name]
                image = frame.images[cam.name]
                writer.write(info_c, stamp, rosmsg.serialize(rosmsg.camera_info(model, stamp, optical)))
                writer.write(color_c, stamp, rosmsg.serialize(compressed_color(image.rgb, stamp, optical,
                                                                               CODECS[cam.name])))
                writer.write(depth_c, stamp, rosmsg.serialize(compressed_depth(image.depth, stamp, optical)))


@pytest.fixture(scope="module")
def simulated_sequence():
    from gs_core.sources import simulated
    source = simulated(frames=4, width=80, height=60)
    return source.rig, list(source.frames())


@pytest.fixture
def robot_bag(tmp_path, simulated_sequence):
    rig, frames = simulated_sequence
    bag = tmp_path / "robot_bag"
    write_robot_bag(bag, rig, frames)
    calibration = tmp_path / "rig.yaml"
    rig.save(calibration)
    return bag, calibration


def assert_same_images(frames, expected):
    assert len(frames) == len(expected)
    for got, want in zip(frames, expected):
        assert got.timestamp == pytest.approx(want.timestamp, abs=1e-6)      # float64 s at 1.7e9 s
        assert got.motor_angle == pytest.approx(want.motor_angle, abs=1e-9)
        for name, codec in CODECS.items():
            rgb, ref = got.images[name].rgb.astype(float), want.images[name].rgb.astype(float)
            if codec == "png":
                np.testing.assert_array_equal(rgb, ref)
            else:
                assert np.abs(rgb - ref).mean() < JPEG_MEAN_ABS_ERROR, (name, np.abs(rgb - ref).mean())
            millimetres = np.round(want.images[name].depth.astype(np.float64) * 1000) / 1000
            np.testing.assert_allclose(got.images[name].depth, millimetres, atol=1e-6)


def test_a_realsense_style_bag_without_rig_transforms_is_refused_and_names_the_fix(robot_bag):
    bag, _ = robot_bag
    refusal = r"has no transform rig_base -> cam_\w+_color_optical_frame .*--calibration rig.yaml"
    with pytest.raises(BagError, match=refusal):
        RigBag(bag)


def test_the_reader_finds_the_realsense_layout_and_reads_the_source_images(robot_bag, simulated_sequence):
    bag, calibration = robot_bag
    rig, frames = simulated_sequence
    with RigBag(bag, calibration=Rig.load(calibration)) as reader:
        assert reader.topic_map.layout == "realsense" and reader.topic_map.motor == MOTOR_TOPIC
        assert reader.topic_map.cameras["up"].depth == realsense_topics("up")["depth"]
        np.testing.assert_allclose(reader.rig.camera("down").T_base_cam, rig.camera("down").T_base_cam)
        read = list(reader.frames())
        assert not reader.drops, reader.drops
    assert_same_images(read, frames)


def test_what_only_the_calibration_file_holds_is_kept_beside_the_camera_info(robot_bag, simulated_sequence):
    """camera_info carries the intrinsics; the file's vignetting, depth registration and clock
    offset are the file's, and the clock offset moves that camera's stamps."""
    bag, _ = robot_bag
    rig, frames = simulated_sequence
    up = replace(rig.camera("up"), vignetting=(-0.2, 0.0), depth_registration_px=(1.0, 0.0), time_offset_s=0.004)
    calibration = replace(rig, cameras=(up, *rig.cameras[1:]))
    with RigBag(bag, calibration=calibration) as reader:
        read_up = reader.rig.camera("up")
        assert (read_up.vignetting, read_up.depth_registration_px, read_up.time_offset_s) == \
            ((-0.2, 0.0), (1.0, 0.0), 0.004)
        read = list(reader.frames())
    assert len(read) == len(frames)
    for frame in read:        # its images, stamped at the trigger, were exposed 4 ms after it
        assert frame.images["up"].color_time.stamp == pytest.approx(frame.timestamp + 0.004, abs=1e-6)
        assert frame.images["mid"].color_time is None


def test_run_and_convert_take_the_calibration_from_a_file(robot_bag, simulated_sequence, tmp_path, capsys):
    bag, calibration = robot_bag
    _, frames = simulated_sequence
    config = tmp_path / "fast.yaml"
    config.write_text(json.dumps(FAST_SLAM))
    assert main(["run", str(bag), "--calibration", str(calibration), "--frames", "3", "--config", str(config),
                 "--no-loop", "--out", str(tmp_path / "run")]) == 0
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["frames_processed"] == 3
    out = tmp_path / "dataset"
    assert main(["bag", "convert", str(bag), "--calibration", str(calibration), "--out", str(out)]) == 0
    assert "wrote 4 frames x 3 cameras" in capsys.readouterr().out
    assert_same_images(list(Dataset(out)), frames)
    # Without it, one line that says what to give.
    assert main(["run", str(bag), "--frames", "3", "--out", str(tmp_path / "run2")]) == 2
    assert "--calibration rig.yaml" in capsys.readouterr().err


def test_rig_transforms_are_found_through_the_drivers_static_frames(tmp_path, simulated_sequence):
    """No calibration: /tf_static with rig_base -> cam_up_link (the mounting) and the
    driver's own cam_up_link -> cam_up_color_optical_frame, composed."""
    rig, frames = simulated_sequence
    static = []
    for cam in rig.cameras:
        link = np.eye(4)
        link[:3, 3] = cam.T_base_cam[:3, 3]
        static.append(rosmsg.transform_stamped(link, 0, "rig_base", f"cam_{cam.name}_link"))
        static.append(rosmsg.transform_stamped(np.linalg.inv(link) @ cam.T_base_cam, 0, f"cam_{cam.name}_link",
                                               f"cam_{cam.name}_color_optical_frame"))
    bag = tmp_path / "bag"
    write_robot_bag(bag, rig, frames[:2], static=static)
    with RigBag(bag) as reader:
        assert set(reader.rig.camera_names) == {"up", "mid", "down"}       # named after the namespaces
        for cam in rig.cameras:
            np.testing.assert_allclose(reader.rig.camera(cam.name).T_base_cam, cam.T_base_cam, atol=1e-6)
        assert len(list(reader.frames())) == 2


def test_a_topic_map_file_says_which_camera_is_which_and_names_the_motor_joint(tmp_path, simulated_sequence):
    rig, frames = simulated_sequence
    bag = tmp_path / "bag"
    write_robot_bag(bag, rig, frames[:2], joint="head_pan")
    topics = tmp_path / "topics.yaml"
    # The cameras swapped on purpose: the file, not the namespaces' names, decides.
    topics.write_text("rig_driver:\n  ros__parameters:\n    camera_names: [up, mid, down]\n"
                      "    camera_namespaces: [/cam_down, /cam_mid, /cam_up]\n"
                      "    color_transport: compressed\n    depth_transport: compressedDepth\n"
                      f"    motor_topic: {MOTOR_TOPIC}\n    motor_joint: head_pan\n")
    with RigBag(bag, calibration=rig, topic_map=TopicMap.load(topics)) as reader:
        read = list(reader.frames())
        assert not reader.drops
    np.testing.assert_array_equal(read[0].images["up"].rgb, frames[0].images["down"].rgb)
    assert read[1].motor_angle == pytest.approx(frames[1].motor_angle)
    # The default joint name is not in these JointStates: each is a counted drop, not position[0].
    with RigBag(bag, calibration=rig) as reader:
        read = list(reader.frames())
        assert reader.drops["no_motor_joint"] == 2
        assert all(np.isnan(frame.motor_angle) for frame in read)


def test_topic_map_errors_are_one_line(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("camera_names: [up, mid]\ncamera_namespaces: [/a]\n")
    with pytest.raises(TopicMapError, match="'camera_namespaces' has 1 entries for 2 camera_names"):
        TopicMap.load(bad)
    with pytest.raises(TopicMapError, match="aligned_depth_to_color.*align_depth.enable"):
        TopicMap.discover({"/cam_up/color/camera_info": CAMERA_INFO_TYPE,
                           "/cam_up/color/image_raw": "sensor_msgs/msg/Image",
                           "/cam_up/depth/image_rect_raw": "sensor_msgs/msg/Image"}, ("up",))


def test_compressed_depth_is_image_transports_format():
    depth = np.array([[0.0, 1.234], [65.0, 0.5]], dtype=np.float32)
    msg = compressed_depth(depth, 5, "f")
    assert msg.format == "16UC1; compressedDepth png"
    data = bytes(msg.data)
    assert data[12:20] == b"\x89PNG\r\n\x1a\n"              # 12-byte ConfigHeader, then the png
    np.testing.assert_allclose(compressed_depth_to_numpy(msg), depth, atol=1e-6)
    with pytest.raises(rosmsg.MessageError, match="RVL"):
        compressed_depth_to_numpy(rosmsg.msg_class(COMPRESSED_IMAGE_TYPE)(
            header=rosmsg.header(0, ""), format="16UC1; compressedDepth rvl", data=msg.data))


def test_the_shipped_realsense_files_are_aligned_synced_and_read_this_layout(robot_bag):
    import yaml
    repo = Path(__file__).resolve().parents[1]
    params = yaml.safe_load((repo / "config" / "realsense_rig.yaml").read_text())
    shared = params["/**"]["ros__parameters"]
    assert shared["align_depth.enable"] is True and shared["enable_sync"] is True
    modes = {node: params[node]["ros__parameters"].get("depth_module.inter_cam_sync_mode",
                                                        shared["depth_module.inter_cam_sync_mode"])
             for node in ("cam_up", "cam_mid", "cam_down")}
    assert sorted(modes.values()) == [1, 2, 2]                 # one master, two slaves
    bag, calibration = robot_bag
    topic_map = TopicMap.load(repo / "config" / "realsense_topics.yaml")
    with RigBag(bag, calibration=Rig.load(calibration), topic_map=topic_map) as reader:
        assert len(list(reader.frames())) == 4 and not reader.drops


def test_a_distorted_camera_is_undistorted_and_an_unknown_model_refused(tmp_path, simulated_sequence):
    from gs_conversions.undistort import Undistorter
    rig, frames = simulated_sequence
    D = (-0.25, 0.08, 0.001, -0.002, 0.0)
    bag = tmp_path / "bag"
    write_robot_bag(bag, rig, frames[:1], distortion={"down": D})
    with RigBag(bag, calibration=rig) as reader:
        assert reader.rig.camera("down").D == (0.0,) * 5 and reader.rig.camera("up").D == rig.camera("up").D
        (frame,) = reader.frames()
    expected = Undistorter(replace(rig.camera("down"), D=D))
    np.testing.assert_array_equal(frame.images["down"].rgb, expected.color(frames[0].images["down"].rgb))
    odd = tmp_path / "odd"
    write_robot_bag(odd, rig, frames[:1], distortion={"down": (0.1,) * 3})       # 3 coefficients: no model
    with pytest.raises(BagError, match="camera down: distortion model 'plumb_bob' with 3"):
        RigBag(odd, calibration=rig)


def test_bag_info_shows_what_it_can_and_launch_passes_the_calibration_to_rig_driver(robot_bag, tmp_path, capsys,
                                                                                    monkeypatch):
    import rigsplat.launch
    bag, calibration = robot_bag
    assert main(["bag", "info", str(bag)]) == 0                   # the topics, and why there is no rig
    out = capsys.readouterr().out
    assert "rig:      unknown:" in out and "--calibration rig.yaml" in out
    assert "/cam_up/color/image_raw/compressed" in out
    assert main(["bag", "info", str(bag), "--calibration", str(calibration), "--check"]) == 0
    out = capsys.readouterr().out
    assert "(realsense topics, motor /motor_controller/joint_states)" in out and "frames:   4 complete" in out
    seen = {}

    def fake_launch(parameters, out, **kwargs):
        seen.update(parameters)
        raise rigsplat.launch.LaunchError("stopped here by the test")
    monkeypatch.setattr(rigsplat.launch, "launch", fake_launch)
    assert main(["launch", "--bag", str(bag), "--calibration", str(calibration), "--out", str(tmp_path / "l")]) == 2
    assert seen == {"source": "bag", "path": str(bag), "calibration": str(calibration.resolve())}
