"""`RerunSink`: the loop's viewer sink. The control thread only enqueues; a thread of its own logs.

``on_cycle(view)`` appends the view to a deque (a reference, no copy: the loop builds a new
`CycleView`, record and arrays every cycle and never changes them afterwards) — no lock, no
system call: the worker is not woken by the control thread (waking a thread makes the kernel
switch to it, ~50 µs on a loaded machine) but looks at the deque every `poll_s` by itself. When `max_pending` views are
waiting (the worker fell behind: a slow viewer, a loaded CPU) the new view is dropped and
counted, so the loop is never blocked and memory stays bounded; events are never dropped.
The worker runs at the lowest CPU priority (nice 19 for its thread), runs `CycleLogger`
(entity layout in `rodservo.viz.entities`) and gives the GIL back between log calls (``time.sleep(0)``), so the control thread waits at most one log call
for it. `close()` drains what is queued, notes any drops in the stream's event log, flushes
and closes the stream (the .rrd file gets its footer).
"""
from __future__ import annotations

import array
import collections
import os
import threading
import time

from rodservo.sinks import CycleView, Sink


def _lowest_priority() -> None:
    """Give this thread the lowest CPU priority (Linux: nice 19 for this thread only; raising
    one's own nice value needs no privilege), so on a busy machine the control thread — and
    everything else — runs before the viewer. Elsewhere a no-op."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
    except (AttributeError, OSError):
        pass


def _yield_gil() -> None:
    time.sleep(0)  # releases the GIL; a waiting control thread takes it first (CPython's forced switching)


class RerunSink(Sink):
    """Streams every cycle to a `ViewStream` (viewer and/or .rrd file), off the control thread."""

    def __init__(self, stream, *, max_pending: int = 90, poll_s: float = 0.02, **logger_options):
        from rodservo.viz.entities import CycleLogger

        self.stream = stream
        self.logger = CycleLogger(stream.rec, yield_gil=_yield_gil, **logger_options)
        self.max_pending = int(max_pending)
        self.dropped = 0
        self.enqueued = 0
        self.logged = 0
        self.errors = 0
        self.first_error = ""
        self.close_note: str | None = None  # the stream's note on closing (a viewer that went away)
        self.worker_s = array.array("d")  # the worker's wall time per cycle view [s]
        self.worker_cpu_s = array.array("d")  # ... and its CPU time (without waits for the GIL or the CPU)
        self.poll_s = float(poll_s)
        self._q: collections.deque = collections.deque()
        self._closing = False
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="rodservo-rerun", daemon=True)
        self._thread.start()

    # -- the control thread's side: return at once ----------------------------------------
    def on_cycle(self, view: CycleView) -> None:
        if self._closing:
            return
        if len(self._q) >= self.max_pending:
            self.dropped += 1
            return
        self._q.append(("cycle", view))
        self.enqueued += 1

    def on_event(self, name: str, fields: dict) -> None:
        if self._closing:
            return
        self._q.append(("event", name, dict(fields)))

    # -- the worker ------------------------------------------------------------------------
    def _run(self) -> None:
        _lowest_priority()
        while True:
            closing = self._closing  # read before draining: what was queued before close() is logged
            while self._q:
                item = self._q.popleft()
                try:
                    if item[0] == "cycle":
                        w0, c0 = time.perf_counter(), time.thread_time()
                        self.logger.cycle(item[1])
                        self.worker_s.append(time.perf_counter() - w0)
                        self.worker_cpu_s.append(time.thread_time() - c0)
                        self.logged += 1
                    else:
                        self.logger.event(item[1], item[2])
                except Exception as exc:  # noqa: BLE001 - the viewer must never take the run down
                    self.errors += 1
                    if not self.first_error:
                        self.first_error = f"{exc.__class__.__name__}: {exc}"
                _yield_gil()
            if closing:
                break
            time.sleep(self.poll_s)

    def close(self, timeout_s: float = 30.0, flush_timeout_s: float = 3.0) -> dict:
        """Drain, flush, close the stream; returns counts (enqueued, logged, dropped, errors). Never
        raises: the run's own way out must not be disturbed by the viewer."""
        if self._closed:
            return self.stats()
        self._closing = True
        self._thread.join(timeout_s)
        try:
            if not self._thread.is_alive():  # (stuck, e.g. a viewer that does not answer: leave the logger to it)
                if self.dropped:
                    self.logger.note(f"viewer: {self.dropped} cycle(s) not shown (the viewer thread fell behind; "
                                     f"the run log has them all)")
                if self.errors:
                    self.logger.note(f"viewer: {self.errors} cycle(s) could not be logged ({self.first_error})",
                                     "ERROR")
                self.logger.flush()
        except Exception as exc:  # noqa: BLE001
            self.errors += 1
            self.first_error = self.first_error or f"{exc.__class__.__name__}: {exc}"
        finally:
            self.close_note = self.stream.close(flush_timeout_s)
            self._closed = True
        return self.stats()

    def stats(self) -> dict:
        return {"enqueued": self.enqueued, "logged": self.logged, "dropped": self.dropped, "errors": self.errors,
                "first_error": self.first_error, "images": self.logger.images, "close_note": self.close_note,
                "worker_alive": self._thread.is_alive()}
