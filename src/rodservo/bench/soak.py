"""`rodservo bench soak`: `bench loop` for 30 minutes — memory growth and cycle-time drift."""
from __future__ import annotations

from rodservo.bench import loop as _loop


def add_arguments(p):
    _loop.add_arguments(p, seconds=1800.0, interval=60.0)


run = _loop.run
