"""rig_driver's `live` source: the cameras' drivers and the motor's JointState in, synchronised
into rig frames (gs_core.sync.FrameAssembler). See rig_driver.node."""
from __future__ import annotations

import threading
import time
from collections import Counter
from dataclasses import replace
from typing import Protocol, runtime_checkable

import numpy as np

from gs_conversions import names, rosmsg
from gs_conversions.static_tree import driver_links, lookup_static
from gs_conversions.image_transport import COMPRESSED_IMAGE_TYPE, image_to_numpy, message_type_of, transport_of
from gs_conversions.topic_map import TopicMap, TopicMapError
from gs_conversions.undistort import DistortionError, undistorter_for
from gs_core.frames import RigFrameData
from gs_core.rig import CalibrationError, Rig
from gs_core.station_marker import StationMarker
from gs_core.sync import FrameAssembler
from gs_node.rosutil import LATCHED_QOS, message_type, stream_qos


# Frames completed before /tf_static has given the extrinsics, kept to publish then.
MAX_HELD_FRAMES = 8
# How often the live source says why frames do not assemble, while they do not (s).
ASSEMBLY_CHECK_S = 10.0


def message_type_of_transport(transport: str) -> str:
    return names.IMAGE_TYPE if transport == "raw" else COMPRESSED_IMAGE_TYPE


@runtime_checkable
class LiveInputsHost(Protocol):
    """What LiveInputs takes from the node it is mixed into (RigDriver, a CountingNode)."""

    params: dict
    counts: Counter
    topics: names.RigTopics
    paused: bool
    exit_code: int

    def create_subscription(self, msg_type, topic, callback, qos_profile, **kwargs): ...
    def create_timer(self, period_s: float, callback): ...
    def get_topic_names_and_types(self) -> list[tuple[str, list[str]]]: ...
    def get_publishers_info_by_topic(self, topic_name: str) -> list: ...
    def get_name(self) -> str: ...
    def destroy_input(self, subscription) -> None: ...
    def get_namespace(self) -> str: ...
    def drop(self, reason: str, detail: str) -> None: ...
    def get_logger(self): ...
    def frame_id(self, name: str) -> str: ...
    def _publish_rig_description(self, rig: Rig, driver_links: dict | None = None) -> None: ...
    def _publish_frame(self, frame: RigFrameData, rig: Rig) -> None: ...


class LiveInputs:
    """The live source of RigDriver (a LiveInputsHost): subscribes to each camera's
    camera_info, colour and depth (raw or image_transport's compressed / compressedDepth;
    which topics: the `topic_map` file, else `camera_names` under the prefix) and to the
    motor, and publishes a frame for each complete trigger.

    Extrinsics and motor axis come from `calibration` (rig.yaml), else from /tf_static
    (head_frame -> each camera_info's frame, through the drivers' static frames) with a
    vertical motor axis through the head frame's origin; with neither within
    `extrinsics_timeout_s` of the first camera_info the node stops with an error (before any
    camera is up it waits: drivers come up in any order). Cameras whose camera_info has a
    non-zero distortion are undistorted (gs_conversions.undistort) before anything else.
    While `paused` (CountingNode's ~/pause) completed frames are dropped, counted."""

    paused = False

    def _start_live(self) -> None:
        p = self.params
        self._live_rig = None
        if p["calibration"]:
            try:
                self._live_rig = Rig.load(p["calibration"])
            except CalibrationError as exc:
                raise SystemExit(str(exc)) from exc
        topic_map = None
        if p["topic_map"]:
            try:
                topic_map = TopicMap.load(p["topic_map"], self.topics)
            except TopicMapError as exc:
                raise SystemExit(str(exc)) from exc
        self._infos: dict[str, object] = {}
        self._undistorters: dict[str, tuple] = {}         # camera -> (camera_info key, Undistorter | None)
        self._static: dict[str, tuple[str, np.ndarray]] = {}
        self._extrinsics: dict[str, np.ndarray] = {}
        self._discovery_timer = None
        self.create_timer(ASSEMBLY_CHECK_S, self._check_assembly)
        self._live_index = 0
        self._live_lock = threading.Lock()
        self._live_started = time.monotonic()
        self._first_info_at: float | None = None          # the first camera_info: a camera is up
        self._described = False
        self._held: list = []
        self._driver_links: dict[str, np.ndarray] | None = None     # None: not joined yet
        if self._live_rig is not None:
            self._publish_rig_description(self._live_rig)
            self._described = True
        else:
            self.get_logger().info(f"live: no calibration file (parameter 'calibration'): taking the extrinsics "
                                   f"from {names.TF_STATIC_TOPIC} ({p['head_frame']} -> each camera_info's frame), "
                                   f"for at most {p['extrinsics_timeout_s']} s after the first camera_info")
            self.create_timer(0.5, self._check_extrinsics)
        # Without a calibration: the extrinsics; with one: the drivers' trees, to join them.
        self.create_subscription(message_type(names.TF_MESSAGE_TYPE), names.TF_STATIC_TOPIC, self._on_tf_static,
                                 LATCHED_QOS, raw=True)
        self._stations = StationMarker(p["station_move_m"], p["station_move_deg"], p["station_settle_s"])
        if p["station_from_odometry"]:
            self.create_subscription(message_type(names.TF_MESSAGE_TYPE), names.TF_TOPIC, self._on_tf,
                                     stream_qos("reliable", 100), raw=True)
        self._input_subscriptions: list = []
        self._images_seen = 0
        if topic_map is not None:
            self._use_topic_map(topic_map, from_file=True)
            return
        self._use_topic_map(TopicMap.from_parameters({"camera_names": list(self._wanted_cameras())}, self.topics),
                            from_file=False)
        if not self._follow_the_graph():
            self._discovery_timer = self.create_timer(0.5, self._follow_the_graph)

    def _wanted_cameras(self) -> tuple[str, ...]:
        return self._live_rig.camera_names if self._live_rig is not None else tuple(self.params["camera_names"])

    def _follow_the_graph(self) -> bool:
        """Without a topic map it listens on rigsplat's layout at once; while nothing has come
        on it (for at most discovery_timeout_s), the ROS graph is looked at the way a bag's
        topics are (TopicMap.discover), and a camera drivers' layout (realsense2_camera's)
        that it shows for every camera (camera_info, colour and depth) replaces it. True once
        settled: an image arrived, rigsplat's layout is published, a layout was taken, or
        the time is up."""
        settled = bool(self._images_seen) or \
            time.monotonic() - self._live_started >= float(self.params["discovery_timeout_s"])
        if not settled:
            # Only what another node publishes: the topics this node subscribes to itself
            # (rigsplat's layout) are in the graph too, and its own joint_states is no motor
            # controller's.
            me = (self.get_name(), self.get_namespace())
            graph = {topic: types[0] for topic, types in self.get_topic_names_and_types() if types and any(
                (info.node_name, info.node_namespace) != me for info in self.get_publishers_info_by_topic(topic))}
            namespace, prefix = self.get_namespace().rstrip("/") + "/", self.topics.prefix
            if not prefix.startswith("/"):          # rigsplat's layout is in this node's namespace
                ours = namespace + prefix.strip("/") + "/"
                graph.update({topic[len(namespace):]: kind for topic, kind in list(graph.items())
                              if topic.startswith(ours)})
            try:
                found = TopicMap.discover(graph, self._wanted_cameras(), self.topics, "live: the ROS graph")
            except TopicMapError:
                found = None
            if found is not None and found.layout != "rigsplat":
                if not found.motor:          # the motor's driver not up yet: its topic in rigsplat's layout
                    found = found.with_motor(self.topics.motor, None)
                for subscription in self._input_subscriptions:
                    self.destroy_input(subscription)
                self._use_topic_map(found, from_file=False)
            settled = found is not None
        if settled and self._discovery_timer is not None:
            self._discovery_timer.cancel()
            self._discovery_timer = None
        return settled

    def _use_topic_map(self, topic_map: TopicMap, from_file: bool) -> None:
        p = self.params
        self._motor_joint = p["motor_joint"] if not from_file or topic_map.motor_joint == names.MOTOR_JOINT \
            else topic_map.motor_joint
        cameras = topic_map.camera_names
        if self._live_rig is not None:
            missing = set(cameras) - set(self._live_rig.camera_names)
            if missing:
                raise SystemExit(f"calibration has no camera(s) {sorted(missing)}")
        with self._live_lock:
            self._assembler = FrameAssembler(
                cameras, tolerance_s=float(p["sync_tolerance_s"]) or None,
                nominal_period_s=None if self._live_rig is None else 1.0 / self._live_rig.frame_rate_hz,
                time_offsets_s=None if self._live_rig is None else self._live_rig.time_offsets_s)
            self._topic_map = topic_map
        info, joint = message_type(names.CAMERA_INFO_TYPE), message_type(names.JOINT_STATE_TYPE)
        qos = stream_qos(p["input_reliability"], p["input_depth"])
        subscribe = self.create_subscription
        made = []
        for name, topics in topic_map.cameras.items():
            made.append(subscribe(info, topics.info, lambda d, n=name: self._on_info(n, d), qos, raw=True))
            for kind, topic in (("color", topics.color), ("depth", topics.depth)):
                transport = transport_of(topic)
                made.append(subscribe(message_type(message_type_of(topic)), topic,
                                      lambda d, n=name, k=kind, t=transport: self._on_image(n, k, d, t),
                                      qos, raw=True, expected=True))
        self._motor_topic = topic_map.motor
        made.append(subscribe(joint, self._motor_topic, self._on_motor, qos, raw=True, expected=True))
        self._input_subscriptions = made
        self.get_logger().info(f"live: synchronising cameras {', '.join(cameras)} ({topic_map.layout} layout: "
                               + "; ".join(f"{n}: {t.color}, {t.depth}" for n, t in topic_map.cameras.items())
                               + f"), motor joint {self._motor_joint!r} on {self._motor_topic}")

    # --- extrinsics from /tf_static -----------------------------------------------------------
    def _on_tf_static(self, data: bytes) -> None:
        msg = self._decoded("tf_static", lambda: rosmsg.deserialize(data, names.TF_MESSAGE_TYPE))
        if msg is None:
            return
        with self._live_lock:
            for transform in msg.transforms:
                try:
                    self._static[transform.child_frame_id] = (transform.header.frame_id,
                                                              rosmsg.transform_from_msg(transform.transform))
                except rosmsg.MessageError as exc:
                    self.drop(exc.reason, f"tf_static {transform.child_frame_id}: {exc}")
            self._resolve_extrinsics()
            if self._driver_links is not None:          # joined at the first frame; a tree seen since
                self._join_driver_trees()

    def _on_tf(self, data: bytes) -> None:
        """The robot's odometry of the mount (odom_frame -> base_frame), for the stations."""
        msg = self._decoded("tf", lambda: rosmsg.deserialize(data, names.TF_MESSAGE_TYPE))
        if msg is None:
            return
        odom, base = self.frame_id(self.params["odom_frame"]), self.frame_id(self.params["base_frame"])
        for transform in msg.transforms:
            if transform.header.frame_id != odom or transform.child_frame_id != base:
                continue
            try:
                T_odom_base = rosmsg.transform_from_msg(transform.transform)
            except rosmsg.MessageError as exc:
                self.drop(exc.reason, f"tf {odom} -> {base}: {exc}")
                continue
            with self._live_lock:
                self._stations.reading(rosmsg.header_ns(transform.header) * 1e-9, T_odom_base)

    def new_station(self) -> str:
        """~/new_station: the next frame is the next station's."""
        with self._live_lock:
            self._stations.request()
            return f"the next frame starts station {self._stations.station + 1}"

    def _join_driver_trees(self) -> None:
        """With a calibration: the head frame -> the root of each camera driver's own tree
        (gs_conversions.static_tree), so that its optical frame lies where the calibration
        puts the camera and TF has one root. Done at the first frame (the drivers latch
        their trees as they start), again when /tf_static shows another tree."""
        p = self.params
        own = {self.frame_id(p["head_frame"]), self.frame_id(p["base_frame"]),
               *(self.frame_id(names.camera_frame(cam.name)) for cam in self._live_rig.cameras)}
        links = driver_links(self._static, {n: str(info.header.frame_id) for n, info in self._infos.items()},
                             {cam.name: cam.T_base_cam for cam in self._live_rig.cameras}, own)
        if self._driver_links is not None and links.keys() == self._driver_links.keys():
            return
        self._driver_links = links
        if links:
            self.get_logger().info(f"live: the camera drivers' TF trees joined under {self.frame_id(p['head_frame'])} "
                                   f"by the calibration: {', '.join(sorted(links))}")
            self._publish_rig_description(self._live_rig, links)

    def _resolve_extrinsics(self) -> None:
        """Extrinsics of every camera whose camera_info frame hangs below head_frame in /tf_static;
        once all have them, the rig (published like a calibration's)."""
        if self._live_rig is not None:
            return
        head = self.params["head_frame"]
        for name, info in self._infos.items():
            if name not in self._extrinsics:
                T = lookup_static(self._static, head, str(info.header.frame_id))
                if T is not None:
                    self._extrinsics[name] = T
        if set(self._extrinsics) >= set(self._topic_map.camera_names):
            models = tuple(self._model(name, self._extrinsics[name]) for name in self._topic_map.camera_names)
            self._live_rig = Rig(models, name="live-tf_static")
            self.get_logger().info(f"live: extrinsics of {', '.join(self._topic_map.camera_names)} from "
                                   f"{names.TF_STATIC_TOPIC}; motor axis: z of {head}")
            self._publish_rig_description(self._live_rig)
            self._described = True
            held, self._held = self._held, []
            for assembled in held:
                self._publish_live_frame(assembled)

    def _check_extrinsics(self) -> None:
        """Live mode without a calibration and without the rig's transforms is refused."""
        if self._live_rig is not None or self.finished:
            return
        first = self._first_info_at
        if first is None or time.monotonic() - first < float(self.params["extrinsics_timeout_s"]):
            return
        with self._live_lock:
            missing = [f"{self.params['head_frame']} -> " + (str(self._infos[n].header.frame_id) if n in self._infos
                                                              else f"<{n}: no camera_info yet>")
                       for n in self._wanted_cameras() if n not in self._extrinsics]
        self.get_logger().error(f"live: no calibration file (parameter 'calibration') and {names.TF_STATIC_TOPIC} "
                                f"has no transform {', '.join(missing)} after {self.params['extrinsics_timeout_s']} "
                                f"s: refusing to guess the extrinsics; give calibration:=rig.yaml or publish the "
                                f"rig's static transforms")
        self.exit_code, self.finished = 1, True

    def _model(self, name: str, extrinsic: np.ndarray):
        """The camera's model from its camera_info, undistorted where it has a distortion."""
        cam = rosmsg.camera_model_from_info(self._infos[name], name, extrinsic)
        undistorter = self._undistorters.get(name, (None, None))[1]
        return replace(undistorter.camera, T_base_cam=extrinsic) if undistorter is not None else cam

    def _decoded(self, what: str, decode):
        """decode(), or None with the drop counted (by the MessageError's reason, or undecodable)."""
        try:
            return decode()
        except rosmsg.MessageError as exc:
            self.drop(exc.reason, f"{what}: {exc}")
        except Exception as exc:
            self.drop("undecodable", f"{what}: {exc}")
        return None

    def _on_info(self, name: str, data: bytes) -> None:
        def decode():
            info = rosmsg.deserialize(data, names.CAMERA_INFO_TYPE)
            rosmsg.camera_model_from_info(info, name, np.eye(4))         # checks it
            return info
        info = self._decoded(f"camera_info of {name}", decode)
        if info is None:
            return
        key = (int(info.width), int(info.height), str(info.distortion_model), tuple(info.k), tuple(info.d))
        with self._live_lock:
            self._infos[name] = info
            if self._first_info_at is None:
                self._first_info_at = time.monotonic()
            self._assembler.set_camera_size(name, int(info.height), int(info.width))
            if self._undistorters.get(name, (None,))[0] != key:
                try:
                    undistorter = undistorter_for(rosmsg.camera_model_from_info(info, name, np.eye(4)))
                except DistortionError as exc:
                    undistorter = exc
                self._undistorters[name] = (key, undistorter)
            if self._live_rig is None:
                self._resolve_extrinsics()

    def _on_motor(self, data: bytes) -> None:
        try:
            msg = rosmsg.deserialize(data, names.JOINT_STATE_TYPE)
            joints = list(msg.name)
            if self._motor_joint not in joints:
                self.drop("no_motor_joint", f"JointState on {self._motor_topic} with joints {joints}, none named "
                                            f"{self._motor_joint!r} (parameter motor_joint)")
                return
            position = float(msg.position[joints.index(self._motor_joint)])
        except Exception as exc:
            self.drop("bad_joint_state", str(exc))
            return
        with self._live_lock:
            self._assembler.add_motor(rosmsg.header_ns(msg.header), position)

    def _check_assembly(self) -> None:
        """Once a check period: say why frames do not assemble, while fewer than half do."""
        with self._live_lock:
            problem = self._assembler.diagnosis() if self._assembler.references_seen else None
        if problem:
            self.get_logger().warning(f"live: {problem}")

    def _on_image(self, name: str, kind: str, data: bytes, transport: str = "raw") -> None:
        self._images_seen += 1          # the layout listened on is published: no other is looked for
        def decode():
            msg = rosmsg.deserialize(data, message_type_of_transport(transport))
            return msg, image_to_numpy(msg, kind, transport)
        decoded = self._decoded(f"{kind} of {name}", decode)
        if decoded is None:
            return
        msg, pixels = decoded
        stamp_ns = rosmsg.header_ns(msg.header)
        undistorter = self._undistorters.get(name, (None, None))[1]
        if isinstance(undistorter, DistortionError):
            self.drop("unsupported_distortion", str(undistorter))
            return
        if undistorter is not None:
            pixels = undistorter.image(kind, pixels)
        with self._live_lock:
            before = Counter(self._assembler.drops)
            frames = self._assembler.add_image(name, kind, stamp_ns, pixels)
            for reason in self._assembler.drops - before:
                self.drop(reason, f"{kind} of {name} stamped {stamp_ns * 1e-9:.3f}")
            for assembled in frames:
                if self._described:
                    self._publish_live_frame(assembled)
                    continue
                self._held.append(assembled)          # published once /tf_static gives the extrinsics
                if len(self._held) > MAX_HELD_FRAMES:
                    self._held.pop(0)
                    self.drop("no_extrinsics", f"a frame stamped {stamp_ns * 1e-9:.3f} while the rig's "
                                               f"extrinsics are not known ({names.TF_STATIC_TOPIC})")

    def _publish_live_frame(self, assembled) -> None:
        if self._driver_links is None and self.params["calibration"]:
            self._join_driver_trees()
        if self.paused:          # the index still counts it: downstream sees the gap
            self.counts["dropped_paused"] += 1
            self._live_index += 1
            return
        models = []
        for cam in self._live_rig.cameras:
            if cam.name in assembled.images:
                models.append(self._model(cam.name, cam.T_base_cam))
        rig = Rig(tuple(models), self._live_rig.axis_point, self._live_rig.axis_direction,
                  self._live_rig.rate_rad_per_s, self._live_rig.frame_rate_hz, self._live_rig.name)
        station = self._stations.frame(assembled.stamp_ns * 1e-9)
        if station is None:          # no station's: the base is on its way to the next
            self.drop("base_moving", f"a frame stamped {assembled.stamp_ns * 1e-9:.3f} while the base moves "
                                     f"({self.params['odom_frame']} -> {self.params['base_frame']} on /tf)")
            self._live_index += 1
            return
        frame = RigFrameData(self._live_index, assembled.stamp_ns * 1e-9, assembled.motor_angle, assembled.images,
                             station=station, T_odom_base=self._stations.latest)
        self._publish_frame(frame, rig)
        self._live_index += 1
