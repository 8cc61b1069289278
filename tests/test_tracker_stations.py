"""gs_tracker's part of a survey without DDS (gs_tracker.stations on a stand-in node): a later
station's frames are held until its first turn is in, then registered; a station the mapper
does not register is dropped and never tracked, and the next one starts over; a registered
one is tracked from the mapper's pose, its first frame first, with map -> odom taking the
jump so that odom -> mount does not move."""
from __future__ import annotations

import dataclasses
import threading
from collections import Counter
from types import SimpleNamespace

import numpy as np
import pytest

from gs_conversions import rosmsg
from gs_core.config import SlamConfig
from gs_core.geometry import invert, make_transform
from gs_core.live import LiveTracker
from gs_core.odometry import MapOdometry
from gs_node.rosutil import to_rclpy
from gs_tracker import stations as tracker_stations
from gs_tracker.stations import STATION_PARAMETERS, TrackerStations
from tests.helpers import small_rig, synthetic_frames


class Done:
    """A future that is done."""

    def __init__(self, result):
        self._result = result

    def done(self):
        return True

    def exception(self):
        return None

    def result(self):
        return self._result


class Mapper:
    """~/register_station's client: answers what it is given, and keeps the requests."""

    def __init__(self, answers):
        self.answers, self.requests = list(answers), []

    def wait_for_service(self, timeout_sec):
        return True

    def call_async(self, request):
        self.requests.append(request)
        return Done(self.answers.pop(0))


class Frontend:
    def __init__(self, *args):
        self.predictor = SimpleNamespace(encoder_step=lambda a, b: make_transform(np.eye(3), [0.0, 0.0, b - a]))


class Tracker(TrackerStations):
    def __init__(self, answers):
        self.params = {name: param.default for name, param in STATION_PARAMETERS.items()}
        self.params.update(max_waiting_frames=1000, optimise_action="")
        self.config, self.rig, self.device, self.gate = SlamConfig(), small_rig(), "cpu", None
        self.counts, self.drops, self.errors = Counter(), [], []
        self._core, self._stop, self._unacked = threading.RLock(), threading.Event(), {}
        self.odometry, self._angles, self.tracked = MapOdometry(), {}, []
        self.frontend = Frontend()
        self.live = LiveTracker(self.frontend)
        self.mapper = Mapper(answers)
        self.create_client = lambda *args: self.mapper
        self.init_stations()
        self._station_T0 = None

    def drop(self, reason, detail):
        self.drops.append(reason)

    def get_logger(self):
        errors = self.errors
        return SimpleNamespace(info=lambda text: None, warning=lambda text: None, error=errors.append)

    def _keep(self, frame, msg):
        pass

    def _offer(self, pair, counted=True):
        self.live.offer(pair[1], pair[0])

    def _track_job(self, job):
        """Tracked where the tracker would start it: the registered pose, then the encoder's turn."""
        start = np.eye(4) if self._station_T0 is None else self._station_T0
        T = start if not self.live.anchors else self.tracked[-1][1]
        self.live.anchors[job.frame.index] = SimpleNamespace(T_world_rig=T)
        self.tracked.append((job.frame.index, T))
        self.odometry.add(job.frame.index, 0, T)
        self._angles[job.frame.index] = job.frame.motor_angle

    def intake(self, frame):
        msg = rosmsg.rig_frame(frame, self.rig)
        if not self.held_for_station(msg, frame):
            self._offer((msg, frame))
            job = self.live.take(timeout=0.0)
            self._track_job(job)


def _survey_frames(rig, stations):
    """(station, count) in turn, 15 degrees a frame, numbered on."""
    frames, index = [], 0
    for station, count in stations:
        for k, frame in zip(range(count), synthetic_frames(rig, count)):
            frames.append(dataclasses.replace(frame, index=index, station=station, motor_angle=np.radians(15.0 * k),
                                              timestamp=100.0 * station + k))
            index += 1
    return frames


def _answer(registered, T=np.eye(4), message=""):
    return SimpleNamespace(registered=registered, pose=to_rclpy(rosmsg.pose_msg(T)), message=message,
                           method="global search", overlap=0.7, runner_up_overlap=0.3, residual_m=0.01)


def test_a_station_the_mapper_does_not_register_is_dropped_and_the_next_starts_over(monkeypatch):
    monkeypatch.setattr(tracker_stations, "FrameTracker", Frontend)
    T_there = make_transform(np.eye(3), [2.0, 1.0, 0.0])
    tracker = Tracker([_answer(False, message="ambiguous"), _answer(True, T_there)])
    frames = _survey_frames(tracker.rig, [(0, 3), (1, 12), (2, 10)])
    for frame in frames[:3]:
        tracker.intake(frame)
    for frame in frames[3:11]:                      # station 1's first 8: under 120 degrees
        tracker.intake(frame)
    assert not tracker.station_due() and [i for i, _ in tracker.tracked] == [0, 1, 2]
    tracker.intake(frames[11])                      # the ninth: 120 degrees turned
    assert tracker.station_due()
    tracker.start_station()
    request = tracker.mapper.requests[0]
    assert request.station == 1 and len(request.frames) == 3 and [f.frame_index for f in request.frames] == [3, 7, 11]
    assert tracker.counts["stations_not_registered"] == 1 and "ambiguous" in tracker.errors[0]
    assert tracker.counts["frames_of_unregistered_stations"] == 9
    assert tracker.station_problems() == ["station 1 not registered: ambiguous"]
    for frame in frames[12:15]:                     # the rest of station 1: dropped, never tracked
        tracker.intake(frame)
    assert tracker.drops == ["station_not_registered"] * 3
    for frame in frames[15:]:                       # station 2: held, registered, tracked from there
        tracker.intake(frame)
    T_odom_mount_before = tracker.odometry.odom_rig(tracker.rig.base_pose(tracker.odometry.last[1],
                                                                          tracker._angles[2]))
    tracker.start_station()
    assert tracker.counts["stations_registered"] == 1 and not tracker.station_problems()
    assert tracker.tracked[3] == (15, pytest.approx(T_there))     # the first frame first, at the answer
    assert [i for i, _ in tracker.tracked[3:4]] == [15] and tracker.live.pending == 9
    # No odometry on the frames: odom -> mount does not jump, map -> odom takes the move.
    T_odom_mount = invert(tracker.odometry.T_map_odom) @ tracker.rig.base_pose(T_there, frames[15].motor_angle)
    np.testing.assert_allclose(T_odom_mount, T_odom_mount_before, atol=1e-9)


def test_with_base_odometry_the_prior_is_the_move_since_the_last_station_and_odom_is_the_robots(monkeypatch):
    monkeypatch.setattr(tracker_stations, "FrameTracker", Frontend)
    T_there = make_transform(np.eye(3), [1.0, 0.5, 0.0])
    tracker = Tracker([_answer(True, T_there)])
    frames = _survey_frames(tracker.rig, [(0, 2), (1, 9)])
    T_odom_here, T_odom_there = np.eye(4), make_transform(np.eye(3), [1.02, 0.48, 0.0])
    for frame in frames:
        frame.T_odom_base = T_odom_here if frame.station == 0 else T_odom_there
        tracker.intake(frame)
    tracker.start_station()
    request = tracker.mapper.requests[0]
    assert request.has_prior
    T_map_mount0 = tracker.rig.base_pose(tracker.odometry.path[0][1], frames[0].motor_angle)
    expected = T_map_mount0 @ invert(T_odom_here) @ T_odom_there @ tracker.rig.motor_transform(frames[2].motor_angle)
    np.testing.assert_allclose(rosmsg.pose_from_msg(_from(request.prior)), expected, atol=1e-9)
    # map -> odom makes odom -> mount the robot's reading at the new station (REP-105).
    T_odom_mount = invert(tracker.odometry.T_map_odom) @ tracker.rig.base_pose(T_there, frames[2].motor_angle)
    np.testing.assert_allclose(T_odom_mount, T_odom_there, atol=1e-9)


def _from(pose):
    from gs_node.rosutil import from_rclpy
    return from_rclpy(pose)
