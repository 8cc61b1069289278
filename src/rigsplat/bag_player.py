"""`rigsplat bag play`: publish a bag's messages as recorded, in real time or lockstep.

Messages go out as their recorded CDR bytes under their recorded types. In lockstep the
player treats messages logged within `group_tolerance_s` of each other as one rig frame
and, after each frame that carried images, waits for a `gs_interfaces/FrameAck` with that
frame's index (0-based, in replay order) from the consumer.
"""
from __future__ import annotations

import threading
from collections import Counter

from rclpy.node import Node

from gs_core import rosmsg
from gs_core.bagio import TF_STATIC_TOPIC, RigBag
from gs_core.pacing import Pacer
from rigsplat.rosutil import LATCHED_QOS, RELIABLE_QOS, SENSOR_QOS, message_type

LATCHED_TOPICS_SUFFIXES = ("/calibration",)


class BagPlayer(Node):
    def __init__(self, bag_path: str, rate: float = 1.0, lockstep: bool = False, loop: bool = False,
                 ack_topic: str = "/rig/frame_ack", ack_timeout_s: float = 30.0, group_tolerance_s: float = 0.005,
                 reliable: bool | None = None):
        super().__init__("rigsplat_bag_player")
        self.bag = RigBag(bag_path)
        self.loop = loop
        self.group_tolerance_ns = int(group_tolerance_s * 1e9)
        self.pacer = Pacer(rate=rate, lockstep=lockstep, ack_timeout_s=ack_timeout_s)
        self.counts: Counter[str] = Counter()
        self.finished = False
        self.exit_code = 0
        self._stop = threading.Event()
        stream_qos = RELIABLE_QOS if (lockstep if reliable is None else reliable) else SENSOR_QOS
        self._topic_publishers = {}
        for topic, (typename, _) in self.bag.topic_summary().items():
            latched = topic == TF_STATIC_TOPIC or topic.endswith(LATCHED_TOPICS_SUFFIXES)
            self._topic_publishers[topic] = self.create_publisher(message_type(typename), topic,
                                                            LATCHED_QOS if latched else stream_qos)
        if lockstep:
            self.create_subscription(message_type(rosmsg.FRAME_ACK), ack_topic, self._on_ack, RELIABLE_QOS,
                                     raw=True)
        self._thread = threading.Thread(target=self._play, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _on_ack(self, data: bytes) -> None:
        self.pacer.acknowledge(int(rosmsg.deserialize(data, rosmsg.FRAME_ACK).frame_index))

    def _play(self) -> None:
        frame_index = 0
        try:
            while not self._stop.is_set():
                group_start, group_has_images = None, False
                for topic, _, log_ns, data in self.bag.raw_messages():
                    if self._stop.is_set():
                        break
                    if group_start is not None and log_ns - group_start > self.group_tolerance_ns:
                        frame_index = self._end_group(group_has_images, frame_index)
                        group_start, group_has_images = None, False
                    if group_start is None:
                        group_start = log_ns
                    self.pacer.wait_until_due(log_ns * 1e-9)
                    self._topic_publishers[topic].publish(bytes(data))
                    self.counts["messages"] += 1
                    group_has_images |= topic.endswith("/image_raw") or topic.endswith("/image_rect_raw")
                if group_start is not None:
                    frame_index = self._end_group(group_has_images, frame_index)
                if not self.loop:
                    break
        except Exception as exc:
            self.get_logger().error(f"playback stopped: {exc}")
            self.exit_code = 1
        self.get_logger().info(f"played {self.counts['messages']} messages, {frame_index} frames"
                               + (f", {self.pacer.ack_timeouts} acknowledgement timeouts"
                                  if self.pacer.ack_timeouts else ""))
        self.finished = True

    def _end_group(self, had_images: bool, frame_index: int) -> int:
        if not had_images:
            return frame_index
        if not self.pacer.wait_for_ack(frame_index, self._stop):
            self.get_logger().warning(f"no acknowledgement of frame {frame_index}; going on")
        return frame_index + 1

    def close(self) -> None:
        self._stop.set()
        self.bag.close()
