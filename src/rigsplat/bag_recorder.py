"""`rigsplat bag record`: write live DDS topics into a rosbag2 bag (mcap or sqlite3).

Messages are stored as received (raw CDR) under the publisher's type, so nothing is lost
to a conversion. A topic is subscribed once it has a publisher (a topic seen only through its
subscribers, the calibration before rig_driver starts, says nothing of the QoS to ask for),
with the QoS every publisher of it serves: reliable where they all are, transient local
(latched) where they all are, so a latched message sent before the recorder came is still
received. Each connection stores its publishers' offered QoS profiles, as `ros2 bag record`
does, for a player to publish latched topics latched again. `all_topics` records every topic
that appears. The bag is closed (its mcap summary and metadata.yaml written) on
SIGINT/SIGTERM; what a recorder killed harder leaves is made readable again by `rigsplat bag
reindex` (gs_conversions.bag_repair).
"""
from __future__ import annotations

import threading
import time
from pathlib import Path

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

from gs_conversions import rosmsg
from gs_conversions.bagio import new_writer
from gs_node.node_base import CountingNode
from gs_node.rosutil import message_type

STREAM_DEPTH = 100          # reliable streams: room for a burst while the disk is busy
_NEVER_NS = 0x7FFFFFFF * 10 ** 9 + 0xFFFFFFFF


def subscription_qos(offered: list[QoSProfile]) -> QoSProfile:
    """The QoS that matches every one of these publishers: a subscription asking for more
    (reliable of a best-effort publisher, transient local of a volatile one) gets nothing."""
    reliable = all(q.reliability == ReliabilityPolicy.RELIABLE for q in offered)
    latched = all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered)
    depth = max([q.depth for q in offered if q.history == HistoryPolicy.KEEP_LAST] or [1]) if latched else \
        (STREAM_DEPTH if reliable else 10)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(1, depth),
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def offered_profile(qos: QoSProfile) -> Qos:
    """rclpy's QoS of a publisher as rosbag2 stores it in a connection's offered_qos_profiles."""
    def duration(d) -> QosTime:
        ns = d.nanoseconds if d.nanoseconds < _NEVER_NS else _NEVER_NS
        return QosTime(sec=ns // 10 ** 9, nsec=ns % 10 ** 9)
    return Qos(history=QosHistory(int(qos.history)), depth=int(qos.depth),
               reliability=QosReliability(int(qos.reliability)), durability=QosDurability(int(qos.durability)),
               deadline=duration(qos.deadline), lifespan=duration(qos.lifespan),
               liveliness=QosLiveliness(int(qos.liveliness)),
               liveliness_lease_duration=duration(qos.liveliness_lease_duration),
               avoid_ros_namespace_conventions=bool(qos.avoid_ros_namespace_conventions))


class BagRecorder(CountingNode):
    def __init__(self, topics: list[str], output: str | Path, storage: str = "mcap",
                 max_messages: int = 0, duration_s: float = 0.0, all_topics: bool = False):
        super().__init__("rigsplat_bag_recorder", {})
        output = Path(output)
        self._writer = new_writer(output, storage)
        self._writer.open()
        self._lock = threading.Lock()
        self._wanted = list(topics)
        self.all_topics = all_topics
        self._connections = {}
        self._refused: set[str] = set()
        self.message_count = 0
        self.max_messages = max_messages
        self.deadline = time.monotonic() + duration_s if duration_s > 0 else None
        self.create_timer(0.2, self._discover)
        what = "every topic" if all_topics else f"{len(self._wanted)} topics"
        self.get_logger().info(f"recorder ready: waiting for {what}, writing {output}")

    def _discover(self) -> None:
        if self.deadline is not None and time.monotonic() > self.deadline:
            self.finished = True
        available = dict(self.get_topic_names_and_types())
        wanted = list(available) if self.all_topics else self._wanted
        for topic in wanted:
            if topic in self._connections or topic in self._refused or topic not in available:
                continue
            publishers = self.get_publishers_info_by_topic(topic)
            if not publishers:          # only subscribers so far: wait for a publisher's QoS
                continue
            typename = available[topic][0]
            try:
                rosmsg.msg_class(typename)
            except KeyError:
                self.get_logger().error(f"cannot record {topic}: type {typename} unknown to the bag writer")
                self._refused.add(topic)
                continue
            offered = [info.qos_profile for info in publishers]
            qos = subscription_qos(offered)
            with self._lock:
                self._connections[topic] = self._writer.add_connection(
                    topic, typename, typestore=rosmsg.typestore(),
                    offered_qos_profiles=[offered_profile(q) for q in offered])
            self.create_subscription(message_type(typename), topic, lambda data, t=topic: self._on_message(t, data),
                                     qos, raw=True)
            self.get_logger().info(f"recording {topic} ({typename}; {qos.reliability.name.lower()}, "
                                   f"{qos.durability.name.lower()})")

    def _on_message(self, topic: str, data: bytes) -> None:
        with self._lock:
            if self.finished:
                return
            self._writer.write(self._connections[topic], time.time_ns(), data)
            self.message_count += 1
            if self.max_messages and self.message_count >= self.max_messages:
                self.finished = True

    def close(self) -> None:
        with self._lock:
            self.finished = True
            self._writer.close()
        self.get_logger().info(f"recorded {self.message_count} messages")
        super().close()
