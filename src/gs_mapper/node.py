"""gs_mapper: owns the Gaussian map, the keyframe database and the rand-list.

Topics are relative (in the node's namespace); frame ids are map_frame with frame_prefix.
In:  slam/tracked_frame gs_interfaces/TrackedFrame (reliable); loop/closure
     gs_interfaces/LoopClosure proposals from gs_loop; map/resync std_msgs/String.
Out: map/updates gs_interfaces/MapUpdate (reliable; after every frame and loop closure,
     a snapshot on a resync request), map/cloud sensor_msgs/PointCloud2 (transient local,
     every cloud_period_s), map/grid nav_msgs/OccupancyGrid (transient local, every grid_period_s
     once the map changed: opaque Gaussians in a height band are obstacles, the space the cameras
     saw through is free), map/render/image sensor_msgs/Image (the map seen by one rig camera at
     the newest tracked pose, every render_period_s while something subscribes),
     loop/applied gs_interfaces/LoopClosure (the final poses after
     Gaussian updating and bundle adjustment), rig/frame_ack gs_interfaces/FrameAck (a frame
     is acknowledged once mapped: lockstep replay waits for it). Frame updates carry the
     frame's stamp; loop and snapshot updates the node's clock (use_sim_time: /clock).
Services: ~/save and ~/load gs_interfaces/MapFile (the state a restarted mapper resumes
from; ~/save with format ply or pcd writes the map as a 3DGS PLY or a PCD point cloud
instead; in a folder: empty for state_dir, else a relative name under `state_root`, default
state_dir; absolute paths and '..' are refused), ~/reset std_srvs/Trigger (an empty map;
replicas follow), ~/render gs_interfaces/RenderView (the map seen by one rig camera at a rig
pose), ~/register_station gs_interfaces/RegisterStation (a survey's next station placed in
the map by its first frames: gs_mapper.stations). `allow_reset`, `allow_load`, `allow_save`
and `allow_refine` switch those four off (the launcher does so in live mode): anyone on the
domain can call a service.
A tracked frame whose index does not fit its stamp against the frames already held (a copy
under a far index) is dropped (`dropped_implausible_frame`): mapped, it would stay in every
resume.
Map refinement: `~/refine` std_srvs/Trigger spends mapping.refine_end_seconds (the launcher
calls it at the end of a scan); while no frame comes for `idle_after_s`, the mapper refines
`idle_refine_s` per tick, up to mapping.refine_end_iterations steps until the next frame (not
in a lockstep launch).
State: with `state_dir` set (default <out_dir>/state) the state is saved every
`autosave_every` mapped frames, and a frame is acknowledged only once a saved state holds it
(default 1: each frame saved, then acknowledged), so no acknowledged frame is lost;
`resume:=true` starts from it (replicas get a snapshot). A failed save is counted
(`state_save_failed`) and logged, and holds the acks back until a save succeeds; the node
and its map go on.
On shutdown, with `out_dir` set: trajectory.txt (TUM, map <- rig base), trajectory_<camera>.txt,
keyframes.txt, map.ply and tracking_map.ply (the map replicas follow), then the state; each
written atomically, and each independently of the others' success.
Loop closures (from gs_loop, or anyone on the domain) are applied only if every frame moves
less than max_loop_correction_m / max_loop_correction_deg and the first frame stays put. A
live loop server is ahead of the mapper: a closure that names frames still waiting is held
until both ends of its edge are mapped (they are mapped next), and the frames still waiting
then move as their nearest mapped frame did.
Frames are taken in as they come and mapped one at a time, in any index order (a live
tracker sends the frames it skipped afterwards): of those waiting, the one whose rig pose is
turned furthest from every mapped frame's goes first while that is more than
`coverage_gap_deg` (`order: coverage`), so a map built while the tracker is ahead covers the
turn evenly; `order: arrival` maps them as they came. A frame
mapped already is acknowledged again, not mapped twice.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from gs_conversions import names, rosmsg, rosmsg_map
from gs_core.durable import check_writable, remove_partials
from gs_core.coverage import next_to_map
from gs_core.loop.plausibility import CorrectionLimits
from gs_core.odometry import carried_along
from gs_core.frames import sequence_mismatch
from gs_core.map_sync import GaussianBlock, MapDelta, MapPublisher
from gs_core.occupancy import GridSpec, map_grid
from gs_core.outputs import write_map_outputs
from gs_core.pipeline import MapBuilder, pick_device
from gs_core.refinement import RefineBudget
from gs_core.rig import Rig
from gs_core.state import StateError, save_state
from gs_mapper.services import MapperServices
from gs_mapper.stations import MapperStations
from gs_node.node_base import SlamNode
from gs_node.parameters import MAP_FRAME_PARAMETER, Param
from gs_node.rosutil import LATCHED_QOS, MAP_QOS, RELIABLE_QOS, message_type, run_node

PARAMETERS = {
    **MAP_FRAME_PARAMETER,
    "cloud_period_s": Param(2.0, "publish the map's PointCloud2 at most this often (s; 0: never)", (0.0, None)),
    "grid_period_s": Param(5.0, f"publish {names.MAP_GRID_TOPIC} (OccupancyGrid) at most this often (s; 0: never)",
                           (0.0, None)),
    "grid_resolution_m": Param(0.05, "the occupancy grid's cell size (m)", (0.005, 10.0)),
    "grid_min_z_m": Param(-0.5, "the grid's height band, lower end (m, along the map's z, up, from the rig's "
                          "height at its first frame): opaque Gaussians in the band are obstacles; below "
                          "the rig's height above the floor", (-100.0, 100.0)),
    "grid_max_z_m": Param(0.5, "the grid's height band, upper end (m)", (-100.0, 100.0)),
    "render_period_s": Param(1.0, f"render the map from the latest tracked pose to {names.MAP_RENDER_TOPIC} at "
                             "most this often, while something subscribes (s; 0: never)", (0.0, None)),
    "render_camera": Param("", "the rig camera of that render (empty: the middle one)"),
    "out_dir": Param("", "where to write the trajectory and the map on shutdown (empty: nowhere)"),
    "state_dir": Param("", "the saved state (empty: <out_dir>/state, or none without out_dir)"),
    "autosave_every": Param(1, "mapped frames between saves of the state (1: each frame is saved before "
                           "it is acknowledged; 0: only on request)", (0, None)),
    "resume": Param(False, "start from the state in state_dir"),
    "state_root": Param("", "~/save and ~/load names are relative to this (empty: state_dir)"),
    "allow_reset": Param(True, "~/reset may clear the map (rigsplat launch --live: false)"),
    "allow_load": Param(True, "~/load may replace the map (rigsplat launch --live: false)"),
    "allow_save": Param(True, "~/save may write a state on request (autosaves go on regardless; rigsplat "
                        "launch --live: false)"),
    "allow_refine": Param(True, "~/refine may run the end-of-scan refinement, which holds the mapper for up to "
                          "mapping.refine_end_seconds (rigsplat launch --live: false; idle refinement goes on)"),
    "idle_refine_s": Param(0.25, "map refinement per idle tick (s) once no frame came for idle_after_s; "
                                 "0: none (rigsplat launch sets 0 in lockstep, which refines a fixed "
                                 "mapping.refine_per_frame instead, so that a replay stays deterministic)",
                           (0.0, 10.0)),
    "idle_after_s": Param(1.0, "seconds without a frame before idle refinement starts", (0.0, None)),
    "max_loop_correction_m": Param(0.5, "a loop closure moving any frame further than this is refused (m)",
                                   (0.0, None)),
    "max_loop_correction_deg": Param(10.0, "a loop closure turning any frame more than this is refused (degrees)",
                                     (0.0, 180.0)),
    "order": Param("coverage", "which waiting frame is mapped next: coverage (the one furthest in rotation from "
                   "every mapped frame) or arrival", choices=("coverage", "arrival")),
    "coverage_gap_deg": Param(30.0, "order coverage: a waiting frame goes first only if it is turned more than "
                              "this from every mapped frame (else arrival order)", (0.0, 180.0)),
    "min_resync_interval_s": Param(1.0, f"at most one snapshot per this long for {names.MAP_RESYNC_TOPIC} (s)",
                                   (0.0, None)),
}


class GsMapper(MapperServices, MapperStations, SlamNode):
    builder: MapBuilder | None = None
    EXECUTOR_THREADS = 3      # ~/refine and mapping hold the work; ~/save, ~/render and parameters answer beside

    def __init__(self):
        super().__init__("gs_mapper", PARAMETERS)

    def configure_node(self) -> None:
        super().configure_node()
        self.device = pick_device(self.config.device)
        self.builder = None
        self.publisher = MapPublisher()
        self._last_cloud = 0.0
        self._grid_version = -1                                       # the map version of the last grid
        self._latest_pose: tuple[int, np.ndarray] | None = None      # (stamp, T) of the newest tracked frame
        self._rendered: tuple | None = None                           # (stamp, map version) last rendered
        self._pubs = {
            "updates": self.create_publisher(message_type(names.MAP_UPDATE_TYPE), names.MAP_UPDATES_TOPIC, MAP_QOS),
            "cloud": self.create_publisher(message_type(names.POINT_CLOUD2_TYPE), names.MAP_CLOUD_TOPIC, LATCHED_QOS),
            "applied": self.create_publisher(message_type(names.LOOP_CLOSURE_TYPE), names.LOOP_APPLIED_TOPIC, MAP_QOS),
            "ack": self.create_publisher(message_type(names.FRAME_ACK_TYPE), names.FRAME_ACK_TOPIC, RELIABLE_QOS),
            "grid": self.create_publisher(message_type(names.OCCUPANCY_GRID_TYPE), names.MAP_GRID_TOPIC, LATCHED_QOS),
            # Reliable: RViz's Image display subscribes reliable, which a best-effort publisher cannot serve.
            "render": self.create_publisher(message_type(names.IMAGE_TYPE), names.MAP_RENDER_TOPIC, RELIABLE_QOS),
        }
        if self.params["render_period_s"] > 0:
            self.create_timer(float(self.params["render_period_s"]), self._publish_render)
        if self.params["grid_period_s"] > 0:
            self.create_timer(float(self.params["grid_period_s"]), self._publish_grid)
        self._frame_input = self.subscribe_with_rig(names.TRACKED_FRAME_TYPE, names.TRACKED_FRAME_TOPIC,
                                                    self._on_frame, MAP_QOS, expected=True)
        self.subscribe_with_rig(names.LOOP_CLOSURE_TYPE, names.LOOP_PROPOSAL_TOPIC, self._on_proposal, MAP_QOS)
        self.subscribe_with_rig(names.STRING_TYPE, names.MAP_RESYNC_TOPIC, self._on_resync, RELIABLE_QOS)
        self.create_services()
        self.create_station_service()
        self.state_dir = self.params["state_dir"] or (str(Path(self.params["out_dir"]) / "state")
                                                      if self.params["out_dir"] else "")
        self._frames_since_save = 0
        self._not_durable: dict[int, int] = {}      # mapped, not yet in a saved state: frame -> stamp
        self._saved_unacknowledged: dict[int, int] = {}
        self._reacks_left = 0
        self._last_resync = -float("inf")
        self.create_timer(2.0, self._reacknowledge)
        self._last_frame_at, self._idle_steps = time.monotonic(), 0
        self._waiting: dict[int, tuple] = {}           # index -> parsed TrackedFrame, not mapped yet
        self._pending_loop = None                      # an accepted loop closure waiting for its frames
        self.create_timer(0.02, self._map_next)
        if self.params["idle_refine_s"] > 0:
            self.create_timer(0.1, self._refine_when_idle)
        self._prepare_folders()
        if self.params["resume"]:
            if not self.state_dir:
                raise SystemExit("resume:=true needs state_dir (or out_dir)")
            try:
                self._load(self.state_dir)
            except StateError as exc:
                raise SystemExit(f"cannot resume: {exc}") from exc

    def cleanup_node(self) -> None:
        self.builder = None          # close() has written the outputs and the state
        super().cleanup_node()

    def _prepare_folders(self) -> None:
        """Fail at start, not at the first save, when a folder cannot be written; clear what
        a write killed mid-way left there."""
        for folder in (self.params["out_dir"], self.state_dir):
            if not folder:
                continue
            try:
                check_writable(folder)
            except OSError as exc:
                raise SystemExit(f"gs_mapper: {exc}") from exc
            for partial in remove_partials(folder):
                self.get_logger().warning(f"removed {partial}, left by a write that did not finish")

    def on_rig(self, rig: Rig) -> None:
        if self.builder is None:
            self.builder = MapBuilder(rig, self.config, self.device)

    def _on_frame(self, data: bytes) -> None:
        parsed = self.parse_tracked_frame(data, self.builder.poses, in_order=False)
        if parsed is None:
            return
        msg, frame, _ = parsed
        if frame.index in self.builder.poses:          # a resend: it is mapped already
            if frame.index in self._not_durable:       # acknowledged once a save holds it
                self.counts["resends_not_yet_saved"] += 1
                return
            self.counts["duplicates_reacknowledged"] += 1
            self._acknowledge(frame.index, rosmsg.header_ns(msg.header))
            return
        known = {**self.builder.timestamps, **{i: w[1].timestamp for i, w in self._waiting.items()}}
        mismatch = sequence_mismatch(frame.index, frame.timestamp, known)
        if mismatch is not None:         # mapped and saved, it would stay in every resume
            self.drop("implausible_frame", mismatch)
            return
        self._waiting[frame.index] = parsed
        self._last_frame_at = time.monotonic()
        stamp = rosmsg.header_ns(msg.header)
        if self._latest_pose is None or stamp > self._latest_pose[0]:
            self._latest_pose = (stamp, parsed[2])

    def _map_next(self) -> None:
        if self.builder is None:
            return
        # Every frame sent so far, before choosing: the coverage order and a pending loop
        # closure's ends are chosen among them, and a closure moves them along.
        self.take_waiting(self._frame_input)
        if self._apply_pending_loop() or not self._waiting:
            return
        ends = [i for i in self._pending_loop_ends() if i in self._waiting]
        index = min(ends) if ends else next_to_map(self._waiting, self.builder.poses, self.params["order"],
                                                   float(self.params["coverage_gap_deg"]))
        self._map_frame(*self._waiting.pop(index))

    def _map_frame(self, msg, frame, T) -> None:
        self._last_frame_at, self._idle_steps = time.monotonic(), 0
        clock = time.perf_counter()
        try:
            added, kind, _ = self.builder.add(frame, T)
        except Exception as exc:          # one bad frame must not lose the map
            self.counts["frames_failed"] += 1
            self.record_failure()
            self.get_logger().error(f"mapping frame {frame.index} failed: {exc!r}")
            # Still answered, so a lockstep replay goes on without it instead of timing out.
            stamp = rosmsg.header_ns(msg.header)
            self._publish_update(stamp)
            self._acknowledge(frame.index, stamp)
            return
        self.counts["frames_mapped"] += 1
        self._reacks_left = 0
        # Acknowledged only once a saved state holds it: a mapper killed after its ack then
        # resumes with the frame, and nothing upstream waits for a frame it lost. A save that
        # fails (a full disk) holds the acks back until one succeeds.
        stamp = rosmsg.header_ns(msg.header)
        self._frames_since_save += 1
        every = int(self.params["autosave_every"])
        if self.state_dir and every > 0:
            self._not_durable[frame.index] = stamp
            if self._frames_since_save >= every and self._save(self.state_dir) is None:
                self.get_logger().error(f"{len(self._not_durable)} mapped frame(s) not acknowledged until a save "
                                        "of the state succeeds", throttle_duration_sec=10.0)
        self._publish_update(stamp)
        if not (self.state_dir and every > 0):
            self._acknowledge(frame.index, stamp)
        self._acknowledge_saved()
        self.get_logger().debug(f"frame {frame.index} ({kind or 'plain'}, {len(self._waiting)} waiting): "
                                f"{added} Gaussians added, {time.perf_counter() - clock:.2f} s")
        self._maybe_publish_cloud(stamp)

    def diagnostic_values(self) -> dict[str, str]:
        return {"frames_waiting": str(len(self._waiting))}

    def _refine_when_idle(self) -> None:
        """A live rig leaves time between frames (and after the last): spend it on the map, up
        to the end-of-scan budget's steps per idle spell (more lowered PSNR again, measured),
        so that a mapper left without frames does not keep a core busy for nothing."""
        c = self.config.mapping
        left = (c.refine_end_iterations or 10**9) - self._idle_steps
        if self.builder is None or not self.builder.poses or left <= 0 or self._waiting or \
                time.monotonic() - self._last_frame_at < self.params["idle_after_s"]:
            return
        report = self.builder.refine(RefineBudget(seconds=self.params["idle_refine_s"], iterations=left))
        self._idle_steps += report.steps
        self.counts["idle_refinement_steps"] += report.steps

    def _acknowledge(self, index: int, stamp: int) -> None:
        self._pubs["ack"].publish(rosmsg.serialize(rosmsg.frame_ack(index, stamp, self.get_name())))

    def _reacknowledge(self) -> None:
        """After a resume: the dead mapper may have saved its last frame but not acknowledged
        it, and a lockstep driver waits for that. Repeated (acks are idempotent) until the
        next frame is mapped, since the driver may not have discovered this process yet."""
        if self._reacks_left <= 0 or not self.builder.poses:
            return
        self._reacks_left -= 1
        last = max(self.builder.poses)
        self._acknowledge(last, rosmsg.stamp_to_ns(self.builder.timestamps[last]))

    def _on_proposal(self, data: bytes) -> None:
        limits = CorrectionLimits(float(self.params["max_loop_correction_m"]),
                                  float(self.params["max_loop_correction_deg"]))
        # Held to every frame this node has a pose for, mapped or waiting: a live loop server
        # sees frames the mapper has not mapped yet, and names them.
        self.take_waiting(self._frame_input)
        known = {**self.builder.poses, **{i: waiting[2] for i, waiting in self._waiting.items()}}
        proposal = self.vetted_loop_closure(data, known, limits, strict=True)
        if proposal is None:
            return
        if self._pending_loop is not None:
            self.counts["loops_superseded"] += 1
        self._pending_loop = proposal
        if not self._apply_pending_loop():
            self.counts["loops_deferred"] += 1
            self.get_logger().info(f"loop {proposal.partner}-{proposal.frame}: applied once frame(s) "
                                   f"{sorted(set(self._pending_loop_ends()) - set(self.builder.poses))} "
                                   "are mapped (mapped first)")

    def _pending_loop_ends(self) -> list[int]:
        """The frames the pending loop closure's edge joins (the pose graph needs both)."""
        proposal = self._pending_loop
        if proposal is None:
            return []
        edge = proposal.loop_edge
        return sorted({edge.i, edge.j} if edge is not None else {proposal.partner, proposal.frame})

    def _apply_pending_loop(self) -> bool:
        """The pending loop closure, applied once both ends of its edge are mapped."""
        proposal = self._pending_loop
        if proposal is None or any(i not in self.builder.poses for i in self._pending_loop_ends()):
            return False
        self._pending_loop = None
        before = dict(self.builder.poses)
        result = self.builder.apply_loop(proposal)
        self.counts["loops_applied"] += 1
        # Frames tracked before the closure and not mapped yet (a live mapper can be minutes
        # behind the tracker) carry pre-closure poses: they move as their mapped neighbours did.
        moved = carried_along(before, result.poses, {i: waiting[2] for i, waiting in self._waiting.items()})
        for index, T in moved.items():
            msg, frame, _ = self._waiting[index]
            self._waiting[index] = (msg, frame, T)
        self.counts["waiting_frames_corrected"] += len(moved)
        self.counts["gaussians_moved"] += result.gaussians_moved
        stamp = self.now_ns()
        self._publish_update(stamp)
        applied = rosmsg_map.loop_closure(result, stamp, self.frame_id(self.params["map_frame"]))
        self._pubs["applied"].publish(rosmsg.serialize(applied))
        self.get_logger().info(f"loop {result.partner}-{result.frame} applied: "
                               f"{result.gaussians_moved} Gaussians moved, frame {result.frame} moved "
                               f"{1000 * result.correction_m:.1f} mm")
        return True

    def _on_resync(self, data: bytes) -> None:
        try:
            rosmsg.deserialize(data, names.STRING_TYPE)        # who asks; what does not decode is no request
        except Exception as exc:         # rosbags raises several types on bad CDR
            self.drop("undecodable", f"map resync request: {type(exc).__name__}: {exc}")
            return
        if self.builder is None:
            return
        # A snapshot is the whole map: one per request would let any process flood the domain.
        if time.monotonic() - self._last_resync < float(self.params["min_resync_interval_s"]):
            self.counts["resyncs_throttled"] += 1
            return
        self._last_resync = time.monotonic()
        self._publish_snapshot()
        self.counts["resyncs"] += 1

    def _save(self, folder: str) -> Path | None:
        """The state to `folder`; a failure (a full disk, a removed folder) is counted and
        logged and leaves the map as it is, and the next save tries again."""
        try:
            path = save_state(folder, self.builder, self.publisher)
        except Exception as exc:          # noqa: BLE001 - torch.save reports a full disk as RuntimeError
            self.counts["state_save_failed"] += 1
            self.get_logger().error(f"saving the state to {folder} failed ({self.counts['state_save_failed']} "
                                    f"so far): {exc!r}")
            return None
        self._frames_since_save = 0
        self.counts["states_saved"] += 1
        self._saved_unacknowledged.update(self._not_durable)
        self._not_durable.clear()
        return path

    def _acknowledge_saved(self) -> None:
        """Acknowledge the frames a save now holds (after their map update is out)."""
        for index, stamp in sorted(self._saved_unacknowledged.items()):
            self._acknowledge(index, stamp)
        self._saved_unacknowledged.clear()

    def _publish_snapshot(self) -> None:
        self._publish_update(self.now_ns())          # bring the version up to date first
        self._send(self.publisher.snapshot(self.builder.map_for_tracking), self.now_ns())

    def _publish_update(self, stamp: int) -> None:
        delta = self.publisher.delta(self.builder.map_for_tracking)
        if delta is None:
            # Nothing changed: still tell replicas this frame is mapped (lockstep trackers wait for it).
            delta = MapDelta(self.publisher.version, self.publisher.version)
        self._send(delta, stamp)

    def _send(self, delta: MapDelta, stamp: int) -> None:
        self._pubs["updates"].publish(rosmsg.serialize(rosmsg_map.map_update(delta, stamp,
                                                                          self.frame_id(self.params["map_frame"]))))

    def _maybe_publish_cloud(self, stamp: int) -> None:
        period = float(self.params["cloud_period_s"])
        if period <= 0 or time.monotonic() - self._last_cloud < period:
            return
        self._last_cloud = time.monotonic()
        cloud = rosmsg_map.map_cloud(GaussianBlock.of(self.builder.map), stamp, self.frame_id(self.params["map_frame"]))
        self._pubs["cloud"].publish(rosmsg.serialize(cloud))

    def _publish_grid(self) -> None:
        """The occupancy grid, when the map changed since the last one."""
        if self.builder is None or not self.builder.poses or self._grid_version == self.publisher.version:
            return
        self._grid_version = self.publisher.version
        try:
            spec = GridSpec(float(self.params["grid_resolution_m"]), float(self.params["grid_min_z_m"]),
                            float(self.params["grid_max_z_m"]))
        except ValueError as exc:
            self.log_limited("grid_spec", 60.0, f"no occupancy grid: {exc}")
            return
        grid = map_grid(self.builder.map, self.builder.rig, self.builder.poses, spec)
        self._pubs["grid"].publish(rosmsg.serialize(
            rosmsg_map.occupancy_grid(grid, self.now_ns(), self.frame_id(self.params["map_frame"]))))
        self.counts["grids_published"] += 1

    def _publish_render(self) -> None:
        """The map from the newest tracked pose, for a viewer: rendered only while one
        subscribes, and only when the pose or the map changed."""
        if self.builder is None or self._pubs["render"].get_subscription_count() == 0:
            return
        latest = self._latest_pose
        if latest is None and self.builder.poses:           # a resumed map: its last frame
            last = max(self.builder.poses)
            latest = (rosmsg.stamp_to_ns(self.builder.timestamps[last]), self.builder.poses[last])
        if latest is None:
            return
        stamp, T = latest
        if self._rendered == (stamp, self.publisher.version):
            return
        self._rendered = (stamp, self.publisher.version)
        name = self.params["render_camera"] or self.builder.keyframes.middle
        color, _ = self.render_images(T, name, stamp)
        self._pubs["render"].publish(rosmsg.serialize(color))
        self.counts["renders_published"] += 1

    def close(self) -> None:
        """The outputs first, then the state: either may fail (a full disk) without costing the other."""
        super().close()
        out = self.params["out_dir"]
        if not out or self.builder is None or not self.builder.poses:
            return
        try:
            write_map_outputs(self.builder, out)
            self.write_station_outputs(out)
            self.builder.map_for_tracking.save_ply(Path(out) / "tracking_map.ply")     # what the replicas copy
            self.get_logger().info(f"trajectory and map of {len(self.builder.poses)} frames written to {out}")
        except Exception as exc:          # noqa: BLE001 - the state below may still be saved
            self.counts["outputs_failed"] += 1
            self.get_logger().error(f"writing the outputs to {out} failed: {exc!r}")
        if self.state_dir:
            self._save(self.state_dir)


def main(args=None) -> int:
    return run_node(GsMapper, args, GsMapper.parameters(PARAMETERS))


if __name__ == "__main__":
    raise SystemExit(main())
