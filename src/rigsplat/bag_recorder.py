"""`rigsplat bag record`: write live DDS topics into a rosbag2 bag (mcap or sqlite3).

Messages are stored as received (raw CDR) under the publisher's type, so nothing is lost
to a conversion. Topics are matched once they appear in the graph. The bag is closed (its
mcap summary and metadata.yaml written) on SIGINT/SIGTERM; what a recorder killed harder
leaves is made readable again by `rigsplat bag reindex` (gs_conversions.bag_repair).
"""
from __future__ import annotations

import threading
import time
from pathlib import Path

from gs_conversions import rosmsg
from gs_conversions.bagio import new_writer
from gs_node.node_base import CountingNode
from gs_node.rosutil import LATCHED_QOS, SENSOR_QOS, message_type


class BagRecorder(CountingNode):
    def __init__(self, topics: list[str], output: str | Path, storage: str = "mcap",
                 max_messages: int = 0, duration_s: float = 0.0):
        super().__init__("rigsplat_bag_recorder", {})
        output = Path(output)
        self._writer = new_writer(output, storage)
        self._writer.open()
        self._lock = threading.Lock()
        self._wanted = list(topics)
        self._connections = {}
        self.message_count = 0
        self.max_messages = max_messages
        self.deadline = time.monotonic() + duration_s if duration_s > 0 else None
        self.create_timer(0.2, self._discover)
        self.get_logger().info(f"recorder ready: waiting for {len(self._wanted)} topics, writing {output}")

    def _discover(self) -> None:
        if self.deadline is not None and time.monotonic() > self.deadline:
            self.finished = True
        available = dict(self.get_topic_names_and_types())
        for topic in self._wanted:
            if topic in self._connections or topic not in available:
                continue
            typename = available[topic][0]
            try:
                rosmsg.msg_class(typename)
            except KeyError:
                self.get_logger().error(f"cannot record {topic}: type {typename} unknown to the bag writer")
                self._wanted.remove(topic)
                continue
            latched = any(info.qos_profile.durability == LATCHED_QOS.durability
                          for info in self.get_publishers_info_by_topic(topic))
            with self._lock:
                self._connections[topic] = self._writer.add_connection(topic, typename,
                                                                       typestore=rosmsg.typestore())
            self.create_subscription(message_type(typename), topic, lambda data, t=topic: self._on_message(t, data),
                                     LATCHED_QOS if latched else SENSOR_QOS, raw=True)
            self.get_logger().info(f"recording {topic} ({typename})")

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
