"""rig_driver: the three-camera rig as ROS 2 topics.

Sources (parameter `source`):
  live     subscribe to the cameras' drivers and the motor's JointState, synchronise them
  sim      the built-in simulator, streamed at a rate
  dataset  a sequence folder (rig.yaml + per-camera TUM lists)
  bag      a rosbag2 bag of a rig sequence
Every source ends on the same output: the bundled `gs_interfaces/RigFrame` on
`<prefix>/frame` (relative: in the node's namespace), `/tf_static` with the extrinsics
(head_frame -> cam_<name>), the calibration text, and per frame the motor joint on
`joint_states` and the mount -> head transform (base_frame -> head_frame) on `/tf`, from
the encoder; the sim, dataset and bag sources also publish the frames' stamps on /clock
and the per-camera topics a real rig's drivers would, so a second rig_driver in `live`
mode can consume them (the tested live path). Frame ids carry `frame_prefix`.
~/pause std_srvs/SetBool: a replay holds its next frame (nothing is lost; pacing starts again
from there on resume), live drops the frames it completes (dropped_paused). A lifecycle
rig_driver (lifecycle:=true) starts its replay on its first activation and holds it while
inactive, as paused; cleanup stops it.
"""
from __future__ import annotations

import itertools
import threading
import time

import numpy as np
from rclpy.duration import Duration

from gs_conversions import names, rosmsg
from gs_conversions.sources import from_path
from gs_core.frames import RigFrameData
from gs_core.pacing import Pacer
from gs_core.rig import Rig
from gs_core.sources import FrameSource, simulated, survey_source
from gs_core.station_start import FirstTurn
from rig_driver.live import LiveInputs
from rig_driver.parameters import PARAMETERS
from gs_node.node_base import CountingNode
from gs_node.rosutil import LATCHED_QOS, RELIABLE_QOS, message_type, run_node, stream_qos


class RigDriver(LiveInputs, CountingNode):
    _thread: threading.Thread | None = None
    _stop: threading.Event | None = None

    def __init__(self):
        super().__init__("rig_driver", PARAMETERS)

    def configure_node(self) -> None:
        super().configure_node()
        p = self.params
        self.topics = names.RigTopics(p["topic_prefix"])
        self._stop = threading.Event()
        self._thread = None
        self._pending_description: tuple[Rig, dict | None] | None = None
        self._pacer = self._new_pacer()
        self._output_qos = stream_qos(p["output_reliability"], p["output_depth"], force_reliable=p["lockstep"])
        self._frame_pub = self.create_publisher(message_type(names.RIG_FRAME_TYPE), self.topics.frame,
                                                self._output_qos)
        self._calibration_pub = self.create_publisher(message_type(names.STRING_TYPE), self.topics.calibration,
                                                      LATCHED_QOS)
        self._joint_pub = self.create_publisher(message_type(names.JOINT_STATE_TYPE), names.JOINT_STATES_TOPIC,
                                                RELIABLE_QOS)
        self._tf_pub = self.create_publisher(message_type(names.TF_MESSAGE_TYPE), names.TF_TOPIC, RELIABLE_QOS)
        self._clock_pub = self.create_publisher(message_type(names.CLOCK_TYPE), names.CLOCK_TOPIC, RELIABLE_QOS) \
            if p["publish_clock"] and p["source"] != "live" else None
        self._latched = {names.TF_STATIC_TOPIC: self.create_publisher(message_type(names.TF_MESSAGE_TYPE),
                                                                      names.TF_STATIC_TOPIC, LATCHED_QOS),
                         self.topics.calibration: self._calibration_pub}
        if p["lockstep"]:
            self.create_subscription(message_type(names.FRAME_ACK_TYPE), p["ack_topic"], self._on_ack,
                                     RELIABLE_QOS, raw=True)
        self.create_pause_service("a replay holds its next frame; live drops its frames (dropped_paused)")
        self.create_service(message_type(names.TRIGGER_TYPE), "~/new_station", self._on_new_station)
        source = p["source"]
        if source == "live":
            self._start_live()
        elif source not in ("sim", "dataset", "bag"):
            raise ValueError(f"parameter 'source' must be live, sim, dataset or bag, got {source!r}")

    def activate_node(self) -> None:
        if self._pending_description is not None:
            (rig, links), self._pending_description = self._pending_description, None
            self._publish_rig_description(rig, links)
        if self.params["source"] != "live" and self._thread is None:
            # The source is opened on the replay thread: the simulator's GL context is bound
            # to the thread that creates it.
            self._thread = threading.Thread(target=self._replay, args=(self._stop,), daemon=True)
            self._thread.start()

    def _new_pacer(self) -> Pacer:
        p = self.params
        return Pacer(rate=float(p["rate"]), lockstep=bool(p["lockstep"]), ack_timeout_s=float(p["ack_timeout_s"]))

    # --- shared output -------------------------------------------------------------------
    def _publish_rig_description(self, rig: Rig, driver_links: dict[str, np.ndarray] | None = None,
                                 stamp_ns: int | None = None) -> None:
        """/tf_static (the extrinsics, and the links to the camera drivers' trees) and the
        calibration text, latched (once active: an inactive lifecycle publisher drops what it
        is given). Again with new links: the one latched message holds them all. stamp_ns: a
        replay's first frame time (default: now)."""
        if not self.active:
            self._pending_description = (rig, driver_links)
            return
        p = self.params
        stamp = self.now_ns() if stamp_ns is None else stamp_ns
        for topic, message in rosmsg.rig_description(rig, stamp, self.topics, p["head_frame"],
                                                     p["frame_prefix"], driver_links):
            if topic == self.topics.calibration:          # the SLAM nodes take only a signed one
                message = rosmsg.string_msg(self.auth.sign_text(message.data))
            self._latched[topic].publish(rosmsg.serialize(message))

    def _publish_frame(self, frame: RigFrameData, rig: Rig) -> None:
        """The frame, and the motor joint as JointState and as the mount -> head transform
        (stamped with the frame's time, like the frame)."""
        p = self.params
        stamp = rosmsg.stamp_to_ns(frame.timestamp)
        self._frame_pub.publish(rosmsg.serialize(rosmsg.rig_frame(frame, rig, p["head_frame"], p["frame_prefix"])))
        self.counts["frames_published"] += 1
        if not np.isfinite(frame.motor_angle):          # no encoder reading: no joint to tell of
            return
        self._joint_pub.publish(rosmsg.serialize(rosmsg.joint_state(frame.motor_angle, stamp, p["motor_joint"],
                                                                    self.frame_id(p["base_frame"]))))
        self._tf_pub.publish(rosmsg.serialize(rosmsg.tf_message([rosmsg.transform_stamped(
            rig.motor_transform(frame.motor_angle), stamp, self.frame_id(p["base_frame"]),
            self.frame_id(p["head_frame"]))])))

    def _on_new_station(self, request, response):
        if self.params["source"] != "live":
            response.success, response.message = False, "refused: a replay's stations are its station_paths"
            self.counts["service_refused"] += 1
            return response
        response.success, response.message = True, self.new_station()
        self.get_logger().info(f"~/new_station: {response.message}")
        return response

    def _on_ack(self, data: bytes) -> None:
        if not self._pacer.acknowledge(rosmsg.header_ns(rosmsg.deserialize(data, names.FRAME_ACK_TYPE).header)):
            self.drop("ack_of_unsent_frame", "an acknowledgement of a frame not yet published")

    def _wait_for_subscribers(self, stop: threading.Event) -> None:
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
        while missing() and not stop.is_set():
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
        paths = [p["path"], *(path.strip() for path in p["station_paths"].split(";") if path.strip())]
        sources = [from_path(path, p["calibration"] or None, p["topic_map"] or None) for path in paths]
        return survey_source(sources) if len(sources) > 1 else sources[0]

    def _replay(self, stop: threading.Event) -> None:
        """The replay thread; `stop` is its own (a configure after cleanup makes the next one's)."""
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
        # A replay is in the bag's time from the start: the description is stamped with its
        # first frame's time (/clock follows each frame, once the consumers are there).
        frames = source.frames()
        try:
            first = next(frames, None)
        except Exception as exc:   # a damaged dataset or bag: as below, for its first frame
            self.get_logger().error(f"replay stopped: {exc}")
            self.exit_code, self.finished = 1, True
            return
        start_ns = None if first is None else rosmsg.stamp_to_ns(first.timestamp)
        self._publish_rig_description(rig, stamp_ns=start_ns)
        self._wait_for_subscribers(stop)
        index = 0
        passes = itertools.chain([] if first is None else [first], frames)
        station, head = 0, None
        try:
            while not stop.is_set():
                for frame in passes:
                    if frame.station != station:        # held by the tracker until its first turn is in
                        station, head = frame.station, FirstTurn(float(p["station_head_deg"]))
                    in_head = head is not None and not head.complete
                    if in_head:
                        head.add(frame)
                    if self._held_back(stop):
                        self._pacer = self._new_pacer()        # the hold is no lateness to catch up on
                    if stop.is_set():
                        break
                    frame.index = index
                    self._pacer.wait_until_due(frame.timestamp)
                    if self._clock_pub is not None:
                        self._clock_pub.publish(rosmsg.serialize(rosmsg.clock_msg(
                            rosmsg.stamp_to_ns(frame.timestamp))))
                    if camera_pubs is not None:
                        for topic, message in rosmsg.sensor_messages(frame, rig, self.topics, p["frame_prefix"],
                                                                     p["map_frame"]):
                            camera_pubs[topic].publish(rosmsg.serialize(message))
                    self._pacer.sending(rosmsg.stamp_to_ns(frame.timestamp))
                    self._publish_frame(frame, rig)
                    if index == 0:
                        self._wait_until_delivered(camera_pubs, "the first frame")
                    if in_head:
                        index += 1
                        continue
                    if not self._pacer.wait_for_ack(rosmsg.stamp_to_ns(frame.timestamp), stop):
                        self.get_logger().warning(f"no acknowledgement of frame {index} within "
                                                  f"{p['ack_timeout_s']} s; going on")
                        self.counts["ack_timeouts"] += 1
                    index += 1
                if not p["loop"]:
                    break
                self._pacer.next_pass()          # the next pass at `rate` too, not all at once
                passes = source.frames()
            if not stop.is_set():
                self._wait_until_delivered(camera_pubs, "the last frames")
            self.get_logger().info(f"{'replay stopped' if stop.is_set() else 'source finished'} after {index} frames")
        except Exception as exc:   # a damaged dataset or bag ends the replay, not the process silently
            self.get_logger().error(f"replay stopped: {exc}")
            self.exit_code = 1
        self.log_counts()
        if not stop.is_set():          # stopped: by cleanup (it may be configured again) or at exit
            self.finished = True

    def _wait_until_delivered(self, camera_pubs: dict | None, what: str) -> None:
        """Wait until every matched reader has acknowledged what was sent. A publisher's match
        is seen from its side first: a reader that has not yet matched back (discovery on a
        loaded machine) takes the frames only once it has, so a burst sent before then
        overflows the history, and a driver that exits before then takes them with it."""
        publishers = [self._frame_pub, self._clock_pub, *(camera_pubs or {}).values()]
        deadline = time.monotonic() + float(self.params["wait_timeout_s"])
        late = [pub.topic_name for pub in publishers if pub is not None and not pub.wait_for_all_acked(
            Duration(seconds=max(0.0, deadline - time.monotonic())))]
        if late:
            self.get_logger().warning(f"{what} not acknowledged by every subscriber of {', '.join(late)} "
                                      f"within {self.params['wait_timeout_s']} s; going on")

    def _held_back(self, stop: threading.Event) -> bool:
        """Wait while paused or inactive (lifecycle); True if it waited."""
        if self.active and not self.paused:
            return False
        self.get_logger().info("replay held (" + ("paused" if self.paused else "inactive") + ")")
        while not (self.active and not self.paused) and not stop.is_set():
            time.sleep(0.05)
        return True

    def _camera_publishers(self, rig: Rig) -> dict:
        """topic -> publisher of what a real rig's drivers publish (rosmsg.sensor_messages)."""
        return {topic: self.create_publisher(message_type(typename), topic, self._output_qos)
                for topic, typename in rosmsg.sensor_topic_types(rig, self.topics).items()}

    def close(self) -> None:
        if self._stop is not None:
            self._stop.set()
        # Joined: after cleanup (or in a test) nothing may publish on what is destroyed next.
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=10.0)
        super().close()


def main(args=None) -> int:
    return run_node(RigDriver, args, RigDriver.parameters(PARAMETERS))


if __name__ == "__main__":
    raise SystemExit(main())
