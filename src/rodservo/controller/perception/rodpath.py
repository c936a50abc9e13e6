"""The rod is what joins the markers: pick the rod out of a cluttered mask (beyond the paper).

The paper (Section V-A) segments a bare table, where the mask holds the rod and nothing else.
On a real table the mask also holds other cables, tape, the table's edge, knots in the wood.
The largest piece is often not the rod (another cable), so "keep the largest piece" is
confidently wrong. What tells the rod apart is that it runs from one gripper's marker to the
other's: its ends lie within `reach_px` of the markers.

`marker_path` finds that structure: the shortest path through the mask (its core: the mask
shrunk by `scale` and eroded by one cell, so that two cables that merely touch are not joined
and the path keeps to the middle of the rod) from the right marker's neighbourhood to the left
marker's, by a breadth-first wave (a 3×3 dilation per step, restricted to the mask). The wave
from every mask cell near the right marker finds the left tip (the reached cell nearest the left
marker); a second wave from that tip finds the right tip (the reached cell nearest the right
marker) and the path between them. At a crossing the shortest path runs straight through.

`rod_selection` keeps the mask pixels within the rod's width of that path (the rod) and
returns the rest as *clutter*: pieces that do not touch the path are counted and otherwise
ignored; pieces that touch it (an object crossing or touching the rod) are examined at the
place where they meet the rod (`junctions`). The image pipeline refuses, saying where, when a
junction leaves the rod's course unclear: another object meeting the rod at a shallow angle
(which of the two goes on?), or one piece touching the rod in two places (the rod lying over
itself, or another path between the same points).

Pure numpy / OpenCV, no I/O.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from rodservo.geometry import resample_polyline

_K3 = np.ones((3, 3), np.uint8)
_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))


@dataclass
class RodPath:
    """What `marker_path` found: the path (image px, right tip first), or why there is none."""

    path: np.ndarray | None  # (K, 2) image pixels (u, v), right marker's end first
    reason: str = ""
    reached: np.ndarray | None = None  # (2,) image px: the reached cell nearest the left marker (refusals)


@dataclass
class Selection:
    rod: np.ndarray  # ROI uint8 0/255: the rod's pixels
    clutter: np.ndarray  # ROI uint8 0/255: everything else of the mask
    clutter_pieces: int  # pieces of clutter (large enough to count)
    junctions: list = field(default_factory=list)  # [(u, v, angle_deg, piece)] where clutter touches the rod


def _wave(domain: np.ndarray, seeds: np.ndarray, stop: np.ndarray | None, extra: int, max_steps: int) -> np.ndarray:
    """int32 steps from `seeds` through `domain` (8-connected), -1 where not reached; stops
    `extra` steps after the wave first touches `stop` (or when it dies out). Each step works on
    the bounding box of the wave's front only (a few OpenCV calls on a small window)."""
    h, w = domain.shape
    avail = cv2.bitwise_and(domain, cv2.bitwise_not(seeds))
    front = cv2.bitwise_and(seeds, domain)
    dist = np.full(domain.shape, -1, np.int32)
    dist[front > 0] = 0
    bx, by, bw, bh = cv2.boundingRect(front)
    if bw == 0:
        return dist
    fw = front[by:by + bh, bx:bx + bw]
    left = -1
    for i in range(1, max_steps):
        x0, y0, x1, y1 = max(0, bx - 1), max(0, by - 1), min(w, bx + bw + 1), min(h, by + bh + 1)
        f = np.zeros((y1 - y0, x1 - x0), np.uint8)
        f[by - y0:by - y0 + bh, bx - x0:bx - x0 + bw] = fw
        av = avail[y0:y1, x0:x1]
        g = cv2.bitwise_and(cv2.dilate(f, _K3), av)
        gx, gy, gw, gh = cv2.boundingRect(g)
        if gw == 0:
            break
        np.subtract(av, g, out=av)
        dist[y0:y1, x0:x1][g > 0] = i
        if left < 0 and stop is not None and cv2.countNonZero(cv2.bitwise_and(g, stop[y0:y1, x0:x1])):
            left = extra
        elif left == 0:
            break
        elif left > 0:
            left -= 1
        bx, by, bw, bh = x0 + gx, y0 + gy, gw, gh
        fw = g[gy:gy + gh, gx:gx + gw]
    return dist


def _disc(shape, centre, radius) -> np.ndarray:
    m = np.zeros(shape, np.uint8)
    cv2.circle(m, (int(round(centre[0])), int(round(centre[1]))), max(1, int(round(radius))), 255, -1)
    return m


def _nearest_reached(dist: np.ndarray, region: np.ndarray, target) -> tuple[int, int] | None:
    ys, xs = np.nonzero((dist >= 0) & (region > 0))
    if len(xs) == 0:
        return None
    k = int(np.argmin((xs - target[0]) ** 2 + (ys - target[1]) ** 2))
    return int(xs[k]), int(ys[k])


def _backtrack(dist: np.ndarray, start: tuple[int, int]) -> list[tuple[int, int]]:
    """Cells from `start` down the wave's steps to a seed (step 0)."""
    d = dist.tolist()
    h, w = dist.shape
    x, y = start
    out = [(x, y)]
    cur = d[y][x]
    while cur > 0:
        best = None
        for dy in (-1, 0, 1):
            yy = y + dy
            if yy < 0 or yy >= h:
                continue
            row = d[yy]
            for dx in (-1, 0, 1):
                xx = x + dx
                if 0 <= xx < w and row[xx] == cur - 1:
                    # prefer the straight (4-neighbour) step: the path stays smoother
                    if best is None or (dx == 0 or dy == 0):
                        best = (xx, yy)
        if best is None:
            break
        x, y = best
        out.append(best)
        cur -= 1
    return out


def marker_path(mask: np.ndarray, offset, markers: np.ndarray, reach_px: float, scale: int = 2,
                half_width: float | None = None) -> RodPath:
    """The path through the ROI `mask` (top-left at image pixel `offset`) that joins the mask
    near `markers[0]` (right) to the mask near `markers[1]` (left); see the module docstring.
    `reach_px`: how far from its marker a rod end may lie."""
    s = max(1, int(scale))
    h, w = mask.shape
    off = np.asarray(offset, float)
    small = cv2.resize(mask, (max(1, w // s), max(1, h // s)), interpolation=cv2.INTER_AREA) if s > 1 else mask
    _, small = cv2.threshold(small, 100, 255, cv2.THRESH_BINARY)
    core = cv2.erode(small, _CROSS)
    mk = (np.asarray(markers, float) - off - (s - 1) / 2.0) / s  # marker positions in cells
    rr = reach_px / s
    reg_r, reg_l = _disc(small.shape, mk[0], rr), _disc(small.shape, mk[1], rr)
    max_steps = int(4 * (small.shape[0] + small.shape[1]))
    domains = (core, small) if half_width is None or half_width >= 1.5 * s else (small,)
    for domain in domains:
        if not cv2.countNonZero(cv2.bitwise_and(domain, reg_r)):
            continue
        d1 = _wave(domain, reg_r, reg_l, int(2 * rr) + 2, max_steps)
        tip_l = _nearest_reached(d1, reg_l, mk[1])
        if tip_l is None:
            continue
        seed = np.zeros_like(domain)
        seed[tip_l[1], tip_l[0]] = 255
        d2 = _wave(domain, seed, reg_r, int(2 * rr) + 2, max_steps)
        tip_r = _nearest_reached(d2, reg_r, mk[0])
        if tip_r is None:
            continue
        cells = np.array(_backtrack(d2, tip_r), float)
        return RodPath(cells * s + (s - 1) / 2.0 + off)
    # no path: say how far the mask from the right marker gets towards the left one
    d1 = _wave(small, reg_r, None, 0, max_steps)
    ys, xs = np.nonzero(d1 >= 0)
    if len(xs) == 0:
        if not cv2.countNonZero(cv2.bitwise_and(small, reg_l)):
            return RodPath(None, f"no rod near either marker (none within {reach_px:.0f} px)")
        return RodPath(None, f"no rod near the right marker (none within {reach_px:.0f} px of "
                             f"({markers[0][0]:.0f}, {markers[0][1]:.0f}))")
    k = int(np.argmin((xs - mk[1][0]) ** 2 + (ys - mk[1][1]) ** 2))
    reached = np.array([xs[k], ys[k]], float) * s + (s - 1) / 2.0 + off
    gap = float(np.hypot(*(reached - markers[1]))) - reach_px
    return RodPath(None, f"no rod joins the markers: the mask from the right marker stops at ({reached[0]:.0f}, "
                         f"{reached[1]:.0f}), {max(gap, 0):.0f} px short of the left marker's reach (rod cut, "
                         "covered, or not segmented there)", reached)


def band(shape, chain: np.ndarray, offset, radius: float) -> np.ndarray:
    """uint8 0/255 ROI image of the pixels within ~`radius` of the polyline `chain` (image px)."""
    out = np.zeros(shape, np.uint8)
    poly = np.round((np.asarray(chain, float) - np.asarray(offset, float)) * 16).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(out, [poly], False, 255, 2 * int(np.ceil(radius)) + 1, cv2.LINE_8, 4)
    return out


def _chain50(chain) -> np.ndarray:
    """The chain as 50 points (as it is already with the default `n_points`)."""
    c = np.asarray(chain, float)
    return c if len(c) == 50 else resample_polyline(c, 50)


def split(mask: np.ndarray, chain: np.ndarray, offset, radius: float, min_piece_px: int,
          junctions: bool = True) -> Selection:
    """The mask split into the rod (pixels within `radius` of `chain`) and clutter (the rest), with
    (`junctions`) the places where clutter touches the rod: the clutter pieces of at least
    `min_piece_px` pixels adjacent to the rod, where they meet it and at what angle to the chain."""
    b = band(mask.shape, chain, offset, radius)
    rod = cv2.bitwise_and(mask, b)
    clutter = cv2.subtract(mask, b)
    if not junctions:
        return Selection(rod, clutter, 0, [])
    # the pieces, labelled on the clutter shrunk 2x (4x fewer pixels; a piece thinner than 2 px is
    # no piece), looked up at full resolution through the shrink
    n, lab, stats, _ = cv2.connectedComponentsWithStats(np.ascontiguousarray(clutter[::2, ::2]), connectivity=8)
    big = stats[:, cv2.CC_STAT_AREA] * 4 >= min_piece_px
    big[0] = False
    found = []
    if big.any():
        touch = cv2.bitwise_and(cv2.dilate(rod, _K3, iterations=2), clutter)
        nz = cv2.findNonZero(touch)
        if nz is not None:
            pts: np.ndarray = nz.reshape(-1, 2)  # int32 (u, v) (cv2's stubs: any number type)
            labs = lab[pts[:, 1] // 2, pts[:, 0] // 2]
            keep = big[labs]
            pts, labs = pts[keep], labs[keep]
            if len(pts) > 600:  # (where they touch is clear from a subsample)
                k = int(np.ceil(len(pts) / 600))
                pts, labs = pts[::k], labs[::k]
            if len(pts):
                c = _chain50(chain) - np.asarray(offset, float)
                node = _sq_dist(pts.astype(np.float32), c.astype(np.float32)).argmin(axis=1)
                for i in np.unique(labs):
                    sel = labs == i
                    found.extend(_junctions_of(pts[sel], node[sel], lab, int(i), c, offset, radius))
    return Selection(rod, clutter, int(big.sum()), found)


def _sq_dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) squared distances between two sets of 2-D points, in their dtype: the
    same numbers as ((a[:, None] - b[None]) ** 2).sum(-1), without its (len(a), len(b), 2) arrays."""
    du = a[:, 0:1] - b[None, :, 0]
    dv = a[:, 1:2] - b[None, :, 1]
    du *= du
    dv *= dv
    du += dv
    return du


def _junctions_of(at: np.ndarray, node: np.ndarray, lab: np.ndarray, label: int, c: np.ndarray, offset,
                  radius: float):
    """[(u, v, angle_deg, label)] for each separate place where one clutter piece touches the rod
    (its touch pixels `at`, grouped by their nearest chain node `node`), the angle between the
    direction in which the piece leaves the rod (towards its pixels within 25 px of there and at
    least twice the band's radius from the chain) and the chain's; a stub or a fringe along the
    rod that gets no farther is no branch (90)."""
    order = np.flatnonzero(np.bincount(node, minlength=len(c)))  # (= np.unique(node))
    groups, cur = [], [order[0]]
    for k in order[1:]:
        if k - cur[-1] <= 3:
            cur.append(k)
        else:
            groups.append(cur)
            cur = [k]
    groups.append(cur)
    out = []
    h, w = lab.shape
    in_group = np.zeros(len(c), bool)
    for g in groups:
        in_group[:] = False
        in_group[g] = True
        sel = at[in_group[node]]
        p0 = sel.sum(axis=0) / float(len(sel))  # (integer sums: exactly the float mean)
        m = len(g) // 2  # (g ascending: its median node, rounded down)
        k = int(g[m]) if len(g) % 2 else (int(g[m - 1]) + int(g[m])) // 2
        t = c[min(k + 3, len(c) - 1)] - c[max(k - 3, 0)]  # the rod's direction over ~6 nodes
        t = t / max(float(np.hypot(*t)), 1e-9)
        # (lab is the shrunk labelling: the window in its cells, the pixels at their cell centres)
        x0, y0 = max(0, int(p0[0]) // 2 - 13), max(0, int(p0[1]) // 2 - 13)
        win = lab[y0:min(h, int(p0[1]) // 2 + 14), x0:min(w, int(p0[0]) // 2 + 14)] == label
        ys, xs = np.nonzero(win)
        ang = 90.0
        if len(xs):
            q = np.empty((len(xs), 2), np.float32)  # the cell centres, image px (small integers + 0.5: exact)
            q[:, 0] = xs
            q[:, 1] = ys
            q += (x0, y0)
            q *= 2.0
            q += 0.5
            cn = c[np.hypot(c[:, 0] - p0[0], c[:, 1] - p0[1]) < 60.0].astype(np.float32)
            if len(cn) == 0:
                cn = c.astype(np.float32)
            off_chain = np.sqrt(_sq_dist(q, cn).min(axis=1))
            far = off_chain >= 2.0 * radius + 2.0
            if far.sum() >= 2:  # a branch leaving the rod, not a fringe along it: its direction from here
                dv = np.add.reduce(q[far] - p0, axis=0) / float(far.sum())  # (np.mean's own sum and division)
                dv /= max(float(np.hypot(*dv)), 1e-9)
                ang = float(np.degrees(np.arccos(min(1.0, abs(float(dv @ t))))))
        out.append((float(p0[0] + offset[0]), float(p0[1] + offset[1]), ang, label))
    return out


def through_crossings(rod: np.ndarray, chain: np.ndarray, junctions: list, offset, half_width: float) -> np.ndarray:
    """The rod's pixels with the crossing objects taken out where they cross it: within
    2 × half-width + 6 px of each junction only the pixels within half-width + 1.5 px of the
    straight line through the crossing (from the chain's point before it to the one after) are
    kept — there the rod runs straight on through; the other object's pixels would pull the
    chain into a kink."""
    if not junctions:
        return rod
    c = _chain50(chain)
    R = 2.0 * half_width + 6.0
    r = int(np.ceil(R))
    out = rod.copy()
    off = np.asarray(offset, float)
    h, w = rod.shape[:2]
    for u, v, _, _ in junctions:
        d = np.hypot(c[:, 0] - u, c[:, 1] - v)
        inside = np.flatnonzero(d < R)
        if len(inside) == 0:
            continue
        a, b = max(int(inside[0]) - 1, 0), min(int(inside[-1]) + 1, len(c) - 1)
        cu, cv_ = int(round(u - off[0])), int(round(v - off[1]))
        # (only the zone's box changes: drawn in a window holding the zone and the whole line, which
        # OpenCV would otherwise clip to the window, the pixels are the same as on the whole ROI)
        ends = np.array([c[a], c[b]]) - off
        m = int(np.ceil(half_width + 1.5)) + 3
        x0 = max(min(cu - r, int(np.floor(ends[:, 0].min())) - m), 0)
        y0 = max(min(cv_ - r, int(np.floor(ends[:, 1].min())) - m), 0)
        x1 = min(max(cu + r + 1, int(np.ceil(ends[:, 0].max())) + m + 1), w)
        y1 = min(max(cv_ + r + 1, int(np.ceil(ends[:, 1].max())) + m + 1), h)
        if x0 >= x1 or y0 >= y1:
            continue
        zone = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.circle(zone, (cu - x0, cv_ - y0), r, 255, -1)
        line = band(zone.shape, np.array([c[a], c[b]]), off + (x0, y0), half_width + 1.5)
        win = out[y0:y1, x0:x1]
        win[...] = cv2.subtract(win, cv2.subtract(zone, line))
    return out
