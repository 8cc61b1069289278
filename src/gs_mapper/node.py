"""gs_mapper: owns the Gaussian map, the keyframe database and the rand-list.

In:  /slam/tracked_frame gs_interfaces/TrackedFrame (reliable); /loop/closure
     gs_interfaces/LoopClosure proposals from gs_loop; /map/resync std_msgs/String.
Out: /map/updates gs_interfaces/MapUpdate (reliable; after every frame and loop closure,
     a snapshot on a resync request), /map/cloud sensor_msgs/PointCloud2 (transient local,
     every cloud_period_s), /loop/applied gs_interfaces/LoopClosure (the final poses after
     Gaussian updating and bundle adjustment), /rig/frame_ack gs_interfaces/FrameAck (a frame
     is acknowledged once mapped: lockstep replay waits for it).
On shutdown, with `out_dir` set: trajectory.txt (TUM, map <- rig base), trajectory_<camera>.txt,
keyframes.txt, map.ply and tracking_map.ply (the map replicas follow).
"""
from __future__ import annotations

import time
from pathlib import Path

from gs_core import rosmsg, rosmsg_map
from gs_core.dataset import write_trajectory
from gs_core.map_sync import GaussianBlock, MapDelta, MapPublisher
from gs_core.pipeline import MapBuilder, pick_device
from gs_core.rig import Rig
from rigsplat import slam_topics as topics
from rigsplat.node_base import SlamNode
from rigsplat.rosutil import LATCHED_QOS, MAP_QOS, RELIABLE_QOS, message_type, run_node

PARAMETERS = {
    "map_frame": rosmsg.WORLD_FRAME,
    "cloud_period_s": 2.0,          # the PointCloud2 of the map at most this often (0: never)
    "out_dir": "",                  # where to write the trajectory and map on shutdown
}


class GsMapper(SlamNode):
    def __init__(self):
        super().__init__("gs_mapper", PARAMETERS)
        self.device = pick_device(self.config.device)
        self.builder: MapBuilder | None = None
        self.publisher = MapPublisher()
        self._last_cloud = 0.0
        self._pubs = {
            "updates": self.create_publisher(message_type(rosmsg_map.MAP_UPDATE), topics.MAP_UPDATES, MAP_QOS),
            "cloud": self.create_publisher(message_type(rosmsg_map.POINT_CLOUD2), topics.MAP_CLOUD, LATCHED_QOS),
            "applied": self.create_publisher(message_type(rosmsg_map.LOOP_CLOSURE), topics.LOOP_APPLIED, MAP_QOS),
            "ack": self.create_publisher(message_type(rosmsg.FRAME_ACK), topics.FRAME_ACK, RELIABLE_QOS),
        }
        self.create_subscription(message_type(rosmsg_map.TRACKED_FRAME), topics.TRACKED_FRAME, self._on_frame,
                                 MAP_QOS, raw=True)
        self.create_subscription(message_type(rosmsg_map.LOOP_CLOSURE), topics.LOOP_PROPOSAL, self._on_proposal,
                                 MAP_QOS, raw=True)
        self.create_subscription(message_type(rosmsg.STRING), topics.MAP_RESYNC, self._on_resync, RELIABLE_QOS,
                                 raw=True)

    def on_rig(self, rig: Rig) -> None:
        if self.builder is None:
            self.builder = MapBuilder(rig, self.config, self.device)

    def _on_frame(self, data: bytes) -> None:
        parsed = self.parse_tracked_frame(data)
        if parsed is None or self.builder is None:
            return
        msg, frame, T = parsed
        if self.builder.poses and frame.index <= max(self.builder.poses):
            self.drop("out_of_order", f"frame {frame.index} after frame {max(self.builder.poses)}")
            return
        clock = time.perf_counter()
        try:
            added, kind, _ = self.builder.add(frame, T)
        except Exception as exc:          # one bad frame must not lose the map
            self.counts["frames_failed"] += 1
            self.get_logger().error(f"mapping frame {frame.index} failed: {exc!r}")
            return
        self.counts["frames_mapped"] += 1
        stamp = rosmsg.header_ns(msg.header)
        self._publish_update(stamp)
        self._pubs["ack"].publish(rosmsg.serialize(rosmsg.frame_ack(frame.index, stamp, self.get_name()),
                                                   rosmsg.FRAME_ACK))
        self.get_logger().debug(f"frame {frame.index} ({kind or 'plain'}): {added} Gaussians added, "
                                f"{time.perf_counter() - clock:.2f} s")
        self._maybe_publish_cloud(stamp)

    def _on_proposal(self, data: bytes) -> None:
        if self.builder is None:
            return
        try:
            proposal = rosmsg_map.loop_result_from_msg(rosmsg.deserialize(data, rosmsg_map.LOOP_CLOSURE))
        except rosmsg.MessageError as exc:
            self.drop(exc.reason, f"loop closure: {exc}")
            return
        if not proposal.accepted:
            return
        unknown = set(proposal.poses) - set(self.builder.poses)
        if unknown:
            self.drop("unknown_frames", f"loop closure moves frames this map never saw: {sorted(unknown)[:5]}")
            return
        result = self.builder.apply_loop(proposal)
        self.counts["loops_applied"] += 1
        stamp = time.time_ns()
        self._publish_update(stamp)
        self._pubs["applied"].publish(rosmsg.serialize(rosmsg_map.loop_closure(result, stamp, self.params["map_frame"]),
                                                       rosmsg_map.LOOP_CLOSURE))
        self.get_logger().info(f"loop {result.partner}-{result.frame} applied: "
                               f"{result.gaussians_moved} Gaussians moved, frame {result.frame} moved "
                               f"{1000 * result.correction_m:.1f} mm")

    def _on_resync(self, data: bytes) -> None:
        if self.builder is None:
            return
        self._publish_update(time.time_ns())          # bring the version up to date first
        snapshot = self.publisher.snapshot(self.builder.tracked_map)
        self._pubs["updates"].publish(rosmsg.serialize(rosmsg_map.map_update(snapshot, time.time_ns(),
                                                                             self.params["map_frame"]),
                                                       rosmsg_map.MAP_UPDATE))
        self.counts["resyncs"] += 1

    def _publish_update(self, stamp: int) -> None:
        delta = self.publisher.delta(self.builder.tracked_map)
        if delta is None:
            # Nothing changed: still tell replicas this frame is mapped (lockstep trackers wait for it).
            delta = MapDelta(self.publisher.version, self.publisher.version)
        self._pubs["updates"].publish(rosmsg.serialize(rosmsg_map.map_update(delta, stamp, self.params["map_frame"]),
                                                       rosmsg_map.MAP_UPDATE))

    def _maybe_publish_cloud(self, stamp: int) -> None:
        period = float(self.params["cloud_period_s"])
        if period <= 0 or time.monotonic() - self._last_cloud < period:
            return
        self._last_cloud = time.monotonic()
        cloud = rosmsg_map.map_cloud(GaussianBlock.of(self.builder.map), stamp, self.params["map_frame"])
        self._pubs["cloud"].publish(rosmsg.serialize(cloud, rosmsg_map.POINT_CLOUD2))

    def close(self) -> None:
        out = self.params["out_dir"]
        if not out or self.builder is None or not self.builder.poses:
            return
        save_outputs(self.builder, Path(out))
        self.get_logger().info(f"trajectory and map of {len(self.builder.poses)} frames written to {out}")


def save_outputs(builder: MapBuilder, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    indices = sorted(builder.poses)
    stamps = [builder.timestamps[i] for i in indices]
    poses = [builder.poses[i] for i in indices]
    write_trajectory(out / "trajectory.txt", stamps, poses)
    for cam in builder.rig.cameras:
        write_trajectory(out / f"trajectory_{cam.name}.txt", stamps, [T @ cam.T_base_cam for T in poses])
    (out / "keyframes.txt").write_text("".join(f"{k.index}\n" for k in builder.keyframes.keyframes))
    builder.map.save_ply(out / "map.ply")
    builder.tracked_map.save_ply(out / "tracking_map.ply")     # what the replicas copy


def main(args=None) -> int:
    return run_node(GsMapper, args)


if __name__ == "__main__":
    raise SystemExit(main())
