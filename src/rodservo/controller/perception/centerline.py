"""Rod centerline from a binary mask: a fast batch SOM, validity verdicts, reference methods.

Public library function: `som_centerline(mask, n_points=50, init=None, ...)` → (N, 2) pixel
(u, v) points, ordered along the rod, at equal arc-length spacing, the ends on the rod's tips.

The model is the paper's 1-D self-organising map (Section III-B): N neurons on a chain, each
mask pixel pulls its winning neuron (eq. 3) and the neurons in a winning field around it
(eq. 4), the field shrinking to zero. Here it is run in *batch* form — every mask sample is
assigned to its winner at once and each neuron moves to the neighbourhood-weighted mean of the samples won by it and by
its chain
neighbours (Gaussian neighbourhood of width σ nodes, σ shrinking, the last iteration σ = 0, i.e.
plain centroids). This is the fixed point the per-sample form approaches. The samples are the
mask pixels pooled into f×f blocks (block centroid, weighted by its pixel count; f chosen so
that about `max_samples` remain): exact first moments, no aliasing. A cold start unfolds a
coarse 12-node chain from the mask's principal axis (10 cheap iterations), puts its ends on the
tips and refines it with all N nodes (4 iterations); a warm start from the previous frame's
chain needs 2 iterations.

A SOM's end neurons sit at the centroid of the last cell, about half a node spacing inside the
rod's tips. `som_centerline` corrects this: each end node is moved along the chain's end
tangent to the extent of the mask there (minus half the rod width for round ends, the
default, which matches the renderer; ``end_inset="none"`` for square-cut ends) and sideways to
the middle of the tip's pixels; the old end nodes stay as vertices and the chain is resampled
at equal arc length.

Orientation: with `right_marker` the first point is the end nearest it; otherwise a
warm-started chain keeps the order of `init` and a cold one starts at the end with the larger
u. The image pipeline re-orients the chain so that its first point is the one nearest
the right gripper's marker (paper V-A).

Reference methods, for `rodservo bench centerline` (paper Table III):
`som_per_sample` (the paper's eq. 3-4 verbatim), `competitive_learning` (winner-take-all +
the nearest-neighbour sort of [12]), `skeleton_centerline` (the previous method: Zhang–Suen
thinning, walk the skeleton in order, resample to N).

`assess_centerline` gives the validity verdict (`CenterlineResult`) the loop relies on: mask
area, a mask wider than any rod, chain length against the expected rod length, rod width
(overall and local: a stretch lying beside or over itself; before the width is known, against
the chain's own median), folds and self-crossings, gaps (a rod cut in two), and the jump from
the last valid frame. `mask_outside_chain` counts the mask pixels away from the chain (the
image pipeline refuses a mask that holds more than the rod).

Occlusion (beyond the paper, which assumes none): with ``som_fit(..., occlusion=True)`` and a
warm start, the previous chain's nodes with no mask pixel near them are *hidden*: they win no
samples and keep the previous chain's shape, moved across the chain with their visible
neighbours (interpolated between the visible stretches; a hidden end follows its nearest
visible node and gets no end correction). Such a chain is resampled on a Catmull–Rom curve
(chord resampling would flatten a bridged bend a little every frame). `SOMFit.support` is the
fraction of the final chain lying on the mask; `assess_centerline` accepts the gap as an
occlusion only when it was bridged, is at most `max_hidden_fraction` of the chain, and the
caller says something other than the table covers it; confidence = support × the checks'
margin (1.0 unoccluded and well inside every bound, ~0.8 with a fifth hidden).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import cv2
import numpy as np

from rodservo.geometry import polyline_length, resample_polyline

__all__ = [
    "CenterlineResult", "SOMFit", "som_centerline", "som_fit", "mask_points", "assess_centerline",
    "orient_chain", "som_per_sample", "competitive_learning", "sort_nearest_neighbour",
    "zhang_suen_thinning", "skeleton_centerline", "chain_self_intersects", "chain_band", "mask_outside_chain",
]


# --------------------------------------------------------------------------------------------
# results


@dataclass
class CenterlineResult:
    """A centerline with its verdict. The loop never acts on ``valid == False``."""

    points: np.ndarray | None  # (N, 2) pixels (u, v), first point nearest the right marker
    valid: bool
    reason: str = ""  # one line; empty when valid
    confidence: float = 0.0  # 0..1: support × the checks' margin (see `assess_centerline`)
    support: float = 0.0  # fraction of the chain seen on rod pixels (1.0 unoccluded); the rest was bridged
    length_px: float = 0.0  # chain length
    area_px: int = 0  # rod pixels in the mask
    half_width_px: float = 0.0  # estimated rod half-width (area / length / 2)
    warm: bool = False  # warm-started from the previous chain
    markers: np.ndarray | None = None  # (2, 2) marker pixels: right, left (image pipeline only)
    roi: tuple[int, int, int, int] | None = None  # (u0, v0, u1, v1), u1/v1 exclusive
    mask: np.ndarray | None = None  # ROI-sized uint8 mask (image pipeline only)
    timings: dict = field(default_factory=dict)  # step → seconds
    timestamp: float | None = None
    clutter: np.ndarray | None = None  # ROI-sized uint8 mask of the pieces off the rod's path (ignored)
    clutter_pieces: int = 0  # how many pieces of clutter (not on the path between the markers)
    junctions: list = field(default_factory=list)  # [(u, v, angle_deg, piece)] where clutter touches the rod


@dataclass
class SOMFit:
    """What `som_fit` found besides the chain (used by the validity checks)."""

    points: np.ndarray  # (n_points, 2) the final chain
    nodes: np.ndarray  # (N, 2) raw SOM nodes before end correction / resampling
    counts: np.ndarray  # (N,) samples won by each node in the last iteration
    node_gap: np.ndarray  # (N,) distance of each node to its nearest sample [px]
    area: int  # mask pixels
    half_width: float  # estimated half-width [px]
    iterations: int
    hidden: np.ndarray | None = None  # (N,) bool: raw nodes with no rod pixel near them, held from `init`
    support: float = 1.0  # fraction of the final chain's points lying on the mask (seen)
    point_support: np.ndarray | None = None  # (n_points,) bool, per final chain point
    support_radius: float = 0.0


# --------------------------------------------------------------------------------------------
# batch SOM


def mask_points(mask: np.ndarray, offset=(0, 0)) -> np.ndarray:
    """(M, 2) float32 pixel (u, v) of the non-zero pixels of a mask, plus `offset` (u0, v0)."""
    m = mask if mask.dtype == np.uint8 else (np.asarray(mask) != 0).astype(np.uint8)
    nz = cv2.findNonZero(m)
    if nz is None:
        return np.zeros((0, 2), np.float32)
    pts = nz.reshape(-1, 2).astype(np.float32)
    if offset[0] or offset[1]:
        pts += np.asarray(offset, np.float32)
    return pts


def _pool(pts: np.ndarray, max_samples: int, columns=None) -> tuple[np.ndarray, np.ndarray | None]:
    """Pool pixels into f×f blocks so that about `max_samples` remain: (block centroids,
    pixel counts). Exact first moments, no aliasing (a raster-order stride biases the
    centroids of a diagonal rod by ~1 px); f = 1 returns the pixels themselves. `columns`: the
    points' u and v as contiguous arrays, when the caller has them."""
    m = len(pts)
    f = int(np.ceil(np.sqrt(m / max(1, max_samples))))
    if f <= 1:
        return pts, None
    pu, pv = columns if columns is not None else (pts[:, 0], pts[:, 1])
    u = pu.astype(np.intp)
    v = pv.astype(np.intp)
    u -= u.min()
    v -= v.min()
    u //= f
    v //= f
    key = v * (int(u.max()) + 1)
    key += u
    cnt = np.bincount(key)
    su = np.bincount(key, pu)
    sv = np.bincount(key, pv)
    nz = cnt > 0
    c = cnt[nz].astype(np.float32)
    out = np.empty((len(c), 2), np.float32)
    out[:, 0] = su[nz]
    out[:, 1] = sv[nz]
    out /= c[:, None]
    return out, c


def _line_init(pts: np.ndarray, n: int) -> np.ndarray:
    """N nodes on the principal axis of the points, spanning their extent, larger u first."""
    p = np.asarray(pts, dtype=np.float64)
    mean = p.mean(axis=0)
    q = p - mean
    cxx, cyy, cxy = float(q[:, 0] @ q[:, 0]), float(q[:, 1] @ q[:, 1]), float(q[:, 0] @ q[:, 1])
    ang = 0.5 * np.arctan2(2.0 * cxy, cxx - cyy)
    axis = np.array([np.cos(ang), np.sin(ang)])
    if axis[0] < 0:
        axis = -axis
    t = q @ axis
    s = np.linspace(t.max(), t.min(), n)
    return mean[None, :] + s[:, None] * axis[None, :]


_H_CACHE: dict[tuple[int, float], np.ndarray] = {}


def _neighbourhood(n: int, sigma: float) -> np.ndarray:
    key = (n, round(float(sigma), 6))
    H = _H_CACHE.get(key)
    if H is None:
        idx = np.arange(n, dtype=np.float64)
        d = idx[:, None] - idx[None, :]
        H = np.exp(-0.5 * (d / sigma) ** 2)
        if len(_H_CACHE) < 512:
            _H_CACHE[key] = H
    return H


def _fill_hidden(W: np.ndarray, W0: np.ndarray, hidden: np.ndarray) -> np.ndarray:
    """Hidden nodes := their `W0` position + the displacement of the visible nodes across the
    chain (normal to it), linearly interpolated along the chain between the visible stretches
    on either side (a hidden run at an end moves with its nearest visible node)."""
    idx = np.arange(len(W))
    vis = ~hidden
    D = np.asarray(W, np.float64) - W0
    # only the motion across the chain: a visible node next to a gap is pulled along the chain
    # into its one-sided cell (as an end node is), which would otherwise drag the gap along
    t = np.gradient(W0, axis=0)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
    D = D - (D * t).sum(1, keepdims=True) * t
    out = np.asarray(W, np.float64).copy()
    for k in (0, 1):
        out[hidden, k] = W0[hidden, k] + np.interp(idx[hidden], idx[vis], D[vis, k])
    return out


def _resample_smooth(points: np.ndarray, n: int) -> np.ndarray:
    """Like `resample_polyline`, but on the Catmull–Rom curve through the vertices (chord-length
    steps): resampling a curved chain on its chords pulls it inwards a little each time, which
    adds up over the frames a hidden stretch is carried from one chain to the next."""
    p = np.asarray(points, float)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    p = p[keep]
    if len(p) < 4:
        return resample_polyline(points, n)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, cum[-1], n)
    i = np.clip(np.searchsorted(cum, t, side="right") - 1, 0, len(seg) - 1)
    u = ((t - cum[i]) / seg[i])[:, None]
    q = np.concatenate([2 * p[:1] - p[1:2], p, 2 * p[-1:] - p[-2:-1]])  # reflected end points
    p0, p1, p2, p3 = q[i], q[i + 1], q[i + 2], q[i + 3]
    u2, u3 = u * u, u * u * u
    out = 0.5 * ((2 * p1) + (-p0 + p2) * u + (2 * p0 - 5 * p1 + 4 * p2 - p3) * u2 + (-p0 + 3 * p1 - 3 * p2 + p3) * u3)
    out[0], out[-1] = p[0], p[-1]
    return out


def _batch_som(P: np.ndarray, W: np.ndarray, sigmas, weights: np.ndarray | None = None,
               hidden: np.ndarray | None = None, d2_first: np.ndarray | None = None,
               pp: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batch SOM iterations (float32) on samples P with optional weights; returns (nodes
    float64, per-node weight won, last squared distances M×N). `hidden` (N bool): nodes that
    win no samples and follow their visible neighbours (`_fill_hidden`) — an occluded stretch.
    `d2_first`: the squared distances to the nodes `W` as given (`_node_sq_dist`), when the caller has
    them already (not modified); `pp`: |p|² per sample (float32)."""
    n = len(W)
    Pf = np.ascontiguousarray(P, dtype=np.float32)
    if pp is None:
        pp = np.einsum("ij,ij->i", Pf, Pf)
    W0 = np.asarray(W, dtype=np.float64)
    W = np.asarray(W, dtype=np.float32).copy()
    if weights is None:
        px, py = Pf[:, 0], Pf[:, 1]
    else:
        px, py = Pf[:, 0] * weights, Pf[:, 1] * weights
    cnt = np.zeros(n)
    sums = np.empty((n, 2))
    d2 = None
    for i, sigma in enumerate(sigmas):
        d2 = d2_first if (i == 0 and d2_first is not None) else _node_sq_dist(Pf, W, pp)
        if hidden is not None:
            d2 = d2.copy() if d2 is d2_first else d2
            d2[:, hidden] = np.inf  # (d2 is recomputed for the final nodes below)
        win = d2.argmin(axis=1)
        cnt = np.bincount(win, weights, minlength=n).astype(np.float64)
        sums[:, 0] = np.bincount(win, px, minlength=n)
        sums[:, 1] = np.bincount(win, py, minlength=n)
        if sigma > 0.05:
            H = _neighbourhood(n, sigma)
            num = H @ sums
            den = H @ cnt
        else:
            num, den = sums, cnt
        ok = den > 1e-9
        if hidden is not None:
            ok &= ~hidden
        if ok.all():
            W[:] = num / den[:, None]
        else:
            W[ok] = (num[ok] / den[ok, None]).astype(np.float32)
        if hidden is not None:
            W = _fill_hidden(W, W0, hidden).astype(np.float32)
    if hidden is not None or d2 is None:  # distances to the final nodes
        d2 = _node_sq_dist(Pf, W, pp)
    return W.astype(np.float64), cnt, d2


def _node_sq_dist(Pf: np.ndarray, W: np.ndarray, pp: np.ndarray) -> np.ndarray:
    """(M, N) float32 squared distances |p_i − w_j|² = |p_i|² − 2 p_i·w_j + |w_j|², `pp` = |p_i|²
    (float32; within ~0.03 px² of the exact value for image coordinates)."""
    Wf = np.asarray(W, np.float32)
    d2 = Pf @ (Wf.T * np.float32(-2.0))
    d2 += np.einsum("ij,ij->i", Wf, Wf)[None, :]
    d2 += pp[:, None]
    return d2


_EMPTY = (np.zeros(0, np.float32), np.zeros(0, np.float32))


def _pixels_near(fu: np.ndarray, fv: np.ndarray, mask: np.ndarray | None = None, offset=(0, 0)):
    """near(cx, cy, r) → (u, v) float32 of the points (`fu`, `fv`) in the box |u − cx| ≤ r,
    |v − cy| ≤ r (a superset of the disc of radius r about (cx, cy)), in their order. With the
    `mask` they came from (``mask_points(mask, offset)``, uint8) the box is read from the mask;
    points in raster order (v ascending) are sliced by rows; others are all returned."""
    if (mask is not None and mask.dtype == np.uint8 and mask.ndim == 2
            and float(offset[0]).is_integer() and float(offset[1]).is_integer()):
        ou, ov = int(offset[0]), int(offset[1])
        h, w = mask.shape

        def near(cx, cy, r):
            u0, u1 = max(int(np.floor(cx - r)) - ou - 1, 0), min(int(np.ceil(cx + r)) - ou + 2, w)
            v0, v1 = max(int(np.floor(cy - r)) - ov - 1, 0), min(int(np.ceil(cy + r)) - ov + 2, h)
            if u0 >= u1 or v0 >= v1:
                return _EMPTY
            nz = cv2.findNonZero(mask[v0:v1, u0:u1])
            if nz is None:
                return _EMPTY
            q = nz.reshape(-1, 2).astype(np.float32)
            q += np.array((u0 + ou, v0 + ov), np.float32)  # (integers: the very values of mask_points)
            return q[:, 0], q[:, 1]
        return near
    if len(fv) and fv[0] <= fv[-1] and bool((fv[1:] >= fv[:-1]).all()):
        def near(cx, cy, r):
            lo, hi = np.searchsorted(fv, (np.float32(cy - r), np.float32(cy + r)), side="left")
            return fu[lo:hi], fv[lo:hi]
        return near
    return lambda cx, cy, r: (fu, fv)


def _extend_end(W: np.ndarray, near, end: int, inward: int, half_width: float, inset: float) -> np.ndarray:
    """Move node `end` along the end tangent to the mask's extent there, minus `inset`, and
    sideways onto the middle of the mask pixels at the tip (the end of a curved rod leaves
    the tangent line). `near` = `_pixels_near` of the mask's pixels."""
    t = W[end] - W[inward]
    norm = float(np.hypot(t[0], t[1]))
    if norm < 1e-9:
        return W[end]
    t = t / norm
    nrm = np.array([-t[1], t[0]], np.float32)
    reach = 2.0 * norm + 4.0 * half_width + 4.0  # the end cell and the cap lie within this radius
    ex, ey = np.float32(W[end, 0]), np.float32(W[end, 1])
    fx, fy = near(float(ex), float(ey), reach)
    dx, dy = fx - ex, fy - ey
    keep = (dx * dx + dy * dy) < reach * reach
    dx, dy = dx[keep], dy[keep]
    along = dx * np.float32(t[0]) + dy * np.float32(t[1])
    across = dx * nrm[0] + dy * nrm[1]
    sel = (along > -norm) & (np.abs(across) < 2.0 * half_width + 2.0)
    if not sel.any():
        return W[end]
    a_sel = along[sel]
    ext = float(a_sel.max())
    tip = (a_sel > ext - 2.0 * half_width) & (a_sel > 0.0)
    n_tip = int(np.count_nonzero(tip))
    side = float(across[sel][tip].sum(dtype=np.float64)) / n_tip if n_tip else 0.0
    return W[end] + max(ext - inset, 0.0) * t + side * nrm


def som_fit(pts: np.ndarray, n_points: int = 50, init: np.ndarray | None = None, *,
            iterations: int | None = None, warm_iterations: int = 2, cold_iterations: int = 10,
            max_samples: int = 800, sigma_start: float = 1.0, sigma_end: float = 0.6,
            end_correction: bool = True, end_inset: str = "half_width", n_nodes: int | None = None,
            coarse_nodes: int = 12, occlusion: bool = False, support_radius: float | None = None,
            expected_half_width: float | None = None, mask: np.ndarray | None = None, offset=(0, 0)) -> SOMFit:
    """Batch SOM on (M, 2) pixel points (see module docstring); returns the chain and diagnostics.

    `occlusion` (warm start only): nodes of `init` with no point within `support_radius`
    (default: expected half-width, or one estimated from the mask, + 4 px) are *hidden*: they
    win no samples and keep the previous chain's shape, moved with their visible neighbours
    (`_fill_hidden`); an end whose node is hidden keeps its previous (moved) position, no end
    correction. `SOMFit.support` is the fraction of the final chain's points that lie on the
    mask (a point within half the half-width + 2.5 px; 1.0 = all of the chain seen). `mask`,
    `offset`: the uint8 mask the points came from (``pts = mask_points(mask, offset)``), when the
    caller has it: the end correction then reads the pixels near each end from it (same result)."""
    full = np.asarray(pts, dtype=np.float32)
    if len(full) < 4:
        raise ValueError(f"som_fit: {len(full)} mask pixels; at least 4 are needed")
    n = int(n_nodes or n_points)
    fu, fv = np.ascontiguousarray(full[:, 0]), np.ascontiguousarray(full[:, 1])
    fxy = _pixels_near(fu, fv, mask, offset)  # (`_extend_end`'s look-ups near the ends)
    P, wts = _pool(full, max_samples, (fu, fv))
    if init is not None:
        W0 = np.asarray(init, dtype=np.float64)
        if len(W0) != n:
            W0 = resample_polyline(W0, n)
        k = int(iterations or warm_iterations)
        sig = [min(1.0, sigma_end * 1.5)] * max(0, k - 2) + ([sigma_end] if k >= 2 else []) + [0.0]
        sig = sig[-k:] if k > 0 else [0.0]
    else:
        occlusion = False
        # coarse to fine: unfold a short chain on few samples, then refine with n nodes
        k = int(iterations or cold_iterations)
        nc = int(min(n, max(4, coarse_nodes)))
        step = int(np.ceil(len(P) / max(50, 36 * nc)))
        Pc, wc = P[::step], (None if wts is None else wts[::step])
        Wc = _line_init(Pc, nc)
        s0 = max(sigma_start * nc, 1.0)
        Wc, _, _ = _batch_som(Pc, Wc, list(np.geomspace(s0, 0.5, max(2, k))) + [0.0], wc)
        if nc >= 3:  # put the coarse ends on the tips before refining
            hw = 0.5 * len(full) / max(polyline_length(Wc) * (1.0 + 1.0 / (nc - 1)), 1.0)
            e0 = _extend_end(Wc, fxy, 0, 1, hw, hw)
            e1 = _extend_end(Wc, fxy, nc - 1, nc - 2, hw, hw)
            Wc[0], Wc[-1] = e0, e1
        W0 = resample_polyline(Wc, n)
        sig = [sigma_end * 2.0, sigma_end * 1.5, sigma_end, 0.0]
    area = len(full)
    hidden = None
    radius = 0.0
    Pf = np.ascontiguousarray(P, dtype=np.float32)
    pp = np.einsum("ij,ij->i", Pf, Pf)
    d2_first = None
    if occlusion:
        hw0 = expected_half_width or 0.5 * area / max(polyline_length(W0), 1.0)
        radius = float(support_radius if support_radius is not None else hw0 + 4.0)
        d2_first = _node_sq_dist(Pf, W0, pp)
        g0 = d2_first.min(axis=0)
        hidden = g0 > radius * radius
        if hidden.sum() > n - 2:  # (almost) nothing of the previous chain is visible: plain fit
            hidden = None
        elif not hidden.any():
            hidden = None
    W, cnt, d2 = _batch_som(Pf, W0, sig, wts, hidden, d2_first=d2_first, pp=pp)
    node_gap = np.sqrt(np.maximum(d2.min(axis=0), 0.0))
    raw_len = polyline_length(W)
    spacing = raw_len / max(1, n - 1)
    seen = 1.0 if hidden is None else 1.0 - hidden.mean()
    half_width = 0.5 * area / max(seen * raw_len + spacing, 1.0)
    out = W.copy()
    if end_correction and n >= 3:
        inset = half_width if end_inset == "half_width" else 0.0
        inward = 2 if n >= 5 else 1
        ends: list[np.ndarray | None] = []
        for end, inw in ((0, inward), (n - 1, n - 1 - inward)):
            if hidden is not None and (hidden[end] or hidden[inw]):
                ends.append(None)  # an occluded end stays where the previous chain had it
            else:
                ends.append(_extend_end(W, fxy, end, inw, half_width, inset))
        # keep the end nodes as vertices (they lie on the rod): a curved end is not cut short
        out = np.concatenate([[e] for e in ends[:1] if e is not None] + [W] + [[e] for e in ends[1:] if e is not None])
    chain = resample_polyline(out, n_points) if hidden is None else _resample_smooth(out, n_points)
    if len(chain) >= 2:  # refine the width with the corrected length
        half_width = 0.5 * area / max(seen * polyline_length(chain)
                                      + (2 * half_width if end_inset == "half_width" else 0.0), 1.0)
    if not radius:
        radius = float(half_width + 4.0)
    support, psup = 1.0, None
    if len(chain) >= 2:  # a chain point is seen when it lies on the mask (a pooled sample near it)
        seen_r = 0.5 * half_width + 2.5
        gc = _node_sq_dist(Pf, chain, pp).min(axis=0)
        psup = gc <= seen_r * seen_r
        support = np.count_nonzero(psup) / len(psup)
    return SOMFit(points=chain, nodes=W, counts=cnt, node_gap=node_gap, area=area,
                  half_width=float(half_width), iterations=len(sig), hidden=hidden, support=support,
                  point_support=psup, support_radius=radius)


def som_centerline(mask: np.ndarray, n_points: int = 50, init: np.ndarray | None = None, *,
                   offset=(0, 0), iterations: int | None = None, max_samples: int = 800,
                   end_correction: bool = True, end_inset: str = "half_width", right_marker=None,
                   **kwargs) -> np.ndarray:
    """Ordered centerline of the rod in a binary `mask`: (n_points, 2) pixel (u, v) points.

    Equal arc-length spacing; the first and last points on the rod's tips (see module
    docstring for the end correction). Order: with `right_marker` (u, v) given, the first
    point is the end nearest it (the paper's convention); otherwise a warm start keeps the order
    of `init` and a cold start begins at the end with the larger u. `init`: the previous chain
    (N, 2) in image pixels for a warm start (a few iterations); None = cold start from the
    mask's principal axis. `offset`: (u0, v0)
    of the mask's top-left pixel in the image, when `mask` is a crop. Other keyword arguments go
    to `som_fit` (cold_iterations, warm_iterations, sigma_start, sigma_end, n_nodes).
    Raises ValueError when the mask has fewer than 4 pixels.
    """
    pts = mask_points(mask, offset)
    fit = som_fit(pts, n_points, init, iterations=iterations, max_samples=max_samples,
                  end_correction=end_correction, end_inset=end_inset, mask=mask, offset=offset, **kwargs)
    if right_marker is not None:
        return orient_chain(fit.points, right_marker)
    return fit.points


# --------------------------------------------------------------------------------------------
# verdicts


def orient_chain(points: np.ndarray, right_marker=None) -> np.ndarray:
    """First point nearest `right_marker` (u, v); without one, the end with the larger u first."""
    p = np.asarray(points)
    if right_marker is not None:
        r = np.asarray(right_marker, float)
        if np.hypot(*(p[-1] - r)) < np.hypot(*(p[0] - r)):
            return p[::-1].copy()
        return p
    return p[::-1].copy() if p[-1, 0] > p[0, 0] else p


_PAIRS: dict[int, np.ndarray] = {}  # n segments → (n, n) bool: the pairs two or more apart


def chain_self_intersects(points: np.ndarray) -> bool:
    """True when two non-adjacent segments of the polyline cross. Only the pairs whose bounding
    boxes meet (within 1e-6 px) are tested: two segments whose boxes lie apart cannot cross."""
    p = np.asarray(points, float)
    n = len(p) - 1
    if n < 3:
        return False
    if n not in _PAIRS:
        _PAIRS[n] = np.triu(np.ones((n, n), bool), k=2)
    lo = np.minimum(p[:-1], p[1:]) - 1e-6
    hi = np.maximum(p[:-1], p[1:]) + 1e-6
    meet = _PAIRS[n] & (lo[:, None, 0] <= hi[None, :, 0]) & (lo[None, :, 0] <= hi[:, None, 0])
    meet &= (lo[:, None, 1] <= hi[None, :, 1]) & (lo[None, :, 1] <= hi[:, None, 1])
    i, j = np.nonzero(meet)
    return bool(len(i)) and _segments_cross(p, i, j)


def _segments_cross(p: np.ndarray, i: np.ndarray, j: np.ndarray) -> bool:
    """True when, for some k, segment i[k] of the polyline `p` crosses segment j[k] (strictly
    inside both)."""
    a, d = p[:-1], np.diff(p, axis=0)
    ai, di, aj, dj = a[i], d[i], a[j], d[j]
    r = aj - ai
    denom = di[:, 0] * dj[:, 1] - di[:, 1] * dj[:, 0]
    tn = r[:, 0] * dj[:, 1] - r[:, 1] * dj[:, 0]
    sn = r[:, 0] * di[:, 1] - r[:, 1] * di[:, 0]
    sgn = np.sign(denom)
    tn, sn, den = tn * sgn, sn * sgn, np.abs(denom)
    hit = (den > 1e-12) & (tn > 0) & (tn < den) & (sn > 0) & (sn < den)
    return bool(hit.any())


def max_turn_deg(points: np.ndarray) -> float:
    """Largest turn between consecutive segments [deg]."""
    d = np.diff(np.asarray(points, float), axis=0)
    ang = np.arctan2(d[:, 1], d[:, 0])
    turn = np.abs((np.diff(ang) + np.pi) % (2 * np.pi) - np.pi)
    return float(np.degrees(turn.max())) if len(turn) else 0.0


def chain_band(shape, chain: np.ndarray, offset, radius: float) -> np.ndarray:
    """uint8 0/255 image of `shape` (an ROI) holding the pixels within about `radius` of the
    polyline `chain` (image pixels; `offset` = the ROI's (u0, v0)), round caps."""
    band = np.zeros(shape, np.uint8)
    poly = np.round((np.asarray(chain, float) - np.asarray(offset, float)) * 16).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(band, [poly], False, 255, 2 * int(np.ceil(radius)) + 1, cv2.LINE_8, 4)
    return band


def mask_outside_chain(mask: np.ndarray, offset, chain: np.ndarray, radius: float) -> int:
    """Number of mask pixels (ROI mask, top-left at `offset`) farther than ~`radius` from the
    polyline `chain`: zero when the mask is the band around the chain that a rod makes."""
    band = chain_band(mask.shape, chain, offset, radius)
    return int(cv2.countNonZero(cv2.subtract(mask, band)))


def _margin(x: float) -> float:
    """Score of a check at `x` = value / bound (valid: x <= 1): 1 up to half the bound, then
    falling linearly to 0.5 at the bound."""
    return min(max(1.5 - max(float(x), 0.5), 0.5), 1.0)


def assess_centerline(fit: SOMFit, *, expected_length: float | None, expected_half_width: float | None = None,
                      previous: np.ndarray | None = None, min_area: int = 300, length_tolerance: float = 0.15,
                      max_gap_px: float = 4.0, max_turn: float = 100.0, max_jump_px: float = 25.0,
                      width_tolerance: float = 0.6, max_hidden_fraction: float = 0.0,
                      occluder_explains: bool | None = None,
                      max_width_px: float | None = None,
                      skip_local: np.ndarray | None = None) -> tuple[bool, str, float]:
    """(valid, reason, confidence) for a SOM fit. Checks, in order: area, width against
    `max_width_px` (a mask far wider than any rod: a shadow or the table taken for it), gaps,
    folds / self-crossing, length against `expected_length`, width against
    `expected_half_width` overall and per node (a rod lying beside or over itself is locally
    wider; before the width is known, the chain's own median local width is the reference, so a
    rod with a blob attached is caught on the first frame), and the mean jump from `previous`
    (same orientation).

    Gaps: a node farther than half-width + `max_gap_px` from every rod pixel is a gap (rod
    cut, or hidden). It is accepted as an *occlusion* only when the fit bridged it from the
    previous chain (`fit.hidden`, a warm start with occlusion on), the hidden part of the chain
    is at most `max_hidden_fraction`, and `occluder_explains` is not False (the image pipeline
    checks that something other than the table covers the gap; False = table visible where the
    rod was: cut or moved).

    confidence = support × margin: support = fraction of the chain seen on rod pixels
    (`fit.support`: 1.0 unoccluded, ~0.8 with a fifth hidden); margin = the smallest score of
    the checks (gap, turn, length, width, jump), each 1 while the value is under half its bound,
    falling to 0.5 at the bound (a valid but borderline frame is not trusted fully).

    `skip_local` (N bool, raw nodes): nodes left out of the local width check: where another
    object crosses the rod (its pixels within the rod's band widen the mask there)."""
    pts = fit.points
    scores = []
    if fit.area < min_area:
        return False, f"no rod: mask area {fit.area} px < {min_area}", 0.0
    if max_width_px is not None and 2.0 * fit.half_width > max_width_px:
        return False, (f"mask {2 * fit.half_width:.0f} px wide on average (area / length), more than any rod "
                       f"(validity.max_width_px {max_width_px:g}): a shadow or the table taken for the rod"), 0.0
    gap_bound = fit.half_width + max_gap_px
    gaps = fit.node_gap
    over = gaps > gap_bound
    hidden_frac = 1.0 - float(fit.support)
    if over.any():
        j = int(np.argmax(np.where(over, gaps, -1.0)))
        bridged = fit.hidden is not None and bool(np.all(fit.hidden[over]))
        if not bridged or max_hidden_fraction <= 0.0:
            return False, f"gap in the rod: node {j} is {gaps[j]:.1f} px from any rod pixel (cut or occluded)", 0.0
        if hidden_frac > max_hidden_fraction:
            return False, (f"occluded: {hidden_frac * 100:.0f}% of the rod hidden (more than "
                           f"{max_hidden_fraction * 100:.0f}% allowed)"), 0.0
        if occluder_explains is False:
            return False, (f"gap in the rod: node {j} is {gaps[j]:.1f} px from any rod pixel and the table "
                           "shows there (rod cut or moved, not covered)"), 0.0
        gaps = gaps[~over]
    worst_gap = float(gaps.max()) if len(gaps) else 0.0
    scores.append(_margin(worst_gap / gap_bound))
    turn = max_turn_deg(pts)
    if turn > max_turn:
        return False, f"fold: chain turns {turn:.0f} deg between two segments (max {max_turn:.0f})", 0.0
    if chain_self_intersects(pts):
        return False, "fold: the chain crosses itself", 0.0
    scores.append(_margin(turn / max_turn))
    length = polyline_length(pts)
    if expected_length:
        rel = length / expected_length - 1.0
        if abs(rel) > length_tolerance:
            return False, (f"length {length:.0f} px is {rel * 100:+.0f}% off the expected {expected_length:.0f} px "
                           f"(tolerance {length_tolerance * 100:.0f}%)"), 0.0
        scores.append(_margin(abs(rel) / length_tolerance))
    if expected_half_width:
        relw = fit.half_width / expected_half_width - 1.0
        if abs(relw) > width_tolerance:
            return False, (f"rod width {2 * fit.half_width:.1f} px vs {2 * expected_half_width:.1f} px expected "
                           "(rod over itself, or not the rod)"), 0.0
        scores.append(_margin(abs(relw) / width_tolerance))
    # local width: pixels won per node over the node spacing, 3-node average, interior nodes
    # seen on both sides (a stretch of rod lying beside / over itself is locally ~2x wide)
    n = len(fit.nodes)
    if n >= 9 and fit.counts is not None and len(fit.counts) == n:
        spacing = polyline_length(fit.nodes) / (n - 1)
        w = np.convolve(np.asarray(fit.counts, float), np.ones(3) / 3.0, mode="same") / max(spacing, 1e-9)
        ok = np.ones(n, bool)
        ok[:3] = ok[-3:] = False
        if fit.hidden is not None:
            near = np.convolve(fit.hidden.astype(float), np.ones(5), mode="same") > 0
            ok &= ~near
        if skip_local is not None and len(skip_local) == n:
            ok &= ~skip_local
        if ok.sum() >= 3:
            ref = 2.0 * expected_half_width if expected_half_width else float(np.median(w[ok]))
            what = "expected" if expected_half_width else "along the rest of the chain"
            k = int(np.argmax(np.where(ok, w, -1.0)))
            rel_local = w[k] / max(ref, 1e-9) - 1.0
            if rel_local > width_tolerance:
                return False, (f"rod width {w[k]:.1f} px at node {k} vs {ref:.1f} px {what} "
                               "(rod beside or over itself, or not the rod)"), 0.0
    if previous is not None and len(previous) == len(pts):
        jump = float(np.mean(np.linalg.norm(pts - previous, axis=1)))
        if jump > max_jump_px:
            return (False, f"jump: points moved {jump:.1f} px on average since the last valid frame "
                           f"(max {max_jump_px:.0f})", 0.0)
        scores.append(_margin(jump / max_jump_px))
    support = min(max(float(fit.support), 0.0), 1.0)
    return True, "", min(max(support * min(scores), 0.0), 1.0)


# --------------------------------------------------------------------------------------------
# reference methods (benchmark)


def som_per_sample(mask: np.ndarray, n_points: int = 50, *, steps: int = 20000, alpha0: float = 0.5,
                   radius0: float | None = None, rng: np.random.Generator | None = None, offset=(0, 0),
                   init: np.ndarray | None = None) -> np.ndarray:
    """The paper's SOM (Section III-B, eq. 3-4) verbatim: one random (normalised) sample per
    step, its winner, a winning field of radius r(k) = r0(1 − k/T) shrinking to zero, and
    α(k, d) = α0(1 − k/T)e^(−d), d the chain distance to the winner. Returns the chain oriented
    like `som_centerline` (no end correction, no resampling: the paper's output)."""
    rng = rng if rng is not None else np.random.default_rng(0)
    pts = mask_points(mask, offset).astype(np.float64)
    lo = pts.min(axis=0)
    scale = float(max(np.ptp(pts, axis=0).max(), 1.0))
    X = (pts - lo) / scale  # step 2: normalised samples
    n = n_points
    W = ((_line_init(pts, n) if init is None else np.asarray(init, float)) - lo) / scale
    r0 = float(radius0 if radius0 is not None else n / 2)
    order = rng.integers(0, len(X), size=steps)
    for k in range(steps):
        x = X[order[k]]
        diff = W - x
        j = int(np.argmin(diff[:, 0] ** 2 + diff[:, 1] ** 2))  # eq. 3
        frac = 1.0 - k / steps
        r = int(r0 * frac)
        a, b = max(0, j - r), min(n, j + r + 1)
        d = np.abs(np.arange(a, b) - j)
        alpha = alpha0 * frac * np.exp(-d)  # eq. 4
        W[a:b] -= alpha[:, None] * diff[a:b]
    return orient_chain(W * scale + lo)


def sort_nearest_neighbour(points: np.ndarray, start=None) -> np.ndarray:
    """The sorting step of [12]: start at the point nearest `start` (default: the point farthest
    from the centroid) and repeatedly go to the nearest unvisited point."""
    p = np.asarray(points, float)
    n = len(p)
    if start is None:
        i = int(np.argmax(np.linalg.norm(p - p.mean(axis=0), axis=1)))
    else:
        i = int(np.argmin(np.linalg.norm(p - np.asarray(start, float), axis=1)))
    D = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)
    seen = np.zeros(n, bool)
    order = [i]
    seen[i] = True
    for _ in range(n - 1):
        d = np.where(seen, np.inf, D[i])
        i = int(np.argmin(d))
        order.append(i)
        seen[i] = True
    return p[order]


def competitive_learning(mask: np.ndarray, n_points: int = 50, *, steps: int = 20000, alpha0: float = 0.3,
                         rng: np.random.Generator | None = None, offset=(0, 0), start=None) -> np.ndarray:
    """Winner-take-all competitive learning [27]: only the winner moves, α = α0(1 − k/T); the
    unordered result is then sorted by `sort_nearest_neighbour` from `start` (the right end)."""
    rng = rng if rng is not None else np.random.default_rng(0)
    pts = mask_points(mask, offset).astype(np.float64)
    W = pts[rng.choice(len(pts), size=n_points, replace=len(pts) < n_points)].copy()
    order = rng.integers(0, len(pts), size=steps)
    for k in range(steps):
        x = pts[order[k]]
        diff = W - x
        j = int(np.argmin(diff[:, 0] ** 2 + diff[:, 1] ** 2))
        W[j] -= alpha0 * (1.0 - k / steps) * diff[j]
    if start is None:
        start = pts[np.argmax(pts[:, 0])]
    return sort_nearest_neighbour(W, start)


def zhang_suen_thinning(mask: np.ndarray) -> np.ndarray:
    """Zhang–Suen thinning (1984) of a binary mask, in numpy; returns a bool skeleton."""
    img = np.pad((np.asarray(mask) != 0).astype(np.uint8), 1)
    while True:
        changed = False
        for step in (0, 1):
            p = img
            P2, P3, P4 = p[:-2, 1:-1], p[:-2, 2:], p[1:-1, 2:]
            P5, P6, P7 = p[2:, 2:], p[2:, 1:-1], p[2:, :-2]
            P8, P9 = p[1:-1, :-2], p[:-2, :-2]
            nb = [P2, P3, P4, P5, P6, P7, P8, P9]
            B = sum(x.astype(np.int16) for x in nb)
            A = sum(((nb[i] == 0) & (nb[(i + 1) % 8] == 1)).astype(np.int16) for i in range(8))
            if step == 0:
                c1 = (P2 * P4 * P6) == 0
                c2 = (P4 * P6 * P8) == 0
            else:
                c1 = (P2 * P4 * P8) == 0
                c2 = (P2 * P6 * P8) == 0
            rm = (p[1:-1, 1:-1] == 1) & (B >= 2) & (B <= 6) & (A == 1) & c1 & c2
            if rm.any():
                img[1:-1, 1:-1][rm] = 0
                changed = True
        if not changed:
            break
    return img[1:-1, 1:-1].astype(bool)


def _longest_skeleton_path(skel: np.ndarray) -> np.ndarray:
    """Ordered (K, 2) pixel (u, v) of the longest path through an 8-connected skeleton."""
    vs, us = np.nonzero(skel)
    if len(us) == 0:
        return np.zeros((0, 2))
    index = {(int(v), int(u)): i for i, (v, u) in enumerate(zip(vs, us, strict=True))}
    nbrs = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]
    adj = [[index[(v + dv, u + du)] for dv, du in nbrs if (v + dv, u + du) in index]
           for v, u in zip(vs, us, strict=True)]

    def bfs(src):
        dist = np.full(len(us), -1)
        prev = np.full(len(us), -1)
        dist[src] = 0
        q = deque([src])
        while q:
            i = q.popleft()
            for j in adj[i]:
                if dist[j] < 0:
                    dist[j] = dist[i] + 1
                    prev[j] = i
                    q.append(j)
        return dist, prev

    d0, _ = bfs(0)
    a = int(np.argmax(d0))
    d1, prev = bfs(a)
    b = int(np.argmax(d1))
    path = [b]
    while path[-1] != a:
        path.append(int(prev[path[-1]]))
    return np.stack([us[path], vs[path]], axis=1).astype(float)


def skeleton_centerline(mask: np.ndarray, n_points: int = 50, *, offset=(0, 0)) -> np.ndarray:
    """The previous method [12]: thin the mask to a skeleton, walk it in order (longest path),
    resample to N points at equal arc length; larger-u end first."""
    skel = zhang_suen_thinning(mask)
    path = _longest_skeleton_path(skel)
    if len(path) < 2:
        raise ValueError("skeleton_centerline: empty skeleton")
    path = path + np.asarray(offset, float)
    return orient_chain(resample_polyline(path, n_points))
