"""Tracking a stream that does not wait: what the tracker node runs between intake and output.

Frames are offered as they arrive (the intake thread) and taken by the tracking thread:
- the newest frame not yet tracked is tracked live, from the last live pose and the motor's
  turn since, whatever the gap; the older frames it jumped over are kept as skipped;
- when no newer frame waits (the turn has ended, or tracking outpaces the rig), the skipped
  frames are tracked afterwards, each from its nearest tracked neighbour
  (FrameTracker.track_afterwards), so the trajectory ends with a pose for every frame. The
  next is the skipped frame whose pose would be the fewest afterwards-trackings away from a
  live one (then the nearest, then the oldest): a gap is filled from both of its ends
  toward the middle, so an error compounds over half the gap, not all of it.
The live pose of a frame is published at once; a frame tracked afterwards only goes to the
mapper. `waiting_limit` bounds the frames held in memory: beyond it the oldest skipped frame
is given up (counted as not_kept), never the newest.
"""
from __future__ import annotations

import bisect
import threading
import time
from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np

from .frames import RigFrameData
from .gaussian_map import GaussianMap
from .pipeline import Anchor, FrameTracker, Tracked

LIVE, AFTERWARDS = "live", "afterwards"


@dataclass
class Job:
    frame: RigFrameData
    payload: Any                 # what the caller keeps with the frame (the message)
    arrived: float               # time.monotonic() at the offer
    mode: str                    # LIVE or AFTERWARDS


class LiveTracker:
    def __init__(self, frontend: FrameTracker, waiting_limit: int = 1000):
        self.frontend = frontend
        self.waiting_limit = max(1, waiting_limit)
        self.counts: Counter[str] = Counter()
        self.anchors: dict[int, Anchor] = {}
        self._depth: dict[int, int] = {}            # per anchor: trackings afterwards from a live frame
        self.latencies_s: list[float] = []          # arrival to live pose, per live frame
        self._fresh: dict[int, Job] = {}            # newer than every tracked frame
        self._skipped: dict[int, Job] = {}
        self._newest_live: int | None = None
        self._received: set[int] = set()
        self._ready = threading.Condition()

    def offer(self, frame: RigFrameData, payload: Any = None, now: float | None = None) -> str | None:
        """Keep a frame for tracking; a reason string where it is refused (a duplicate)."""
        with self._ready:
            if frame.index in self._received:
                return "duplicate"
            self._received.add(frame.index)
            self.counts["received"] += 1
            job = Job(frame, payload, time.monotonic() if now is None else now, LIVE)
            if self._newest_live is not None and frame.index < self._newest_live:
                self._skipped[frame.index] = job          # arrived late: only afterwards
            else:
                self._fresh[frame.index] = job
            self._bound()
            self._ready.notify()
        return None

    def _bound(self) -> None:
        while len(self._fresh) + len(self._skipped) > self.waiting_limit:
            pool = self._skipped or {i: j for i, j in self._fresh.items() if i != max(self._fresh)}
            oldest = min(pool)
            self._skipped.pop(oldest, None) or self._fresh.pop(oldest, None)
            self.counts["not_kept"] += 1

    def take(self, timeout: float | None = None, afterwards: bool = True) -> Job | None:
        """The next job: the newest fresh frame (the older fresh ones become skipped), else,
        with `afterwards`, the skipped one nearest a tracked frame; None after `timeout`
        without either."""
        with self._ready:
            if not self._ready.wait_for(lambda: self._fresh or (afterwards and self._skipped), timeout):
                return None
            if self._fresh:
                newest = max(self._fresh)
                job = self._fresh.pop(newest)
                self._skipped.update(self._fresh)
                self._fresh.clear()
                return job
            job = self._skipped.pop(self._nearest_skipped())
            job.mode = AFTERWARDS
            return job

    def _nearest_skipped(self) -> int:
        if not self.anchors:
            return min(self._skipped)
        tracked = sorted(self.anchors)

        def cost(index: int) -> tuple[int, int, int]:
            anchor = self._anchor_for(index, tracked)
            return self._depth[anchor] + 1, abs(index - anchor), index
        return min(self._skipped, key=cost)

    def _anchor_for(self, index: int, tracked: list[int]) -> int:
        """The tracked frame to track `index` from: the nearest, the shallowest among equals."""
        at = bisect.bisect_left(tracked, index)
        sides = [tracked[j] for j in (at - 1, at) if 0 <= j < len(tracked)]
        return min(sides, key=lambda i: (abs(index - i), self._depth[i], i))

    def put_back(self, job: Job) -> None:
        """A job taken but not tracked (the node was paused meanwhile) waits again."""
        with self._ready:
            (self._fresh if job.mode == LIVE else self._skipped)[job.frame.index] = job
            self._ready.notify()

    @property
    def pending(self) -> int:
        with self._ready:
            return len(self._fresh) + len(self._skipped)

    def track(self, job: Job, gmap: GaussianMap, T_world_rig0: np.ndarray | None = None,
              now: float | None = None) -> Tracked:
        frame = job.frame
        depth = 0
        if job.mode == LIVE or not self.anchors:
            tracked = self.frontend.track(frame, gmap, T_world_rig0)
            with self._ready:
                self._newest_live = frame.index
            self.counts["tracked_live"] += 1
            self.latencies_s.append((time.monotonic() if now is None else now) - job.arrived)
        else:
            anchor, later = self._neighbours(frame.index)
            tracked = self.frontend.track_afterwards(frame, gmap, anchor, later)
            self.counts["tracked_afterwards"] += 1
            depth = self._depth[anchor.index] + 1
        if tracked.from_encoder:
            self.counts["encoder_poses"] += 1
        self.anchors[frame.index] = Anchor(frame.index, tracked.T_world_rig, frame.motor_angle, frame.timestamp)
        self._depth[frame.index] = depth
        return tracked

    def _neighbours(self, index: int) -> tuple[Anchor, Anchor | None]:
        """The tracked frame to track from (_anchor_for), and the nearest on its other side (if any)."""
        tracked = sorted(self.anchors)
        chosen = self._anchor_for(index, tracked)
        other_side = [i for i in tracked if (i > index) != (chosen > index)]
        other = (max(other_side) if chosen > index else min(other_side)) if other_side else None
        return self.anchors[chosen], self.anchors[other] if other is not None else None

    def start_station(self, frontend: FrameTracker) -> int:
        """The rig stands at a survey's next station: track from `frontend` (started over
        there), with no anchor at the last station's frames, which moved with the base. The
        frames of that station still waiting are given up (counted as not_kept; the tracker
        waits for them first); their number is returned."""
        with self._ready:
            given_up = len(self._fresh) + len(self._skipped)
            self._fresh.clear()
            self._skipped.clear()
            self.counts["not_kept"] += given_up
            self.frontend = frontend
            self.anchors, self._depth, self._newest_live = {}, {}, None
        return given_up

    def correct(self, poses: dict[int, np.ndarray]) -> None:
        """A loop closure's poses for the anchors (the frames it names; others keep theirs)."""
        for index, T in poses.items():
            if index in self.anchors:
                self.anchors[index].T_world_rig = np.asarray(T, dtype=np.float64)

    def latency_median_s(self) -> float:
        return float(np.median(self.latencies_s)) if self.latencies_s else float("nan")
