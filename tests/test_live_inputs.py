"""rig_driver's live source without DDS: its callbacks fed CDR bytes on a
stand-in node. Extrinsics from the calibration or /tf_static, and neither refused; the motor
joint by name; distortion undone; compressed transports and a topic map."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from gs_conversions import rosmsg
from gs_conversions.image_transport import compressed_color, compressed_depth
from gs_conversions.names import CAMERA_INFO_TYPE, IMAGE_TYPE, JOINT_STATE_TYPE, RigTopics
from gs_conversions.undistort import Undistorter
from rig_driver.live import LiveInputs
from rig_driver.parameters import PARAMETERS
from tests.helpers import small_rig, synthetic_frames


class StandIn(LiveInputs):
    """What LiveInputs needs of RigDriver, recorded."""

    def __init__(self, graph: dict[str, str] | None = None, own: dict[str, str] | None = None, **params):
        self.params = {name: param.default for name, param in PARAMETERS.items()}
        self.params.update(params)
        self.topics = RigTopics("rig")
        # The ROS graph: topic -> type (default: rigsplat's layout of the cameras, published)
        self.graph = graph if graph is not None else rigsplat_graph(self.topics, self.params["camera_names"])
        self.own = own or {}          # what the driver itself publishes (also in the graph)
        self.graph.update(self.own)
        self.timers = []
        self.subscriptions, self.frames, self.descriptions, self.links = {}, [], [], []
        self.drops, self.errors, self.warnings = [], [], []
        self.finished, self.exit_code = False, 0

    def get_logger(self):
        stand_in = self

        class Logger:
            info = staticmethod(lambda text: None)

            @staticmethod
            def warning(text):
                stand_in.warnings.append(text)

            @staticmethod
            def error(text):
                stand_in.errors.append(text)
        return Logger

    def create_subscription(self, msg_type, topic, callback, qos, raw=False, expected=False):
        self.subscriptions[topic] = callback
        return topic

    def destroy_input(self, topic):
        del self.subscriptions[topic]

    def create_timer(self, period, callback):
        self.timer = callback
        self.timers.append(callback)
        return type("Timer", (), {"cancel": lambda timer: self.timers.remove(callback)})()

    def get_topic_names_and_types(self):
        return [(topic, [typename]) for topic, typename in self.graph.items()]

    def get_namespace(self):
        return "/"

    def get_name(self):
        return "rig_driver"

    def get_publishers_info_by_topic(self, topic):
        """Who publishes it: this driver for its own topics, a camera driver for the rest; the
        topics it only subscribes to (rigsplat's layout, unless given in the graph) have none."""
        node = ("rig_driver", "/") if topic in self.own else ("camera_driver", "/")
        info = type("Info", (), {"node_name": node[0], "node_namespace": node[1]})
        return [info] if topic in self.graph else []

    def frame_id(self, name):
        return name

    def drop(self, reason, detail):
        self.drops.append((reason, detail))

    def _publish_rig_description(self, rig, driver_links=None):
        self.descriptions.append(rig)
        self.links.append(driver_links)

    def _publish_frame(self, frame, rig):
        self.frames.append((frame, rig))


def rigsplat_graph(topics: RigTopics, cameras) -> dict[str, str]:
    """rigsplat's layout as the ROS graph names it (absolute)."""
    graph = {"/" + topics.motor: JOINT_STATE_TYPE}
    for name in cameras:
        graph.update({"/" + topics.info(name): CAMERA_INFO_TYPE, "/" + topics.color(name): IMAGE_TYPE,
                      "/" + topics.depth(name): IMAGE_TYPE})
    return graph


def realsense_graph(cameras, motor: str = "/motor/joint_states") -> dict[str, str]:
    """realsense2_camera's topics, one namespace a camera, colour and aligned depth."""
    graph = {motor: JOINT_STATE_TYPE}
    for name in cameras:
        graph.update({f"/cam_{name}/color/camera_info": CAMERA_INFO_TYPE, f"/cam_{name}/color/image_raw": IMAGE_TYPE,
                      f"/cam_{name}/aligned_depth_to_color/image_raw": IMAGE_TYPE,
                      f"/cam_{name}/depth/image_rect_raw": IMAGE_TYPE})
    return graph


def feed(node: StandIn, rig, frame, joint="rig_motor", frame_ids=None, cameras=None, compressed=False):
    stamp = rosmsg.stamp_to_ns(frame.timestamp)
    state = rosmsg.msg_class("sensor_msgs/msg/JointState")(header=rosmsg.header(stamp, ""), name=[joint],
                                                           position=np.array([frame.motor_angle]),
                                                           velocity=np.zeros(0), effort=np.zeros(0))
    node.subscriptions[node._topic_map.motor](rosmsg.serialize(state))
    for cam in (cameras or rig.cameras):
        frame_id = (frame_ids or {}).get(cam.name, f"cam_{cam.name}")
        topics = node._topic_map.cameras[cam.name]
        image = frame.images[cam.name]
        node.subscriptions[topics.info](rosmsg.serialize(rosmsg.camera_info(cam, stamp, frame_id)))
        if compressed:
            color = compressed_color(image.rgb, stamp, frame_id, "png")
            depth = compressed_depth(image.depth, stamp, frame_id)
        else:
            color, depth = rosmsg.color_image(image.rgb, stamp, frame_id), rosmsg.depth_image(image.depth, stamp,
                                                                                               frame_id)
        node.subscriptions[topics.color](rosmsg.serialize(color))
        node.subscriptions[topics.depth](rosmsg.serialize(depth))


@pytest.fixture
def rig_and_frames(tmp_path):
    rig = small_rig()
    path = tmp_path / "rig.yaml"
    rig.save(path)
    return rig, synthetic_frames(rig, 3), path


def test_live_takes_the_extrinsics_and_axis_from_the_calibration(rig_and_frames):
    rig, frames, path = rig_and_frames
    node = StandIn(source="live", calibration=str(path), camera_names=list(rig.camera_names))
    node._start_live()
    assert len(node.descriptions) == 1
    for frame in frames:
        feed(node, rig, frame)
    assert len(node.frames) == 3 and not node.drops, node.drops
    published, published_rig = node.frames[-1]
    np.testing.assert_allclose(published_rig.camera("up").T_base_cam, rig.camera("up").T_base_cam)
    np.testing.assert_array_equal(published.images["mid"].rgb, frames[-1].images["mid"].rgb)
    assert published.motor_angle == pytest.approx(frames[-1].motor_angle)


def test_live_takes_the_extrinsics_from_tf_static_through_the_drivers_frames(rig_and_frames):
    rig, frames, _ = rig_and_frames
    node = StandIn(source="live", camera_names=list(rig.camera_names))
    node._start_live()
    assert not node.descriptions
    ids = {cam.name: f"cam_{cam.name}_color_optical_frame" for cam in rig.cameras}
    feed(node, rig, frames[0], frame_ids=ids)                 # before /tf_static: held, not published
    assert not node.drops and not node.frames
    static = []
    for cam in rig.cameras:
        link = np.eye(4)
        link[:3, 3] = cam.T_base_cam[:3, 3]
        static += [rosmsg.transform_stamped(link, 0, "rig_base", f"cam_{cam.name}_link"),
                   rosmsg.transform_stamped(np.linalg.inv(link) @ cam.T_base_cam, 0, f"cam_{cam.name}_link",
                                            ids[cam.name])]
    node.subscriptions["/tf_static"](rosmsg.serialize(rosmsg.tf_message(static)))
    assert len(node.descriptions) == 1 and len(node.frames) == 1    # the held frame, now
    for frame in frames[1:]:
        feed(node, rig, frame, frame_ids=ids)
    assert [frame.index for frame, _ in node.frames] == [0, 1, 2] and not node.drops
    for cam in rig.cameras:
        np.testing.assert_allclose(node.frames[-1][1].camera(cam.name).T_base_cam, cam.T_base_cam, atol=1e-6)


def _driver_tree(rig, ids: dict[str, str]) -> list:
    """What realsense2_camera latches: <cam>_link -> its optical frame (a turn and an offset)."""
    static = []
    for cam in rig.cameras:
        optical = np.eye(4)
        optical[:3, :3] = [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]
        optical[:3, 3] = [0.0, 0.015, 0.0]
        static.append(rosmsg.transform_stamped(optical, 0, f"{cam.name}_link", ids[cam.name]))
    return static


def test_with_a_calibration_the_drivers_tf_trees_are_joined_under_the_rig(rig_and_frames):
    rig, frames, path = rig_and_frames
    node = StandIn(source="live", calibration=str(path), camera_names=list(rig.camera_names))
    node._start_live()
    ids = {cam.name: f"{cam.name}_color_optical_frame" for cam in rig.cameras}
    node.subscriptions["/tf_static"](rosmsg.serialize(rosmsg.tf_message(_driver_tree(rig, ids)[:2])))
    feed(node, rig, frames[0], frame_ids=ids)
    # the first frame joins what is known: two drivers' trees, and the third camera's lone frame
    links = node.links[-1]
    assert set(links) == {"up_link", "mid_link", "down_color_optical_frame"}, links
    tree = {t.child_frame_id: (t.header.frame_id, rosmsg.transform_from_msg(t.transform))
            for t in _driver_tree(rig, ids)[:2]}
    for cam in rig.cameras[:2]:
        np.testing.assert_allclose(links[f"{cam.name}_link"] @ tree[ids[cam.name]][1], cam.T_base_cam, atol=1e-9)
    np.testing.assert_allclose(links["down_color_optical_frame"], rig.camera("down").T_base_cam)
    joined = len(node.links)
    feed(node, rig, frames[1], frame_ids=ids)
    assert len(node.links) == joined                    # nothing new: not published again
    node.subscriptions["/tf_static"](rosmsg.serialize(rosmsg.tf_message(_driver_tree(rig, ids))))
    assert set(node.links[-1]) == {"up_link", "mid_link", "down_link"}     # the third driver's tree, seen later


def test_images_in_the_rigs_own_frames_need_no_join(rig_and_frames):
    rig, frames, path = rig_and_frames
    node = StandIn(source="live", calibration=str(path), camera_names=list(rig.camera_names))
    node._start_live()
    feed(node, rig, frames[0])                          # frame ids cam_<name>: the rig's own
    assert node.links == [None] and node.frames


def test_live_without_calibration_or_tf_static_is_refused_with_a_clear_error(rig_and_frames, monkeypatch):
    rig, frames, _ = rig_and_frames
    node = StandIn(source="live", camera_names=list(rig.camera_names), extrinsics_timeout_s=0.0)
    node._start_live()
    check = node._check_extrinsics
    check()
    assert not node.finished                           # no camera up yet: drivers may come later
    feed(node, rig, frames[0])
    check()
    assert node.finished and node.exit_code == 1
    (error,) = node.errors
    assert "no calibration file" in error and "has no transform rig_base -> cam_up" in error, error
    assert "calibration:=rig.yaml" in error


def test_a_joint_state_without_the_motor_joint_is_a_counted_drop(rig_and_frames):
    rig, frames, path = rig_and_frames
    node = StandIn(source="live", calibration=str(path), camera_names=list(rig.camera_names),
                   motor_joint="head_pan")
    node._start_live()
    feed(node, rig, frames[0], joint="wheel_left")
    reasons = [reason for reason, _ in node.drops]
    assert reasons == ["no_motor_joint"], node.drops
    assert "'head_pan' (parameter motor_joint)" in node.drops[0][1]
    assert np.isnan(node.frames[0][0].motor_angle)              # not wheel_left's position[0]
    feed(node, rig, frames[1], joint="head_pan")
    assert node.frames[-1][0].motor_angle == pytest.approx(frames[1].motor_angle)


def test_distorted_cameras_are_undistorted_and_published_as_pinhole(rig_and_frames):
    rig, frames, path = rig_and_frames
    node = StandIn(source="live", calibration=str(path), camera_names=list(rig.camera_names))
    node._start_live()
    distorted = tuple(replace(cam, D=(-0.2, 0.05, 0.001, -0.001, 0.0)) if cam.name == "up" else cam
                      for cam in rig.cameras)
    feed(node, rig, frames[0], cameras=distorted)
    frame, published = node.frames[0]
    assert published.camera("up").D == (0.0,) * 5 and published.camera("mid").D == rig.camera("mid").D
    expected = Undistorter(distorted[0])
    np.testing.assert_array_equal(frame.images["up"].rgb, expected.color(frames[0].images["up"].rgb))
    raw_depth = np.round(frames[0].images["up"].depth * 1000).astype(np.float32) / np.float32(1000)
    depth = frame.images["up"].depth
    np.testing.assert_array_equal(depth, expected.depth(raw_depth))
    # Nearest neighbour: every undistorted depth is one the camera measured (or 0 outside).
    assert set(np.unique(depth)) <= set(np.unique(raw_depth)) | {0.0}
    assert not np.array_equal(frame.images["up"].rgb, frames[0].images["up"].rgb)
    np.testing.assert_array_equal(frame.images["mid"].rgb, frames[0].images["mid"].rgb)


def test_a_distortion_model_it_cannot_undo_is_refused_per_image(rig_and_frames):
    rig, frames, path = rig_and_frames
    node = StandIn(source="live", calibration=str(path), camera_names=list(rig.camera_names))
    node._start_live()
    odd = tuple(replace(cam, distortion_model="kannala_brandt_8", D=(0.1,) * 8) if cam.name == "up" else cam
                for cam in rig.cameras)
    feed(node, rig, frames[0], cameras=odd)
    assert not node.frames
    assert {reason for reason, _ in node.drops} == {"unsupported_distortion"}
    assert "'kannala_brandt_8'" in node.drops[0][1]


def test_a_topic_map_file_selects_realsense_compressed_topics(rig_and_frames, tmp_path):
    rig, frames, path = rig_and_frames
    topics = tmp_path / "topics.yaml"
    names = list(rig.camera_names)
    topics.write_text(f"camera_names: {names}\ncamera_namespaces: {['/cam_' + n for n in names]}\n"
                      "color_transport: compressed\ndepth_transport: compressedDepth\n"
                      "motor_topic: /motor/joint_states\n")
    node = StandIn(source="live", calibration=str(path), topic_map=str(topics))
    node._start_live()
    assert "/cam_up/color/image_raw/compressed" in node.subscriptions
    assert "/cam_up/aligned_depth_to_color/image_raw/compressedDepth" in node.subscriptions
    for frame in frames:
        feed(node, rig, frame, compressed=True)
    assert len(node.frames) == 3 and not node.drops, node.drops
    np.testing.assert_array_equal(node.frames[0][0].images["up"].rgb, frames[0].images["up"].rgb)



def test_without_a_topic_map_the_realsense_layout_is_found_on_the_graph(rig_and_frames):
    rig, frames, path = rig_and_frames
    node = StandIn(graph=realsense_graph(rig.camera_names), source="live", calibration=str(path))
    node._start_live()
    assert node._topic_map.layout == "realsense" and not node.timers[-1:] == [node._follow_the_graph]
    assert "/cam_up/aligned_depth_to_color/image_raw" in node.subscriptions
    assert "rig/up/color/image_raw" not in node.subscriptions            # rigsplat's, given up
    assert node._topic_map.motor == "/motor/joint_states"


def test_the_drivers_own_joint_states_are_not_taken_for_the_motor_controllers(rig_and_frames):
    """rig_driver publishes the motor joint on joint_states itself: beside a motor controller's
    JointState topic that would be two candidates, and no layout found."""
    rig, frames, path = rig_and_frames
    node = StandIn(graph=realsense_graph(rig.camera_names, motor="/motor_controller/joint_states"),
                   own={"/joint_states": JOINT_STATE_TYPE, "/tf": "tf2_msgs/msg/TFMessage"},
                   source="live", calibration=str(path))
    # rigsplat's layout is in the graph as well, through the driver's own subscriptions to it.
    node.get_topic_names_and_types = lambda: [(t, [k]) for t, k in {
        **node.graph, **rigsplat_graph(node.topics, rig.camera_names)}.items()]
    node._start_live()
    assert node._topic_map.layout == "realsense", node.errors
    assert node._topic_map.motor == "/motor_controller/joint_states"


def test_drivers_that_come_up_later_are_followed_until_an_image_arrives(rig_and_frames):
    rig, frames, path = rig_and_frames
    node = StandIn(graph={}, source="live", calibration=str(path))
    node._start_live()
    assert node._topic_map.layout == "rigsplat" and "rig/up/color/image_raw" in node.subscriptions
    look = node.timers[-1]
    node.graph.update(realsense_graph(rig.camera_names[:2]))
    look()
    assert node._topic_map.layout == "rigsplat"                     # two of three cameras: not yet
    node.graph.update(realsense_graph(rig.camera_names))
    look()
    assert node._topic_map.layout == "realsense" and look not in node.timers


def test_once_images_come_on_rigsplats_layout_it_stays_there(rig_and_frames):
    rig, frames, path = rig_and_frames
    node = StandIn(graph={}, source="live", calibration=str(path))
    node._start_live()
    look = node.timers[-1]
    feed(node, rig, frames[0])
    node.graph.update(realsense_graph(rig.camera_names))             # another rig's drivers, later
    look()
    assert node._topic_map.layout == "rigsplat" and len(node.frames) == 1 and look not in node.timers


def test_rigsplats_layout_published_on_the_graph_settles_it_at_once(rig_and_frames):
    rig, frames, path = rig_and_frames
    node = StandIn(source="live", calibration=str(path))            # the graph: rigsplat's layout
    node._start_live()
    assert node._topic_map.layout == "rigsplat" and node._discovery_timer is None


def test_live_frames_take_their_station_from_the_base_odometry_and_from_new_station(rig_and_frames):
    from gs_conversions.names import TF_TOPIC
    from gs_core.geometry import make_transform
    rig, _, path = rig_and_frames
    frames = synthetic_frames(rig, 4)                     # 1/30 s apart
    node = StandIn(source="live", calibration=str(path), camera_names=list(rig.camera_names),
                   station_from_odometry=True, station_settle_s=0.02)
    node._start_live()
    here, there = np.eye(4), make_transform(np.eye(3), [1.0, 0.5, 0.0])

    def odometry(T, stamp_s):
        node.subscriptions[TF_TOPIC](rosmsg.serialize(rosmsg.tf_message([rosmsg.transform_stamped(
            T, rosmsg.stamp_to_ns(stamp_s), "odom", "rig_mount")])))
    odometry(here, frames[0].timestamp - 0.001)
    feed(node, rig, frames[0])
    odometry(there, frames[1].timestamp - 0.001)          # driving: that frame is no station's
    feed(node, rig, frames[1])
    odometry(there, frames[2].timestamp - 0.001)          # at rest for a frame period
    feed(node, rig, frames[2])
    assert node.new_station() == "the next frame starts station 2"
    feed(node, rig, frames[3])
    published = [frame for frame, _ in node.frames]
    assert [(f.index, f.station) for f in published] == [(0, 0), (2, 1), (3, 2)]
    assert [reason for reason, _ in node.drops] == ["base_moving"]
    np.testing.assert_allclose(published[0].T_odom_base, here)
    np.testing.assert_allclose(published[1].T_odom_base, there)
