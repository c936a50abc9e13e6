"""Clocks for the fixed-rate loop.

The loop and every time-dependent device take a clock so that tests and benchmarks can run
in simulated time (`SimClock`) and real runs use the monotonic clock (`RealClock`).
"""
from __future__ import annotations

import threading
import time


class Clock:
    """Monotonic seconds, and a way to wait until an absolute time."""

    def now(self) -> float:  # pragma: no cover - interface
        raise NotImplementedError

    def sleep_until(self, t: float) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def sleep(self, dt: float) -> None:
        self.sleep_until(self.now() + max(0.0, dt))

    @property
    def simulated(self) -> bool:
        return False


class RealClock(Clock):
    """`time.monotonic`; `sleep_until` sleeps most of the way, then spins the last ~0.5 ms."""

    spin_s = 0.0005

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t: float) -> None:
        while True:
            remaining = t - time.monotonic()
            if remaining <= 0:
                return
            if remaining > self.spin_s:
                time.sleep(remaining - self.spin_s)
            # spin for the last fraction of a millisecond


class SimClock(Clock):
    """Simulated time: `sleep_until` jumps the clock forward at once (thread-safe)."""

    def __init__(self, start: float = 0.0):
        self._t = float(start)
        self._lock = threading.Lock()

    def now(self) -> float:
        with self._lock:
            return self._t

    def advance(self, dt: float) -> None:
        with self._lock:
            self._t += max(0.0, float(dt))

    def sleep_until(self, t: float) -> None:
        with self._lock:
            if t > self._t:
                self._t = float(t)

    @property
    def simulated(self) -> bool:
        return True
