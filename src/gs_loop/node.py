"""gs_loop: the loop-closure server.

Topics are relative (in the node's namespace); frame ids are map_frame with frame_prefix.
In:  slam/tracked_frame gs_interfaces/TrackedFrame; map/updates gs_interfaces/MapUpdate
     (its replica of the map); loop/applied gs_interfaces/LoopClosure (the mapper's result).
Out: loop/closure gs_interfaces/LoopClosure: the loop edge (measured against the history
     Gaussians) and the pose graph's corrected poses, or a refusal with its reason;
     map/resync std_msgs/String when its replica missed an update.
Action ~/optimise gs_interfaces/GlobalOptimise: finish detection now (the candidates a
window still holds, as at the end of a sequence) and propose what it closes, with feedback.
Detection, the loop edge and the GTSAM pose graph are gs_core's LoopServer; the mapper
applies the Gaussian update and the bundle adjustment.
"""
from __future__ import annotations

from rclpy.action import ActionServer

from gs_conversions import names, rosmsg, rosmsg_map
from gs_core.pipeline import LoopServer, frame_views, pick_device
from gs_core.rig import Rig
from gs_node.node_base import SlamNode
from gs_node.parameters import MAP_FRAME_PARAMETER, REPLICA_PARAMETERS
from gs_node.rosutil import MAP_QOS, message_type, run_node

PARAMETERS = {
    **MAP_FRAME_PARAMETER,
    **REPLICA_PARAMETERS,
}


class GsLoop(SlamNode):
    server: LoopServer | None = None          # none before configure: ~/optimise then has no rig
    EXECUTOR_THREADS = 2              # loop detection and ~/optimise hold the work; parameters answer beside

    def __init__(self):
        super().__init__("gs_loop", PARAMETERS)
        # Not a configure_node entity: rclpy's lifecycle manages no action servers, and a goal
        # before configure is answered (aborted: no rig calibration yet).
        self._optimise = ActionServer(self, message_type(names.GLOBAL_OPTIMISE_TYPE), "~/optimise",
                                      self._optimise_guarded)

    def configure_node(self) -> None:
        super().configure_node()
        self.device = pick_device(self.config.device)
        self.keep_replica(self.device)
        self.server = None
        self._proposals = self.create_publisher(message_type(names.LOOP_CLOSURE_TYPE), names.LOOP_PROPOSAL_TOPIC,
                                                MAP_QOS)
        self.subscribe_with_rig(names.TRACKED_FRAME_TYPE, names.TRACKED_FRAME_TOPIC, self._on_frame, MAP_QOS,
                                expected=True)
        self.subscribe_with_rig(names.LOOP_CLOSURE_TYPE, names.LOOP_APPLIED_TOPIC, self._on_applied, MAP_QOS)
        self._stamp = 0
        self._station_starts: dict[int, int] = {}     # a survey's station -> its first frame seen

    def cleanup_node(self) -> None:
        self.server = None
        super().cleanup_node()

    def on_rig(self, rig: Rig) -> None:
        if self.server is None:
            self.server = LoopServer(rig, self.config)

    def _on_frame(self, data: bytes) -> None:
        parsed = self.parse_tracked_frame(data, self.server.poses, in_order=False)
        if parsed is None:
            return
        msg, frame, T = parsed
        if frame.index in self.server.poses:
            self.counts["duplicates_ignored"] += 1
            return
        self._note_station(frame)
        # A frame older than one already here was skipped live and tracked afterwards: the
        # candidate runs follow the live order, so its candidate is held until one ends or
        # ~/optimise flushes it.
        afterwards = bool(self.server.poses) and frame.index < max(self.server.poses)
        views = frame_views(self.rig, frame, self.device, self.config.densify.max_depth)
        try:
            proposal = None
            if afterwards:
                self.server.observe_afterwards(frame.index, views, T, frame.motor_angle, self.replica.map)
            else:
                proposal = self.server.observe(frame.index, views, T, frame.motor_angle, self.replica.map)
        except Exception as exc:          # a failed detection must not stop the server
            self.counts["frames_failed"] += 1
            self.record_failure()
            self.get_logger().error(f"loop detection on frame {frame.index} failed: {exc!r}")
            return
        self.counts["frames_observed_afterwards" if afterwards else "frames_observed"] += 1
        if not afterwards:
            self._stamp = rosmsg.header_ns(msg.header)
        if proposal is not None:
            self._publish_proposal(proposal)

    def _note_station(self, frame) -> None:
        """A survey's later stations start at their first frames: a closure moves the
        station it is in, never those before (LoopProposer.station_starts)."""
        starts = self._station_starts
        if frame.station in starts and starts[frame.station] <= frame.index:
            return
        starts[frame.station] = frame.index
        first = min(starts)
        self.server.proposer.station_starts = {index for station, index in starts.items() if station != first}

    def _publish_proposal(self, proposal) -> None:
        self.counts["loops_accepted" if proposal.accepted else "loops_refused"] += 1
        self._proposals.publish(rosmsg.serialize(
            rosmsg_map.loop_closure(proposal, self._stamp, self.frame_id(self.params["map_frame"]))))

    def _optimise_guarded(self, goal):
        """The action's boundary: whatever fails, the goal is aborted and the server stays up."""
        try:
            return self._run_optimise(goal)
        except Exception as exc:          # noqa: BLE001 - this is the boundary
            self.drop(f"error_{type(exc).__name__}", f"action ~/optimise: {exc!r}")
            goal.abort()
            return message_type(names.GLOBAL_OPTIMISE_TYPE).Result(success=False, message=f"failed: {exc!r}"[:500])

    def _run_optimise(self, goal):
        result = message_type(names.GLOBAL_OPTIMISE_TYPE).Result()
        feedback = message_type(names.GLOBAL_OPTIMISE_TYPE).Feedback(stage="detection: flushing the candidate window",
                                                          progress=0.0)
        goal.publish_feedback(feedback)
        if self.server is None:
            goal.abort()
            result.success, result.message = False, "no rig calibration yet"
            return result
        try:
            proposal = self.server.finish(self.replica.map)
        except Exception as exc:          # the server must stay up for the next request
            goal.abort()
            self.counts["optimise_failed"] += 1
            result.success, result.message = False, f"failed: {exc!r}"
            return result
        feedback.stage, feedback.progress = "loop edge and pose graph done", 1.0
        goal.publish_feedback(feedback)
        if proposal is not None:
            self._publish_proposal(proposal)
        goal.succeed()
        result.success = True
        result.loops_proposed = int(proposal is not None)
        result.loops_accepted = int(proposal is not None and proposal.accepted)
        result.message = ("no loop candidate pending" if proposal is None else
                          f"loop {proposal.partner}-{proposal.frame}: "
                          + ("proposed to the mapper" if proposal.accepted else f"refused ({proposal.reason})"))
        self.get_logger().info(f"global optimisation: {result.message}")
        return result

    def _on_applied(self, data: bytes) -> None:
        result = self.vetted_loop_closure(data, self.server.poses)
        if result is not None:
            self.server.applied(result)


def main(args=None) -> int:
    return run_node(GsLoop, args, GsLoop.parameters(PARAMETERS))


if __name__ == "__main__":
    raise SystemExit(main())
