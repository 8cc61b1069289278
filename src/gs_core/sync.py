"""Assemble rig frames from separate camera streams and motor readings.

Cameras on one trigger stamp their images equally; free-running ones differ by a few
milliseconds, so images are grouped by nearest stamp within a tolerance. Whatever cannot
become a frame is dropped with a counted reason, never raised: a live rig keeps going.
Used by rig_driver's live source and by the bag reader alike.
"""
from __future__ import annotations

import bisect
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from .frames import CameraImage

KINDS = ("color", "depth")


@dataclass
class _Slot:
    stamp_ns: int
    images: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)


@dataclass
class AssembledFrame:
    stamp_ns: int
    images: dict[str, CameraImage]
    motor_angle: float            # NaN when no encoder reading is close enough in time


class FrameAssembler:
    def __init__(self, camera_names, tolerance_s: float = 0.005, max_pending: int = 8,
                 motor_tolerance_s: float = 0.1, motor_max_gap_s: float = 1.0):
        """motor_max_gap_s: readings up to this far apart are interpolated between (or, past
        the newest, extrapolated from); motor_tolerance_s: otherwise the nearest reading is
        taken if it is this close."""
        self.camera_names = tuple(camera_names)
        self.tolerance_ns = int(tolerance_s * 1e9)
        self.motor_tolerance_ns = int(motor_tolerance_s * 1e9)
        self.motor_max_gap_ns = int(max(motor_max_gap_s, motor_tolerance_s) * 1e9)
        self.max_pending = max_pending
        self.drops: Counter[str] = Counter()            # reason -> images or frames lost
        self.warnings: Counter[str] = Counter()         # reason -> frames kept with a defect
        self.sizes: dict[str, tuple[int, int]] = {}        # camera -> (height, width) from camera_info
        self._slots: list[_Slot] = []
        self._motor_stamps: list[int] = []
        self._motor_angles: list[float] = []
        self._last_emitted_ns: int | None = None

    def set_camera_size(self, camera: str, height: int, width: int) -> None:
        self.sizes[camera] = (height, width)

    def add_motor(self, stamp_ns: int, angle: float) -> None:
        if not np.isfinite(angle):
            self.drops["motor_not_finite"] += 1
            return
        position = bisect.bisect(self._motor_stamps, stamp_ns)
        self._motor_stamps.insert(position, stamp_ns)
        self._motor_angles.insert(position, float(angle))
        if len(self._motor_stamps) > 2000:          # bounded memory on long live runs
            del self._motor_stamps[:1000], self._motor_angles[:1000]

    def motor_angle_at(self, stamp_ns: int) -> float:
        """The encoder's angle at an image's stamp: linear between the bracketing readings,
        or, past the newest (an image arrives before the reading after it), extrapolated from
        the two newest, when the readings are at most motor_max_gap_s apart; else the nearest
        reading within motor_tolerance_s; else NaN. A free-running encoder at the frame rate
        is never within a few milliseconds of an image, and a NaN angle leaves tracking
        without its prior."""
        stamps, angles = self._motor_stamps, self._motor_angles
        if not stamps:
            return float("nan")
        position = bisect.bisect_left(stamps, stamp_ns)
        if 0 < position < len(stamps):
            pair = position - 1, position
        elif position == len(stamps) and len(stamps) >= 2:
            pair = position - 2, position - 1
        else:
            pair = None
        if pair is not None:
            (t0, t1), (a0, a1) = (stamps[i] for i in pair), (angles[i] for i in pair)
            reach = stamp_ns - t1 if position == len(stamps) else 0
            if 0 < t1 - t0 <= self.motor_max_gap_ns and reach <= t1 - t0:
                return a0 + (a1 - a0) * (stamp_ns - t0) / (t1 - t0)
        nearest = min((i for i in (position - 1, position) if 0 <= i < len(stamps)),
                      key=lambda i: abs(stamps[i] - stamp_ns))
        if abs(stamps[nearest] - stamp_ns) <= self.motor_tolerance_ns:
            return angles[nearest]
        return float("nan")

    def add_image(self, camera: str, kind: str, stamp_ns: int, pixels: np.ndarray) -> list[AssembledFrame]:
        """Add one image; returns the frames it completed (usually zero or one)."""
        if camera not in self.camera_names:
            self.drops["unknown_camera"] += 1
            return []
        if camera not in self.sizes:
            self.drops["no_camera_info"] += 1
            return []
        if pixels.shape[:2] != self.sizes[camera]:
            self.drops["size_mismatch"] += 1
            return []
        if self._last_emitted_ns is not None and stamp_ns <= self._last_emitted_ns + self.tolerance_ns:
            self.drops["stale_stamp"] += 1
            return []
        slot = self._slot_for(stamp_ns)
        if (camera, kind) in slot.images:
            self.drops["duplicate"] += 1
            return []
        slot.images[(camera, kind)] = pixels
        if len(slot.images) < len(self.camera_names) * len(KINDS):
            return []
        return [self._emit(slot)]

    def _slot_for(self, stamp_ns: int) -> _Slot:
        for slot in self._slots:
            if abs(slot.stamp_ns - stamp_ns) <= self.tolerance_ns:
                return slot
        slot = _Slot(stamp_ns)
        self._slots.append(slot)
        self._slots.sort(key=lambda s: s.stamp_ns)
        while len(self._slots) > self.max_pending:
            oldest = self._slots.pop(0)
            missing = sorted({c for c in self.camera_names for k in KINDS if (c, k) not in oldest.images})
            self.drops["incomplete_frame"] += 1
            self.drops["missing_" + "_".join(missing)] += 1
        return slot

    def _emit(self, slot: _Slot) -> AssembledFrame:
        # Frames come out in time order: older partial frames can no longer complete.
        older = [s for s in self._slots if s.stamp_ns < slot.stamp_ns]
        if older:
            self.drops["incomplete_frame"] += len(older)
        self._slots = [s for s in self._slots if s.stamp_ns > slot.stamp_ns]
        self._last_emitted_ns = slot.stamp_ns
        images = {c: CameraImage(slot.images[(c, "color")], slot.images[(c, "depth")]) for c in self.camera_names}
        angle = self.motor_angle_at(slot.stamp_ns)
        if not np.isfinite(angle):
            self.warnings["no_motor_reading"] += 1
        return AssembledFrame(slot.stamp_ns, images, angle)
