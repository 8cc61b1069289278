"""Is tracking still right? A state per frame from what the tracker itself can see.

    tracking   the frame aligned as the recent ones did
    degraded   fewer pairs, a larger residual, or the encoder disagreeing: the pose is used
               but marked
    lost       the alignment cannot be trusted: the frame takes the encoder's pose (the last
               trusted pose moved by the motor's turn), is not kept as a reference, and its
               covariance is the encoder's

The evidence, each against the median of the last `health_window` frames that were tracking
(a room's texture and depth noise set what is normal, not a constant):
- the pairs that took part at the finest level (a wrong or missing depth image loses them);
- the residual variance of the depth term (wrong depth that still pairs raises it);
- the distance of the tracked pose from the encoder's increment since the last frame (a
  tracker that slid along a wall, or a frozen camera, disagrees with the motor), in absolute
  units: the encoder's own sigma shrinks to a tenth of a millimetre on an exact encoder;
- cameras whose images did not change while the motor turned (a frozen driver repeats them).

The state changes to lost at once and back to tracking only after `health_recover_frames`
good frames in a row, so one lucky alignment does not end a loss.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from .config import TrackingConfig
from .tracking import TrackingResult

TRACKING, DEGRADED, LOST = "tracking", "degraded", "lost"
STATES = (TRACKING, DEGRADED, LOST)


@dataclass
class HealthVerdict:
    state: str                        # the state after this frame
    frame_state: str                  # this frame's own verdict
    reasons: list[str] = field(default_factory=list)
    changed: bool = False             # the state differs from the last frame's


class TrackingHealth:
    def __init__(self, config: TrackingConfig):
        self.config = config
        self.state = TRACKING
        self._pixels: deque[float] = deque(maxlen=max(1, config.health_window))
        self._residuals: deque[float] = deque(maxlen=max(1, config.health_window))
        self._good_run = 0
        self.frames: dict[str, int] = {s: 0 for s in STATES}     # frames by their own verdict

    def assess(self, result: TrackingResult | None, encoder_offset: np.ndarray | None,
               frozen_cameras: list[str]) -> HealthVerdict:
        """One tracked frame: its result (None: the alignment failed outright), the tracked
        pose against the encoder's (a 6-vector: translation m, rotation vector rad; None: no
        encoder reading) and the cameras that repeated their last images."""
        c = self.config
        lost, degraded = [], []
        if frozen_cameras:
            lost.append("frozen camera " + ", ".join(frozen_cameras))
        if result is None or not np.all(np.isfinite(result.T_world_rig)):
            lost.append("alignment failed")
        else:
            pixels, residual = float(result.pixels), float(result.residual_variance)
            if self._pixels:
                ratio = pixels / max(float(np.median(self._pixels)), 1.0)
                if ratio < c.health_pixels_lost:
                    lost.append(f"pairs at {ratio:.0%} of the usual")
                elif ratio < c.health_pixels_degraded:
                    degraded.append(f"pairs at {ratio:.0%} of the usual")
            if self._residuals and np.isfinite(residual):
                ratio = residual / max(float(np.median(self._residuals)), 1e-12)
                if ratio > c.health_residual_lost:
                    lost.append(f"residual {ratio:.1f}x the usual")
                elif ratio > c.health_residual_degraded:
                    degraded.append(f"residual {ratio:.1f}x the usual")
        if encoder_offset is not None and np.all(np.isfinite(encoder_offset)):
            metres = float(np.linalg.norm(encoder_offset[:3]))
            degrees = float(np.degrees(np.linalg.norm(encoder_offset[3:])))
            text = f"{100 * metres:.1f} cm / {degrees:.2f} deg from the encoder"
            if metres > c.health_encoder_lost_m or degrees > c.health_encoder_lost_deg:
                lost.append(text)
            elif metres > c.health_encoder_degraded_m or degrees > c.health_encoder_degraded_deg:
                degraded.append(text)
        frame_state = LOST if lost else DEGRADED if degraded else TRACKING
        self.frames[frame_state] += 1
        if frame_state == TRACKING and result is not None:
            self._pixels.append(float(result.pixels))
            if np.isfinite(result.residual_variance):
                self._residuals.append(float(result.residual_variance))
        before = self.state
        if frame_state == LOST:
            self.state, self._good_run = LOST, 0
        elif self.state == LOST:
            self._good_run = self._good_run + 1 if frame_state == TRACKING else 0
            if self._good_run >= c.health_recover_frames:
                self.state = TRACKING
        else:
            self.state = frame_state
        return HealthVerdict(self.state, frame_state, lost + degraded, self.state != before)
