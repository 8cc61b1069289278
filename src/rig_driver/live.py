"""rig_driver's `live` source: the cameras' drivers and the motor's JointState in, synchronised
into rig frames (gs_core.sync.FrameAssembler). See rig_driver.node."""
from __future__ import annotations

import threading
import time
from collections import Counter
from dataclasses import replace

import numpy as np

from gs_conversions import names, rosmsg
from gs_conversions.bagio import lookup_static
from gs_conversions.image_transport import COMPRESSED_IMAGE_TYPE, image_to_numpy, message_type_of, transport_of
from gs_conversions.topic_map import TopicMap, TopicMapError
from gs_conversions.undistort import DistortionError, undistorter_for
from gs_core.frames import RigFrameData
from gs_core.rig import CalibrationError, Rig
from gs_core.sync import FrameAssembler
from rigsplat.rosutil import LATCHED_QOS, message_type, stream_qos


# Frames completed before /tf_static has given the extrinsics, kept to publish then.
MAX_HELD_FRAMES = 8
# How often the live source says why frames do not assemble, while they do not (s).
ASSEMBLY_CHECK_S = 10.0


def message_type_of_transport(transport: str) -> str:
    return names.IMAGE_TYPE if transport == "raw" else COMPRESSED_IMAGE_TYPE


class LiveInputs:
    """The live source of RigDriver (a CountingNode with `topics`, `_publish_rig_description`
    and `_publish_frame`): subscribes to each camera's camera_info, colour and depth (raw or
    image_transport's compressed / compressedDepth; which topics: the `topic_map` file, else
    `camera_names` under the prefix) and to the motor, and publishes a frame for each complete
    trigger.

    Extrinsics and motor axis come from `calibration` (rig.yaml), else from /tf_static
    (head_frame -> each camera_info's frame, through the drivers' static frames) with a
    vertical motor axis through the head frame's origin; with neither within
    `extrinsics_timeout_s` the node stops with an error. Cameras whose camera_info has a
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
        try:
            self._topic_map = TopicMap.load(p["topic_map"], self.topics) if p["topic_map"] else \
                TopicMap.from_parameters({"camera_names": list(p["camera_names"])}, self.topics)
        except TopicMapError as exc:
            raise SystemExit(str(exc)) from exc
        self._motor_joint = p["motor_joint"] if not p["topic_map"] or self._topic_map.motor_joint == \
            names.MOTOR_JOINT else self._topic_map.motor_joint
        cameras = self._topic_map.camera_names
        if self._live_rig is not None:
            missing = set(cameras) - set(self._live_rig.camera_names)
            if missing:
                raise SystemExit(f"calibration has no camera(s) {sorted(missing)}")
        self._infos: dict[str, object] = {}
        self._undistorters: dict[str, tuple] = {}         # camera -> (camera_info key, Undistorter | None)
        self._static: dict[str, tuple[str, np.ndarray]] = {}
        self._extrinsics: dict[str, np.ndarray] = {}
        self._assembler = FrameAssembler(
            cameras, tolerance_s=float(p["sync_tolerance_s"]) or None,
            nominal_period_s=None if self._live_rig is None else 1.0 / self._live_rig.frame_rate_hz)
        self.create_timer(ASSEMBLY_CHECK_S, self._check_assembly)
        self._live_index = 0
        self._live_lock = threading.Lock()
        self._live_started = time.monotonic()
        self._described = False
        self._held: list = []
        if self._live_rig is not None:
            self._publish_rig_description(self._live_rig)
            self._described = True
        else:
            self.get_logger().info(f"live: no calibration file (parameter 'calibration'): taking the extrinsics "
                                   f"from {names.TF_STATIC_TOPIC} ({p['head_frame']} -> each camera_info's frame), "
                                   f"for at most {p['extrinsics_timeout_s']} s")
            self.create_subscription(message_type(names.TF_MESSAGE_TYPE), names.TF_STATIC_TOPIC, self._on_tf_static,
                                     LATCHED_QOS, raw=True)
            self.create_timer(0.5, self._check_extrinsics)
        info, joint = message_type(names.CAMERA_INFO_TYPE), message_type(names.JOINT_STATE_TYPE)
        qos = stream_qos(p["input_reliability"], p["input_depth"])
        for name, topics in self._topic_map.cameras.items():
            self.create_subscription(info, topics.info, lambda d, n=name: self._on_info(n, d), qos, raw=True)
            for kind, topic in (("color", topics.color), ("depth", topics.depth)):
                transport = transport_of(topic)
                self.create_subscription(message_type(message_type_of(topic)), topic,
                                         lambda d, n=name, k=kind, t=transport: self._on_image(n, k, d, t),
                                         qos, raw=True, expected=True)
        self._motor_topic = self._topic_map.motor
        self.create_subscription(joint, self._motor_topic, self._on_motor, qos, raw=True, expected=True)
        self.get_logger().info(f"live: synchronising cameras {', '.join(cameras)} ("
                               + "; ".join(f"{n}: {t.color}, {t.depth}" for n, t in self._topic_map.cameras.items())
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
        if time.monotonic() - self._live_started < float(self.params["extrinsics_timeout_s"]):
            return
        with self._live_lock:
            missing = [f"{self.params['head_frame']} -> " + (str(self._infos[n].header.frame_id) if n in self._infos
                                                              else f"<{n}: no camera_info yet>")
                       for n in self._topic_map.camera_names if n not in self._extrinsics]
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
        frame = RigFrameData(self._live_index, assembled.stamp_ns * 1e-9, assembled.motor_angle, assembled.images)
        self._publish_frame(frame, rig)
        self._live_index += 1
