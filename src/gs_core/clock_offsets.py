"""Each camera's clock against the reference camera's, from where their views overlap.

A camera whose images were exposed dt after their stamps saw the head turned further, by
the motor's rate times dt, than its stamp says: its depth, placed at the frame's pose,
sits turned about the motor axis against the reference camera's depth of the same frame.
Per tracked frame, the depth term of the two cameras' alignment, restricted to that one
turn, gives the angle; over frames, the angle over the rate is the offset.

At a constant rate a yaw error of the camera's extrinsic calibration turns it the same way
at every frame, so the two cannot be told apart: the report gives the angle beside the
offset, and the offset is what `time_offset_s` in rig.yaml takes if the extrinsics are
trusted. Where the rate changes (start, stop), the two separate; that is not modelled here.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import TrackingConfig
from .geometric_tracking import GeometricTracker, RigDepthFrame
from .rig import Rig

MIN_PAIRS = 300               # overlap pairs a frame needs to count
MIN_RATE_RAD_S = np.radians(2.0)   # slower, the angle says nothing of the clock
MIN_FRAMES = 5                # frames before an estimate is given
WINDOW = 1000                 # the latest frames an estimate is the median of


@dataclass
class ClockOffset:
    camera: str
    offset_s: float           # median over the frames of angle / rate
    spread_s: float           # median absolute deviation of the same
    yaw_deg: float            # the median angle itself (an extrinsic yaw error looks the same)
    frames: int

    def summary(self) -> dict:
        return {"offset_s": self.offset_s, "spread_s": self.spread_s, "yaw_deg": self.yaw_deg,
                "frames": self.frames}


class ClockOffsetEstimator:
    def __init__(self, rig: Rig, config: TrackingConfig, aligner: GeometricTracker):
        self.reference = rig.middle_camera
        self.cameras = [name for name in aligner.camera_names if name != self.reference]
        self.aligner = aligner
        self.factor = config.icp_factors[-1]
        direction = np.asarray(rig.axis_direction, dtype=np.float64)
        direction = direction / np.linalg.norm(direction)
        # A turn about the motor axis as a step (translation, rotation) of the rig frame.
        self._turn = np.concatenate([-np.cross(direction, np.asarray(rig.axis_point, dtype=np.float64)), direction])
        # (angle rad, rate rad/s) per frame. A node's diagnostics read it from another thread:
        # copying a list is atomic under the GIL, and the estimator stays deep-copyable (a
        # run's saved state holds it), which a lock is not.
        self._seen: dict[str, list[tuple[float, float]]] = {name: [] for name in self.cameras}
        self._last: tuple[float, float] | None = None      # (stamp, motor angle) of the last frame

    def observe(self, frame: RigDepthFrame, stamp: float, motor_angle: float) -> None:
        """One tracked frame (its pose the tracked one)."""
        last, self._last = self._last, (stamp, motor_angle)
        if last is None or not np.isfinite(motor_angle) or not np.isfinite(last[1]) or stamp <= last[0]:
            return
        rate = (motor_angle - last[1]) / (stamp - last[0])
        if abs(rate) < MIN_RATE_RAD_S or self.reference not in frame.views:
            return
        for name in self.cameras:
            normal = self.aligner.cross_camera_normal_equations(frame, name, self.reference, self.factor)
            curvature = float(self._turn @ normal.H @ self._turn)
            if normal.pixels < MIN_PAIRS or curvature <= 0:
                continue
            seen = self._seen[name]
            seen.append((-float(self._turn @ normal.g) / curvature, rate))
            if len(seen) > 2 * WINDOW:
                del seen[:-WINDOW]

    def estimates(self) -> dict[str, ClockOffset]:
        found = {}
        for name in self.cameras:
            seen = np.asarray(list(self._seen[name])[-WINDOW:], dtype=np.float64).reshape(-1, 2)
            if len(seen) < MIN_FRAMES:
                continue
            angles, rates = seen[:, 0], seen[:, 1]
            offsets = angles / rates
            median = float(np.median(offsets))
            found[name] = ClockOffset(name, median, float(np.median(np.abs(offsets - median))),
                                      float(np.degrees(np.median(angles))), len(seen))
        return found


# An offset this large is worth calibrating: 2 ms at 45 degrees a second is 0.09 degrees.
ADVISE_ABOVE_S = 0.002


def advice(estimates: dict[str, ClockOffset]) -> list[str]:
    """One line per camera whose clock looks off by more than ADVISE_ABOVE_S."""
    return [f"camera {e.camera}'s images look {abs(e.offset_s) * 1000:.1f} ms "
            f"{'later' if e.offset_s > 0 else 'earlier'} than their stamps say ({e.yaw_deg:+.2f} deg about the "
            f"motor axis over {e.frames} frames); if its extrinsics are right, set time_offset_s: "
            f"{e.offset_s:+.4f} for it in rig.yaml (added to its current value)"
            for e in estimates.values() if abs(e.offset_s) > ADVISE_ABOVE_S]


def clock_offsets_report(estimator: ClockOffsetEstimator | None, rig: Rig) -> dict:
    """metrics.json's: per camera, the estimate beside the calibration's time_offset_s."""
    if estimator is None:
        return {"estimated": False, "why": "render tracking (the estimate comes from the geometric tracker)"}
    estimates = estimator.estimates()
    return {"estimated": True, "reference": estimator.reference, "advice": advice(estimates),
            "cameras": {cam.name: {"calibrated_s": cam.time_offset_s,
                                   **(estimates[cam.name].summary() if cam.name in estimates else {})}
                        for cam in rig.cameras if cam.name != estimator.reference}}
