"""What the loop hands out each cycle, and the sinks that take it (run log, status, viewer).

After each cycle's write step the loop builds one `CycleView` — the cycle's `CycleRecord`
(what the run log stores) plus what is too big or too transient to log (the camera frame,
the image pipeline's result with its markers, ROI and mask, the target) — and gives it to
every `Sink`. Sinks run on the control thread: ``on_cycle`` must return at once (a cheap
copy or an enqueue; a sink that renders or writes files does it in a thread of its own and
drops views when it falls behind, never blocking the loop).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from rodservo.controller.perception.centerline import CenterlineResult
    from rodservo.drivers.base import Frame
    from rodservo.records import CycleRecord


@dataclass
class CycleView:
    """One cycle as the loop saw it (see module docstring)."""

    record: CycleRecord
    frame: Frame | None = None  # the camera frame of this cycle (its image may be None: truth, no render)
    centerline: CenterlineResult | None = None  # the image pipeline's result (None: truth or no frame)
    target_c: np.ndarray | None = None  # the target centerline (N, 2) px, once known
    target_s: np.ndarray | None = None  # the target features
    saturation: np.ndarray | None = None  # per command axis
    axis_names: list[str] = field(default_factory=list)
    policy: str = ""  # the policy's name (servo, circle, collect, ...)
    status: dict = field(default_factory=dict)  # the loop's own figures: cycles, rate, p50/p99, overruns, flags


class Sink:
    """Takes each cycle's view and the run's events; every method must return at once."""

    def on_cycle(self, view: CycleView) -> None:
        pass

    def on_event(self, name: str, fields: dict) -> None:
        pass

    def close(self) -> dict | None:
        """At the end of the run; a sink may return its own counts (`RerunSink`: enqueued, logged, dropped)."""
        return None
