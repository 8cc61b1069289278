"""A node's health for /diagnostics, without ROS: input rates over a window, and a level.

OK; WARN when an expected input has been silent for `input_timeout_s` (since the node
started, if it never came), when inputs were dropped within the window, or for a problem
the node reports (waiting for its calibration); ERROR when a callback failed within the
window. Times are monotonic seconds, given by the caller (tests give their own)."""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

OK, WARN, ERROR = 0, 1, 2            # diagnostic_msgs/DiagnosticStatus levels
LEVEL_NAMES = {OK: "OK", WARN: "WARN", ERROR: "ERROR"}


@dataclass
class Health:
    level: int
    message: str
    values: dict[str, str]


class HealthMonitor:
    def __init__(self, started: float, input_timeout_s: float, window_s: float = 5.0):
        self.started = started
        self.input_timeout_s = float(input_timeout_s)
        self.window_s = float(window_s)
        self._arrivals: dict[str, deque] = {}        # topic -> arrival times within the window
        self._last: dict[str, float] = {}            # topic -> last arrival
        self.expected: set[str] = set()              # the topics whose silence is a warning
        self._drops: deque = deque()
        self._failures: deque = deque()

    def restart(self, now: float) -> None:
        """Silence counts from `now` (a lifecycle node activated: it took nothing while inactive)."""
        self.started = now
        self._last.clear()

    def expect(self, topic: str) -> None:
        self.expected.add(topic)
        self._arrivals.setdefault(topic, deque())

    def forget(self, topic: str) -> None:
        """A topic no longer subscribed (a live source that moved to other topics)."""
        self.expected.discard(topic)
        self._arrivals.pop(topic, None)
        self._last.pop(topic, None)

    def arrived(self, topic: str, now: float) -> None:
        self._arrivals.setdefault(topic, deque()).append(now)
        self._last[topic] = now

    def dropped(self, now: float) -> None:
        self._drops.append(now)

    def failed(self, now: float) -> None:
        self._failures.append(now)

    def _trim(self, times: deque, now: float) -> deque:
        while times and times[0] < now - self.window_s:
            times.popleft()
        return times

    def rate_hz(self, topic: str, now: float) -> float:
        """Arrivals per second over the last window (the node's age, while it is younger)."""
        span = min(self.window_s, max(now - self.started, 1e-9))
        return len(self._trim(self._arrivals.get(topic, deque()), now)) / span

    def silent(self, now: float) -> dict[str, float]:
        """Expected topics silent for input_timeout_s or more: topic -> seconds silent."""
        if self.input_timeout_s <= 0:
            return {}
        quiet = {topic: now - self._last.get(topic, self.started) for topic in sorted(self.expected)}
        return {topic: s for topic, s in quiet.items() if s >= self.input_timeout_s}

    def status(self, now: float, counts: dict | None = None, problems: list[str] = (),
               watch_silence: bool = True) -> Health:
        """watch_silence False: no silent-input warnings (an inactive node takes no input)."""
        values = {key: str(value) for key, value in sorted((counts or {}).items())}
        for topic in sorted(self._arrivals):
            values[f"rate_hz {topic}"] = f"{self.rate_hz(topic, now):.2f}"
        failures, drops = len(self._trim(self._failures, now)), len(self._trim(self._drops, now))
        silent = self.silent(now) if watch_silence else {}
        words = [f"no input on {topic} for {s:.0f} s" for topic, s in silent.items()] + list(problems)
        if drops:
            words.append(f"{drops} inputs dropped in the last {self.window_s:g} s")
        level = WARN if words else OK
        if failures:
            level = ERROR
            words.insert(0, f"{failures} callbacks failed in the last {self.window_s:g} s")
        values["level"] = LEVEL_NAMES[level]
        return Health(level, "; ".join(words) or "ok", values)
