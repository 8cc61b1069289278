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

A frame of a survey's next station (RigFrame.station) is held until that station is
registered by gs_mapper's ~/register_station, and tracked from there (gs_tracker.stations).
Frames are taken in by the executor and tracked on a thread of their own (gs_core.live), so
intake never waits for tracking: the newest frame is tracked live and its pose published at
once, and the frames it jumped over are tracked afterwards, once no newer frame waits
(`track_skipped`), and sent to the mapper, so that the final trajectory has every frame.
`lockstep`: frame k+1 is released only once the map update for frame k has arrived, so a
replay gives what `rigsplat run` gives.
Tracking health (gs_core.tracking_health: tracking / degraded / lost) is logged when it
changes, on /diagnostics (WARN while not tracking), and in the odometry: a lost frame's pose
is the encoder's, published with the encoder's covariance. With `out_dir`, shutdown writes
trajectory_live.txt and trajectory_live_<camera>.txt (TUM: the rig's and each camera's poses
as published live, beside the mapper's trajectory files) and live.json (frames
received, tracked live and afterwards, encoder poses, the tracker's latency).
"""
from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np

from gs_conversions import names, rosmsg, rosmsg_map
from gs_conversions.spool import FrameSpool
from gs_core.clock_offsets import advice, clock_offsets_report
from gs_core.dataset import write_trajectory
from gs_core.durable import atomic_write_text
from gs_core.keyframes import KeyframeDatabase
from gs_core.live import LIVE, LiveTracker
from gs_core.lockstep import LockstepGate
from gs_core.odometry import MapOdometry
from gs_core.pipeline import FrameRejected, FrameTracker, pick_device
from gs_core.rig import Rig
from gs_core.tracking import encoder_covariance, pose_covariance
from gs_core.tracking_health import TRACKING
from gs_core.trajectory import rotation_angle_deg
from gs_node.node_base import SlamNode
from gs_tracker.stations import STATION_PARAMETERS, TrackerStations
from gs_node.parameters import (FRAME_PARAMETERS, PAUSE_PARAMETERS, REPLICA_PARAMETERS, Param,
                                 input_qos_parameters)
from gs_node.rosutil import MAP_QOS, RELIABLE_QOS, from_rclpy, message_type, run_node, stream_qos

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
    **PAUSE_PARAMETERS,
    "allow_set_pose": Param(True, "~/set_pose may move the rig (rigsplat launch --live: false)"),
    "track_skipped": Param(True, "track the frames skipped while live once no newer frame waits, and send them "
                           "to the mapper"),
    "max_waiting_frames": Param(1000, "frames held for tracking at most; beyond, the oldest skipped one is given up "
                                "(counted as frames_not_kept)", (1, None)),
    "out_dir": Param("", "on shutdown: trajectory_live.txt, trajectory_live_<camera>.txt and live.json here "
                     "(empty: not written); every received frame goes to <out_dir>/received (a bag)"),
    "spool_max_mb": Param(4096, "<out_dir>/received holds at most this many MiB of frames (0: no spool); frames "
                          "past it are counted as frames_not_spooled", (0, None)),
    # As a loop closure is held to (gs_mapper max_loop_correction_*): anyone on the domain can call it.
    "max_set_pose_jump_m": Param(0.5, "~/set_pose moves the mount at most this far from its tracked pose "
                                 "without `force` (m)", (0.0, None)),
    "max_set_pose_jump_deg": Param(10.0, "~/set_pose turns the mount at most this much from its tracked pose "
                                   "without `force` (degrees)", (0.0, 180.0)),
    **STATION_PARAMETERS,
}


class GsTracker(TrackerStations, SlamNode):
    frontend: FrameTracker | None = None

    def __init__(self):
        super().__init__("gs_tracker", PARAMETERS)

    def configure_node(self) -> None:
        super().configure_node()
        p = self.params
        self.device = pick_device(self.config.device)
        self.keep_replica(self.device, self._on_update)
        self.frontend = None
        self.live: LiveTracker | None = None
        self.schedule: KeyframeDatabase | None = None
        self.odometry = MapOdometry()
        self._initial_pose: np.ndarray | None = None     # ~/set_pose before the first frame: the mount's
        self._last_angle = 0.0                         # the motor angle of the last live frame
        self._angles: dict[int, float] = {}            # each tracked frame's, for the mount's path
        self._live_poses: dict[int, tuple[float, np.ndarray]] = {}   # index -> (stamp s, T_map_rig) as published
        self._newest_received: int | None = None
        self._spool: FrameSpool | None = None
        self._last_tracked: bytes | None = None
        self._tracking = None                          # the last live frame's TrackingResult (the covariance)
        self._from_encoder = False
        self._health_state, self._health_reasons = TRACKING, []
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
        self.init_stations()
        # Tracked frames are kept until the mapper acknowledges them: a mapper that restarts
        # has lost the frames it held unmapped, and gets them again.
        self._unacked: dict[int, bytes] = {}
        self._consumers_seen: set[bytes] = set()
        self._new_consumers_seen: set[bytes] = set()
        self.create_subscription(message_type(names.FRAME_ACK_TYPE), names.FRAME_ACK_TOPIC, self._on_ack,
                                 MAP_QOS, raw=True)
        self.create_timer(1.0, self._resend_to_new_mapper)
        # The tracking thread; the lock keeps it and the executor's callbacks (loop closures,
        # ~/set_pose, the replica's updates) from changing the tracker's state under each other.
        self._core = threading.RLock()
        self._stop = threading.Event()
        self._worker = threading.Thread(target=self._work, name="gs_tracker tracking", daemon=True)
        self._worker.start()

    def cleanup_node(self) -> None:
        self._stop_worker()
        self.frontend = self.schedule = self.live = None
        super().cleanup_node()

    def _stop_worker(self) -> None:
        worker = getattr(self, "_worker", None)
        if worker is not None and worker.is_alive():
            self._stop.set()
            worker.join(timeout=60.0)

    def on_rig(self, rig: Rig) -> None:
        if self.frontend is None:
            self.frontend = FrameTracker(rig, self.config, self.device)
            self.schedule = KeyframeDatabase(rig, self.config.keyframes)
            self.live = LiveTracker(self.frontend, int(self.params["max_waiting_frames"]))
            self._open_spool(rig)

    def _open_spool(self, rig: Rig) -> None:
        """<out_dir>/received, or received.1, .2, ... after a restart into the same folder."""
        p = self.params
        if not p["out_dir"] or p["spool_max_mb"] <= 0:
            return
        folder = Path(p["out_dir"])
        path = next(folder / name for name in ["received", *(f"received.{k}" for k in range(1, 1000))]
                    if not (folder / name).exists())
        try:
            folder.mkdir(parents=True, exist_ok=True)
            self._spool = FrameSpool(path, rig, int(p["spool_max_mb"]) * 2**20)
        except OSError as exc:
            self.get_logger().error(f"cannot keep the received frames in {path}: {exc!r}; going on without")
            return
        self.get_logger().info(f"every received frame is kept in {path}")

    # --- frames ------------------------------------------------------------------------------
    def _on_frame(self, data: bytes) -> None:
        if self.paused:
            self.counts["dropped_paused"] += 1
            return
        try:
            msg = rosmsg.deserialize(data, names.RIG_FRAME_TYPE)
            frame, _ = rosmsg.rig_frame_from_msg(msg, self.rig)
            self.frontend.validate(frame, check_order=False)
        except (rosmsg.MessageError, FrameRejected) as exc:
            self.drop(exc.reason, str(exc))
            return
        except Exception as exc:          # a message rosbags cannot decode at all
            self.drop("undecodable", str(exc))
            return
        if self.held_for_station(msg, frame):
            return
        if self.gate is None:
            self._offer((msg, frame))
            return
        with self._core:
            self._offer(self.gate.offer((msg, frame), self._consumers(), time.monotonic()))

    def _offer(self, released, counted: bool = True) -> None:
        """Hand a (message, frame) pair to the tracking thread; None (a frame the gate holds)
        does nothing. `counted`: not yet counted as received (nor kept in the spool)."""
        if released is None:
            return
        msg, frame = released
        newest = self._newest_received
        if newest is not None and frame.index > newest + 1:
            self.counts["frames_missed_upstream"] += frame.index - newest - 1
        refused = self.live.offer(frame, msg)
        if refused is not None:
            self.drop(refused, f"frame {frame.index} is already in")
            return
        self._newest_received = frame.index if newest is None else max(newest, frame.index)
        if counted:
            self._keep(frame, msg)
            self.counts["frames_received"] += 1

    def _keep(self, frame, msg) -> None:
        if self._spool is None:
            return
        try:
            if not self._spool.write(rosmsg.stamp_to_ns(frame.timestamp), rosmsg.serialize(msg)):
                self.counts["frames_not_spooled"] += 1
        except OSError as exc:          # a full disk: tracking goes on without the spool
            self.counts["frames_not_spooled"] += 1
            self.log_limited("spool", float(self.params["stats_period_s"]), f"spooling frame {frame.index} "
                             f"failed: {exc!r}")

    def _consumers(self) -> int:
        return self._pubs["tracked"].get_subscription_count()

    def _consumers_missing(self, matched: int) -> None:
        self.get_logger().warning(f"only {matched} of {self.params['min_consumers']} consumers matched "
                                  f"{names.TRACKED_FRAME_TOPIC}; tracking anyway")

    def _work(self) -> None:
        """The tracking thread: the newest frame live, the skipped ones when nothing newer waits."""
        while not self._stop.is_set():
            live = self.live
            if live is None:
                self._stop.wait(0.1)
                continue
            if self.paused:
                self._stop.wait(0.1)
                continue
            job = live.take(timeout=0.2, afterwards=bool(self.params["track_skipped"]))
            if job is None:
                if self.station_due():          # nothing of the last station is left to track
                    self.start_station()
                continue
            with self._core:
                if self.paused:           # paused while this job was taken: it waits for the resume
                    live.put_back(job)
                    continue
                try:
                    self._track_job(job)
                except Exception as exc:          # one bad frame must not take the node (and its replica) down
                    self.counts["frames_failed"] += 1
                    self.record_failure()
                    self.get_logger().error(f"tracking frame {job.frame.index} failed: {exc!r}")
            self.counts["frames_not_kept"] = live.counts["not_kept"]

    def _track_job(self, job) -> None:
        msg, frame = job.payload, job.frame
        T0 = None
        if not self.live.anchors and self._station_T0 is not None:      # a survey's next station, registered
            T0 = self._station_T0
        elif not self.live.anchors:    # the first pose is known: set with ~/set_pose, else the ground truth's
            T0 = frame.T_world_rig_gt if self._initial_pose is None else \
                self._initial_pose @ np.linalg.inv(self._head_to_mount(frame.motor_angle))
        clock = time.perf_counter()
        tracked = self.live.track(job, self.replica.map, T0)
        live = job.mode == LIVE
        self.counts["frames_tracked"] += 1
        self.counts["frames_tracked_live" if live else "frames_tracked_afterwards"] += 1
        if tracked.from_encoder:
            self.counts["frames_encoder_pose"] += 1
        stamp = rosmsg.stamp_to_ns(frame.timestamp)
        self.odometry.add(frame.index, stamp, tracked.T_world_rig)
        if len(self.odometry.path) == 1 and frame.T_odom_base is not None:
            # The robot's odometry is known (REP-105): odom -> mount is its reading.
            self.odometry.place_odom(self.rig.base_pose(tracked.T_world_rig, frame.motor_angle), frame.T_odom_base)
        self._angles[frame.index] = frame.motor_angle
        kind = "keyframe" if self.schedule.is_keyframe(frame.index) else \
            "rand" if self.schedule.is_rand_frame(frame.index) else ""
        serialized = rosmsg.serialize(
            rosmsg_map.tracked_frame(msg, tracked.T_world_rig, kind, stamp, self.frame_id(self.params["map_frame"])))
        self._unacked[frame.index] = serialized
        self._pubs["tracked"].publish(serialized)
        if not live:
            self.get_logger().debug(f"frame {frame.index} tracked afterwards in {time.perf_counter() - clock:.2f} s")
            return
        self._last_tracked = serialized
        if self.gate is not None:
            self.gate.tracked(stamp, time.monotonic())
        self._last_angle = frame.motor_angle
        self._tracking, self._from_encoder = tracked.tracking, tracked.from_encoder
        self._live_poses[frame.index] = (frame.timestamp, tracked.T_world_rig)
        self._note_health(frame.index, tracked.health)
        self._publish_pose(stamp, tracked.T_world_rig, frame.motor_angle)
        self.get_logger().debug(f"frame {frame.index} tracked in {time.perf_counter() - clock:.2f} s")

    def _on_pause(self, request, response):
        """Under the tracking lock: once paused, no frame is being tracked."""
        with self._core:
            return super()._on_pause(request, response)

    def _on_ack(self, data: bytes) -> None:
        try:
            index = int(rosmsg.deserialize(data, names.FRAME_ACK_TYPE).frame_index)
        except Exception:          # noqa: BLE001 - anyone on the domain can publish here
            return
        with self._core:
            self._unacked.pop(index, None)

    def _resend_to_new_mapper(self) -> None:
        """A consumer of the tracked frames (a subscription) not seen before, after others
        were: once it has been in the graph for a tick (a frame sent before the writer has
        matched it is lost), the frames sent and not acknowledged go again. A restarted mapper
        has the ones it saved, and acknowledges those again."""
        consumers = {bytes(info.endpoint_gid) for info in self.get_subscriptions_info_by_topic(
            self.resolve_topic_name(names.TRACKED_FRAME_TOPIC))}
        due = self._new_consumers_seen
        self._new_consumers_seen = consumers - self._consumers_seen if self._consumers_seen else set()
        self._consumers_seen |= consumers
        if not due or not due <= consumers:
            return
        with self._core:
            frames = [self._unacked[i] for i in sorted(self._unacked)]
        for serialized in frames:
            self._pubs["tracked"].publish(serialized)
        self.counts["frames_resent"] += len(frames)
        self.get_logger().info(f"a new consumer of {names.TRACKED_FRAME_TOPIC}: {len(frames)} unacknowledged "
                               "frames resent")

    def _note_health(self, index: int, verdict) -> None:
        if verdict is None:
            return
        self._health_state, self._health_reasons = verdict.state, verdict.reasons
        self.counts[f"frames_{verdict.frame_state}"] += 1
        if not verdict.changed:
            return
        self.counts["health_changes"] += 1
        text = f"tracking {verdict.state} at frame {index}" + (f": {'; '.join(verdict.reasons)}"
                                                               if verdict.reasons else "")
        if verdict.state == TRACKING:
            self.get_logger().info(text)
        else:
            self.get_logger().warning(text + ("; poses from the encoder until the view is recognised again"
                                              if verdict.state == "lost" else ""))

    def health_problems(self, now: float) -> list[str]:
        problems = super().health_problems(now)
        if self._health_state != TRACKING:
            problems.append(f"tracking {self._health_state}: {'; '.join(self._health_reasons)}")
        return problems + self.station_problems()

    def diagnostic_values(self) -> dict[str, str]:
        live = self.live
        values = {"tracking_state": self._health_state}
        if self.frontend is not None and self.frontend.clock_offsets is not None:
            values.update({f"clock_offset_{name}_ms": f"{estimate.offset_s * 1000:.1f}"
                           for name, estimate in self.frontend.clock_offsets.estimates().items()})
        if live is not None:
            values.update(frames_waiting=str(live.pending + self.frames_held_for_station),
                          latency_median_s=f"{live.latency_median_s():.3f}")
        return values

    def close(self) -> None:
        self._stop_worker()
        if self._spool is not None:
            self._spool.close()
        if self.frontend is not None and self.frontend.clock_offsets is not None:
            for line in advice(self.frontend.clock_offsets.estimates()):
                self.get_logger().warning(f"clock: {line}")
        super().close()
        out = self.params["out_dir"]
        if out and self._live_poses and self.rig is not None:
            try:
                self._write_live_outputs(Path(out))
            except OSError as exc:
                self.get_logger().error(f"writing the live poses to {out} failed: {exc!r}")

    def _write_live_outputs(self, out: Path) -> None:
        out.mkdir(parents=True, exist_ok=True)
        indices = sorted(self._live_poses)
        stamps = np.array([self._live_poses[i][0] for i in indices])
        rig_poses = np.stack([self._live_poses[i][1] for i in indices])
        write_trajectory(out / "trajectory_live.txt", stamps, rig_poses)
        for cam in self.rig.cameras:
            write_trajectory(out / f"trajectory_live_{cam.name}.txt", stamps, rig_poses @ cam.T_base_cam)
        live = self.live
        summary = {"frames_received": live.counts["received"], "frames_tracked_live": live.counts["tracked_live"],
                   "frames_tracked_afterwards": live.counts["tracked_afterwards"],
                   "frames_encoder_pose": live.counts["encoder_poses"], "frames_not_kept": live.counts["not_kept"],
                   "frames_waiting_at_stop": live.pending,
                   "latency_median_s": round(live.latency_median_s(), 4),
                   "latency_p90_s": round(float(np.percentile(live.latencies_s, 90)), 4) if live.latencies_s else None,
                   "live_indices": indices,
                   "T_map_odom": self.odometry.T_map_odom.round(6).tolist(),
                   "clock_offsets": clock_offsets_report(self.frontend.clock_offsets, self.rig)}
        atomic_write_text(out / "live.json", json.dumps(summary, indent=1))

    def _head_to_mount(self, angle: float) -> np.ndarray:
        """T_head_mount: the rig pose (the head's) times this is the mount's pose."""
        return np.linalg.inv(self.rig.motor_transform(angle if np.isfinite(angle) else 0.0))

    def _publish_pose(self, stamp: int, T_map_rig: np.ndarray, angle: float) -> None:
        p = self.params
        map_frame, odom_frame, base_frame = (self.frame_id(p[k]) for k in ("map_frame", "odom_frame", "base_frame"))
        T_odom_rig = self.odometry.odom_rig(T_map_rig)
        T_odom_mount = T_odom_rig @ self._head_to_mount(angle)
        covariance = encoder_covariance(self.config.tracking) if self._from_encoder else \
            pose_covariance(self._tracking, T_odom_rig[:3, :3], self._head_to_mount(angle)[:3, 3])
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
        with self._core:
            return self._set_pose(request, response)

    def _set_pose(self, request, response):
        if not self.params["allow_set_pose"]:
            self.counts["service_refused"] += 1
            response.success, response.message = False, "refused: set_pose is switched off (parameter allow_set_pose)"
            return response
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
            stamp, T_now = self.odometry.last
            T_map_rig = T_map_mount @ np.linalg.inv(self._head_to_mount(self._last_angle))
            jump_m = float(np.linalg.norm(T_map_rig[:3, 3] - T_now[:3, 3]))
            jump_deg = float(rotation_angle_deg((T_now[:3, :3].T @ T_map_rig[:3, :3])[None])[0])
            if not request.force and (jump_m > float(self.params["max_set_pose_jump_m"]) or
                                      jump_deg > float(self.params["max_set_pose_jump_deg"])):
                self.counts["service_refused"] += 1
                response.success = False
                response.message = (f"refused: {jump_m:.3f} m and {jump_deg:.1f} degrees from the tracked pose, "
                                    f"beyond max_set_pose_jump_m {self.params['max_set_pose_jump_m']} / "
                                    f"max_set_pose_jump_deg {self.params['max_set_pose_jump_deg']}; "
                                    "set force to take it")
                self.get_logger().warning(f"~/set_pose: {response.message}")
                return response
            self.odometry.correct({self.odometry.last_index: T_map_rig})
            self.live.correct(self.odometry.poses)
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
            with self._core:
                self._offer(self.gate.update(rosmsg.header_ns(msg.header), bool(msg.full)))

    def _lockstep_watchdog(self) -> None:
        """A frame held for the consumers goes out once they have matched. And a reliable
        message can still be lost while DDS discovery is not complete (the mapper not yet
        matched to this node when the frame went out, or the update back to it): resend
        the frame (the mapper drops it as out of order if it has it) and ask for a
        snapshot, whose arrival releases the next frame either way."""
        now = time.monotonic()
        with self._core:
            held = self.gate.release(self._consumers(), now)
        if held is not None:
            self._offer(held)
            return
        if not self.gate.overdue(now):
            return
        self.counts["lockstep_timeouts"] += 1
        self._pubs["tracked"].publish(self._last_tracked)
        self.request_resync(f"no map update for frame {self.odometry.last_index} in "
                            f"{self.params['lockstep_timeout_s']:.0f} s; frame resent")

    def _on_loop(self, data: bytes) -> None:
        with self._core:
            self._apply_loop(data)

    def _apply_loop(self, data: bytes) -> None:
        result = self.vetted_loop_closure(data, self.odometry.poses)
        if result is None or not self.odometry.known(result.poses) or self.odometry.last_index is None:
            return
        poses = result.poses
        # Loop corrections go into map -> odom, so odom -> rig_base does not jump (REP-105).
        correction = self.odometry.correct(poses)
        self.live.correct(self.odometry.poses)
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
