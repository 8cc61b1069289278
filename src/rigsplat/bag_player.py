"""`rigsplat bag play`: publish a bag's messages as recorded, in real time or lockstep.

Messages go out as their recorded CDR bytes under their recorded types. In lockstep the
player treats messages logged within `group_tolerance_s` of each other as one rig frame
and, after each frame that carried images, waits for a `gs_interfaces/FrameAck` stamped
with that frame's image stamp (or a later one) from the consumer. With `clock`, each
message's recorded (log) time goes out on /clock before it, for nodes with use_sim_time;
`loop` replays at the rate too, the stamps and /clock starting again.
"""
from __future__ import annotations

import threading
import time

from gs_conversions import names, rosmsg
from gs_conversions.bagio import BagError, RigBag
from gs_conversions.image_transport import COMPRESSED_IMAGE_TYPE
from gs_core.pacing import Pacer
from gs_node.node_base import CountingNode
from gs_node.rosutil import LATCHED_QOS, RELIABLE_QOS, SENSOR_QOS, message_type

LATCHED_TOPICS_SUFFIXES = ("/calibration",)


class BagPlayer(CountingNode):
    def __init__(self, bag_path: str, rate: float = 1.0, lockstep: bool = False, loop: bool = False,
                 ack_topic: str = names.FRAME_ACK_TOPIC, ack_timeout_s: float = 30.0,
                 group_tolerance_s: float = 0.005,
                 reliable: bool | None = None, wait_for_subscribers: int = 0, wait_timeout_s: float = 30.0,
                 clock: bool = False):
        super().__init__("rigsplat_bag_player", {})
        self.bag = RigBag(bag_path, require_rig=False)     # raw messages only: a bag without a rig plays too
        self.loop = loop
        self.group_tolerance_ns = int(group_tolerance_s * 1e9)
        self.pacer = Pacer(rate=rate, lockstep=lockstep, ack_timeout_s=ack_timeout_s)
        self._stop = threading.Event()
        self.wait_for_subscribers, self.wait_timeout_s = wait_for_subscribers, wait_timeout_s
        stream_qos = RELIABLE_QOS if (lockstep if reliable is None else reliable) else SENSOR_QOS
        self._topic_publishers = {}
        # Raw and compressed (image_transport) image topics alike: what discovery must reach first.
        self._image_topics = [topic for topic, (typename, _) in self.bag.topic_summary().items()
                              if typename in (names.IMAGE_TYPE, COMPRESSED_IMAGE_TYPE)]
        self._calibration_topics = {topic for topic, (typename, _) in self.bag.topic_summary().items()
                                    if topic.endswith(LATCHED_TOPICS_SUFFIXES) and typename == names.STRING_TYPE}
        # As recorded where the bag says how the topic was published (rigsplat bag record and
        # ros2 bag record store the offered QoS), else by name; `reliable` overrides streams.
        recorded = self.bag.recorded_qos()
        for topic, (typename, _) in self.bag.topic_summary().items():
            was_reliable, was_latched = recorded.get(topic, (None, False))
            latched = topic == names.TF_STATIC_TOPIC or topic.endswith(LATCHED_TOPICS_SUFFIXES) or was_latched
            if not latched and reliable is None and was_reliable is not None:
                qos = RELIABLE_QOS if was_reliable or lockstep else SENSOR_QOS
            else:
                qos = LATCHED_QOS if latched else stream_qos
            self._topic_publishers[topic] = self.create_publisher(message_type(typename), topic, qos)
        # not `_clock`: rclpy's Node keeps its own clock there, which the diagnostics timer reads
        self._clock_publisher = self.create_publisher(message_type(names.CLOCK_TYPE), names.CLOCK_TOPIC,
                                                      RELIABLE_QOS) if clock else None
        if lockstep:
            self.create_subscription(message_type(names.FRAME_ACK_TYPE), ack_topic, self._on_ack, RELIABLE_QOS,
                                     raw=True)
        self._thread = threading.Thread(target=self._play, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _on_ack(self, data: bytes) -> None:
        if not self.pacer.acknowledge(rosmsg.header_ns(rosmsg.deserialize(data, names.FRAME_ACK_TYPE).header)):
            self.drop("ack_of_unsent_frame", "an acknowledgement of a frame not yet played")

    def _vouched(self, topic: str, data: bytes) -> bytes:
        """A recorded calibration signed under this player's key (a node with a key takes no
        other); the rest as recorded."""
        if not (self.auth.enabled and topic in self._calibration_topics):
            return data
        text = rosmsg.deserialize(data, names.STRING_TYPE).data
        return rosmsg.serialize(rosmsg.string_msg(self.auth.sign_text(text)))

    def _wait_for_subscribers(self) -> None:
        """Hold the first message until every image topic has that many subscribers: what is
        published before discovery completes is lost, even to reliable subscribers."""
        images = self._image_topics
        deadline = time.monotonic() + self.wait_timeout_s
        while self.wait_for_subscribers and not self._stop.is_set() and any(
                self._topic_publishers[t].get_subscription_count() < self.wait_for_subscribers for t in images):
            if time.monotonic() > deadline:
                self.get_logger().warning(f"not every image topic has {self.wait_for_subscribers} subscriber(s) "
                                          f"after {self.wait_timeout_s} s; starting anyway")
                return
            time.sleep(0.05)

    def _play(self) -> None:
        frame_index = 0
        self._wait_for_subscribers()
        try:
            while not self._stop.is_set():
                group_start, image_stamp = None, None
                for topic, _, log_ns, data in self.bag.raw_messages():
                    if self._stop.is_set():
                        break
                    if group_start is not None and log_ns - group_start > self.group_tolerance_ns:
                        frame_index = self._end_group(image_stamp, frame_index)
                        group_start, image_stamp = None, None
                    if group_start is None:
                        group_start = log_ns
                    self.pacer.wait_until_due(log_ns * 1e-9)
                    if self._clock_publisher is not None:
                        self._clock_publisher.publish(rosmsg.serialize(rosmsg.clock_msg(log_ns)))
                    if topic.endswith("/image_raw") or topic.endswith("/image_rect_raw"):
                        image_stamp = max(image_stamp or 0, self._image_stamp(topic, log_ns, data))
                        self.pacer.sending(image_stamp)        # an ack of a later frame is no ack
                    self._topic_publishers[topic].publish(self._vouched(topic, bytes(data)))
                    self.counts["messages"] += 1
                if group_start is not None:
                    frame_index = self._end_group(image_stamp, frame_index)
                if not self.loop:
                    break
                self.pacer.next_pass()
        except Exception as exc:
            self.get_logger().error(f"playback stopped: {exc}")
            self.exit_code = 1
        self.get_logger().info(f"played {self.counts['messages']} messages, {frame_index} frames"
                               + (f", {self.pacer.ack_timeouts} acknowledgement timeouts"
                                  if self.pacer.ack_timeouts else ""))
        self.finished = True

    def _image_stamp(self, topic: str, log_ns: int, data: bytes) -> int:
        try:
            return rosmsg.leading_stamp_ns(data)
        except ValueError as exc:         # shorter than a header: a damaged recording
            raise BagError(f"{self.bag.path}: the {topic} message logged at {log_ns * 1e-9:.6f} s "
                           f"({len(data)} bytes) has no header stamp") from exc

    def _end_group(self, image_stamp: int | None, frame_index: int) -> int:
        if image_stamp is None:
            return frame_index
        if not self.pacer.wait_for_ack(image_stamp, self._stop):
            self.get_logger().warning(f"no acknowledgement of frame {frame_index} "
                                      f"(stamp {image_stamp * 1e-9:.3f}); going on")
        return frame_index + 1

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self.bag.close()
        super().close()
