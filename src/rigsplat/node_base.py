"""What the nodes share: counted drops with /diagnostics (every node), and for the SLAM
nodes a SLAM config file parameter and the rig from rig_driver's latched calibration."""
from __future__ import annotations

import json
import time
from collections import Counter, deque
from pathlib import Path

from rclpy.node import Node

from gs_core import rosmsg, rosmsg_map
from gs_core.config import ConfigError, SlamConfig
from gs_core.map_sync import MapGap, MapReplica
from gs_core.rig import CalibrationError, Rig
from rigsplat import slam_topics as topics
from rigsplat.rosutil import LATCHED_QOS, MAP_QOS, RELIABLE_QOS, message_type


class CountingNode(Node):
    """Declares `parameters` (plus stats_period_s, counts_out) into self.params; counts dropped
    inputs by reason and reports the counts in the log and on /diagnostics every stats_period_s
    (and on shutdown to the file counts_out, if set)."""

    def __init__(self, name: str, parameters: dict):
        super().__init__(name)
        defaults = {"stats_period_s": 5.0, "counts_out": "", **parameters}
        for key, default in defaults.items():
            self.declare_parameter(key, default)
        self.params = {key: self.get_parameter(key).value for key in defaults}
        self.counts: Counter[str] = Counter()
        self.finished = False
        self.exit_code = 0
        self._diagnostics = self.create_publisher(message_type(rosmsg.DIAGNOSTIC_ARRAY), "/diagnostics",
                                                  RELIABLE_QOS)
        self.create_timer(float(self.params["stats_period_s"]), self.log_counts)

    def close(self) -> None:
        """On shutdown: the counts to `counts_out` (JSON), for supervisors and tests; the map
        replica (if this node keeps one) to `replica_out`."""
        if self.params["counts_out"]:
            Path(self.params["counts_out"]).write_text(json.dumps(dict(self.counts), indent=1, sort_keys=True))
        if self.params.get("replica_out") and getattr(self, "replica", None) is not None:
            self.replica.map.save_ply(self.params["replica_out"])

    def drop(self, reason: str, detail: str) -> None:
        """Count a refused input and log the first, 10th, 100th... of each reason."""
        key = "dropped_" + reason
        self.counts[key] += 1
        if self.counts[key] in (1, 10, 100) or self.counts[key] % 1000 == 0:
            self.get_logger().warning(f"dropped input ({reason}, {self.counts[key]} so far): {detail}")

    def log_counts(self) -> None:
        if not self.counts:
            return
        self.get_logger().info("counts: " + ", ".join(f"{k}={v}" for k, v in sorted(self.counts.items())))
        dropped = sum(v for k, v in self.counts.items() if k.startswith("dropped_"))
        status = rosmsg.diagnostic_status(self.get_fully_qualified_name(), dict(self.counts), warn=dropped > 0,
                                          message=f"{dropped} inputs dropped")
        self._diagnostics.publish(rosmsg.serialize(rosmsg.diagnostic_array([status], time.time_ns()),
                                                   rosmsg.DIAGNOSTIC_ARRAY))


class SlamNode(CountingNode):
    """Adds `config` (a SLAM YAML file) and the rig from `calibration_topic`.

    Inputs that need the rig are subscribed with `subscribe_with_rig`: what arrives before the
    calibration is held (up to `max_held_before_calibration`) and handled once it is there.
    The calibration is latched, but DDS discovery runs per pair of nodes: under load a node
    can match the tracker (and get its first tracked frame) seconds before it matches
    rig_driver, and a lockstep replay would wait for ever on a frame dropped for that."""

    def __init__(self, name: str, parameters: dict):
        super().__init__(name, {"config": "", "calibration_topic": "/rig/calibration",
                                "max_held_before_calibration": 200, **parameters})
        try:
            self.config = SlamConfig.load(self.params["config"]) if self.params["config"] else SlamConfig()
        except ConfigError as exc:
            raise SystemExit(str(exc)) from exc
        self.rig: Rig | None = None
        self._held: deque = deque()
        self.create_subscription(message_type(rosmsg.STRING), self.params["calibration_topic"],
                                 self._on_calibration, LATCHED_QOS, raw=True)

    def _on_calibration(self, data: bytes) -> None:
        try:
            self.rig = Rig.from_yaml(rosmsg.deserialize(data, rosmsg.STRING).data, "calibration topic")
        except (CalibrationError, ValueError) as exc:
            self.drop("bad_calibration", str(exc))
            return
        self.on_rig(self.rig)
        if self._held:
            self.get_logger().info(f"calibration arrived: handling {len(self._held)} inputs held for it")
        while self._held:
            callback, data = self._held.popleft()
            callback(data)

    def on_rig(self, rig: Rig) -> None:
        """Called once the rig's calibration arrives (override to build what needs it)."""

    def subscribe_with_rig(self, msg_type: str, topic: str, callback, qos, hold: bool = True) -> None:
        """A raw subscription whose callback runs only once the rig is known (see the class);
        hold=False drops what comes before (live sensor data is stale by then)."""
        def hold_or_handle(data: bytes) -> None:
            if self.rig is not None:
                callback(data)
            elif hold and len(self._held) < int(self.params["max_held_before_calibration"]):
                self._held.append((callback, data))
                self.counts["held_for_calibration"] += 1
            else:
                self.drop("no_calibration", f"{topic}: no rig calibration yet"
                          + (f" and {len(self._held)} inputs already held" if hold else ""))
        self.create_subscription(message_type(msg_type), topic, hold_or_handle, qos, raw=True)

    def parse_tracked_frame(self, data: bytes, handled: dict):
        """(message, RigFrameData, T_world_rig) of a TrackedFrame, or None (counted) if unusable
        or not newer than every frame in `handled` (by index: a resend, or out of order)."""
        try:
            msg = rosmsg.deserialize(data, rosmsg_map.TRACKED_FRAME)
            frame, _ = rosmsg.rig_frame_from_msg(msg.frame, self.rig)
            T = rosmsg.pose_from_msg(msg.pose)
            if handled and frame.index <= max(handled):
                self.drop("out_of_order", f"frame {frame.index} after frame {max(handled)}")
                return None
            return msg, frame, T
        except rosmsg.MessageError as exc:
            self.drop(exc.reason, str(exc))
        except Exception as exc:          # a message rosbags cannot decode at all
            self.drop("undecodable", str(exc))
        return None

    def keep_replica(self, device, on_update=None) -> MapReplica:
        """Follow the mapper's /map/updates into a replica; a missed update asks for a resync.
        on_update(message) runs after each applied update. Parameter replica_out: on
        shutdown, the replica is written there (PLY), for checks."""
        self.declare_parameter("replica_out", "")
        self.params["replica_out"] = self.get_parameter("replica_out").value
        self.replica = MapReplica(device)
        self._resync_requested = False
        self._resync = self.create_publisher(message_type(rosmsg.STRING), topics.MAP_RESYNC, RELIABLE_QOS)
        self._on_replica_update = on_update
        self.create_subscription(message_type(rosmsg_map.MAP_UPDATE), topics.MAP_UPDATES, self._on_map_update,
                                 MAP_QOS, raw=True)
        return self.replica

    def request_resync(self, why: str) -> None:
        """Ask the mapper for a full snapshot of the map."""
        self.get_logger().warning(f"{why}; asking the mapper for a resync")
        self._resync.publish(rosmsg.serialize(rosmsg.string_msg(self.get_name()), rosmsg.STRING))
        self._resync_requested = True
        self.counts["resyncs_requested"] += 1

    def _on_map_update(self, data: bytes) -> None:
        try:
            msg = rosmsg.deserialize(data, rosmsg_map.MAP_UPDATE)
            self.replica.apply(rosmsg_map.map_delta_from_msg(msg))
        except MapGap as exc:
            self.counts["map_gaps"] += 1
            if not self._resync_requested:
                self.request_resync(f"map replica out of step ({exc})")
            return
        except rosmsg.MessageError as exc:
            self.drop(exc.reason, f"map update: {exc}")
            return
        if msg.full:
            self._resync_requested = False
            self.counts["map_snapshots"] += 1
        self.counts["map_updates"] += 1
        if self._on_replica_update is not None:
            self._on_replica_update(msg)
