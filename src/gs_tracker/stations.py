"""gs_tracker's part of a survey: a frame whose RigFrame.station differs from the one being
tracked means the base moved (rig_driver says so: a bag per station, ~/new_station, or the
base's motion on /tf), and the rig's last pose says nothing of the new one.

1. The new station's frames are held, not tracked, until its first turn
   (stations.register_span_deg of the encoder, gs_core.station_start.FirstTurn) is in; later
   ones wait behind it (bounded by max_waiting_frames).
2. Once the last station's frames are all tracked and the mapper has acknowledged them (it
   registers against them), and gs_loop has closed that station's loop (its ~/optimise,
   applied by the mapper), `registration_frames` of the turn go to gs_mapper's
   ~/register_station, with the base odometry's move since an earlier station as the prior
   where the frames carry it.
3. Registered: tracking starts over from the returned pose (a fresh tracker, as `rigsplat run
   SEQ1 SEQ2` does), the held frames are tracked as if they had just arrived, and map -> odom
   takes the jump (REP-105: with base odometry on the frames, map -> odom is set so that
   odom -> mount is the robot's reading; without, odom -> mount stays where it was).
   Not registered: the station's frames are dropped (counted as frames_of_unregistered_stations,
   and those after as dropped_station_not_registered; the received-frames bag keeps them),
   the reason is logged and on /diagnostics, and the tracker waits for the next station.
"""
from __future__ import annotations

import threading
import time

import numpy as np

from gs_conversions import names, rosmsg
from gs_core.pipeline import FrameTracker
from gs_core.station_start import FirstTurn, odometry_prior, registration_frames
from gs_node.parameters import Param
from gs_node.rosutil import from_rclpy, message_type, to_rclpy

STATION_PARAMETERS = {
    "register_service": Param("gs_mapper/register_station", "gs_mapper's ~/register_station (a later station is "
                              "registered there)"),
    "register_timeout_s": Param(600.0, "give a station's registration up after this long (s)", (1.0, None)),
    "station_wait_s": Param(120.0, "before registering a station, wait at most this long for the mapper to "
                            "acknowledge the last station's frames (s)", (0.0, None)),
    "optimise_action": Param("gs_loop/optimise", "before a station is registered, ask gs_loop to close the last "
                             "station's loop (its ~/optimise: the candidates it still holds) and wait until the "
                             "mapper has applied it (empty: not)"),
    "station_head_timeout_s": Param(5.0, "register a station's first turn before it spans "
                                    "stations.register_span_deg once no frame came for this long (s)", (0.0, None)),
}


class TrackerStations:
    """Mixed into GsTracker (which has live, frontend, odometry, rig, config, counts, _core).
    Intake's state (the station, the held frames) has a lock of its own: intake never waits
    for tracking."""

    def init_stations(self) -> None:
        self._station_lock = threading.Lock()
        self._station: int | None = None           # the station of the frames being tracked
        self._station_firsts: dict[int, tuple[int, np.ndarray | None]] = {}   # station -> (first index, odometry)
        self._head: FirstTurn | None = None        # the next station's first turn, gathered
        self._head_station: int | None = None
        self._head_msgs: dict[int, object] = {}
        self._behind_head: list[tuple[object, object]] = []     # (msg, frame) after the first turn
        self._last_head_frame_at = 0.0
        self._station_T0: np.ndarray | None = None    # the registered pose of a new station's first frame
        self._refused_station: int | None = None
        self._station_problem = ""
        self._register_client = self.create_client(message_type(names.REGISTER_STATION_TYPE),
                                                   self.params["register_service"])
        self._optimise_client = None
        if self.params["optimise_action"]:
            from rclpy.action import ActionClient
            self._optimise_client = ActionClient(self, message_type(names.GLOBAL_OPTIMISE_TYPE),
                                                 self.params["optimise_action"])

    def held_for_station(self, msg, frame) -> bool:
        """Intake: True where the frame is held for, or dropped with, a station it starts or
        belongs to; False for a frame of the station tracked."""
        with self._station_lock:
            return self._held_for_station(msg, frame)

    def _held_for_station(self, msg, frame) -> bool:
        station = frame.station
        if self._station is None:
            self._station = station
            self._station_firsts[station] = (frame.index, frame.T_odom_base)
            return False
        if station == self._station and self._head is None:
            return False
        if station == self._refused_station:
            self.drop("station_not_registered", f"frame {frame.index}: station {station} was not registered")
            return True
        if self._head is not None and station == self._head_station:
            self._hold(msg, frame)
            return True
        if station <= max(self._station, self._head_station if self._head_station is not None else -1):
            if station == self._station:          # a late frame of the station tracked
                return False
            self.drop("station_passed", f"frame {frame.index} of station {station}, after station "
                      f"{max(self._station, self._head_station or 0)} began")
            return True
        if self._head is not None:
            dropped = len(self._head.frames) + len(self._behind_head)
            self.counts["frames_of_unregistered_stations"] += dropped
            self.get_logger().warning(f"station {station} began before station {self._head_station} was "
                                      f"registered: its {dropped} frames are dropped")
        self.get_logger().info(f"frame {frame.index}: station {station} begins; its first turn is gathered "
                               "for its registration")
        self._head, self._head_station = FirstTurn(self.config.stations.register_span_deg), station
        self._head_msgs, self._behind_head = {}, []
        self._hold(msg, frame)
        return True

    def _hold(self, msg, frame) -> None:
        self._last_head_frame_at = time.monotonic()
        self.counts["frames_received"] += 1
        self._keep(frame, msg)
        if not self._head.complete:
            self._head.add(frame)
            self._head_msgs[frame.index] = msg
            return
        self._behind_head.append((msg, frame))
        if len(self._behind_head) + len(self._head.frames) > int(self.params["max_waiting_frames"]):
            self._behind_head.pop(0)
            self.live.counts["not_kept"] += 1          # the tracker's frames_not_kept

    def station_due(self) -> bool:
        """A gathered first turn is ready for its registration."""
        with self._station_lock:
            head = self._head
            if head is None or not head.frames:
                return False
            quiet = time.monotonic() - self._last_head_frame_at > float(self.params["station_head_timeout_s"])
            return head.complete or quiet

    def start_station(self) -> None:
        """On the tracking thread, once nothing of the last station waits to be tracked."""
        with self._station_lock:
            head, station, msgs = self._head, self._head_station, dict(self._head_msgs)
            frames = list(head.frames)
        first = frames[0]
        with self._core:
            chosen = registration_frames(frames, self.config.stations.register_frames,
                                         self.frontend.predictor.encoder_step)
            prior = self._odometry_prior(first)
        self._wait_for_mapper()
        self._close_last_station()
        request = message_type(names.REGISTER_STATION_TYPE).Request()
        request.station = int(station)
        request.frames = [to_rclpy(msgs[frame.index]) for frame, _ in chosen]
        request.rig_steps = [to_rclpy(rosmsg.pose_msg(T)) for _, T in chosen]
        request.has_prior = prior is not None
        if prior is not None:
            request.prior = to_rclpy(rosmsg.pose_msg(prior))
        self.get_logger().info(f"registering station {station} by {len(chosen)} of its first {len(frames)} "
                               f"frames{' around the odometry' if prior is not None else ''}")
        answer, why = self._call_register(request)
        # Intake holds the station's frames until the held ones are handed on: one that came
        # first would be tracked first, from the wrong pose.
        with self._station_lock:
            if self._head is not head:          # superseded by a later station meanwhile
                return
            self._head = None
            held = [(self._head_msgs[frame.index], frame) for frame in head.frames] + self._behind_head
            self._behind_head = []
            if answer is None or not answer.registered:
                self._refuse_station(station, why or answer.message, len(held))
                return
            self._station = station
            self._station_firsts[station] = (first.index, first.T_odom_base)
            with self._core:
                self._rebase_at_station(first, rosmsg.pose_from_msg(from_rclpy(answer.pose)))
                self.counts["stations_registered"] += 1
                self._station_problem = ""
            self.get_logger().info(f"station {station} registered by {answer.method}: overlap "
                                   f"{100 * answer.overlap:.0f} % (next best "
                                   f"{100 * answer.runner_up_overlap:.0f} %), median residual "
                                   f"{1000 * answer.residual_m:.1f} mm; tracking from frame {first.index}")
            self._release(held)

    def _odometry_prior(self, first) -> np.ndarray | None:
        """The first frame's rig pose from the base odometry's move since the last station
        whose first frame has a reading and a tracked pose; None without."""
        if first.T_odom_base is None or not np.isfinite(first.motor_angle):
            return None
        for index, T_odom_then in (self._station_firsts[s] for s in sorted(self._station_firsts, reverse=True)):
            if T_odom_then is None or index not in self.odometry.path:
                continue
            T_map_base = self.rig.base_pose(self.odometry.path[index][1], self._angles.get(index, 0.0))
            return odometry_prior(T_map_base, T_odom_then, first.T_odom_base) @ self.rig.motor_transform(
                first.motor_angle)
        return None

    def _wait_for_mapper(self) -> None:
        """The registration is against the map: the last station's frames must be in it."""
        deadline = time.monotonic() + float(self.params["station_wait_s"])
        while self._unacked and time.monotonic() < deadline and not self._stop.is_set():
            time.sleep(0.1)
        if self._unacked:
            self.get_logger().warning(f"registering with {len(self._unacked)} frame(s) of the last station not yet "
                                      f"acknowledged by the mapper after {self.params['station_wait_s']} s")

    def _close_last_station(self) -> None:
        """The last station's loop closed before the next is registered against its map, as
        at the end of a sequence: live, the loop server still holds the candidates of the
        frames tracked afterwards (measured on two 80x60 stations in real time: without it,
        the first station was 2 cm off at its end and the second registered 4.6 cm off)."""
        client = self._optimise_client
        if client is None:
            return
        if not client.wait_for_server(timeout_sec=5.0):
            self.get_logger().warning(f"no {self.params['optimise_action']} action: registering without closing "
                                      "the last station's loop")
            return
        applied_before = self.counts["loops_applied"]
        sent = client.send_goal_async(message_type(names.GLOBAL_OPTIMISE_TYPE).Goal())
        if not self._wait(sent, 30.0) or not sent.result().accepted:
            self.get_logger().warning(f"{self.params['optimise_action']} did not take the goal")
            return
        answer = sent.result().get_result_async()
        if not self._wait(answer, float(self.params["register_timeout_s"])):
            self.get_logger().warning(f"no result from {self.params['optimise_action']}")
            return
        result = answer.result().result
        self.get_logger().info(f"the last station's loop: {result.message}")
        if result.loops_accepted:           # the mapper's Gaussian update and bundle adjustment
            deadline = time.monotonic() + float(self.params["station_wait_s"])
            while self.counts["loops_applied"] == applied_before and time.monotonic() < deadline \
                    and not self._stop.is_set():
                time.sleep(0.1)

    def _wait(self, future, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not future.done():
            if self._stop.is_set() or time.monotonic() > deadline:
                return False
            time.sleep(0.05)
        return future.exception() is None

    def _call_register(self, request):
        """(answer, None) or (None, why)."""
        if not self._register_client.wait_for_service(timeout_sec=10.0):
            return None, f"no {self.params['register_service']} service"
        future = self._register_client.call_async(request)
        if not self._wait(future, float(self.params["register_timeout_s"])):
            if not future.done():
                future.cancel()
                return None, (f"no answer from {self.params['register_service']} in "
                              f"{self.params['register_timeout_s']} s")
            return None, f"{self.params['register_service']} failed: {future.exception()!r}"
        return future.result(), None

    def _refuse_station(self, station: int, why: str, frames: int) -> None:
        self._refused_station = station
        self.counts["stations_not_registered"] += 1
        self.counts["frames_of_unregistered_stations"] += frames
        self._station_problem = f"station {station} not registered: {why}"
        self.get_logger().error(f"{self._station_problem}; its {frames} frames so far are not tracked (the "
                                "received-frames bag keeps them), nor those that follow until the next station")

    def _rebase_at_station(self, first, T_map_rig: np.ndarray) -> None:
        """Tracking starts over at the new station; map -> odom takes the jump."""
        T_map_mount = self.rig.base_pose(T_map_rig, first.motor_angle)
        if first.T_odom_base is not None:
            self.odometry.place_odom(T_map_mount, first.T_odom_base)
        elif self.odometry.last_index is not None:
            last = self.odometry.last_index
            self.odometry.place_odom(T_map_mount, self.odometry.odom_rig(
                self.rig.base_pose(self.odometry.path[last][1], self._angles.get(last, 0.0))))
        self.frontend = FrameTracker(self.rig, self.config, self.device)
        self.live.start_station(self.frontend)
        self._station_T0 = T_map_rig

    def _release(self, held: list[tuple[object, object]]) -> None:
        """The held frames, as if they arrived now: the first alone and at once (it is
        tracked from the registered pose; in lockstep the next waits for its map update),
        then the rest."""
        first, rest = held[0], held[1:]
        self._offer(first, counted=False)
        job = self.live.take(timeout=1.0, afterwards=False)
        if job is not None:
            with self._core:
                self._track_job(job)
        for pair in rest:
            if self.gate is None:
                self._offer(pair, counted=False)
                continue
            with self._core:
                self._offer(self.gate.offer(pair, self._consumers(), time.monotonic()), counted=False)

    @property
    def frames_held_for_station(self) -> int:
        with self._station_lock:
            return 0 if self._head is None else len(self._head.frames) + len(self._behind_head)

    def station_problems(self) -> list[str]:
        return [self._station_problem] if self._station_problem else []

