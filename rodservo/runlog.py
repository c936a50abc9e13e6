"""Run records: one JSON line per cycle, appended and flushed as the run goes.

A run log survives a crash of the process (each line is flushed to the OS before the next
cycle). Line types: ``header`` (config, versions), ``event`` (phase changes, faults, the
target), ``cycle`` (one per loop cycle) and ``summary`` (written at exit).
"""
from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import numpy as np


def to_plain(v, digits: int | None = 6):
    """numpy / tuples → JSON types; non-finite floats → null; floats rounded to `digits` (None: kept)."""
    if isinstance(v, np.ndarray):
        return to_plain(v.tolist(), digits)
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (np.floating, float)):
        f = float(v)
        if not math.isfinite(f):
            return None
        return f if digits is None else round(f, digits)
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, dict):
        return {str(k): to_plain(x, digits) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [to_plain(x, digits) for x in v]
    return v


class RunLog:
    """Append-only JSONL run record."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "a", encoding="utf-8", buffering=1)

    def write(self, kind: str, **fields) -> None:
        if self._f.closed:
            return
        rec = {"type": kind, **to_plain(fields)}
        self._f.write(json.dumps(rec, separators=(",", ":")) + "\n")
        self._f.flush()

    def event(self, name: str, **fields) -> None:
        self.write("event", name=name, wall=time.time(), **fields)

    def close(self) -> None:
        if not self._f.closed:
            self._f.flush()
            try:
                os.fsync(self._f.fileno())
            except OSError:
                pass
            self._f.close()


def read_runlog(path: str | os.PathLike) -> list[dict]:
    """All records of a run log; a truncated last line (crash mid-write) is ignored."""
    out = []
    with open(path, encoding="utf-8") as f:
        for line in f:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return out
