"""Assemble rig frames from separate camera streams and motor readings.

Cameras on one trigger stamp their images equally; free-running ones expose up to half a
frame period apart, each image stamped by its own clock, so a frame takes each stream's
image nearest the reference camera's colour stamp. Whatever cannot
become a frame is dropped with a counted reason, never raised: a live rig keeps going.
Used by rig_driver's live source and by the bag reader alike.
"""
from __future__ import annotations

import bisect
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from .frames import CameraImage, ImageTime
from .rig import MIDDLE_CAMERA

KINDS = ("color", "depth")
Stream = tuple[str, str]          # (camera, kind)
PERIOD_WINDOW = 16                # stamp spacings a stream's period is the median of
OFFSET_WINDOW = 64                # matched offsets kept for diagnosis()


@dataclass
class AssembledFrame:
    stamp_ns: int
    images: dict[str, CameraImage]
    motor_angle: float            # NaN when no encoder reading is close enough in time


class FrameAssembler:
    """Frames from free-running (or triggered) cameras: each image of the reference camera's
    colour stream starts a frame, and every other stream gives it its image nearest in time
    within the tolerance. With `tolerance_s` None (or 0), the tolerance is half the
    reference stream's frame period, measured from its stamps (`nominal_period_s` until two
    have arrived; exact stamps without it): one image of a stream at that rate lies within
    it, however the cameras' clocks are set apart. Each image keeps its own stamp and the
    encoder's angle there (gs_core.image_time places it at its own pose)."""

    def __init__(self, camera_names, tolerance_s: float | None = None, max_pending: int = 8,
                 motor_tolerance_s: float = 0.1, motor_max_gap_s: float = 1.0, reference: str | None = None,
                 nominal_period_s: float | None = None, time_offsets_s: dict[str, float] | None = None):
        """time_offsets_s: per camera, added to its images' stamps (CameraModel.time_offset_s).
        motor_max_gap_s: readings up to this far apart are interpolated between (or, past
        the newest, extrapolated from); motor_tolerance_s: otherwise the nearest reading is
        taken if it is this close. reference: the camera whose colour stamps are the frames'
        (default: the middle camera, else the first)."""
        self.camera_names = tuple(camera_names)
        self.reference = reference or (MIDDLE_CAMERA if MIDDLE_CAMERA in self.camera_names else self.camera_names[0])
        if self.reference not in self.camera_names:
            raise ValueError(f"reference camera {self.reference!r} is not one of {self.camera_names}")
        self.fixed_tolerance_ns = int(tolerance_s * 1e9) if tolerance_s else None
        self.nominal_period_ns = int(nominal_period_s * 1e9) if nominal_period_s else None
        self.motor_tolerance_ns = int(motor_tolerance_s * 1e9)
        self.motor_max_gap_ns = int(max(motor_max_gap_s, motor_tolerance_s) * 1e9)
        self.max_pending = max_pending
        self.time_offsets_ns = {c: round(t * 1e9) for c, t in (time_offsets_s or {}).items() if t}
        self.drops: Counter[str] = Counter()            # reason -> images or frames lost
        self.warnings: Counter[str] = Counter()         # reason -> frames kept with a defect
        self.sizes: dict[str, tuple[int, int]] = {}        # camera -> (height, width) from camera_info
        self.references_seen = 0
        self.frames_emitted = 0
        self._streams: dict[Stream, list[tuple[int, np.ndarray]]] = {
            (c, k): [] for c in self.camera_names for k in KINDS}
        self._pending: list[int] = []                   # reference stamps not yet emitted or dropped
        self._periods: dict[Stream, deque[int]] = {s: deque(maxlen=PERIOD_WINDOW) for s in self._streams}
        self._last_stamp: dict[Stream, int] = {}
        self._offsets: dict[Stream, deque[int]] = {s: deque(maxlen=OFFSET_WINDOW) for s in self._streams}
        self._motor_stamps: list[int] = []
        self._motor_angles: list[float] = []
        self._last_emitted_ns: int | None = None

    def set_camera_size(self, camera: str, height: int, width: int) -> None:
        self.sizes[camera] = (height, width)

    @property
    def tolerance_ns(self) -> int:
        if self.fixed_tolerance_ns is not None:
            return self.fixed_tolerance_ns
        period = self._period_ns((self.reference, "color")) or self.nominal_period_ns
        return period // 2 if period else 0

    def _period_ns(self, stream: Stream) -> int | None:
        spacings = self._periods[stream]
        return int(np.median(spacings)) if spacings else None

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
        stamp_ns += self.time_offsets_ns.get(camera, 0)
        stream = (camera, kind)
        is_reference = stream == (self.reference, "color")
        if self._last_emitted_ns is not None and stamp_ns <= self._last_emitted_ns - \
                (0 if is_reference else self.tolerance_ns):
            self.drops["stale_stamp"] += 1
            return []
        images = self._streams[stream]
        position = bisect.bisect_left(images, stamp_ns, key=lambda item: item[0])
        if position < len(images) and images[position][0] == stamp_ns:
            self.drops["duplicate"] += 1
            return []
        images.insert(position, (stamp_ns, pixels))
        previous = self._last_stamp.get(stream)
        if previous is not None and stamp_ns > previous:
            self._periods[stream].append(stamp_ns - previous)
        self._last_stamp[stream] = max(stamp_ns, previous or stamp_ns)
        if is_reference:
            self.references_seen += 1
            bisect.insort(self._pending, stamp_ns)
            while len(self._pending) > self.max_pending:
                self._drop_pending(self._pending[0])
        while len(images) > 2 * self.max_pending + 2:        # bounded memory: a stream no frame takes
            self.drops["unmatched_image"] += 1
            images.pop(0)
        return self._complete(final=False)

    def finish(self) -> list[AssembledFrame]:
        """At the end of a recording: the frames still waiting for a possibly nearer image."""
        frames = self._complete(final=True)
        for stamp in list(self._pending):
            self._drop_pending(stamp)
        return frames

    def _complete(self, final: bool) -> list[AssembledFrame]:
        frames = []
        for stamp in list(self._pending):
            if stamp not in self._pending:
                continue
            match = self._match(stamp, final)
            if match is not None:
                frames.append(self._emit(stamp, match))
        return frames

    def _match(self, reference_ns: int, final: bool) -> dict[Stream, tuple[int, np.ndarray]] | None:
        """Every stream's image for the frame at reference_ns, or None while one is missing or
        a nearer one may still come."""
        tolerance = self.tolerance_ns
        match = {}
        for stream, images in self._streams.items():
            nearest = self._nearest(images, reference_ns)
            if nearest is None or abs(images[nearest][0] - reference_ns) > tolerance:
                return None
            stamp = images[nearest][0]
            # An image before the reference, with none after it yet: one of a faster stream
            # may still land nearer.
            period = self._period_ns(stream)
            if not final and stamp < reference_ns and nearest == len(images) - 1 and period \
                    and 2 * (reference_ns - stamp) > period:
                return None
            match[stream] = images[nearest]
        return match

    @staticmethod
    def _nearest(images: list[tuple[int, np.ndarray]], stamp_ns: int) -> int | None:
        if not images:
            return None
        position = bisect.bisect_left(images, stamp_ns, key=lambda item: item[0])
        candidates = [i for i in (position - 1, position) if 0 <= i < len(images)]
        return min(candidates, key=lambda i: abs(images[i][0] - stamp_ns))

    def _drop_pending(self, reference_ns: int) -> None:
        self._pending.remove(reference_ns)
        tolerance = self.tolerance_ns
        missing = []
        for stream, images in self._streams.items():
            nearest = self._nearest(images, reference_ns)
            if nearest is None or abs(images[nearest][0] - reference_ns) > tolerance:
                missing.append(stream)
            if nearest is not None:
                self._offsets[stream].append(images[nearest][0] - reference_ns)
        self.drops["incomplete_frame"] += 1
        cameras = sorted({camera for camera, _ in missing})
        self.drops["missing_" + "_".join(cameras or ["none"])] += 1

    def _emit(self, reference_ns: int, match: dict[Stream, tuple[int, np.ndarray]]) -> AssembledFrame:
        # Frames come out in time order: older partial frames can no longer complete.
        for older in [s for s in self._pending if s < reference_ns]:
            self._drop_pending(older)
        self._pending.remove(reference_ns)
        for stream, (stamp, _) in match.items():
            self._offsets[stream].append(stamp - reference_ns)
            images = self._streams[stream]
            used = bisect.bisect_right(images, stamp, key=lambda item: item[0])
            if used > 1:                   # older images of this stream that no frame took
                self.drops["unmatched_image"] += used - 1
            del images[:used]
        self._last_emitted_ns = reference_ns
        self.frames_emitted += 1
        reference_angle = self.motor_angle_at(reference_ns)
        if not np.isfinite(reference_angle):
            self.warnings["no_motor_reading"] += 1

        def time_of(stream: Stream) -> ImageTime | None:
            stamp = match[stream][0]
            return None if stamp == reference_ns else ImageTime(stamp * 1e-9, self.motor_angle_at(stamp))

        images = {c: CameraImage(match[(c, "color")][1], match[(c, "depth")][1], time_of((c, "color")),
                                 time_of((c, "depth"))) for c in self.camera_names}
        return AssembledFrame(reference_ns, images, reference_angle)

    def diagnosis(self) -> str | None:
        """Why fewer than half the reference images became frames (None when at least half
        did): each stream's median stamp offset from the reference camera's colour, the
        tolerance, and what to set."""
        if self.references_seen == 0:
            silent = [f"{c} {k}" for (c, k), images in self._streams.items() if self._last_stamp.get((c, k)) is None]
            return (f"no image from the reference camera ({self.reference} colour) arrived, so no frame "
                    f"assembled" + (f"; no images at all from: {', '.join(silent)}" if silent else ""))
        if 2 * self.frames_emitted >= self.references_seen:
            return None
        tolerance = self.tolerance_ns
        period = self._period_ns((self.reference, "color")) or self.nominal_period_ns or 2 * tolerance
        parts, widest, clocks = [], 0, []
        for (camera, kind), offsets in self._offsets.items():
            if (camera, kind) == (self.reference, "color"):
                continue
            if self._last_stamp.get((camera, kind)) is None:
                parts.append(f"{camera} {kind}: no images")
                continue
            if not offsets:
                continue
            median = float(np.median(offsets))
            widest = max(widest, max(abs(o) for o in offsets))
            if period and abs(median) > period:
                clocks.append(f"{camera} {kind}")
            flag = "" if abs(median) <= tolerance else " (outside)"
            parts.append(f"{camera} {kind} {median * 1e-6:+.1f} ms{flag}")
        if clocks:
            advice = (f"{', '.join(clocks)} stamped more than a frame period off: another clock (device time "
                      f"against host time?); stamp every camera on one clock")
        elif widest > tolerance:
            advice = f"set sync_tolerance_s to at least {widest * 1e-9 * 1.1:.4f} s, or 0 for half the frame period"
        else:
            advice = "check that every camera publishes at the reference camera's rate"
        return (f"{self.frames_emitted} of {self.references_seen} {self.reference} colour images became frames; "
                f"median stamp offsets from them: {'; '.join(parts) or 'none measured'}; tolerance "
                f"+-{tolerance * 1e-6:.1f} ms: {advice}")
