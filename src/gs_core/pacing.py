"""Replay pacing: real time at a rate, as fast as possible, or lockstep with a consumer.

Real time never waits for the consumer (what it cannot take it drops, as with a live
rig); lockstep waits for the consumer's acknowledgement of each frame, so an offline
evaluation is deterministic on a slow machine. Frames are acknowledged by their stamp:
an acknowledgement covers every frame up to it, so one frame lost on the way costs one
timeout, not a stall of every later frame.
"""
from __future__ import annotations

import threading
import time


# Stamps pass through float seconds on their way to a consumer and back (a 1.7e9 s stamp
# has a 240 ns float64 step), so an acknowledgement can be a little past the stamp it answers;
# a frame period (33 ms at 30 Hz) is far larger than that.
ACK_SLACK_NS = 1_000_000


class Pacer:
    def __init__(self, rate: float = 1.0, lockstep: bool = False, ack_timeout_s: float = 30.0,
                 clock=time.monotonic, sleep=time.sleep):
        if rate < 0:
            raise ValueError(f"rate must be >= 0 (0: as fast as possible), got {rate}")
        self.rate = rate
        self.lockstep = lockstep
        self.ack_timeout_s = ack_timeout_s
        self.ack_timeouts = 0
        self._clock, self._sleep = clock, sleep
        self._first_stamp: float | None = None
        self._start_wall = 0.0
        self._last_stamp: float | None = None
        self._period_s = 0.0          # the last gap between two stamps: a loop's next pass is due after it
        self._new_pass = False
        self._acked: int | None = None
        self._newest_sent: int | None = None
        self._ack_changed = threading.Condition()

    def wait_until_due(self, stamp_s: float) -> float:
        """Sleep until a message stamped `stamp_s` is due; returns how late it is (s)."""
        if self._first_stamp is None:
            self._first_stamp, self._start_wall = stamp_s, self._clock()
        elif self._new_pass:          # the sequence again: its first stamp is due a period after the last
            if self.rate > 0:
                self._start_wall += (self._last_stamp - self._first_stamp + self._period_s) / self.rate
            self._first_stamp, self._new_pass = stamp_s, False
        elif stamp_s > self._last_stamp:
            self._period_s = stamp_s - self._last_stamp
        self._last_stamp = stamp_s
        if self.rate == 0 or self.lockstep:
            return 0.0
        due = self._start_wall + (stamp_s - self._first_stamp) / self.rate
        delay = due - self._clock()
        if delay > 0:
            self._sleep(delay)
            return 0.0
        return -delay

    def next_pass(self) -> None:
        """A looped replay starts the sequence again: its stamps go back to the first, and
        its frames are paced from where the last pass ended (not replayed at once)."""
        if self._first_stamp is not None:
            self._new_pass = True
        with self._ack_changed:          # acknowledgements are by stamp, and the stamps start again
            self._acked, self._newest_sent = None, None

    def sending(self, stamp_ns: int) -> None:
        """The frame stamped `stamp_ns` is about to go out: from now on, acknowledgements up
        to it count. Callers that say this get acknowledgements of frames not yet sent
        (anyone on the domain can publish one) ignored, instead of releasing every frame."""
        with self._ack_changed:
            self._newest_sent = stamp_ns if self._newest_sent is None else max(self._newest_sent, stamp_ns)

    def acknowledge(self, stamp_ns: int) -> bool:
        """Record an acknowledgement; False if it was for a frame not yet sent (ignored)."""
        with self._ack_changed:
            if self._newest_sent is not None and stamp_ns > self._newest_sent + ACK_SLACK_NS:
                return False
            if self._acked is None or stamp_ns > self._acked:
                self._acked = stamp_ns
                self._ack_changed.notify_all()
            return True

    def wait_for_ack(self, stamp_ns: int, stop: threading.Event | None = None) -> bool:
        """In lockstep, block until the frame stamped `stamp_ns` (or a later one) is
        acknowledged; False on timeout or stop."""
        if not self.lockstep:
            return True
        deadline = self._clock() + self.ack_timeout_s
        with self._ack_changed:
            while self._acked is None or self._acked < stamp_ns:
                remaining = deadline - self._clock()
                if remaining <= 0 or (stop is not None and stop.is_set()):
                    self.ack_timeouts += 1
                    return False
                self._ack_changed.wait(min(remaining, 0.1))
        return True
