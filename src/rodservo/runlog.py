"""Run records: one JSON line per cycle, appended and flushed as the run goes (the reader and the
record types: `rodservo.records`, below the loop's sinks, so a driver can replay a log).

A run log survives a crash of the process (each line is flushed to the OS before the next
cycle). Line types: ``header`` (config, versions), ``event`` (phase changes, faults, the
target, the stop), ``cycle`` (one `CycleRecord` per loop cycle) and ``summary`` (at exit).

`CycleRecord` is the one type of a cycle's record: the loop makes it, `RunLog.cycle` writes
it, `load_run` reads it back (tolerating truncated and unknown lines), and the status display,
`rodservo plot` and the viewer read its fields. Its JSON keys are the field names.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

from rodservo.errors import Fault, InputError
from rodservo.records import (  # noqa: F401 - the records and their reader, kept importable from here
    CycleRecord,
    RunData,
    load_run,
    to_plain,
)
from rodservo.sinks import CycleView, Sink


class RunLogError(Fault):
    """The run log cannot be written (disk full, read-only, removed): the run stops (exit 1)."""


class RunLog(Sink):
    """Append-only JSONL run record (a loop `Sink`).

    Each line goes to the OS with one `os.write` as it is written, whole: a crash of the process
    loses nothing already recorded. When a write fails (no space left, an I/O error) the file is
    cut back to the end of the last whole line, the log stops writing, and `RunLogError` (a
    fault: the loop stops the arms) says why in one line; later writes do nothing."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.error: str | None = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            self._good = os.fstat(self._fd).st_size
        except OSError as exc:
            raise InputError(f"run log {self.path}: cannot write ({_why(exc)})") from None

    @property
    def closed(self) -> bool:
        return self._fd is None

    def write(self, kind: str, **fields) -> None:
        if self._fd is None:
            return
        data = (json.dumps({"type": kind, **to_plain(fields)}, separators=(",", ":")) + "\n").encode("utf-8")
        try:
            view = memoryview(data)
            while view:
                n = os.write(self._fd, view)
                view = view[n:]
            self._good += len(data)
        except OSError as exc:
            self._fail(exc)

    def _fail(self, exc: OSError) -> None:
        self.error = f"run log {self.path}: {_why(exc)}"
        try:
            if self._fd is not None:  # (write() only runs with the file open)
                os.ftruncate(self._fd, self._good)  # no partial last line
        except OSError:
            pass
        self._close_fd()
        raise RunLogError(self.error, "runlog")

    def cycle(self, rec: CycleRecord) -> None:
        self.write("cycle", **rec.to_json())

    def event(self, name: str, **fields) -> None:
        self.write("event", name=name, wall=time.time(), **fields)

    # -- as the loop's sink
    def on_cycle(self, view: CycleView) -> None:
        self.cycle(view.record)

    def on_event(self, name: str, fields: dict) -> None:
        if name == "summary":
            self.write("summary", **fields)
        else:
            self.event(name, **fields)

    def _close_fd(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            try:
                os.close(fd)
            except OSError:
                pass

    def close(self) -> None:
        if self._fd is not None:
            try:
                os.fsync(self._fd)
            except OSError:
                pass
            self._close_fd()


def _why(exc: OSError) -> str:
    return (exc.strerror or exc.__class__.__name__).lower()
