"""gs_tracker: rig frames in, rig poses out, against a replica of the mapper's map.

In:  <frame_topic> gs_interfaces/RigFrame; /map/updates gs_interfaces/MapUpdate (reliable);
     /loop/applied gs_interfaces/LoopClosure (reliable); the latched rig calibration.
Out: /slam/pose geometry_msgs/PoseStamped (map), /slam/odometry nav_msgs/Odometry
     (odom -> rig_base), /slam/path nav_msgs/Path (map), /tf map -> odom -> rig_base (REP-105:
     odom -> rig_base is continuous, loop corrections go into map -> odom),
     /slam/tracked_frame gs_interfaces/TrackedFrame (reliable) for the mapper and the loop
     server, /map/resync std_msgs/String (its name, when its replica missed an update).

`lockstep`: track frame k+1 only once the map update for frame k has arrived, so a replay
gives what `rigsplat run` gives. Otherwise the tracker takes the newest frame and the
replica as they are, and frames it could not take are counted as dropped.
"""
from __future__ import annotations

import time
from collections import deque

import numpy as np

from gs_core import rosmsg, rosmsg_map
from gs_core.geometry import invert
from gs_core.keyframes import KeyframeDatabase
from gs_core.loop.plausibility import implausible_correction
from gs_core.pipeline import FrameRejected, FrameTracker, pick_device
from gs_core.rig import Rig
from rigsplat import slam_topics as topics
from rigsplat.node_base import REPLICA_PARAMETERS, Param, SlamNode
from rigsplat.rosutil import MAP_QOS, RELIABLE_QOS, SENSOR_QOS, message_type, run_node

PARAMETERS = {
    "frame_topic": Param("/rig/frame", "the RigFrames to track (rig_driver's <prefix>/frame)"),
    "reliable_frames": Param(False, "RigFrame QoS: reliable (lockstep replays publish reliably) or best effort"),
    "lockstep": Param(False, "track frame k+1 only once the map update for frame k has arrived "
                      "(a replay then gives what `rigsplat run` gives)"),
    "map_frame": Param(rosmsg.WORLD_FRAME, "TF frame of the map"),
    "odom_frame": Param("odom", "TF frame of the odometry (map -> odom carries the loop corrections)"),
    "base_frame": Param(rosmsg.RIG_FRAME, "TF frame of the rig"),
    "lockstep_timeout_s": Param(30.0, "lockstep: resend the frame and ask for a resync after this long (s)",
                                (0.0, None)),
    "min_consumers": Param(0, "lockstep: hold the first frame until this many match /slam/tracked_frame "
                           "(the launcher: 2)",
                           (0, None)),
    **REPLICA_PARAMETERS,
}
ODOMETRY = "nav_msgs/msg/Odometry"
PATH = "nav_msgs/msg/Path"


class GsTracker(SlamNode):
    def __init__(self):
        super().__init__("gs_tracker", PARAMETERS)
        p = self.params
        self.device = pick_device(self.config.device)
        self.keep_replica(self.device, self._on_update)
        self.frontend: FrameTracker | None = None
        self.schedule: KeyframeDatabase | None = None
        self.pending: deque = deque()
        self.awaiting_stamp: int | None = None        # lockstep: the map update we wait for
        self._awaiting_since = 0.0
        self._snapshot_releases: int | None = None    # the awaited stamp a requested snapshot releases
        self._consumers_ok = False
        self._started = time.monotonic()
        self._last_tracked: bytes | None = None
        self.T_map_odom = np.eye(4)
        self.path: dict[int, tuple[int, np.ndarray]] = {}     # index -> (stamp, T_map_rig)
        self.angles: dict[int, float] = {}
        self.last_index: int | None = None
        self._pubs = {
            "pose": self.create_publisher(message_type(rosmsg.POSE_STAMPED), topics.POSE, RELIABLE_QOS),
            "odometry": self.create_publisher(message_type(ODOMETRY), topics.ODOMETRY, RELIABLE_QOS),
            "path": self.create_publisher(message_type(PATH), topics.PATH, RELIABLE_QOS),
            "tf": self.create_publisher(message_type(rosmsg.TF_MESSAGE), topics.TF, RELIABLE_QOS),
            "tracked": self.create_publisher(message_type(rosmsg_map.TRACKED_FRAME), topics.TRACKED_FRAME, MAP_QOS),
        }
        frame_qos = RELIABLE_QOS if (p["reliable_frames"] or p["lockstep"]) else SENSOR_QOS
        self.subscribe_with_rig(rosmsg.RIG_FRAME_MSG, p["frame_topic"], self._on_frame, frame_qos,
                                hold=p["reliable_frames"] or p["lockstep"])
        self.create_subscription(message_type(rosmsg_map.LOOP_CLOSURE), topics.LOOP_APPLIED, self._on_loop,
                                 RELIABLE_QOS, raw=True)
        if p["lockstep"]:
            self.create_timer(1.0, self._lockstep_watchdog)

    def on_rig(self, rig: Rig) -> None:
        if self.frontend is None:
            self.frontend = FrameTracker(rig, self.config, self.device)
            self.schedule = KeyframeDatabase(rig, self.config.keyframes)

    # --- frames ------------------------------------------------------------------------------
    def _on_frame(self, data: bytes) -> None:
        try:
            msg = rosmsg.deserialize(data, rosmsg.RIG_FRAME_MSG)
            frame, _ = rosmsg.rig_frame_from_msg(msg, self.rig)
            self.frontend.validate(frame)
        except rosmsg.MessageError as exc:
            self.drop(exc.reason, str(exc))
            return
        except FrameRejected as exc:
            self.drop(exc.reason, str(exc))
            return
        except Exception as exc:          # a message rosbags cannot decode at all
            self.drop("undecodable", str(exc))
            return
        if self.params["lockstep"] and (self.awaiting_stamp is not None or not self._consumers_matched()):
            self.pending.append((msg, frame))
            return
        self._track(msg, frame)

    def _consumers_matched(self) -> bool:
        """Lockstep: a tracked frame goes out only once `min_consumers` subscribers have matched
        this node's publisher (a reliable volatile message sent before that is lost to them,
        and lockstep would wait for its watchdog); after `lockstep_timeout_s`, regardless."""
        if self._consumers_ok:
            return True
        wanted = int(self.params["min_consumers"])
        if self._pubs["tracked"].get_subscription_count() >= wanted:
            self._consumers_ok = True
        elif time.monotonic() - self._started > self.params["lockstep_timeout_s"]:
            self.get_logger().warning(f"only {self._pubs['tracked'].get_subscription_count()} of {wanted} "
                                      f"consumers matched {topics.TRACKED_FRAME}; tracking anyway")
            self._consumers_ok = True
        return self._consumers_ok

    def _track(self, msg, frame) -> None:
        try:
            self._track_frame(msg, frame)
        except Exception as exc:          # one bad frame must not take the node (and its replica) down
            self.counts["frames_failed"] += 1
            self.get_logger().error(f"tracking frame {frame.index} failed: {exc!r}")

    def _track_frame(self, msg, frame) -> None:
        if self.last_index is not None and frame.index > self.last_index + 1:
            self.counts["frames_missed_upstream"] += frame.index - self.last_index - 1
        T0 = frame.T_world_rig_gt if self.last_index is None else None    # the first pose is known
        clock = time.perf_counter()
        tracked = self.frontend.track(frame, self.replica.map, T0)
        self.counts["frames_tracked"] += 1
        self.last_index = frame.index
        stamp = rosmsg.stamp_to_ns(frame.timestamp)
        self.path[frame.index] = (stamp, tracked.T_world_rig)
        self.angles[frame.index] = frame.motor_angle
        kind = "keyframe" if self.schedule.is_keyframe(frame.index) else \
            "rand" if self.schedule.is_rand_frame(frame.index) else ""
        self._last_tracked = rosmsg.serialize(
            rosmsg_map.tracked_frame(msg, tracked.T_world_rig, kind, stamp, self.params["map_frame"]),
            rosmsg_map.TRACKED_FRAME)
        self._pubs["tracked"].publish(self._last_tracked)
        if self.params["lockstep"]:
            self.awaiting_stamp = stamp
            self._awaiting_since = time.monotonic()
        self._publish_pose(stamp, tracked.T_world_rig)
        self.get_logger().debug(f"frame {frame.index} tracked in {time.perf_counter() - clock:.2f} s")

    def _publish_pose(self, stamp: int, T_map_rig: np.ndarray) -> None:
        p = self.params
        T_odom_rig = invert(self.T_map_odom) @ T_map_rig
        self._pubs["pose"].publish(rosmsg.serialize(rosmsg.pose_stamped(T_map_rig, stamp, p["map_frame"]),
                                                    rosmsg.POSE_STAMPED))
        odometry = rosmsg.odometry(T_odom_rig, stamp, p["odom_frame"], p["base_frame"])
        self._pubs["odometry"].publish(rosmsg.serialize(odometry, ODOMETRY))
        tf = rosmsg.msg_class(rosmsg.TF_MESSAGE)(transforms=[
            rosmsg.transform_stamped(self.T_map_odom, stamp, p["map_frame"], p["odom_frame"]),
            rosmsg.transform_stamped(T_odom_rig, stamp, p["odom_frame"], p["base_frame"])])
        self._pubs["tf"].publish(rosmsg.serialize(tf, rosmsg.TF_MESSAGE))
        self._publish_path(stamp)

    def _publish_path(self, stamp: int) -> None:
        frame_id = self.params["map_frame"]
        poses = [rosmsg.pose_stamped(T, s, frame_id) for _, (s, T) in sorted(self.path.items())]
        path = rosmsg.msg_class(PATH)(header=rosmsg.header(stamp, frame_id), poses=poses)
        self._pubs["path"].publish(rosmsg.serialize(path, PATH))

    # --- the map replica and loop closures ----------------------------------------------------
    def _on_update(self, msg) -> None:
        """Lockstep: the update of the last tracked frame releases the next frame."""
        stamp = rosmsg.header_ns(msg.header)
        # The snapshot the watchdog asked for is the whole map as the mapper has it: nothing
        # more will come for the awaited frame (a restarted mapper may never have seen it).
        # Other updates (loop closures, snapshots, a resumed mapper's catch-up) are stamped
        # with the mapper's clock and say nothing about the awaited frame.
        answered = msg.full and self._snapshot_releases == self.awaiting_stamp
        if self.awaiting_stamp is not None and (answered or stamp == self.awaiting_stamp):
            self.awaiting_stamp = None
            if self.pending:
                self._track(*self.pending.popleft())

    def _lockstep_watchdog(self) -> None:
        """A reliable message can still be lost while DDS discovery is not complete (the mapper
        not yet matched to this node when the frame went out, or the update back to it):
        resend the frame (the mapper drops it as out of order if it has it) and ask for a
        snapshot, whose arrival releases the next frame either way."""
        if self.awaiting_stamp is None and self.pending and self._consumers_matched():
            self._track(*self.pending.popleft())          # held for the consumers to match
            return
        if self.awaiting_stamp is None or time.monotonic() - self._awaiting_since < self.params["lockstep_timeout_s"]:
            return
        self.counts["lockstep_timeouts"] += 1
        self._snapshot_releases = self.awaiting_stamp
        self._pubs["tracked"].publish(self._last_tracked)
        self.request_resync(f"no map update for frame {self.last_index} in "
                            f"{self.params['lockstep_timeout_s']:.0f} s; frame resent")
        self._awaiting_since = time.monotonic()

    def _on_loop(self, data: bytes) -> None:
        try:
            accepted, poses = rosmsg_map.loop_closure_from_msg(rosmsg.deserialize(data, rosmsg_map.LOOP_CLOSURE))
        except rosmsg.MessageError as exc:
            self.drop(exc.reason, f"loop closure: {exc}")
            return
        known = [i for i in poses if i in self.path]
        if not accepted or not known or self.last_index is None:
            return
        why = implausible_correction({i: poses[i] for i in known}, {i: T for i, (_, T) in self.path.items()})
        if why is not None:
            self.drop("implausible_loop", f"loop closure not applied: {why}")
            return
        newest = max(known)
        correction = poses[newest] @ invert(self.path[newest][1])     # carries frames the loop did not see
        odom_rig_before = invert(self.T_map_odom) @ self.path[self.last_index][1]
        for index, (stamp, T) in list(self.path.items()):
            self.path[index] = (stamp, poses[index] if index in poses else correction @ T)
        T_last = self.path[self.last_index][1]
        # Loop corrections go into map -> odom, so odom -> rig_base does not jump (REP-105).
        self.T_map_odom = T_last @ invert(odom_rig_before)
        self.frontend.rebase(T_last, self.angles[self.last_index])
        self._publish_pose(self.path[self.last_index][0], T_last)      # the corrected path and map -> odom
        self.counts["loops_applied"] += 1
        self.get_logger().info(f"loop closure applied: frame {self.last_index} re-based "
                               f"({1000 * np.linalg.norm(correction[:3, 3]):.1f} mm)")


def main(args=None) -> int:
    return run_node(GsTracker, args, GsTracker.parameters(PARAMETERS))


if __name__ == "__main__":
    raise SystemExit(main())
