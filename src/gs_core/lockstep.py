"""The tracker's side of lockstep: frame k+1 is tracked only once the map update for frame k
has arrived, so that a replay over DDS gives what `rigsplat run` gives.

The gate is the protocol alone: times (monotonic seconds) and stamps (ns) come in as
arguments, what to do comes out. It holds frames in arrival order and releases one at a
time; the node tracks what it releases, publishes, resends and asks for snapshots.
"""
from __future__ import annotations

from collections import deque
from typing import Callable, Generic, TypeVar

Frame = TypeVar("Frame")


class LockstepGate(Generic[Frame]):
    """Frames wait here while

    - the map update of the last tracked frame (`awaiting`, its stamp) has not arrived, or
    - fewer than `min_consumers` subscribers have matched the tracked-frame publisher (a
      reliable volatile message sent before they match is lost to them), until
      `timeout_s` after `started`, when the gate gives up waiting for them
      (`on_give_up(matched)` is told once).

    A frame is released by `offer` (nothing to wait for), `update` (the awaited update, or
    the snapshot asked for after a timeout) or `release` (the consumers matched since).
    `overdue` says when to resend the awaited frame and ask for a snapshot: every
    `timeout_s` without its update.
    """

    def __init__(self, timeout_s: float, min_consumers: int, started: float,
                 on_give_up: Callable[[int], None] | None = None):
        self.timeout_s = float(timeout_s)
        self.min_consumers = int(min_consumers)
        self.started = started
        self.on_give_up = on_give_up
        self.pending: deque[Frame] = deque()
        self.awaiting: int | None = None           # the stamp of the frame whose update is awaited
        self._awaiting_since = 0.0
        self._snapshot_releases: int | None = None  # the awaited stamp a requested snapshot releases
        self._consumers_ok = False

    def consumers_ready(self, matched: int, now: float) -> bool:
        """Whether frames may go out, given `matched` subscribers at time `now`."""
        if self._consumers_ok:
            return True
        if matched >= self.min_consumers:
            self._consumers_ok = True
        elif now - self.started > self.timeout_s:
            self._consumers_ok = True
            if self.on_give_up is not None:
                self.on_give_up(matched)
        return self._consumers_ok

    def offer(self, frame: Frame, matched: int, now: float) -> Frame | None:
        """A frame arrives: the frame to track now (this one, or an older one held before
        it), or None while the gate waits."""
        self.pending.append(frame)
        return self.release(matched, now)

    def release(self, matched: int, now: float) -> Frame | None:
        """The oldest held frame, if nothing is awaited and the consumers are ready; else None."""
        if self.awaiting is None and self.pending and self.consumers_ready(matched, now):
            return self.pending.popleft()
        return None

    def tracked(self, stamp: int, now: float) -> None:
        """The frame stamped `stamp` went out at `now`: its map update is awaited."""
        self.awaiting = stamp
        self._awaiting_since = now

    def update(self, stamp: int, full: bool) -> Frame | None:
        """A map update stamped `stamp` arrived (`full`: a snapshot). The awaited frame's own
        update, or the snapshot asked for after its timeout (the whole map as the mapper
        has it: nothing more will come for that frame), ends the wait and releases the next
        held frame (returned, or None if none is held). Other updates (loop closures, other
        replicas' snapshots, a resumed mapper's catch-up) carry the mapper's clock and say
        nothing about the awaited frame."""
        if self.awaiting is None:
            return None
        answered = full and self._snapshot_releases == self.awaiting
        if not (answered or stamp == self.awaiting):
            return None
        self.awaiting = None
        return self.pending.popleft() if self.pending else None

    def overdue(self, now: float) -> bool:
        """True once the awaited update is `timeout_s` late (and every `timeout_s` after):
        the caller resends the frame and asks for a snapshot, whose arrival ends the wait."""
        if self.awaiting is None or now - self._awaiting_since < self.timeout_s:
            return False
        self._snapshot_releases = self.awaiting
        self._awaiting_since = now
        return True
