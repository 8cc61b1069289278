"""When a live rig is at a new station: from a request (rig_driver ~/new_station), or from the
base odometry (odom -> mount on /tf) once the base has moved and come to rest again.

The frames taken while the base moves are no station's: the motor axis is not where any
turn's is, so they are dropped (counted), not tracked.
"""
from __future__ import annotations

import numpy as np

from .geometry import invert

# Below these, two readings are the base standing still (wheel odometry at rest reads the same).
STILL_M, STILL_DEG = 0.002, 0.2


def _moved(T_a: np.ndarray, T_b: np.ndarray, metres: float, degrees: float) -> bool:
    step = invert(T_a) @ T_b
    angle = np.degrees(np.arccos(np.clip((np.trace(step[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))
    return bool(np.linalg.norm(step[:3, 3]) > metres or angle > degrees)


class StationMarker:
    """The station number of each frame. `reading` takes the base odometry as it comes,
    `request` marks the next frame as a new station's, `frame(stamp)` says the station of a
    frame taken then, or None while the base moves."""

    def __init__(self, move_m: float, move_deg: float, settle_s: float):
        self.move_m, self.move_deg, self.settle_s = float(move_m), float(move_deg), float(settle_s)
        self.station = 0
        self.latest: np.ndarray | None = None          # the newest reading, odom <- mount
        self._reference: np.ndarray | None = None      # the reading where this station's turn began
        self._last_motion = -np.inf                    # stamp (s) of the newest reading that moved
        self._moving = False
        self._requested = False

    def reading(self, stamp: float, T_odom_base: np.ndarray) -> None:
        if self.latest is not None and _moved(self.latest, T_odom_base, STILL_M, STILL_DEG):
            self._last_motion = stamp
        self.latest = np.asarray(T_odom_base, dtype=np.float64)
        if self._reference is None:
            self._reference = self.latest
        elif _moved(self._reference, self.latest, self.move_m, self.move_deg):
            self._moving = True

    def request(self) -> None:
        self._requested = True

    def frame(self, stamp: float) -> int | None:
        if self._moving and stamp - self._last_motion < self.settle_s and not self._requested:
            return None
        if self._moving or self._requested:
            self.station += 1
            self._reference, self._moving, self._requested = self.latest, False, False
        return self.station
