"""`rodservo plot RUNLOG`: PNG figures of a run log (headless, matplotlib Agg).

Figures written to ``--out`` (default: a ``plots`` folder next to the run log):

* ``t3_commands.png``: T3 and each sent command axis over time with its saturation band
  (the paper's Fig. 10 / 18);
* ``centerline_progress.png``: the initial, several transitional and the final centerline
  against the target, image coordinates with v down (Fig. 9 / 17);
* ``error_condition.png``: ‖e‖ and cond(Ĵ) over time, log scale.

Phase boundaries are shaded and marked. Partial logs (a run that ended in a fault, a
truncated last line from a crash) plot what is there; cycles without a centerline (hold)
leave gaps. A missing file or one that is not a run log is an `InputError` (exit 2).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rodservo.errors import InputError


def add_arguments(p):
    p.add_argument("runlog", metavar="RUNLOG", help="a run log (run.jsonl) or the run's folder")
    p.add_argument("--out", metavar="DIR", help="folder for the PNG files (default: RUNLOG's folder/plots)")
    p.add_argument("--transitions", type=int, default=6,
                   help="transitional centerlines drawn between the initial and the final one (default 6)")


@dataclass
class RunData:
    path: Path
    header: dict | None
    cycles: list[dict]
    events: list[dict]
    summary: dict | None
    skipped_lines: int = 0
    notes: list[str] = field(default_factory=list)

    # -- derived ------------------------------------------------------------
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
        for ev in self.events:
            if ev.get("name") == "target" and ev.get("c") is not None:
                try:
                    c = np.asarray(ev["c"], dtype=float)
                except (TypeError, ValueError):
                    return None
                return c if c.ndim == 2 and c.shape[1] == 2 else None
        return None

    def phases(self) -> list[tuple[float, str]]:
        """[(t_start, phase)] from the cycles' phase changes."""
        out = []
        for c in self.cycles:
            ph = c.get("phase")
            if not out or out[-1][1] != ph:
                out.append((float(c["t"]), str(ph)))
        return out

    def hold_spans(self) -> list[tuple[float, float]]:
        spans, start, last = [], None, None
        for c in self.cycles:
            if c.get("hold"):
                start = float(c["t"]) if start is None else start
                last = float(c["t"])
            elif start is not None:
                spans.append((start, float(c["t"])))
                start = None
        if start is not None:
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
        t = float(self.cycles[-1]["t"]) if t is None else float(t)
        return t, f"{outcome or 'log ends'}: {reason or 'no stop record'}"[:80]

    @property
    def outcome(self) -> str:
        if self.summary:
            return f"{self.summary.get('outcome')}: {self.summary.get('reason')}"
        for ev in reversed(self.events):
            if ev.get("name") == "stop":
                return f"{ev.get('outcome')}: {ev.get('reason')}"
        return "ended without a summary (crash or still running)"


def _resolve(path: str) -> Path:
    p = Path(path)
    if p.is_dir():
        cand = p / "run.jsonl"
        if not cand.is_file():
            raise InputError(f"{p}: a folder without run.jsonl; give the run log file")
        return cand
    if not p.is_file():
        raise InputError(f"{p}: run log not found")
    return p


def load_run(path: str) -> RunData:
    """Parse a run log, tolerating a truncated last line and unknown records."""
    p = _resolve(path)
    header, summary, cycles, events, bad = None, None, [], [], 0
    try:
        with open(p, encoding="utf-8", errors="replace") as f:
            for line in f:
                if not line.strip():
                    continue
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    bad += 1
                    continue
                if not isinstance(rec, dict):
                    bad += 1
                    continue
                kind = rec.get("type")
                if kind == "header" and header is None:
                    header = rec
                elif kind == "cycle" and isinstance(rec.get("t"), (int, float)):
                    cycles.append(rec)
                elif kind == "event":
                    events.append(rec)
                elif kind == "summary":
                    summary = rec
    except OSError as exc:
        raise InputError(f"{p}: cannot read the run log ({exc.strerror or exc.__class__.__name__})") from None
    if header is None and not cycles:
        raise InputError(f"{p}: not a run log (no header or cycle records; expected the JSONL of 'rodservo run')")
    if not cycles:
        raise InputError(f"{p}: run log without cycle records (the run ended before its first cycle)")
    return RunData(p, header, cycles, events, summary, bad)


def _vec(rec: dict, key: str, q: int) -> np.ndarray:
    v = rec.get(key)
    try:
        a = np.asarray([np.nan if x is None else x for x in v], dtype=float) if v is not None else None
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape != (q,):
        return np.full(q, np.nan)
    return a


def _num(rec: dict, key: str) -> float:
    v = rec.get(key)
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else float("nan")


def _centerline(rec: dict) -> np.ndarray | None:
    c = rec.get("c")
    if c is None:
        return None
    try:
        a = np.asarray(c, dtype=float)
    except (TypeError, ValueError):
        return None
    return a if a.ndim == 2 and a.shape[1] == 2 and len(a) > 1 and np.all(np.isfinite(a)) else None


def pick_progress(run: RunData, n_trans: int) -> tuple[list[np.ndarray], list[float], list[str]]:
    """Initial, `n_trans` transitional and the final centerline: of the servo phase when there is one."""
    with_c = [(rec, _centerline(rec)) for rec in run.cycles]
    with_c = [(rec, c) for rec, c in with_c if c is not None]
    if not with_c:
        return [], [], []
    servo = [(rec, c) for rec, c in with_c if rec.get("phase") in ("servo", "converged")]
    pool = servo if len(servo) >= 2 else with_c
    idx = np.unique(np.round(np.linspace(0, len(pool) - 1, n_trans + 2)).astype(int))
    chosen = [pool[i] for i in idx]
    return ([c for _, c in chosen], [float(rec["t"]) for rec, _ in chosen],
            [str(rec.get("phase")) for rec, _ in chosen])


def make_figures(run: RunData, out: Path, n_trans: int = 6) -> list[Path]:
    from rodservo import plots

    cyc = run.cycles
    t = np.array([float(c["t"]) for c in cyc])
    q = None
    for c in cyc:
        if isinstance(c.get("sent"), list):
            q = len(c["sent"])
            break
    q = q or 6
    sent = np.array([_vec(c, "sent", q) for c in cyc])
    t3 = np.array([_num(c, "t3") for c in cyc])
    target = run.target
    t3_derived = None
    if target is not None:
        t3_derived = np.full(len(cyc), np.nan)
        for i, rec in enumerate(cyc):
            c = _centerline(rec)
            if c is not None and c.shape == target.shape and not np.isfinite(t3[i]):
                t3_derived[i] = float(np.mean(np.linalg.norm(c - target, axis=1)))
        if not np.isfinite(t3_derived).any():
            t3_derived = None
    phases = run.phases()
    conv = (run.config.get("convergence") or {}).get("t3_px")
    est = (run.summary or {}).get("estimator") or (run.config.get("estimator") or {}).get("kind", "")
    title_tail = f"{run.path.parent.name}/{run.path.name} — estimator {est} — {run.outcome}"
    if run.skipped_lines:
        title_tail += f" ({run.skipped_lines} unreadable line(s) skipped)"
    out.mkdir(parents=True, exist_ok=True)
    files = [plots.plot_t3_and_commands(out / "t3_commands.png", t, t3, sent, run.saturation(q), run.axis_names(q),
                                        phases=phases, t3_threshold=conv, t3_derived=t3_derived,
                                        title="T3 and the sent command (Fig. 10/18)\n" + title_tail,
                                        holds=run.hold_spans(), stop=run.stop_mark())]
    cs, ts, labels = pick_progress(run, n_trans)
    if cs:
        cam = run.config.get("camera") or {}
        size = (cam.get("width"), cam.get("height")) if cam.get("width") else None
        files.append(plots.plot_centerline_progress(out / "centerline_progress.png", cs, ts, target=target,
                                                    image_size=size, labels=labels,
                                                    title="centerline progress (Fig. 9/17)"
                                                    + ("" if target is not None else " — no target in the log")
                                                    + "\n" + title_tail))
    else:
        run.notes.append("no cycle has a centerline: centerline_progress.png not written")
    e = np.array([_num(c, "e") for c in cyc])
    cond = np.array([_num(c, "cond") for c in cyc])
    upd_t = t[np.array([bool(c.get("upd")) for c in cyc], dtype=bool)]
    files.append(plots.plot_error_and_condition(out / "error_condition.png", t, e, cond, phases=phases,
                                                updates_t=upd_t,
                                                title="‖e‖ and cond(Ĵ) (log y where the range exceeds 10×)\n"
                                                + title_tail,
                                                holds=run.hold_spans(), stop=run.stop_mark()))
    return files


def run(args) -> int:
    if args.transitions < 0:
        raise InputError(f"--transitions: {args.transitions} is not allowed; expected 0 or more")
    data = load_run(args.runlog)
    out = Path(args.out) if args.out else data.path.parent / "plots"
    try:
        files = make_figures(data, out, args.transitions)
    except OSError as exc:
        raise InputError(f"--out {out}: cannot write the figures ({exc.strerror or exc.__class__.__name__})") \
            from None
    holds = sum(1 for c in data.cycles if c.get("hold"))
    print(f"{data.path}: {len(data.cycles)} cycles, {data.phases()[-1][1]} at the end, {data.outcome}"
          + (f", {holds} hold cycles" if holds else "")
          + (f", {data.skipped_lines} unreadable line(s) skipped" if data.skipped_lines else ""))
    for note in dict.fromkeys(data.notes):
        print(f"note: {note}")
    for f in files:
        print(f"wrote {f}")
    return 0
