"""`RerunSink`: the loop's viewer sink. The control thread only enqueues; a process of its own logs.

``on_cycle(view)`` appends the view to a deque (a reference, no copy: the loop builds a new
`CycleView`, record and arrays every cycle and never changes them afterwards) — no lock, no
system call. When `max_pending` views are waiting (the viewer fell behind: a slow viewer, a
loaded CPU) the new view is dropped and counted, so the loop is never blocked and memory stays
bounded; events are never dropped. On a simulated clock (``lossless``: `rodservo run
--sim-time`, which runs faster than real time) it waits for room instead: nothing is dropped.

Rerun's logging and encoding (the `CycleLogger`: JPEG and PNG encoding, Rerun's serialisation)
run in the viewer process (`rodservo.viz.worker`, nice 19, a session of its own so that Ctrl-C
on the terminal does not cut its file short), kept with its sender thread on the background CPU
(`rodservo.cpus`: the loop's thread keeps off it). Here only that sender thread (nice 19) remains: it
looks at the deque every `poll_s` (it is never woken by the control thread: waking a thread
makes the kernel switch to it), keeps of each view what the logger reads (the record, the
targets; the camera image and the image pipeline's layers only at the image cadence, as the
logger's own `wants_image` would; the clutter the pipeline ignored as the boxes of its largest
pieces, `entities.clutter_boxes`, and its piece count every cycle) and writes it to the pipe: a pickle of a few kB, and
the
image's 0.9 MB straight from its array (`worker.write_message`; the write itself releases the
GIL). Measured: `rodservo bench loop --view-save` against the same run without it.

A viewer process that dies (or whose pipe breaks) never takes the run down: one line on
stderr (``rodservo: viewer: ...; the run goes on``), the views are dropped from then on, the run
log has every cycle. Its notes (the disk holding the .rrd is full) come out the same way.
`close()` drains what is queued, sends ``close`` and waits for the process to flush and close
the stream (the .rrd gets its footer), at most `close_timeout_s`; a process that does not end by
then (a --view-port peer that is not a Rerun viewer) is killed, and the run's own way out goes on.
"""
from __future__ import annotations

import array
import collections
import json
import os
import subprocess
import sys
import threading
import time
from typing import IO

from rodservo.cpus import pin_to_background
from rodservo.errors import InputError
from rodservo.sinks import CycleView, Sink


def _lowest_priority() -> None:
    """Give this thread the lowest CPU priority (Linux: nice 19 for this thread only; raising
    one's own nice value needs no privilege). Elsewhere a no-op."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
    except (AttributeError, OSError):
        pass


def _warn(text: str) -> None:
    try:
        print(f"rodservo: viewer: {text}", file=sys.stderr, flush=True)
    except (OSError, ValueError):
        pass


class RerunSink(Sink):
    """Streams every cycle to a viewer process writing an .rrd file and/or to a Rerun viewer."""

    def __init__(self, save=None, url: str | None = None, *, name: str = "run", max_pending: int = 90,
                 poll_s: float = 0.02, start_timeout_s: float = 30.0, close_timeout_s: float = 8.0,
                 flush_timeout_s: float = 3.0, lossless: bool = False, **logger_options):
        from rodservo.viz.entities import clutter_boxes
        from rodservo.viz.stream import private_log
        from rodservo.viz.worker import write_message

        self._clutter_boxes = clutter_boxes

        self._write = write_message
        self.max_pending = int(max_pending)
        self.lossless = bool(lossless)  # a simulated clock: wait for room instead of dropping (no real time to keep)
        self.poll_s = float(poll_s)
        self.close_timeout_s = float(close_timeout_s)
        hz = logger_options.get("image_hz", 10.0)  # the logger's image cadence, decided here (`_payload`)
        self.image_period = 1.0 / hz if hz and hz > 0 else None
        self._next_image_t = -float("inf")
        self.dropped = self.enqueued = self.sent = self.errors = 0
        self.first_error = ""
        self.close_note: str | None = None
        self.worker_s = array.array("d")  # the sender's wall time per cycle view [s] (this process)
        self.worker_cpu_s = array.array("d")  # ... and its CPU time
        self._q: collections.deque = collections.deque()
        self._closing = self._closed = False
        self._dead: str | None = None  # why the viewer process can take nothing more
        self._stats: dict = {}
        self.log_path, log_fd = private_log("rodservo-viewer-process.log")
        try:
            self.proc = subprocess.Popen([sys.executable, "-m", "rodservo.viz.worker"], stdin=subprocess.PIPE,
                                         stdout=subprocess.PIPE, stderr=log_fd, start_new_session=True)
        except OSError as exc:
            raise InputError(f"--view: cannot start the viewer process ({exc.strerror or exc.__class__.__name__})") \
                from None
        finally:
            os.close(log_fd)
        # on the background CPU (`rodservo.cpus`), before it starts Rerun's threads (they inherit it);
        # the loop keeps off that CPU while it runs
        self.background_cpu = pin_to_background(self.proc.pid)
        assert self.proc.stdin is not None and self.proc.stdout is not None  # both are pipes (PIPE above)
        self._stdin: IO[bytes] = self.proc.stdin
        self._stdout: IO[bytes] = self.proc.stdout
        self._fd = self._stdin.fileno()
        opts = {"save": None if save is None else str(save), "url": url, "name": name,
                "flush_timeout_s": float(flush_timeout_s), "logger": logger_options}
        try:
            write_message(self._fd, ("open", opts))
        except OSError:
            pass
        line = self._ready_line(start_timeout_s)
        if line != "ready":
            self._kill()
            why = line[6:] if line.startswith("error ") else (line or "no answer")
            raise InputError(f"--view: the viewer process could not open the stream ({why[:200]}; log "
                             f"{self.log_path})")
        self._reader = threading.Thread(target=self._read, name="rodservo-viewer-notes", daemon=True)
        self._reader.start()
        self._thread = threading.Thread(target=self._run, name="rodservo-rerun", daemon=True)
        self._thread.start()

    def _ready_line(self, timeout_s: float) -> str:
        import selectors

        with selectors.DefaultSelector() as sel:
            sel.register(self._stdout, selectors.EVENT_READ)
            if not sel.select(timeout=timeout_s):
                return ""
        return self._stdout.readline().decode(errors="replace").strip()

    # -- the control thread's side: return at once ----------------------------------------
    def on_cycle(self, view: CycleView) -> None:
        if self._closing or self._dead:
            if self._dead and not self._closing:
                self.dropped += 1
            return
        while self.lossless and len(self._q) >= self.max_pending and not self._dead:
            time.sleep(0.002)
        if len(self._q) >= self.max_pending:
            self.dropped += 1
            return
        self._q.append(("cycle", view))
        self.enqueued += 1

    def on_event(self, name: str, fields: dict) -> None:
        if self._closing or self._dead:
            return
        self._q.append(("event", name, dict(fields)))

    # -- the sender ------------------------------------------------------------------------
    def _payload(self, view: CycleView) -> dict[str, object]:
        """What the logger reads of a view (the image only at the image cadence)."""
        d: dict[str, object] = {"record": view.record, "target_c": view.target_c, "target_s": view.target_s,
             "saturation": view.saturation, "axis_names": list(view.axis_names), "policy": view.policy,
             "status": view.status}
        t = float(view.record.t)
        res = view.centerline
        if res is not None:
            d["clutter_pieces"] = int(getattr(res, "clutter_pieces", 0) or 0)
        if self.image_period is not None and t >= self._next_image_t - 1e-9 and \
                (view.frame is not None or view.centerline is not None):
            self._next_image_t = t + self.image_period
            d["has_frame"] = view.frame is not None
            d["image"] = getattr(view.frame, "image", None)
            if res is not None:
                # the clutter as boxes (`clutter_boxes`: a few hundred bytes), not its mask
                d.update(has_centerline=True, roi=res.roi, mask=res.mask, markers=res.markers,
                         clutter_boxes=self._clutter_boxes(getattr(res, "clutter", None), res.roi))
        return d

    def _send(self, item) -> None:
        if item[0] == "cycle":
            w0, c0 = time.perf_counter(), time.thread_time()
            self._write(self._fd, ("cycle", self._payload(item[1])))
            self.worker_s.append(time.perf_counter() - w0)
            self.worker_cpu_s.append(time.thread_time() - c0)
            self.sent += 1
        else:
            try:
                self._write(self._fd, item)
            except (TypeError, AttributeError, ValueError, __import__("pickle").PicklingError):
                self._write(self._fd, (item[0], item[1], {k: repr(v) for k, v in item[2].items()}))

    def _run(self) -> None:
        _lowest_priority()
        if self.background_cpu is not None:
            pin_to_background(threading.get_native_id())
        while True:
            closing = self._closing  # read before draining: what was queued before close() is sent
            while self._q and not self._dead:
                item = self._q.popleft()
                try:
                    self._send(item)
                except OSError as exc:  # the viewer process is gone: the run goes on without it
                    self._gone(f"the viewer process ended ({exc.strerror or exc.__class__.__name__})")
                except Exception as exc:  # noqa: BLE001 - the viewer must never take the run down
                    self.errors += 1
                    self.first_error = self.first_error or f"{exc.__class__.__name__}: {exc}"
                time.sleep(0)
            if closing or self._dead:
                break
            time.sleep(self.poll_s)
        if not self._dead:
            try:
                if self.dropped:
                    self._write(self._fd, ("note", f"viewer: {self.dropped} cycle(s) not shown (the viewer fell "
                                                   f"behind; the run log has them all)", "WARN"))
                self._write(self._fd, ("close", {}))
            except OSError as exc:
                self._gone(f"the viewer process ended ({exc.strerror or exc.__class__.__name__})")
        try:
            self._stdin.close()
        except OSError:
            pass

    def _gone(self, why: str) -> None:
        if self._dead is None:
            self._dead = why
            self._q.clear()
            if not self._closing:
                _warn(f"{why}; the run goes on without it (the run log has every cycle; log {self.log_path})")

    def _read(self) -> None:
        """The viewer process's lines: notes (one rodservo line each) and its final stats."""
        for raw in self._stdout:
            line = raw.decode(errors="replace").strip()
            if line.startswith("note "):
                _warn(line[5:])
            elif line.startswith("stats "):
                try:
                    self._stats = json.loads(line[6:])
                except ValueError:
                    pass
        if self.proc.poll() is None:
            try:
                self.proc.wait(0.5)
            except subprocess.TimeoutExpired:
                pass
        rc = self.proc.poll()
        if rc not in (None, 0) and not self._closing:
            self._gone(f"the viewer process ended (exit {rc})")

    def _kill(self) -> None:
        for stop in (self.proc.terminate, self.proc.kill):
            if self.proc.poll() is not None:
                return
            try:
                stop()
                self.proc.wait(1.0)
            except (OSError, subprocess.TimeoutExpired):
                pass

    def close(self, timeout_s: float | None = None, flush_timeout_s: float | None = None) -> dict:
        """Drain, let the viewer process flush and close the stream; returns counts (enqueued,
        logged, dropped, errors). Waits at most `timeout_s` (default `close_timeout_s`), then kills
        the process. Never raises: the run's own way out must not be disturbed by the viewer."""
        if self._closed:
            return self.stats()
        timeout = self.close_timeout_s if timeout_s is None else float(timeout_s)
        deadline = time.monotonic() + timeout
        self._closing = True
        try:
            self._thread.join(max(0.0, deadline - time.monotonic()))
            while self.proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.02)  # (short sleeps: a signal handler runs between them)
            if self.proc.poll() is None:
                self.close_note = f"the viewer did not close its stream within {timeout:g} s; stopped it"
                self._kill()
            self._reader.join(1.0)
            self.close_note = self.close_note or self._stats.get("close_note")
            if self._dead and not self.close_note:
                self.close_note = self._dead
        except Exception as exc:  # noqa: BLE001
            self.errors += 1
            self.first_error = self.first_error or f"{exc.__class__.__name__}: {exc}"
        finally:
            self._closed = True
        return self.stats()

    @property
    def logged(self) -> int:
        return int(self._stats.get("logged", 0))

    def stats(self) -> dict:
        return {"enqueued": self.enqueued, "logged": self.logged, "dropped": self.dropped,
                "errors": self.errors + int(self._stats.get("errors", 0)),
                "first_error": self.first_error or self._stats.get("first_error", ""),
                "images": int(self._stats.get("images", 0)), "close_note": self.close_note,
                "worker_alive": self._thread.is_alive() or self.proc.poll() is None}
