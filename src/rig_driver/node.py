"""rig_driver: the three-camera rig as ROS 2 topics.

Sources (parameter `source`):
  live     subscribe to the cameras' drivers and the motor's JointState, synchronise them
  sim      the built-in simulator, streamed at a rate
  dataset  a sequence folder (rig.yaml + per-camera TUM lists)
  bag      a rosbag2 bag of a rig sequence
Every source ends on the same output: the bundled `gs_interfaces/RigFrame` on
`<prefix>/frame`, `/tf_static` with the extrinsics and the calibration text; the sim,
dataset and bag sources also publish the per-camera topics a real rig's drivers would,
so a second rig_driver in `live` mode can consume them (the tested live path).
"""
from __future__ import annotations

import threading
import time
from collections import Counter

import numpy as np

from gs_core import rosmsg
from gs_core.bagio import TF_STATIC_TOPIC, RigTopics
from gs_core.frames import RigFrameData
from gs_core.pacing import Pacer
from gs_core.rig import DEFAULT_CAMERA_NAMES, CalibrationError, Rig, default_rig
from gs_core.sources import FrameSource, from_path, simulated
from gs_core.sync import FrameAssembler
from rigsplat.cli import SIM_NOISE, SIM_SCENES
from rigsplat.node_base import CountingNode, Param
from rigsplat.rosutil import LATCHED_QOS, RELIABLE_QOS, SENSOR_QOS, message_type, run_node

SOURCES = ("live", "sim", "dataset", "bag")
PARAMETERS = {
    "source": Param("sim", "live: the rig's camera topics; sim: the simulator; dataset: a sequence folder; "
                    "bag: a rosbag2 bag", choices=SOURCES),
    "path": Param("", "the dataset folder or bag (sources dataset, bag)"),
    "calibration": Param("", "rig.yaml with the extrinsics and the motor axis (source live; empty: the simulated rig)"),
    "topic_prefix": Param("/rig", "prefix of the output topics (<prefix>/frame, <prefix>/calibration)"),
    "rate": Param(1.0, "replay speed (1: real time; 0: as fast as possible)", (0.0, None)),
    "lockstep": Param(False, "wait for a FrameAck of each frame before the next"),
    "ack_topic": Param("/rig/frame_ack", "lockstep: where the FrameAcks arrive"),
    "ack_timeout_s": Param(30.0, "lockstep: go on without an ack after this long (s)", (0.0, None)),
    "loop": Param(False, "replay: start again at the end"),
    "publish_camera_topics": Param(True, "sim, dataset, bag: also publish the per-camera topics a rig's "
                                   "drivers would"),
    "reliable_frames": Param(False, "RigFrame QoS: reliable (always with lockstep) or best effort"),
    "camera_names": Param(list(DEFAULT_CAMERA_NAMES), "live: the cameras, as named in their topics"),
    "reliable_inputs": Param(False, "live: reliable camera subscriptions (for lockstep replays; a real "
                           "driver's best-effort streams need false)"),
    "sync_tolerance_s": Param(0.005, "live: images stamped within this are one trigger (s)", (0.0, None)),
    "wait_for_subscribers": Param(0, "replay: hold the first frame until wait_for_topic has this many "
                                  "subscribers", (0, None)),
    "wait_for_topic": Param("", "replay: the topic wait_for_subscribers counts on (empty: the frame topic)"),
    "wait_for_calibration_subscribers": Param(0, "replay: and until this many have matched the calibration "
                                              "(the launcher: 3)",
                                              (0, None)),
    "wait_timeout_s": Param(30.0, "replay: start anyway after waiting this long (s)", (0.0, None)),
    "sim_scene": Param("room", "sim: the scene", choices=SIM_SCENES),
    "sim_deg": Param(3.0, "sim: motor turn per frame (degrees)"),
    "sim_noise": Param("", "sim: noise model (empty: none)", choices=("", *SIM_NOISE)),
    "sim_frames": Param(0, "sim: frame count (0: enough to turn a little more than 360 degrees)", (0, None)),
    "sim_width": Param(320, "sim: image width (pixels)", (1, None)),
    "sim_height": Param(240, "sim: image height (pixels)", (1, None)),
    "sim_seed": Param(0, "sim: random seed of the noise", (0, None)),
}


class RigDriver(CountingNode):
    def __init__(self):
        super().__init__("rig_driver", PARAMETERS)
        p = self.params
        self.topics = RigTopics(p["topic_prefix"])
        self._stop = threading.Event()
        self._pacer = Pacer(rate=float(p["rate"]), lockstep=bool(p["lockstep"]),
                            ack_timeout_s=float(p["ack_timeout_s"]))
        frame_qos = RELIABLE_QOS if (p["reliable_frames"] or p["lockstep"]) else SENSOR_QOS
        self._frame_pub = self.create_publisher(message_type(rosmsg.RIG_FRAME_MSG), self.topics.frame, frame_qos)
        self._tf_static_pub = self.create_publisher(message_type(rosmsg.TF_MESSAGE), TF_STATIC_TOPIC, LATCHED_QOS)
        self._calibration_pub = self.create_publisher(message_type(rosmsg.STRING), self.topics.calibration,
                                                      LATCHED_QOS)
        if p["lockstep"]:
            self.create_subscription(message_type(rosmsg.FRAME_ACK), p["ack_topic"], self._on_ack,
                                     RELIABLE_QOS, raw=True)
        source = p["source"]
        if source == "live":
            self._start_live()
        elif source in ("sim", "dataset", "bag"):
            # The source is opened on the replay thread: the simulator's GL context is bound
            # to the thread that creates it.
            self._thread = threading.Thread(target=self._replay, daemon=True)
            self._thread.start()
        else:
            raise ValueError(f"parameter 'source' must be live, sim, dataset or bag, got {source!r}")

    # --- shared output -------------------------------------------------------------------
    def _publish_rig_description(self, rig: Rig) -> None:
        stamp = time.time_ns()
        self._tf_static_pub.publish(rosmsg.serialize(rosmsg.rig_static_tf(rig, stamp), rosmsg.TF_MESSAGE))
        self._calibration_pub.publish(rosmsg.serialize(rosmsg.string_msg(rig.to_yaml()), rosmsg.STRING))

    def _publish_frame(self, frame: RigFrameData, rig: Rig) -> None:
        self._frame_pub.publish(rosmsg.serialize(rosmsg.rig_frame(frame, rig), rosmsg.RIG_FRAME_MSG))
        self.counts["frames_published"] += 1

    def _on_ack(self, data: bytes) -> None:
        if not self._pacer.acknowledge(rosmsg.header_ns(rosmsg.deserialize(data, rosmsg.FRAME_ACK).header)):
            self.drop("ack_of_unsent_frame", "an acknowledgement of a frame not yet published")

    def _wait_for_subscribers(self) -> None:
        """Discovery runs per pair of processes: a node the launcher sees may not have matched
        this new process yet, and a short replay can end (taking the latched calibration
        with it) before it does."""
        wanted = int(self.params["wait_for_subscribers"])
        topic = self.params["wait_for_topic"] or self._frame_pub.topic_name
        calibrated = int(self.params["wait_for_calibration_subscribers"])

        def missing() -> str:
            if wanted and self.count_subscribers(topic) < wanted:
                return f"only {self.count_subscribers(topic)} of {wanted} subscribers on {topic}"
            if calibrated and self._calibration_pub.get_subscription_count() < calibrated:
                return (f"only {self._calibration_pub.get_subscription_count()} of {calibrated} subscribers "
                        f"matched on {self._calibration_pub.topic_name}")
            return ""
        deadline = time.monotonic() + float(self.params["wait_timeout_s"])
        while missing() and not self._stop.is_set():
            if time.monotonic() > deadline:
                self.get_logger().warning(f"{missing()} after {self.params['wait_timeout_s']} s; starting")
                return
            time.sleep(0.05)

    # --- sim / dataset / bag ----------------------------------------------------------------
    def _open_source(self) -> FrameSource:
        p = self.params
        if p["source"] == "sim":
            return simulated(p["sim_scene"], float(p["sim_deg"]), p["sim_noise"] or None,
                             int(p["sim_frames"]) or None, int(p["sim_width"]), int(p["sim_height"]),
                             int(p["sim_seed"]))
        if not p["path"]:
            raise ValueError(f"source {p['source']} needs the parameter 'path'")
        return from_path(p["path"])

    def _replay(self) -> None:
        p = self.params
        try:
            source = self._open_source()
        except Exception as exc:
            self.get_logger().error(f"cannot open the {p['source']} source: {exc}")
            self.exit_code, self.finished = 1, True
            return
        self.get_logger().info(f"replaying {source.description}: {source.length or '?'} frames, rate "
                               f"{p['rate']}{', lockstep' if p['lockstep'] else ''}")
        rig = source.rig
        camera_pubs = self._camera_publishers(rig) if p["publish_camera_topics"] else None
        self._publish_rig_description(rig)
        self._wait_for_subscribers()
        index = 0
        try:
            while not self._stop.is_set():
                for frame in source.frames():
                    if self._stop.is_set():
                        break
                    frame.index = index
                    self._pacer.wait_until_due(frame.timestamp)
                    if camera_pubs is not None:
                        self._publish_camera_topics(camera_pubs, frame, rig)
                    self._pacer.sending(rosmsg.stamp_to_ns(frame.timestamp))
                    self._publish_frame(frame, rig)
                    if not self._pacer.wait_for_ack(rosmsg.stamp_to_ns(frame.timestamp), self._stop):
                        self.get_logger().warning(f"no acknowledgement of frame {index} within "
                                                  f"{p['ack_timeout_s']} s; going on")
                        self.counts["ack_timeouts"] += 1
                    index += 1
                if not p["loop"]:
                    break
            self.get_logger().info(f"source finished after {index} frames")
        except Exception as exc:   # a damaged dataset or bag ends the replay, not the process silently
            self.get_logger().error(f"replay stopped: {exc}")
            self.exit_code = 1
        self.log_counts()
        self.finished = True

    def _camera_publishers(self, rig: Rig) -> dict:
        image, info, joint = (message_type(t) for t in (rosmsg.IMAGE, rosmsg.CAMERA_INFO, rosmsg.JOINT_STATE))
        pubs = {"motor": self.create_publisher(joint, self.topics.motor, SENSOR_QOS),
                "truth": self.create_publisher(message_type(rosmsg.POSE_STAMPED), self.topics.ground_truth,
                                               SENSOR_QOS)}
        for cam in rig.cameras:
            pubs[cam.name] = (self.create_publisher(image, self.topics.color(cam.name), SENSOR_QOS),
                              self.create_publisher(image, self.topics.depth(cam.name), SENSOR_QOS),
                              self.create_publisher(info, self.topics.info(cam.name), SENSOR_QOS))
        return pubs

    def _publish_camera_topics(self, pubs: dict, frame: RigFrameData, rig: Rig) -> None:
        stamp = rosmsg.stamp_to_ns(frame.timestamp)
        pubs["motor"].publish(rosmsg.serialize(rosmsg.joint_state(frame.motor_angle, stamp), rosmsg.JOINT_STATE))
        if frame.T_world_rig_gt is not None:
            pubs["truth"].publish(rosmsg.serialize(rosmsg.pose_stamped(frame.T_world_rig_gt, stamp),
                                                   rosmsg.POSE_STAMPED))
        for cam in rig.cameras:
            color_pub, depth_pub, info_pub = pubs[cam.name]
            frame_id = rosmsg.camera_frame(cam.name)
            image = frame.images[cam.name]
            info_pub.publish(rosmsg.serialize(rosmsg.camera_info(cam, stamp, frame_id), rosmsg.CAMERA_INFO))
            color_pub.publish(rosmsg.serialize(rosmsg.color_image(image.rgb, stamp, frame_id), rosmsg.IMAGE))
            depth_pub.publish(rosmsg.serialize(rosmsg.depth_image(image.depth, stamp, frame_id), rosmsg.IMAGE))

    # --- live ---------------------------------------------------------------------------------
    def _start_live(self) -> None:
        p = self.params
        if p["calibration"]:
            try:
                self._live_rig = Rig.load(p["calibration"])
            except CalibrationError as exc:
                raise SystemExit(str(exc)) from exc
        else:
            self.get_logger().warning("no calibration file (parameter 'calibration'): using the simulated rig's "
                                      "extrinsics and motor axis")
            self._live_rig = default_rig()
        names = tuple(p["camera_names"])
        missing = set(names) - set(self._live_rig.camera_names)
        if missing:
            raise SystemExit(f"calibration has no camera(s) {sorted(missing)}")
        self._infos: dict[str, object] = {}
        self._assembler = FrameAssembler(names, tolerance_s=float(p["sync_tolerance_s"]))
        self._live_index = 0
        self._live_lock = threading.Lock()
        self._publish_rig_description(self._live_rig)
        image, info, joint = (message_type(t) for t in (rosmsg.IMAGE, rosmsg.CAMERA_INFO, rosmsg.JOINT_STATE))
        qos = RELIABLE_QOS if p["reliable_inputs"] else SENSOR_QOS
        for name in names:
            self.create_subscription(info, self.topics.info(name), lambda d, n=name: self._on_info(n, d),
                                     qos, raw=True)
            for kind, topic in (("color", self.topics.color(name)), ("depth", self.topics.depth(name))):
                self.create_subscription(image, topic, lambda d, n=name, k=kind: self._on_image(n, k, d),
                                         qos, raw=True)
        self.create_subscription(joint, self.topics.motor, self._on_motor, qos, raw=True)
        self.get_logger().info(f"live: synchronising cameras {', '.join(names)} on {self.topics.prefix}/*")

    def _on_info(self, name: str, data: bytes) -> None:
        try:
            info = rosmsg.deserialize(data, rosmsg.CAMERA_INFO)
            rosmsg.camera_model_from_info(info, name, np.eye(4))
        except rosmsg.MessageError as exc:
            self.drop(exc.reason, f"camera_info of {name}: {exc}")
            return
        except Exception as exc:
            self.drop("undecodable", f"camera_info of {name}: {exc}")
            return
        with self._live_lock:
            self._infos[name] = info
            self._assembler.set_camera_size(name, int(info.height), int(info.width))

    def _on_motor(self, data: bytes) -> None:
        try:
            msg = rosmsg.deserialize(data, rosmsg.JOINT_STATE)
            names = list(msg.name)
            position = float(msg.position[names.index(rosmsg.MOTOR_JOINT)]) if rosmsg.MOTOR_JOINT in names \
                else float(msg.position[0])
        except Exception as exc:
            self.drop("bad_joint_state", str(exc))
            return
        with self._live_lock:
            self._assembler.add_motor(rosmsg.header_ns(msg.header), position)

    def _on_image(self, name: str, kind: str, data: bytes) -> None:
        try:
            msg = rosmsg.deserialize(data, rosmsg.IMAGE)
            pixels = rosmsg.color_to_numpy(msg) if kind == "color" else rosmsg.depth_to_numpy(msg)
        except rosmsg.MessageError as exc:
            self.drop(exc.reason, f"{kind} of {name}: {exc}")
            return
        except Exception as exc:
            self.drop("undecodable", f"{kind} of {name}: {exc}")
            return
        stamp_ns = rosmsg.header_ns(msg.header)
        with self._live_lock:
            before = Counter(self._assembler.drops)
            frames = self._assembler.add_image(name, kind, stamp_ns, pixels)
            for reason in self._assembler.drops - before:
                self.drop(reason, f"{kind} of {name} stamped {stamp_ns * 1e-9:.3f}")
            for assembled in frames:
                self._publish_live_frame(assembled)

    def _publish_live_frame(self, assembled) -> None:
        models = []
        for cam in self._live_rig.cameras:
            if cam.name in assembled.images:
                models.append(rosmsg.camera_model_from_info(self._infos[cam.name], cam.name, cam.T_base_cam))
        rig = Rig(tuple(models), self._live_rig.axis_point, self._live_rig.axis_direction,
                  self._live_rig.rate_rad_per_s, self._live_rig.frame_rate_hz, self._live_rig.name)
        frame = RigFrameData(self._live_index, assembled.stamp_ns * 1e-9, assembled.motor_angle, assembled.images)
        self._publish_frame(frame, rig)
        self._live_index += 1

    def close(self) -> None:
        self._stop.set()
        super().close()


def main(args=None) -> int:
    return run_node(RigDriver, args, RigDriver.parameters(PARAMETERS))


if __name__ == "__main__":
    raise SystemExit(main())
