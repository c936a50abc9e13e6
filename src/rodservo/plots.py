"""Figures of runs and experiments: pure matplotlib (Agg backend) on arrays, no file parsing.

Every function takes plain arrays, draws one figure, writes it to `path` (PNG) and returns
the path. The command modules (`rodservo.commands.plot`, `rodservo.commands.experiment`)
turn run logs and experiment results into these arrays.

* `plot_t3_and_commands`: T3 and each command axis over time with its saturation band
  (paper Fig. 10 / 18).
* `plot_centerline_progress`: initial, transitional and final centerlines against the
  target, in image coordinates with v pointing down (paper Fig. 9 / 17).
* `plot_error_and_condition`: ‖e‖ and cond(Ĵ) over time, log scale.
* `plot_jacobian_validation`: T1 and T2 (eq. 23) per estimator along the circle (Fig. 8 / 16).
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # headless; must precede pyplot
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.transforms  # noqa: E402,F401
import numpy as np  # noqa: E402

PHASE_COLORS = {
    "connect": "#dddddd", "record_target": "#f3e6c8", "explore": "#d9e8f5", "servo": "#ffffff",
    "converged": "#d8f0d8", "stopped": "#f5d5d5",
}
ESTIMATOR_COLORS = {"r1": "tab:blue", "sr1": "tab:orange", "dfp": "tab:green", "bfgs": "tab:red",
                    "j0": "tab:gray", "true": "black"}


def _save(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def mark_phases(ax, phases: Sequence[tuple[float, str]], t_end: float | None = None, label: bool = True) -> None:
    """Shade each phase's stretch and draw a line at each boundary; `phases` is [(t_start, name)]."""
    if not phases:
        return
    ends = [t for t, _ in phases[1:]] + [t_end if t_end is not None else phases[-1][0]]
    trans = matplotlib.transforms.blended_transform_factory(ax.transData, ax.transAxes)
    for (t0, name), t1 in zip(phases, ends, strict=False):
        color = PHASE_COLORS.get(name, "#eeeeee")
        if t1 > t0:
            ax.axvspan(t0, t1, color=color, alpha=0.5, lw=0, zorder=0)
        ax.axvline(t0, color="0.5", lw=0.8, ls=":", zorder=1)
        if label:
            ax.text(t0, 1.01, name, transform=trans, rotation=25, va="bottom", ha="left", fontsize=7,
                    color="0.3")


def mark_holds_and_stop(ax, holds=(), stop=None, label: bool = True) -> None:
    """Hatch the hold stretches [(t0, t1)] and draw the end of a run that did not converge."""
    for i, (t0, t1) in enumerate(holds):
        ax.axvspan(t0, max(t1, t0 + 1e-3), facecolor="none", edgecolor="tab:red", hatch="///", lw=0, alpha=0.6,
                   zorder=1, label="hold (no valid observation)" if (label and i == 0) else None)
    if stop is not None:
        t, text = stop
        ax.axvline(t, color="tab:red", lw=1.5, zorder=3)
        if label:
            ax.text(t, ax.get_ylim()[0], " " + text, rotation=90, va="bottom", ha="right", fontsize=7,
                    color="tab:red", clip_on=True)


def _finite_or_nan(x) -> np.ndarray:
    a = np.array([np.nan if v is None else v for v in x], dtype=float) if not isinstance(x, np.ndarray) \
        else np.asarray(x, dtype=float)
    return a


def plot_t3_and_commands(path, t, t3, sent, saturation, axis_names, phases=(), t3_threshold=None,
                         t3_derived=None, title="", holds=(), stop=None) -> Path:
    """T3 over time (top) and each sent command axis with its ±saturation band (paper Fig. 10)."""
    t = np.asarray(t, dtype=float)
    t3 = _finite_or_nan(t3)
    sent = np.asarray(sent, dtype=float).reshape(len(t), -1) if len(t) else np.zeros((0, len(axis_names)))
    sat = np.asarray(saturation, dtype=float)
    q = sent.shape[1]
    n_arms = max(1, q // 3)
    fig, axes = plt.subplots(1 + n_arms, 1, figsize=(10, 2.6 + 2.2 * n_arms), sharex=True,
                             gridspec_kw={"height_ratios": [1.3] + [1] * n_arms})
    axes = np.atleast_1d(axes)
    ax = axes[0]
    if t3_derived is not None:
        td = _finite_or_nan(t3_derived)
        ax.plot(t, td, color="0.6", lw=1.0, ls="--", label="T3 from c vs target (outside servo)")
    ax.plot(t, t3, color="k", lw=1.4, label="T3 (logged)")
    if t3_threshold is not None:
        ax.axhline(t3_threshold, color="tab:green", lw=0.8, ls="--", label=f"threshold {t3_threshold:g} px")
    ax.set_ylabel("T3 [px]\n(mean per point)")
    finite = np.concatenate([t3[np.isfinite(t3)], _finite_or_nan(t3_derived)[np.isfinite(_finite_or_nan(
        t3_derived))] if t3_derived is not None else np.zeros(0)])
    if finite.size and finite.max() > 0 and finite.max() / max(finite[finite > 0].min(), 1e-9) > 50:
        ax.set_yscale("log")
        ax.set_ylim(bottom=max(finite[finite > 0].min(), 1e-2 * (t3_threshold or 1.0)))
    ax.grid(alpha=0.3)
    t_end = float(t[-1]) if len(t) else None
    mark_phases(ax, phases, t_end)
    mark_holds_and_stop(ax, holds, stop)
    ax.legend(loc="lower left", fontsize=8)
    styles = ["-", "-", "-"]
    colors = ["tab:blue", "tab:orange", "tab:green"]
    for a in range(n_arms):
        ax = axes[1 + a]
        for j in range(3):
            i = 3 * a + j
            if i >= q:
                break
            # rotation axes are in rad/s, ten times the linear ones by default: normalise per axis
            ax.plot(t, sent[:, i] / sat[i], color=colors[j], ls=styles[j], lw=1.1,
                    label=f"{axis_names[i] if i < len(axis_names) else i} (sat {sat[i]:g})")
        ax.axhspan(-1, 1, color="tab:green", alpha=0.06, lw=0)
        ax.axhline(1, color="tab:red", lw=0.8, ls="--")
        ax.axhline(-1, color="tab:red", lw=0.8, ls="--")
        ax.set_ylim(-1.25, 1.25)
        ax.set_ylabel("sent / saturation")
        ax.legend(loc="upper right", fontsize=7, ncol=3)
        ax.grid(alpha=0.3)
        mark_phases(ax, phases, t_end, label=False)
        mark_holds_and_stop(ax, holds, stop, label=False)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(title or "T3 and the velocity command (paper Fig. 10/18)", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_centerline_progress(path, centerlines: Sequence[np.ndarray], times: Sequence[float], target=None,
                             image_size=None, title="", labels: Sequence[str] | None = None) -> Path:
    """Initial (first), transitional and final (last) centerlines against the target (paper Fig. 9).

    Image coordinates: u to the right, v pointing down.
    """
    fig, ax = plt.subplots(figsize=(8, 6))
    n = len(centerlines)
    cmap = plt.get_cmap("viridis")
    style: dict[str, Any]
    for i, (c, tt) in enumerate(zip(centerlines, times, strict=False)):
        c = np.asarray(c, dtype=float)
        if i == 0:
            style = dict(color="tab:blue", lw=2.0, label=f"initial (t = {tt:.1f} s)")
        elif i == n - 1:
            style = dict(color="tab:red", lw=2.0, ls=(0, (4, 2)), zorder=5, label=f"final (t = {tt:.1f} s)")
        else:
            style = dict(color=cmap(0.2 + 0.6 * i / max(1, n - 1)), lw=1.0, ls="--", alpha=0.85,
                         label=f"t = {tt:.1f} s" + (f" ({labels[i]})" if labels else ""))
        ax.plot(c[:, 0], c[:, 1], **style)
        ax.plot(c[0, 0], c[0, 1], "o", color=style["color"], ms=3)
    if target is not None:
        tc = np.asarray(target, dtype=float)
        ax.plot(tc[:, 0], tc[:, 1], color="k", lw=3.0, zorder=4, label="target c̄*")
        ax.plot(tc[0, 0], tc[0, 1], "o", color="k", ms=4)
    allc = [np.asarray(c, dtype=float) for c in centerlines] + ([np.asarray(target, dtype=float)]
                                                                 if target is not None else [])
    if allc:
        pts = np.concatenate(allc)
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        pad = 0.08 * max(float(np.max(hi - lo)), 1.0)
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(hi[1] + pad, lo[1] - pad)  # v down
    elif image_size is not None:
        ax.set_xlim(0, image_size[0])
        ax.set_ylim(image_size[1], 0)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("u [px]")
    ax.set_ylabel("v [px] (down)")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=7)
    ax.set_title(title or "centerline progress (paper Fig. 9/17); dot = first point", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_error_and_condition(path, t, e_norm, cond, phases=(), updates_t=None, title="", holds=(),
                             stop=None) -> Path:
    """‖e‖ (feature error) and the condition number of Ĵ over time, log scales."""
    t = np.asarray(t, dtype=float)
    e = _finite_or_nan(e_norm)
    k = _finite_or_nan(cond)
    fig, axes = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True)
    t_end = float(t[-1]) if len(t) else None
    for ax, y, name, color in ((axes[0], e, "‖e‖ = ‖s* − s‖", "tab:blue"),
                               (axes[1], k, "cond(Ĵ)", "tab:purple")):
        ok = np.isfinite(y) & (y > 0)
        ax.plot(t, np.where(ok, y, np.nan), color=color, lw=1.3)
        if ok.any() and y[ok].max() / y[ok].min() > 10:
            ax.set_yscale("log")
        elif ok.any():
            ax.set_ylabel(name + " (linear)")
        else:
            ax.text(0.5, 0.5, "no data (not logged outside the servo phase)", transform=ax.transAxes,
                    ha="center", va="center", color="0.4")
        if not ax.get_ylabel():
            ax.set_ylabel(name)
        ax.grid(alpha=0.3, which="both")
        mark_phases(ax, phases, t_end, label=ax is axes[0])
        mark_holds_and_stop(ax, holds, stop, label=ax is axes[0])
    if updates_t is not None and len(updates_t):
        for tu in updates_t:
            axes[1].axvline(tu, color="tab:purple", alpha=0.08, lw=0.6)
    axes[1].set_xlabel("t [s]")
    fig.suptitle(title or "feature error and Jacobian condition number", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_jacobian_validation(path, series: dict, title="", circle_start: float | None = None) -> Path:
    """T1, re-anchored T1, T2 (and ‖Ĵ − J‖/‖J‖ when given) per estimator over time (paper Fig. 8).

    `series[name]` holds arrays 't', 't1', 't1w', 't2' and optionally 'jt', 'jerr' (times and
    relative errors against the simulator's finite-difference Jacobian).
    """
    has_j = any(len(s.get("jerr", [])) for s in series.values())
    rows = [("t1", "T1 = ‖s_k − ŝ_k‖\n(no reset)"), ("t1w", "T1, ŝ re-anchored\nevery window"),
            ("t2", "T2 = ‖Δs_k − Ĵ Δr_k‖")]
    if has_j:
        rows.append(("jerr", "‖Ĵ − J_true‖_F / ‖J_true‖_F"))
    fig, axes = plt.subplots(len(rows), 1, figsize=(10, 2.4 * len(rows) + 0.6), sharex=True)
    for ax, (key, label) in zip(axes, rows, strict=False):
        for name, s in series.items():
            y = np.asarray(s.get(key, []), dtype=float)
            if not y.size:
                continue
            tt = np.asarray(s["jt"] if key == "jerr" else s["t"], dtype=float)
            ls = ":" if name in ("j0", "true") else "-"
            ax.plot(tt, y, lw=1.0, ls=ls, color=ESTIMATOR_COLORS.get(name), label=name)
        ax.set_yscale("log")
        ax.set_ylabel(label, fontsize=8)
        ax.grid(alpha=0.3, which="both")
        if circle_start is not None:
            ax.axvline(circle_start, color="0.4", lw=0.8, ls="--")
    axes[0].legend(loc="upper left", fontsize=7, ncol=6)
    axes[-1].set_xlabel("t [s] (simulated)")
    fig.suptitle(title or "Jacobian validation along the circle (paper Fig. 8/16)", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_circle_setup(path, t, poses, samples, title="") -> Path:
    """Fig. 7: (a) each gripper's path (x, y relative to its start, base frame) and its heading over
    time; (b) measured centerlines and their reconstruction from the features (decode(s))."""
    t = np.asarray(t, dtype=float)
    poses = np.asarray(poses, dtype=float)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.8), gridspec_kw={"width_ratios": [1, 1.2, 1.6]})
    n_arms = poses.shape[1] // 3 if poses.ndim == 2 else 0
    colors = ["tab:blue", "tab:red", "tab:green", "tab:purple"]
    for a in range(n_arms):
        xy = poses[:, 3 * a:3 * a + 2] - poses[0, 3 * a:3 * a + 2]
        axes[0].plot(1000 * xy[:, 0], 1000 * xy[:, 1], color=colors[a % 4], lw=1.6 - 0.6 * a,
                     ls="-" if a == 0 else "--", label=f"arm {a}")
        axes[0].plot(0, 0, "k+")
        axes[1].plot(t, poses[:, 3 * a + 2], color=colors[a % 4], lw=1.0, label=f"arm {a} θ")
    axes[0].set_aspect("equal", adjustable="datalim")
    axes[0].set_xlabel("Δx [mm] (base frame)")
    axes[0].set_ylabel("Δy [mm]")
    axes[0].set_title("(a) gripper paths (incl. the J_0 exploration)", fontsize=9)
    axes[0].legend(fontsize=7)
    axes[0].grid(alpha=0.3)
    axes[1].set_xlabel("t [s] (0 = circle start; before: J_0 exploration)")
    axes[1].set_ylabel("θ [rad]")
    axes[1].set_title("(a) gripper headings", fontsize=9)
    axes[1].legend(fontsize=7)
    axes[1].grid(alpha=0.3)
    ax = axes[2]
    cmap = plt.get_cmap("viridis")
    for i, (ts, c, rec) in enumerate(samples):
        col = cmap(i / max(1, len(samples) - 1))
        ax.plot(c[:, 0], c[:, 1], color=col, lw=2.0, label=f"measured t = {ts:.1f} s")
        if rec is not None:
            ax.plot(rec[:, 0], rec[:, 1], color="tab:red", lw=1.0, ls="--",
                    label="reconstruction" if i == 0 else None)
    ax.invert_yaxis()
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("u [px]")
    ax.set_ylabel("v [px] (down)")
    ax.set_title("(b) centerline (solid) vs decode(f(c̄)) (red dashed)", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)
