"""gs_tracker: rig frames in, rig poses out, against a replica of the mapper's map.

Topics are relative (in the node's namespace), but /tf. Frames: parameters map_frame,
odom_frame, base_frame (the fixed mount), each with frame_prefix.
In:  <frame_topic> gs_interfaces/RigFrame; map/updates gs_interfaces/MapUpdate (reliable);
     loop/applied gs_interfaces/LoopClosure (reliable); the latched rig calibration.
Out: slam/pose geometry_msgs/PoseStamped (the mount in map), slam/odometry nav_msgs/Odometry
     (odom -> mount; pose covariance from the geometric tracker's normal matrix), slam/path
     nav_msgs/Path (map), /tf map -> odom -> mount (REP-105:
     odom -> mount is continuous, loop corrections go into map -> odom; `publish_tf` false:
     none, `publish_odom_tf` false: map -> odom only, for a robot whose own odometry
     publishes odom -> base). The tracked rig pose is the head's; the mount is the head
     turned back by the motor angle (rig_driver publishes mount -> head from the encoder).
     slam/tracked_frame gs_interfaces/TrackedFrame (reliable) for the mapper and the loop
     server, map/resync std_msgs/String (its name, when its replica missed an update).
Services: ~/pause std_srvs/SetBool (true: frames that arrive are dropped, counted as
     dropped_paused, and nothing is tracked; false: tracking goes on from the last pose);
     ~/set_pose gs_interfaces/SetPose (the mount, base_frame, is at this pose in map_frame:
     before the first frame, the first frame's pose; after, the tracker is re-based there as
     by a loop closure, path and map -> odom with it, so odom -> mount does not jump).

`lockstep`: track frame k+1 only once the map update for frame k has arrived, so a replay
gives what `rigsplat run` gives. Otherwise the tracker takes the newest frame and the
replica as they are, and frames it could not take are counted as dropped.
"""
from __future__ import annotations

import time

import numpy as np

from gs_conversions import names, rosmsg, rosmsg_map
from gs_core.keyframes import KeyframeDatabase
from gs_core.lockstep import LockstepGate
from gs_core.loop.plausibility import implausible_correction
from gs_core.odometry import MapOdometry
from gs_core.pipeline import FrameRejected, FrameTracker, pick_device
from gs_core.rig import Rig
from gs_core.tracking import pose_covariance
from rigsplat.node_base import SlamNode
from rigsplat.parameters import FRAME_PARAMETERS, REPLICA_PARAMETERS, Param, input_qos_parameters
from rigsplat.rosutil import MAP_QOS, RELIABLE_QOS, from_rclpy, message_type, run_node, stream_qos

PARAMETERS = {
    "frame_topic": Param(names.RigTopics(names.NODE_PREFIX).frame,
                         "the RigFrames to track (rig_driver's <prefix>/frame)"),
    **input_qos_parameters("the RigFrame subscription"),
    "lockstep": Param(False, "track frame k+1 only once the map update for frame k has arrived "
                      "(a replay then gives what `rigsplat run` gives)"),
    **FRAME_PARAMETERS,
    "publish_tf": Param(True, "publish map -> odom -> base_frame on /tf"),
    "publish_odom_tf": Param(True, "with publish_tf: also odom -> base_frame (false: map -> odom only, where the "
                         "robot's own odometry publishes odom -> base_frame)"),
    "lockstep_timeout_s": Param(30.0, "lockstep: resend the frame and ask for a resync after this long (s)",
                                (0.0, None)),
    "min_consumers": Param(0, f"lockstep: hold the first frame until this many match {names.TRACKED_FRAME_TOPIC} "
                           "(the launcher: 2)",
                           (0, None)),
    **REPLICA_PARAMETERS,
}


class GsTracker(SlamNode):
    frontend: FrameTracker | None = None

    def __init__(self):
        super().__init__("gs_tracker", PARAMETERS)

    def configure_node(self) -> None:
        super().configure_node()
        p = self.params
        self.device = pick_device(self.config.device)
        self.keep_replica(self.device, self._on_update)
        self.frontend = None
        self.schedule: KeyframeDatabase | None = None
        self.odometry = MapOdometry()
        self._initial_pose: np.ndarray | None = None     # ~/set_pose before the first frame: the mount's
        self._last_angle = 0.0                         # the motor angle of the last tracked frame
        self._angles: dict[int, float] = {}            # each tracked frame's, for the mount's path
        self._last_tracked: bytes | None = None
        self._tracking = None                          # the last frame's TrackingResult (the covariance)
        self._pubs = {
            "pose": self.create_publisher(message_type(names.POSE_STAMPED_TYPE), names.POSE_TOPIC, RELIABLE_QOS),
            "odometry": self.create_publisher(message_type(names.ODOMETRY_TYPE), names.ODOMETRY_TOPIC, RELIABLE_QOS),
            "path": self.create_publisher(message_type(names.PATH_TYPE), names.PATH_TOPIC, RELIABLE_QOS),
            "tf": self.create_publisher(message_type(names.TF_MESSAGE_TYPE), names.TF_TOPIC, RELIABLE_QOS),
            "tracked": self.create_publisher(message_type(names.TRACKED_FRAME_TYPE), names.TRACKED_FRAME_TOPIC,
                                             MAP_QOS),
        }
        # Lockstep: frames wait for the map update of the last one (gs_core.lockstep).
        self.gate: LockstepGate | None = LockstepGate(
            p["lockstep_timeout_s"], p["min_consumers"], time.monotonic(), self._consumers_missing) \
            if p["lockstep"] else None
        reliable = p["input_reliability"] == "reliable" or p["lockstep"]
        self.subscribe_with_rig(names.RIG_FRAME_TYPE, p["frame_topic"], self._on_frame,
                                stream_qos(p["input_reliability"], p["input_depth"], force_reliable=reliable),
                                hold=reliable, expected=True)
        self.create_subscription(message_type(names.LOOP_CLOSURE_TYPE), names.LOOP_APPLIED_TOPIC, self._on_loop,
                                 RELIABLE_QOS, raw=True)
        if self.gate is not None:
            self.create_timer(1.0, self._lockstep_watchdog)
        self.create_pause_service("frames are dropped (dropped_paused), nothing is tracked")
        self.create_service(message_type(names.SET_POSE_TYPE), "~/set_pose", self._set_pose_service)

    def cleanup_node(self) -> None:
        self.frontend = self.schedule = None
        super().cleanup_node()

    def on_rig(self, rig: Rig) -> None:
        if self.frontend is None:
            self.frontend = FrameTracker(rig, self.config, self.device)
            self.schedule = KeyframeDatabase(rig, self.config.keyframes)

    # --- frames ------------------------------------------------------------------------------
    def _on_frame(self, data: bytes) -> None:
        if self.paused:
            self.counts["dropped_paused"] += 1
            return
        try:
            msg = rosmsg.deserialize(data, names.RIG_FRAME_TYPE)
            frame, _ = rosmsg.rig_frame_from_msg(msg, self.rig)
            self.frontend.validate(frame)
        except (rosmsg.MessageError, FrameRejected) as exc:
            self.drop(exc.reason, str(exc))
            return
        except Exception as exc:          # a message rosbags cannot decode at all
            self.drop("undecodable", str(exc))
            return
        if self.gate is None:
            self._track((msg, frame))
            return
        self._track(self.gate.offer((msg, frame), self._consumers(), time.monotonic()))

    def _consumers(self) -> int:
        return self._pubs["tracked"].get_subscription_count()

    def _consumers_missing(self, matched: int) -> None:
        self.get_logger().warning(f"only {matched} of {self.params['min_consumers']} consumers matched "
                                  f"{names.TRACKED_FRAME_TOPIC}; tracking anyway")

    def _track(self, released) -> None:
        """Track a (message, frame) pair; None (a frame the gate holds) does nothing."""
        if released is None:
            return
        msg, frame = released
        try:
            self._track_frame(msg, frame)
        except Exception as exc:          # one bad frame must not take the node (and its replica) down
            self.counts["frames_failed"] += 1
            self.record_failure()
            self.get_logger().error(f"tracking frame {frame.index} failed: {exc!r}")

    def _track_frame(self, msg, frame) -> None:
        last = self.odometry.last_index
        if last is not None and frame.index > last + 1:
            self.counts["frames_missed_upstream"] += frame.index - last - 1
        T0 = None
        if last is None:          # the first pose is known: set with ~/set_pose, else the ground truth's
            T0 = frame.T_world_rig_gt if self._initial_pose is None else \
                self._initial_pose @ np.linalg.inv(self._head_to_mount(frame.motor_angle))
        clock = time.perf_counter()
        tracked = self.frontend.track(frame, self.replica.map, T0)
        self.counts["frames_tracked"] += 1
        stamp = rosmsg.stamp_to_ns(frame.timestamp)
        self.odometry.add(frame.index, stamp, tracked.T_world_rig)
        self._last_angle = frame.motor_angle
        self._angles[frame.index] = frame.motor_angle
        kind = "keyframe" if self.schedule.is_keyframe(frame.index) else \
            "rand" if self.schedule.is_rand_frame(frame.index) else ""
        self._last_tracked = rosmsg.serialize(
            rosmsg_map.tracked_frame(msg, tracked.T_world_rig, kind, stamp, self.frame_id(self.params["map_frame"])))
        self._pubs["tracked"].publish(self._last_tracked)
        if self.gate is not None:
            self.gate.tracked(stamp, time.monotonic())
        self._tracking = tracked.tracking
        self._publish_pose(stamp, tracked.T_world_rig, frame.motor_angle)
        self.get_logger().debug(f"frame {frame.index} tracked in {time.perf_counter() - clock:.2f} s")

    def _head_to_mount(self, angle: float) -> np.ndarray:
        """T_head_mount: the rig pose (the head's) times this is the mount's pose."""
        return np.linalg.inv(self.rig.motor_transform(angle if np.isfinite(angle) else 0.0))

    def _publish_pose(self, stamp: int, T_map_rig: np.ndarray, angle: float) -> None:
        p = self.params
        map_frame, odom_frame, base_frame = (self.frame_id(p[k]) for k in ("map_frame", "odom_frame", "base_frame"))
        T_odom_rig = self.odometry.odom_rig(T_map_rig)
        T_odom_mount = T_odom_rig @ self._head_to_mount(angle)
        covariance = pose_covariance(self._tracking, T_odom_rig[:3, :3], self._head_to_mount(angle)[:3, 3])
        self._pubs["pose"].publish(rosmsg.serialize(rosmsg.pose_stamped(T_map_rig @ self._head_to_mount(angle),
                                                                        stamp, map_frame)))
        self._pubs["odometry"].publish(rosmsg.serialize(rosmsg.odometry(T_odom_mount, stamp, odom_frame,
                                                                        base_frame, covariance)))
        if p["publish_tf"]:
            transforms = [rosmsg.transform_stamped(self.odometry.T_map_odom, stamp, map_frame, odom_frame)]
            if p["publish_odom_tf"]:
                transforms.append(rosmsg.transform_stamped(T_odom_mount, stamp, odom_frame, base_frame))
            self._pubs["tf"].publish(rosmsg.serialize(rosmsg.tf_message(transforms)))
        poses = [rosmsg.pose_stamped(T @ self._head_to_mount(self._angles.get(i, 0.0)), s, map_frame)
                 for i, (s, T) in sorted(self.odometry.path.items())]
        self._pubs["path"].publish(rosmsg.serialize(rosmsg.path(poses, stamp, map_frame)))

    # --- ~/set_pose ----------------------------------------------------------------------------
    def _set_pose_service(self, request, response):
        """The mount is at request.pose in the map now; the head's pose is it turned by the motor."""
        map_frame = self.frame_id(self.params["map_frame"])
        pose = from_rclpy(request.pose)
        given = pose.header.frame_id
        try:
            if given and given != map_frame:
                raise rosmsg.MessageError("wrong_frame", f"a pose in {given!r}; set_pose takes {map_frame!r}")
            T_map_mount = rosmsg.pose_from_msg(pose.pose)
        except rosmsg.MessageError as exc:
            self.counts["service_refused"] += 1
            response.success, response.message = False, f"refused: {exc}"
            return response
        if self.odometry.last_index is None:
            self._initial_pose = T_map_mount
            response.success, response.message = True, "the first frame will be tracked from this pose"
        else:
            stamp, _ = self.odometry.last
            T_map_rig = T_map_mount @ np.linalg.inv(self._head_to_mount(self._last_angle))
            self.odometry.correct({self.odometry.last_index: T_map_rig})
            self.frontend.relocalise(T_map_rig, self._last_angle)
            self._publish_pose(stamp, T_map_rig, self._last_angle)
            response.success, response.message = True, f"frame {self.odometry.last_index} re-based; " \
                                                        "the next frame is tracked from there"
        self.counts["poses_set"] += 1
        self.get_logger().info(f"~/set_pose: {response.message}")
        return response

    # --- the map replica and loop closures ----------------------------------------------------
    def _on_update(self, msg) -> None:
        """Lockstep: the update of the last tracked frame releases the next frame."""
        if self.gate is not None:
            self._track(self.gate.update(rosmsg.header_ns(msg.header), bool(msg.full)))

    def _lockstep_watchdog(self) -> None:
        """A frame held for the consumers goes out once they have matched. And a reliable
        message can still be lost while DDS discovery is not complete (the mapper not yet
        matched to this node when the frame went out, or the update back to it): resend
        the frame (the mapper drops it as out of order if it has it) and ask for a
        snapshot, whose arrival releases the next frame either way."""
        now = time.monotonic()
        held = self.gate.release(self._consumers(), now)
        if held is not None:
            self._track(held)
            return
        if not self.gate.overdue(now):
            return
        self.counts["lockstep_timeouts"] += 1
        self._pubs["tracked"].publish(self._last_tracked)
        self.request_resync(f"no map update for frame {self.odometry.last_index} in "
                            f"{self.params['lockstep_timeout_s']:.0f} s; frame resent")

    def _on_loop(self, data: bytes) -> None:
        try:
            accepted, poses = rosmsg_map.loop_closure_from_msg(rosmsg.deserialize(data, names.LOOP_CLOSURE_TYPE))
        except rosmsg.MessageError as exc:
            self.drop(exc.reason, f"loop closure: {exc}")
            return
        known = self.odometry.known(poses)
        if not accepted or not known or self.odometry.last_index is None:
            return
        why = implausible_correction({i: poses[i] for i in known}, self.odometry.poses)
        if why is not None:
            self.drop("implausible_loop", f"loop closure not applied: {why}")
            return
        # Loop corrections go into map -> odom, so odom -> rig_base does not jump (REP-105).
        correction = self.odometry.correct(poses)
        stamp, T_last = self.odometry.last
        self.frontend.rebase(T_last, self._last_angle)
        self._publish_pose(stamp, T_last, self._last_angle)      # the corrected path and map -> odom
        self.counts["loops_applied"] += 1
        self.get_logger().info(f"loop closure applied: frame {self.odometry.last_index} re-based "
                               f"({1000 * np.linalg.norm(correction[:3, 3]):.1f} mm)")


def main(args=None) -> int:
    return run_node(GsTracker, args, GsTracker.parameters(PARAMETERS))


if __name__ == "__main__":
    raise SystemExit(main())
