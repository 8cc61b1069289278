"""A survey's next station, from its first frames to its place in the map.

The steps that `rigsplat run SEQ1 SEQ2 ...` (gs_core.survey, one process) and the node suite
share: gs_tracker gathers the first turn and picks the frames (its encoder knows how they
are turned from each other), gs_mapper, which holds the map and the keyframes, places them.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from .frames import RigFrameData
from .geometry import invert
from .image_time import depth_in_color_view
from .stations import Registration, StationRegistrar, station_views
from .views import View, frame_views


class FirstTurn:
    """A station's frames from its first on, until the encoder has turned `span_deg` from
    its first reading: what the registration sees. `add` says when it is complete."""

    def __init__(self, span_deg: float):
        self.span = np.radians(span_deg)
        self.frames: list[RigFrameData] = []
        self._start: float | None = None

    def add(self, frame: RigFrameData) -> bool:
        self.frames.append(frame)
        if self._start is None and np.isfinite(frame.motor_angle):
            self._start = frame.motor_angle
        return self.complete

    @property
    def complete(self) -> bool:
        last = self.frames[-1].motor_angle if self.frames else float("nan")
        return self._start is not None and np.isfinite(last) and abs(last - self._start) >= self.span


def registration_frames(usable: list[RigFrameData], count: int,
                        encoder_step: Callable[[float, float], np.ndarray]) -> list[tuple[RigFrameData, np.ndarray]]:
    """(frame, T_rig0_rig): the first usable frame and, with encoder readings, up to `count`
    in all evenly spread over the rest, each turned from the first as the encoder says
    (`encoder_step(from_angle, to_angle)`, its scale as estimated so far)."""
    first = usable[0]
    turned = [frame for frame in usable if np.isfinite(frame.motor_angle)] if np.isfinite(first.motor_angle) else []
    count = min(count, len(turned))
    if count <= 1:
        return [(first, np.eye(4))]
    picks = sorted(set(np.linspace(0, len(turned) - 1, count).round().astype(int).tolist()))
    return [(turned[k], encoder_step(first.motor_angle, turned[k].motor_angle)) for k in picks]


def odometry_prior(T_world_base_then: np.ndarray, T_odom_base_then: np.ndarray,
                   T_odom_base_now: np.ndarray) -> np.ndarray:
    """Where the base odometry puts the mount now, from where an earlier station's mount is
    in the map and what the odometry read there: only the legs since then add their drift."""
    return T_world_base_then @ invert(T_odom_base_then) @ T_odom_base_now


def place_station(builder, registrar: StationRegistrar, station: int,
                  chosen: list[tuple[RigFrameData, np.ndarray]],
                  T_world_rig_prior: np.ndarray | None = None) -> Registration:
    """Register the chosen frames (registration_frames) in `builder`'s map; registered, the
    frames from the first chosen one on are the new station's (MapBuilder.start_station:
    their encoder poses turn about its axis). `T_world_rig_prior`: the first frame's rig
    pose from the base odometry, a prior that narrows the search."""
    names = list(builder.rig.camera_names)
    joined = station_views([(T_rig0_rig, _views(builder, frame, names)) for frame, T_rig0_rig in chosen])
    registration = registrar.register(station, builder.map, joined, builder.poses[min(builder.poses)],
                                      T_world_rig_prior, _earlier_frames(builder, names))
    first = chosen[0][0]
    registration.index, registration.frames = first.index, len(chosen)
    builder.stations.append({**registration.summary(), "first_index": first.index})
    if registration.registered:
        builder.start_station(first.index, registration.T_world_rig, first.motor_angle)
    return registration


def _views(builder, frame: RigFrameData, names: list[str]) -> dict[str, View]:
    return frame_views(builder.rig, depth_in_color_view(builder.rig, frame), builder.device,
                       builder.config.densify.max_depth, names)


def _earlier_frames(builder, names: list[str]) -> list[tuple[np.ndarray, dict[str, View]]]:
    """The stored keyframes (the earlier stations' so far) at their current poses."""
    if not builder.config.stations.frame_references:
        return []
    return [(builder.poses[stored.index], _views(builder, stored.frame, names))
            for stored in builder.keyframes.keyframes if stored.index in builder.poses]
