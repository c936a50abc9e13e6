"""A run log's records and their reader: `CycleRecord` (one loop cycle), `to_plain` (its JSON form),
`load_run` and `RunData` (a log read back, tolerating truncated and unknown lines).

Below the loop's sinks and the run log's writer (`rodservo.runlog.RunLog`, which re-exports these),
so that a driver can replay a recorded run (`rodservo.drivers.replay`) without reaching up to the loop.
Reads files; writes none.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rodservo.errors import InputError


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


def _array(v, ndim: int) -> np.ndarray | None:
    if v is None:
        return None
    try:
        a = np.asarray([np.nan if x is None else x for x in v] if ndim == 1 else v, dtype=float)
    except (TypeError, ValueError):
        return None
    return a if a.ndim == ndim else None


def _float(v) -> float:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else float("nan")


@dataclass
class CycleRecord:
    """One loop cycle: what was read, what the policy asked for, what was sent (base frames,
    m, rad, s, px). `hold` is the reason the cycle held (zero command), '' when it did not."""

    t: float  # cycle start, seconds since the loop started
    phase: str  # the policy's phase (record_target, explore, servo, converged, circle, collect, ...)
    note: str = ""
    r: np.ndarray | None = None  # measured poses, 3 per arm
    s: np.ndarray | None = None  # features (None: no valid centerline)
    c: np.ndarray | None = None  # centerline (N, 2) px
    cmd: np.ndarray | None = None  # the policy's command (zero while holding)
    sent: np.ndarray | None = None  # what the driver sent
    e: float = float("nan")  # ‖e‖ = ‖s* − s‖
    t3: float = float("nan")  # T3, mean per-point px
    cond: float = float("nan")  # cond(Ĵ)
    upd: bool = False  # a Jacobian update was applied this cycle
    hold: str = ""
    compute: float = float("nan")  # cycle compute time [s]
    stages: dict = field(default_factory=dict)  # stage → seconds
    rec_px: float = float("nan")  # the feature model's reconstruction error [px]
    sat_scale: float = 1.0  # saturation scale applied by the limiter (1 = untouched)
    ws: list = field(default_factory=list)  # axes zeroed at the workspace boundary
    dist: bool = False  # the gripper-distance limit acted
    frame_age: float = float("nan")  # cycle start − the frame's capture time [s]
    r_frame: np.ndarray | None = None  # the poses measured around the frame's capture time (what c goes with)
    segment: int = 0  # which of the policy's targets (a sequence of shapes: 0, 1, 2, ...)
    refused: str = ""  # the driver refused the limited command (reason); the run stops

    def to_json(self) -> dict:
        return {f.name: to_plain(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_json(cls, rec: dict) -> CycleRecord:
        """A record from its JSON form; missing or mistyped fields get their defaults."""
        raw = rec.get("stages")
        stages: dict = raw if isinstance(raw, dict) else {}
        return cls(
            t=float(rec["t"]), phase=str(rec.get("phase")), note=str(rec.get("note") or ""),
            r=_array(rec.get("r"), 1), s=_array(rec.get("s"), 1), c=_centerline(rec.get("c")),
            cmd=_array(rec.get("cmd"), 1), sent=_array(rec.get("sent"), 1),
            e=_float(rec.get("e")), t3=_float(rec.get("t3")), cond=_float(rec.get("cond")),
            upd=bool(rec.get("upd")), hold=str(rec.get("hold") or ""), compute=_float(rec.get("compute")),
            stages={str(k): _float(v) for k, v in stages.items()}, rec_px=_float(rec.get("rec_px")),
            sat_scale=_float(rec.get("sat_scale")) if rec.get("sat_scale") is not None else 1.0,
            ws=list(rec.get("ws") or []) if isinstance(rec.get("ws"), list) else [], dist=bool(rec.get("dist")),
            frame_age=_float(rec.get("frame_age")), refused=str(rec.get("refused") or ""),
            r_frame=_array(rec.get("r_frame"), 1),
            segment=int(rec.get("segment") or 0) if isinstance(rec.get("segment"), (int, float)) else 0)


def _centerline(c) -> np.ndarray | None:
    a = _array(c, 2)
    return a if a is not None and a.shape[1:] == (2,) and len(a) > 1 and np.all(np.isfinite(a)) else None


# --------------------------------------------------------------------------------------------
# reading


@dataclass
class RunData:
    """A run log read back: header, cycles, events, summary (any of them may be missing)."""

    path: Path
    header: dict | None
    cycles: list[CycleRecord]
    events: list[dict]
    summary: dict | None
    skipped_lines: int = 0
    notes: list[str] = field(default_factory=list)

    @property
    def config(self) -> dict:
        return (self.header or {}).get("config") or {}

    def saturation(self, q: int) -> np.ndarray:
        arms = (self.config.get("robot") or {}).get("arms") or []
        sat = [v for a in arms for v in (a.get("saturation") or [])]
        if len(sat) != q:
            from rodservo.config.schema import Config

            self.notes.append("saturation from the default config (not in the log's header)")
            sat = [v for a in Config().robot.arms for v in a.saturation]
            if len(sat) != q:
                sat = [1.0] * q
        return np.asarray(sat, dtype=float)

    def axis_names(self, q: int) -> list[str]:
        arms = (self.config.get("robot") or {}).get("arms") or []
        names = [f"{a.get('name', i)}.{ax}" for i, a in enumerate(arms) for ax in ("vx", "vy", "wz")]
        return names if len(names) == q else [f"axis {i}" for i in range(q)]

    @property
    def target(self) -> np.ndarray | None:
        """The target centerline of the (first) target event."""
        for ev in self.events:
            if ev.get("name") == "target" and ev.get("c") is not None:
                return _centerline(ev["c"])
        return None

    def phases(self) -> list[tuple[float, str]]:
        """[(t_start, phase)] from the cycles' phase changes (and, in a sequence of shapes, the
        shape's number: 'servo 2')."""
        out: list[tuple[float, str]] = []
        sequence = any(c.segment for c in self.cycles)
        for c in self.cycles:
            name = f"{c.phase} {c.segment + 1}" if sequence and c.phase in ("servo", "converged") else c.phase
            if not out or out[-1][1] != name:
                out.append((c.t, name))
        return out

    @property
    def targets(self) -> list[np.ndarray]:
        """Every target centerline of the run, in order (a sequence has several)."""
        return [c for c in (_centerline(ev.get("c")) for ev in self.events if ev.get("name") == "target")
                if c is not None]

    def hold_spans(self) -> list[tuple[float, float]]:
        spans: list[tuple[float, float]] = []
        start: float | None = None
        last = 0.0
        for c in self.cycles:
            if c.hold:
                start = c.t if start is None else start
                last = c.t
            elif start is not None:
                spans.append((start, c.t))
                start = None
        if start is not None:  # (last is then a held cycle's time)
            spans.append((start, last))
        return spans

    def stop_mark(self) -> tuple[float, str] | None:
        """(t, text) of the end of a run that did not converge; None for a converged run."""
        outcome = (self.summary or {}).get("outcome")
        reason = (self.summary or {}).get("reason")
        t = None
        for ev in reversed(self.events):
            if ev.get("name") == "stop":
                outcome = outcome or ev.get("outcome")
                reason = reason or ev.get("reason")
                t = ev.get("t") if isinstance(ev.get("t"), (int, float)) else None
                break
        if outcome == "converged":
            return None
        t = self.cycles[-1].t if t is None else float(t)
        return t, f"{outcome or 'log ends'}: {reason or 'no stop record'}"[:80]

    @property
    def outcome(self) -> str:
        if self.summary:
            return f"{self.summary.get('outcome')}: {self.summary.get('reason')}"
        for ev in reversed(self.events):
            if ev.get("name") == "stop":
                return f"{ev.get('outcome')}: {ev.get('reason')}"
        return "ended without a summary (crash or still running)"


def _resolve(path: str | os.PathLike) -> Path:
    """The run log file of `path` (the file or its folder); a FIFO or device is refused, since
    opening one would block until a writer comes."""
    p = Path(path)
    if p.is_dir():
        cand = p / "run.jsonl"
        if cand.exists() and not cand.is_file():
            raise InputError(f"{cand}: a pipe or device, not a run log file")
        if not cand.is_file():
            raise InputError(f"{p}: a folder without run.jsonl; give the run log file")
        return cand
    if p.exists() and not p.is_file():
        raise InputError(f"{p}: a pipe or device, not a run log file")
    if not p.is_file():
        raise InputError(f"{p}: run log not found")
    return p


def load_run(path: str | os.PathLike) -> RunData:
    """Parse a run log (the file or its folder), tolerating a truncated last line (a crash
    mid-write) and unknown records. A missing file or one that is not a run log is an
    `InputError` (one line)."""
    p = _resolve(path)
    header: dict | None = None
    summary: dict | None = None
    cycles: list[CycleRecord] = []
    events: list[dict] = []
    bad = 0
    notes: list[str] = []
    try:
        with open(p, encoding="utf-8", errors="replace") as f:
            for line in f:
                if not line.strip():
                    continue
                try:
                    rec = json.loads(line)
                except (json.JSONDecodeError, RecursionError):  # RecursionError: nested too deep to parse
                    bad += 1
                    continue
                if not isinstance(rec, dict):
                    bad += 1
                    continue
                kind = rec.get("type")
                if kind == "header" and header is None:
                    header = _sane_header(rec, notes)
                elif kind == "cycle" and isinstance(rec.get("t"), (int, float)) and math.isfinite(rec["t"]):
                    cycles.append(CycleRecord.from_json(rec))
                elif kind == "event":
                    events.append(_sane_event(rec))
                elif kind == "summary":
                    summary = _sane_flat(rec)
    except OSError as exc:
        raise InputError(f"{p}: cannot read the run log ({exc.strerror or exc.__class__.__name__})") from None
    if header is None and not cycles:
        raise InputError(f"{p}: not a run log (no header or cycle records; expected the JSONL of 'rodservo run')")
    if not cycles:
        raise InputError(f"{p}: run log without cycle records (the run ended before its first cycle)")
    return RunData(p, header, cycles, events, summary, bad, notes)


# A run log is a file anyone can edit or damage: what the readers (plot, view, the status) take
# from its header, events and summary is put back into the shape the writer gives it. A part of
# the wrong type is replaced by its default (or dropped), with a note; nesting deeper than the
# config's own is cut, so no reader recurses without bound.

_MAX_DEPTH = 6  # the config's deepest value: robot.arms[i].workspace_min[k] is 4 levels down


def _shaped_like(value, default, depth: int = 0):
    """`value` in the shape of `default` (a config mapping): sections stay mappings, lists stay
    lists (of mappings where the default's are), scalars stay scalars; None where it does not fit."""
    if depth > _MAX_DEPTH:
        return None
    if isinstance(default, dict):
        if not isinstance(value, dict):
            return None
        out = {}
        for k, v in value.items():
            if k in default:
                fit = _shaped_like(v, default[k], depth + 1)
                out[k] = fit if fit is not None or v is None else default[k]
            else:
                kept = _shallow(v, depth + 1)
                if kept is not None:
                    out[k] = kept
        return out
    if isinstance(default, list):
        if not isinstance(value, list):
            return None
        if default and isinstance(default[0], dict):
            return [x for x in (_shaped_like(v, default[0], depth + 1) for v in value) if x is not None]
        return _shallow(value, depth)
    if isinstance(default, bool):
        return value if isinstance(value, bool) else None
    if isinstance(default, (int, float)):
        return value if isinstance(value, (int, float)) and not isinstance(value, bool) else None
    if isinstance(default, str):
        return value if isinstance(value, str) else None
    return _shallow(value, depth)


def _shallow(value, depth: int):
    """A scalar, or a list / mapping of them nested no deeper than _MAX_DEPTH; None otherwise."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if depth > _MAX_DEPTH:
        return None
    if isinstance(value, list):
        items = [_shallow(v, depth + 1) for v in value]
        return None if any(k is None and v is not None for k, v in zip(items, value, strict=False)) else items
    if isinstance(value, dict):
        kept = {str(k): _shallow(v, depth + 1) for k, v in value.items()}
        return None if any(kept[str(k)] is None and v is not None for k, v in value.items()) else kept
    return None


def _sane_header(rec: dict, notes: list) -> dict:
    from rodservo.config import to_mapping
    from rodservo.config.schema import Config

    out = _sane_flat(rec)
    config = rec.get("config")
    if config is not None:
        fit = _shaped_like(config, to_mapping(Config()))
        if fit is None:
            notes.append("the header's config is not a mapping: defaults used")
            fit = {}
        elif fit != config:
            notes.append("parts of the header's config are malformed: defaults used for them")
        out["config"] = fit
    argv = rec.get("argv")
    out["argv"] = [a for a in argv if isinstance(a, str)] if isinstance(argv, list) else []
    return out


def _sane_flat(rec: dict) -> dict:
    """A record's fields, each kept only when shallow (scalars, short nestings)."""
    return {str(k): v for k, v in ((k, _shallow(v, 1)) for k, v in rec.items()) if v is not None or rec[k] is None}


def _sane_event(rec: dict) -> dict:
    out = _sane_flat(rec)
    if out.get("name") == "target":  # readers take arrays from it
        out["c"] = _centerline(out.get("c"))
        s = _array(out.get("s"), 1)
        out["s"] = s if s is not None and np.all(np.isfinite(s)) else None
        if out["c"] is not None:
            out["c"] = out["c"].tolist()
        if out["s"] is not None:
            out["s"] = out["s"].tolist()
    return out
