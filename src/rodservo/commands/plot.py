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

from pathlib import Path

import numpy as np

from rodservo.controller.control.servo import shape_error_px
from rodservo.errors import InputError
from rodservo.runlog import RunData, load_run

MAX_TRANSITIONS = 100  # transitional centerlines a figure can show apart


def add_arguments(p):
    from rodservo.commands.common import input_path, integer, output_folder

    p.add_argument("runlog", metavar="RUNLOG", type=input_path, help="a run log (run.jsonl) or the run's folder")
    p.add_argument("--out", metavar="DIR", type=output_folder, help="folder for the PNG files (default: RUNLOG's "
                                                                    "folder/plots)")
    p.add_argument("--transitions", type=integer(0, MAX_TRANSITIONS), default=6,
                   help="transitional centerlines drawn between the initial and the final one (default 6)")


def pick_progress(run: RunData, n_trans: int) -> tuple[list[np.ndarray], list[float], list[str]]:
    """Initial, `n_trans` transitional and the final centerline: of the servo phase when there is one."""
    with_c = [(rec, rec.c) for rec in run.cycles if rec.c is not None]
    if not with_c:
        return [], [], []
    servo = [(rec, c) for rec, c in with_c if rec.phase in ("servo", "converged")]
    pool = servo if len(servo) >= 2 else with_c
    idx = np.unique(np.round(np.linspace(0, len(pool) - 1, n_trans + 2)).astype(int))
    chosen = [pool[i] for i in idx]
    return [c for _, c in chosen], [rec.t for rec, _ in chosen], [rec.phase for rec, _ in chosen]


def _drawable(text: str) -> str:
    """Text a figure can draw: a file name undecodable in the locale (its bytes kept as surrogates)
    is decoded as UTF-8, whatever is left over replaced."""
    return text.encode("utf-8", "surrogateescape").decode("utf-8", "replace")


def make_figures(run: RunData, out: Path, n_trans: int = 6) -> list[Path]:
    from rodservo import plots

    cyc = run.cycles
    t = np.array([c.t for c in cyc])
    q = next((len(c.sent) for c in cyc if c.sent is not None), 6)
    sent = np.array([c.sent if c.sent is not None and c.sent.shape == (q,) else np.full(q, np.nan) for c in cyc])
    t3 = np.array([c.t3 for c in cyc])
    target = run.target
    t3_derived = None
    if target is not None:
        t3_derived = np.full(len(cyc), np.nan)
        for i, rec in enumerate(cyc):
            if rec.c is not None and rec.c.shape == target.shape and not np.isfinite(t3[i]):
                t3_derived[i] = shape_error_px(rec.c, target)
        if not np.isfinite(t3_derived).any():
            t3_derived = None
    phases = run.phases()
    conv = (run.config.get("convergence") or {}).get("t3_px")
    est = (run.summary or {}).get("estimator") or (run.config.get("estimator") or {}).get("kind", "")
    title_tail = _drawable(f"{run.path.parent.name}/{run.path.name} — estimator {est} — {run.outcome}")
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
    e = np.array([c.e for c in cyc])
    cond = np.array([c.cond for c in cyc])
    upd_t = t[np.array([c.upd for c in cyc], dtype=bool)]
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
    holds = sum(1 for c in data.cycles if c.hold)
    print(f"{data.path}: {len(data.cycles)} cycles, {data.phases()[-1][1]} at the end, {data.outcome}"
          + (f", {holds} hold cycles" if holds else "")
          + (f", {data.skipped_lines} unreadable line(s) skipped" if data.skipped_lines else ""))
    for note in dict.fromkeys(data.notes):
        print(f"note: {note}")
    for f in files:
        print(f"wrote {f}")
    return 0
