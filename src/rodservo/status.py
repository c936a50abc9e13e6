"""Live status display, refreshed off the control thread.

The `StatusBoard` is one of the loop's sinks: each cycle it keeps the newest `CycleView`'s
record and the loop's own figures (a cheap assignment under a lock); `LiveStatus` renders it
with `rich` in its own thread at a few Hz, and `PlainStatus` prints one log line a second
instead (``--no-status``). Neither can slow or stall the loop.
"""
from __future__ import annotations

import sys
import threading
from typing import TypeGuard

import numpy as np

from rodservo.sinks import CycleView, Sink


class StatusBoard(Sink):
    """The newest cycle for the display: a flat snapshot of the record and the loop's figures.
    Before the first cycle it shows the start-up steps (`starting`): loading the models,
    connecting the arms, opening the camera, so the screen is never blank."""

    def __init__(self, notes: list[str] | None = None, clock=None):
        import time

        self._lock = threading.Lock()
        self._snap: dict = {}
        self.notes = list(notes or [])  # shown on every refresh (e.g. safety overrides in force)
        self._now = clock or time.monotonic
        self._steps: list[list] = []  # [what, started, finished or None]

    def starting(self, what: str) -> None:
        """A start-up step begins (the one before it is done); shown until the first cycle."""
        now = self._now()
        with self._lock:
            if self._steps and self._steps[-1][2] is None:
                self._steps[-1][2] = now
            self._steps.append([what, now, None])

    def steps(self) -> list[tuple[str, float, bool]]:
        """(step, seconds it took or has taken so far, done) for every start-up step."""
        now = self._now()
        with self._lock:
            return [(w, (end if end is not None else now) - t0, end is not None) for w, t0, end in self._steps]

    def on_cycle(self, view: CycleView) -> None:
        rec = view.record
        snap = {"t": rec.t, "phase": rec.phase, "note": rec.note, "stages": rec.stages, "e_norm": rec.e,
                "t3": rec.t3, "cond": rec.cond, "rec_px": rec.rec_px,
                "command": None if rec.sent is None else rec.sent.tolist(),
                "saturation": None if view.saturation is None else view.saturation.tolist(),
                "axis_names": view.axis_names, **view.status}
        if self.notes:
            snap["flags"] = list(snap.get("flags", [])) + self.notes
        self.publish(snap)

    def on_event(self, name: str, fields: dict) -> None:
        if name == "summary":  # the run's end: its outcome replaces the phase
            snap = self.snapshot()
            snap.update({"phase": fields.get("outcome"), "note": fields.get("reason"), "ended": True})
            self.publish(snap)

    def publish(self, snap: dict) -> None:
        with self._lock:
            self._snap = snap

    def snapshot(self) -> dict:
        with self._lock:
            snap = dict(self._snap)
        if not snap.get("cycles") and self._steps:
            snap["startup"] = self.steps()
        return snap


def _finite(x: object) -> TypeGuard[float]:
    """`x` is a finite number (an int or a float, not a bool)."""
    return isinstance(x, (int, float)) and not isinstance(x, bool) and bool(np.isfinite(x))


def _fmt_ms(x) -> str:
    return "-" if x is None or not _finite(x) else f"{1000 * x:.2f}"


def _fmt(x, spec: str, unit: str = "") -> str:
    """`x` formatted, or '-' (as the summary shows) when it is missing or not finite."""
    return "-" if x is None or not _finite(x) else f"{x:{spec}}{unit}"


GOOD_OUTCOMES = ("converged", "completed")
BAD_OUTCOMES = ("fault", "interrupted", "usage", "stopped")
STAGES_WIDTH = 64  # characters of one stages row: the table stays within 100 columns


def _stage_rows(stages: dict) -> list[str]:
    """The stage times, `name 1.23 ms` each, packed into rows of at most STAGES_WIDTH characters."""
    rows, row = [], ""
    for k, v in stages.items():
        item = f"{k} {_fmt_ms(v)} ms"
        if row and len(row) + 3 + len(item) > STAGES_WIDTH:
            rows.append(row)
            row = ""
        row = f"{row} · {item}" if row else item
    return rows + ([row] if row else [])


def _flag_style(flag: str) -> str:
    if flag.startswith(("REFUSED", "OUT OF TRAINING DATA")):
        return "bold red"
    if flag.startswith("HOLD"):
        return "bold yellow"
    if flag.startswith("CAP RAISED"):
        return "magenta"
    return "yellow"


def render_table(snap: dict):
    """The status table (rich): problems in colour — a fault or stop in red, holds and limits in
    yellow, overruns, a loop rate below its target and saturated command axes marked; '-' for
    figures not known yet; before the first cycle, the start-up steps."""
    from rich.table import Table
    from rich.text import Text

    t = Table(title="rodservo", show_header=False, expand=False, min_width=60)
    t.add_column("key", style="bold cyan", no_wrap=True)
    t.add_column("value", overflow="fold")
    if not snap.get("cycles") and not snap.get("ended"):
        t.add_row("phase", Text("starting", style="bold"))
        for what, secs, done in snap.get("startup", []):
            t.add_row("", Text(f"{'✓' if done else '…'} {what}  {secs:.1f} s", style="green" if done else "bold"))
        return t
    phase = str(snap.get("phase"))
    flags = list(snap.get("flags") or [])
    style = ("bold red" if phase in BAD_OUTCOMES else "bold green" if phase in GOOD_OUTCOMES
             else "bold yellow" if any(f.startswith("HOLD") for f in flags) else "")
    t.add_row("phase", Text(f"{phase}  {snap.get('note') or ''}", style=style))
    t.add_row("time", f"{_fmt(snap.get('t'), '.1f', ' s')}   cycles {snap.get('cycles', 0)}")
    rate, target = snap.get("rate_hz"), snap.get("target_hz") or 0
    slow = _finite(rate) and target and rate < 0.95 * target and snap.get("cycles", 0) > target
    t.add_row("loop rate", Text(f"{_fmt(rate, '.1f', ' Hz')} (target {target:.0f} "
                                f"Hz)" + ("  BELOW TARGET" if slow else ""),
                                style="bold red" if slow else ""))
    overruns = snap.get("overruns", 0) or 0
    cc = Text(f"p50 {_fmt_ms(snap.get('p50'))} ms  p99 {_fmt_ms(snap.get('p99'))} ms  max {_fmt_ms(snap.get('max'))} "
              f"ms  ")
    cc.append(f"overruns {overruns}", style="bold yellow" if overruns else "")
    t.add_row("cycle compute", cc)
    for i, row in enumerate(_stage_rows(snap.get("stages") or {})):
        t.add_row("stages" if i == 0 else "", row)
    t.add_row("feature error ‖e‖", _fmt(snap.get("e_norm"), ".3f"))
    t.add_row("shape error T3", f"{_fmt(snap.get('t3'), '.2f', ' px')} (mean per point)")
    t.add_row("feature reconstruction", f"{_fmt(snap.get('rec_px'), '.2f', ' px')} (mean per point)")
    t.add_row("Jacobian cond", f"{_fmt(snap.get('cond'), '.3g')}   updates {snap.get('updates', 0)}")
    cmd, sat = snap.get("command"), snap.get("saturation")
    names = snap.get("axis_names", [])
    if cmd is not None and sat is not None:
        for name, c, s in zip(names, cmd, sat, strict=False):
            frac = min(1.0, abs(c) / s) if s else 0.0
            bar = "█" * int(round(frac * 20))
            saturated = frac >= 0.999
            line = Text(f"{c:+.4f} / {s:.3f}  ")
            line.append(f"{bar:<20}", style="bold yellow" if saturated else "green")
            if saturated:
                line.append("  SATURATED", style="bold yellow")
            t.add_row(f"  {name}", line)
    t.add_row("driver", str(snap.get("driver", "")))
    for i, flag in enumerate(flags):
        t.add_row("flags" if i == 0 else "", Text(flag, style=_flag_style(flag)))
    return t


class _StatusThread:
    """A daemon thread that renders the board every `period` seconds until `stop()`."""

    def __init__(self, board: StatusBoard, period: float):
        self.board, self.period = board, period
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="status", daemon=True)

    def _run(self):  # pragma: no cover - interface
        raise NotImplementedError

    def start(self):
        self._thread.start()
        return self

    def stop(self):
        """Stop rendering; safe before `start()` and more than once."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)


class LiveStatus(_StatusThread):
    """rich.Live display in a background thread."""

    def __init__(self, board: StatusBoard, hz: float = 8.0):
        super().__init__(board, 1.0 / hz)

    def _run(self):
        from rich.live import Live

        with Live(render_table({}), refresh_per_second=1 / self.period, transient=False) as live:
            while not self._stop.wait(self.period):
                live.update(render_table(self.board.snapshot()))
            live.update(render_table(self.board.snapshot()))


class PlainStatus(_StatusThread):
    """One plain log line a second (for --no-status, CI, and pipes)."""

    def __init__(self, board: StatusBoard, period: float = 1.0, stream=None):
        super().__init__(board, period)
        self.stream = stream or sys.stderr

    def _line(self, s: dict) -> str:
        return (f"[{s.get('t', 0):7.2f}s] {s.get('phase', '?'):<13} T3 {_fmt(s.get('t3'), '7.2f')} px  "
                f"|e| {_fmt(s.get('e_norm'), '8.3f')}  cycle p99 {_fmt_ms(s.get('p99'))} ms  "
                f"overruns {s.get('overruns', 0)}")

    def _run(self):
        shown = 0  # start-up steps already printed
        while not self._stop.wait(self.period):
            s = self.board.snapshot()
            steps = [st for st in self.board.steps() if st[2]]  # every finished one, also once the cycles run
            for what, secs, _ in steps[shown:]:
                print(f"[start] {what}: {secs:.1f} s", file=self.stream, flush=True)
            shown = max(shown, len(steps))
            if s.get("cycles"):
                print(self._line(s), file=self.stream, flush=True)


class NullStatus:
    def start(self):
        return self

    def stop(self):
        pass
