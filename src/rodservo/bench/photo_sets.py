"""Labelled photograph sets for `rodservo bench photos`, made from public datasets' layouts.

`rodservo bench photos` reads folders in the format of the cables dataset (``NAME.jpg`` +
``NAME.txt`` with one polyline per cable + optional ``NAME_mask_K.png``). This module writes
such folders from other layouts and makes more cases from them:

- **instance masks → polylines** (`trace_centerline`): the mask thinned to a skeleton
  (Zhang–Suen), its spurs pruned, and the skeleton walked from one end to the other, straight on
  through every junction (the branch that continues the incoming direction best: where the rod
  crosses itself or another rod) and across short gaps that continue the rod's direction (where
  another rod lies over it and owns the pixels of the crossing);
- **cut cases** (`cut_case`): a cable whose ends leave the frame (most cables of these
  datasets) becomes a rod of the rig's kind: the longest stretch of it whose ends and markers
  lie in the frame, its ends at least half its length apart, and the rest of the cable painted
  out (`cv2.inpaint` over its pixels). The painted-out strip is where the markers and the
  grippers sit on a real rig; the rod's own pixels, the table and every other cable are the
  photograph's;
- **table textures** (`table_texture`): a photograph with every cable painted out, to render
  frames of the simulated webcam on (`rodservo.bench.photos` `--render`).

Formats read (`python bench/photo_sets.py FORMAT SRC DST`):

- ``cables``: the cables dataset itself (``NAME.jpg``, ``NAME.txt``, ``NAME_mask_K.png``); only
  the cut cases are written (its uncut ones `bench photos` reads in place);
- ``mbest``: StructuresComp/mBEST ``dataset/S1..S3`` (``images/imgK.jpg`` +
  ``gt_labels/imgK.npy``, instance ids per pixel);
- ``ewd``: FASTDLO's EWD test set as CVF-DLO ships it (``test_imgs/X.png`` +
  ``test_labels/X.png``, one colour per instance).

Written: ``DST/NAME.png`` (the photograph, or the cut case's painted one), ``DST/NAME.txt``
(the polylines; a line ``# cases: K`` says which cable is the case, the others are there for the
clean / cluttered split), ``DST/NAME_mask_K.png``. Nothing of a dataset is written into the
repository.

Pure numpy / OpenCV, no I/O except the `write_*` functions and the script.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from rodservo.controller.perception.centerline import zhang_suen_thinning
from rodservo.cvio import read_image, write_image
from rodservo.geometry import polyline_length, resample_polyline

_NB = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


# --------------------------------------------------------------------------------------------
# instance mask → centerline polyline


def _skeleton(mask: np.ndarray) -> np.ndarray:
    """bool skeleton of a bool mask (Zhang–Suen on the mask's bounding box)."""
    m = mask.astype(np.uint8)
    x, y, w, h = cv2.boundingRect(m)
    out = np.zeros(mask.shape, bool)
    if w == 0:
        return out
    x0, y0 = max(0, x - 2), max(0, y - 2)
    x1, y1 = min(mask.shape[1], x + w + 2), min(mask.shape[0], y + h + 2)
    out[y0:y1, x0:x1] = zhang_suen_thinning(m[y0:y1, x0:x1])
    return out


@dataclass
class _Edge:
    a: int  # node ids
    b: int
    px: np.ndarray  # (K, 2) float (u, v) from node a to node b


def _crossing_number(skel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(neighbour count, crossing number) per pixel of a bool skeleton: the crossing number is the
    number of 0 → 1 transitions around the pixel's 8 neighbours (1 an end, 2 a run, 3+ a junction)."""
    p = np.pad(skel.astype(np.uint8), 1)
    ring = [p[:-2, 1:-1], p[:-2, 2:], p[1:-1, 2:], p[2:, 2:], p[2:, 1:-1], p[2:, :-2], p[1:-1, :-2], p[:-2, :-2]]
    count = np.zeros(skel.shape, np.int16)
    cn = np.zeros(skel.shape, np.int16)
    for i, r in enumerate(ring):
        count += r
        cn += (r == 0) & (ring[(i + 1) % 8] == 1)
    return count, cn


def _bfs_path(pixels: set, start) -> list:
    """The pixels of a branch ordered from `start` to the farthest pixel (a BFS parent chain)."""
    from collections import deque

    prev = {start: None}
    q = deque([start])
    last = start
    while q:
        c = q.popleft()
        last = c
        x, y = c
        for dy, dx in _NB:
            r = (x + dx, y + dy)
            if r in pixels and r not in prev:
                prev[r] = c
                q.append(r)
    out = [last]
    while prev[out[-1]] is not None:
        out.append(prev[out[-1]])
    return out[::-1]


def _graph(skel: np.ndarray):
    """(node positions, node kinds ('end' / 'junction'), edges) of a skeleton: its junction pixels
    (crossing number 3+) grown by one pixel and grouped into nodes, its ends
    (one neighbour) nodes, and each remaining branch (an 8-connected run) an edge between the
    nodes at its two ends; a closed loop gets a node of its own."""
    count, cn = _crossing_number(skel)
    sk = skel.astype(np.uint8)
    junc = (cn >= 3) & skel
    jgrow = (cv2.dilate(junc.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0) & skel
    nj, jlab = cv2.connectedComponents(jgrow.astype(np.uint8), connectivity=8)
    nodes = [np.array([0.0, 0.0])] * 0
    kinds: list[str] = []
    jnode = {}
    for k in range(1, nj):
        ys, xs = np.nonzero(jlab == k)
        jnode[k] = len(nodes)
        nodes.append(np.array([xs.mean(), ys.mean()]))
        kinds.append("junction")
    rest = (sk > 0) & ~jgrow
    nb, blab = cv2.connectedComponents(rest.astype(np.uint8), connectivity=8)
    jl_pad = np.pad(jlab, 1)
    _, rest_cn = _crossing_number(rest)
    edges: list[_Edge] = []
    for k in range(1, nb):
        ys, xs = np.nonzero(blab == k)
        pix = set(zip(xs.tolist(), ys.tolist(), strict=True))
        # the branch's extremities: its pixels with a crossing number of at most 1 within it
        ext = [(x, y) for x, y in pix if rest_cn[y, x] <= 1]
        if not ext:  # a closed loop
            start = next(iter(pix))
            path = _bfs_path(pix, start)
            node = len(nodes)
            nodes.append(np.array(start, float))
            kinds.append("junction")
            edges.append(_Edge(node, node, np.array(path + [start], float)))
            continue
        path = _bfs_path(pix, ext[0])
        path = _bfs_path(pix, path[-1])  # (from one extremity to the farthest: the whole run)
        ends = []
        for x, y in (path[0], path[-1]):
            win = jl_pad[y:y + 3, x:x + 3]
            touch = [int(v) for v in np.unique(win) if v > 0]
            if touch:
                ends.append(jnode[touch[0]])
            else:
                ends.append(len(nodes))
                nodes.append(np.array((x, y), float))
                kinds.append("end")
        px = np.array(path, float)
        if kinds[ends[0]] == "junction":
            px = np.concatenate([nodes[ends[0]][None], px])
        if kinds[ends[1]] == "junction":
            px = np.concatenate([px, nodes[ends[1]][None]])
        edges.append(_Edge(ends[0], ends[1], px))
    return nodes, kinds, edges


def _direction(px: np.ndarray, span: float) -> np.ndarray:
    """Unit vector from px[0] towards the point ~`span` px along the run (the run's direction at its start)."""
    d = np.linalg.norm(np.diff(px, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(d)])
    k = int(np.searchsorted(s, span))
    k = min(max(k, 1), len(px) - 1)
    v = px[k] - px[0]
    n = float(np.hypot(*v))
    return v / n if n > 1e-9 else np.zeros(2)


def _prune(nodes, kinds, edges, min_len: float):
    """Drop spurs: edges from an end node to a junction shorter than `min_len`."""
    changed = True
    while changed:
        changed = False
        deg = np.zeros(len(nodes), int)
        for e in edges:
            deg[e.a] += 1
            deg[e.b] += 1
        keep = []
        for e in edges:
            spur = ((kinds[e.a] == "end" and deg[e.b] >= 3) or (kinds[e.b] == "end" and deg[e.a] >= 3))
            if spur and polyline_length(e.px) < min_len:
                changed = True
                continue
            keep.append(e)
        edges = keep
    return edges


def _fill_holes(m: np.ndarray, max_area: float) -> np.ndarray:
    """The mask with its holes smaller than `max_area` filled (specular highlights, label noise; a
    loop the rod makes encloses more)."""
    inv = (~m).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(inv, connectivity=4)
    out = m.copy()
    h, w = m.shape
    for k in range(1, n):
        x, y, bw, bh, a = stats[k]
        if a < max_area and x > 0 and y > 0 and x + bw < w and y + bh < h:
            out |= lab == k
    return out


def trace_centerline(mask: np.ndarray, width: float | None = None, border: int = 3) -> np.ndarray | None:
    """(K, 2) polyline (u, v) along the rod of a bool instance mask, from one end to the other,
    through its crossings (module docstring); None when the mask holds no rod. `width`: the
    rod's width (else from the mask: 2 × area / skeleton length)."""
    m = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)) > 0
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m.astype(np.uint8), connectivity=8)
    keep = np.zeros(n, bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= 40
    m = keep[np.asarray(lab, np.intp)]
    if not m.any():
        return None
    m = _fill_holes(m, 20.0 * (width or 8.0) ** 2)
    skel = _skeleton(m)
    if skel.sum() < 10:
        return None
    if width is None:
        width = max(2.0, float(m.sum()) / max(float(skel.sum()), 1.0))
    nodes, kinds, edges = _graph(skel)
    edges = _prune(nodes, kinds, edges, max(1.5 * width, 8.0))
    if not edges:
        return None
    # merge junction nodes joined by a short edge (an X crossing thins into two 3-way junctions)
    parent = list(range(len(nodes)))

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    short = max(1.2 * width, 6.0)
    for e in edges:
        if e.a != e.b and kinds[e.a] == "junction" and kinds[e.b] == "junction" and polyline_length(e.px) < short:
            parent[root(e.a)] = root(e.b)
    edges = [e for e in edges if not (e.a != e.b and root(e.a) == root(e.b) and polyline_length(e.px) < short)]
    for e in edges:
        e.a, e.b = root(e.a), root(e.b)
    h, w = mask.shape
    inc: dict[int, list] = {}
    for i, e in enumerate(edges):
        inc.setdefault(e.a, []).append((i, False))
        inc.setdefault(e.b, []).append((i, True))
    ends = [k for k, lst in inc.items() if len(lst) == 1]
    span = max(2.0 * width, 12.0)

    def oriented(i, rev):
        return edges[i].px[::-1] if rev else edges[i].px

    def walk(start: int) -> list[np.ndarray]:
        """From end node `start`: the runs, in order."""
        i, rev = inc[start][0]
        out, used = [], set()
        for _ in range(4 * len(edges) + 4):
            run = oriented(i, rev)
            out.append(run)
            used.add(i)
            node = edges[i].a if rev else edges[i].b
            d_in = -_direction(run[::-1], span)  # direction of travel into the node
            cands = [(j, r) for j, r in inc.get(node, []) if not (j == i and r != rev)]
            cands = [(j, r) for j, r in cands if j not in used or len(inc.get(node, [])) >= 4]
            best, bs = None, -2.0
            for j, r in cands:
                if j == i:
                    continue
                d_out = _direction(oriented(j, r), span)
                s = float(d_in @ d_out)
                if s > bs and j not in used:
                    best, bs = (j, r), s
            others = [c for c in cands if c[0] != i and c[0] not in used]
            if best is not None and (bs > 0.3 or len(others) == 1):  # (one way on: no choice to make)
                i, rev = best
                continue
            # an end (or no straight continuation): bridge a gap that continues the direction
            p = run[-1]
            if border <= p[0] < w - border and border <= p[1] < h - border:
                gap_best, gd = None, 5.0 * width + 20.0
                for k in ends:
                    if k == start or k == node:
                        continue
                    j, r = inc[k][0]
                    if j in used:
                        continue
                    q = oriented(j, r)
                    v = q[0] - p
                    dist = float(np.hypot(*v))
                    if dist < 1e-9 or dist > gd:
                        continue
                    ahead, along = float(v @ d_in) / dist, float(_direction(q, span) @ d_in)
                    lateral = abs(float(v[0] * d_in[1] - v[1] * d_in[0]))
                    straight = ahead >= 0.8 and along >= 0.7
                    beside = ahead >= 0.6 and along >= 0.85 and lateral <= 1.5 * width
                    if not (straight or beside):
                        continue
                    gap_best, gd = (j, r), dist
                if gap_best is not None:
                    i, rev = gap_best
                    continue
            break
        return out

    best, best_len = None, -1.0
    for s in ends or [edges[0].a]:
        if s not in inc:
            continue
        runs = walk(s)
        pts = np.concatenate(runs)
        L = polyline_length(pts)
        if L > best_len:
            best, best_len = pts, L
    if best is None:
        return None
    # smooth (the skeleton's pixel steps), resample every ~2 px
    keep = np.concatenate([[True], np.linalg.norm(np.diff(best, axis=0), axis=1) > 1e-9])
    best = best[keep]
    n = max(2, int(np.ceil(polyline_length(best) / 2.0)) + 1)
    p = resample_polyline(best, n)
    if len(p) >= 7:
        k = np.ones(5) / 5.0
        sm = np.stack([np.convolve(np.pad(p[:, j], 2, mode="edge"), k, mode="valid") for j in (0, 1)], axis=1)
        sm[:2], sm[-2:] = p[:2], p[-2:]
        p = sm
    return _extend_ends(p, m, width)


def _extend_ends(p: np.ndarray, m: np.ndarray, width: float) -> np.ndarray:
    """The polyline's ends moved out along their tangents to the mask's extent minus half the
    width (a skeleton stops short of the tips by about half the width)."""
    out = [p]
    h, w = m.shape
    for end in (0, -1):
        q = p if end == 0 else p[::-1]
        t = -_direction(q, 10.0)
        e = q[0]
        s = 0.0
        while s < 3.0 * width:
            x = e + (s + 1.0) * t
            xi, yi = int(round(x[0])), int(round(x[1]))
            if not (0 <= xi < w and 0 <= yi < h) or not m[yi, xi]:
                break
            s += 1.0
        ext = max(0.0, s - 0.5 * width + 0.5)
        if ext > 0.5:
            tip = e + ext * t
            out = [tip[None, :], *out] if end == 0 else [*out, tip[None, :]]
    return np.concatenate(out)


# --------------------------------------------------------------------------------------------
# cut cases


MARKER_OFFSET = 30.0
MARKER_RADIUS = 9


def _arc(p: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])


def _tangent_out(p: np.ndarray, i: int, s: np.ndarray, back: float = 15.0, first: bool = True) -> np.ndarray:
    """Unit vector out of the stretch at index i (its first end when `first`, else its last)."""
    if first:
        j = int(np.searchsorted(s, s[i] + back))
        j = min(j, len(p) - 1)
        d = p[i] - p[j]
    else:
        j = int(np.searchsorted(s, s[i] - back)) - 1
        j = max(j, 0)
        d = p[i] - p[j]
    n = float(np.hypot(*d))
    return d / n if n > 1e-9 else np.array([1.0, 0.0])


def cut_stretch(p: np.ndarray, size, others: np.ndarray | None = None, min_len: float = 200.0,
                max_len: float = 700.0, step: float = 8.0, clear_px: float = 30.0) -> tuple[int, int] | None:
    """(i, j) indices of the longest stretch p[i..j] (at most `max_len` px) that a rig could hold:
    both ends and the markers 30 px beyond them along the end tangents inside the frame (marker
    radius + 1 px from the border), the ends at least half its length apart, ends and markers off
    every other cable (`others`: bool H×W, the other cables' pixels dilated), and the rest of the
    cable (painted out) at least `clear_px` from the stretch (where the cable crossed itself the
    painting would leave a smear on it); None if none is at least `min_len`."""
    w, h = size
    s = _arc(p)
    if s[-1] < min_len:
        return None
    idx = np.unique(np.searchsorted(s, np.arange(0.0, s[-1], step)).clip(0, len(p) - 1))
    m = MARKER_RADIUS + 1

    def ok_point(q, margin):
        return margin <= q[0] < w - margin and margin <= q[1] < h - margin

    def free(q):
        if others is None:
            return True
        xi, yi = int(round(q[0])), int(round(q[1]))
        return not (0 <= xi < w and 0 <= yi < h) or not others[yi, xi]

    # pairs of points where the cable comes back near itself (a loop, a crossing): each (i, j) with
    # the two at least `clear_px` apart along it but nearer than that in the image
    q = p[idx]
    near = np.sqrt(((q[:, None] - q[None]) ** 2).sum(-1)) < clear_px
    near &= np.abs(s[idx][:, None] - s[idx][None]) > 2.0 * clear_px
    close = [(int(idx[a]), int(idx[b])) for a, b in zip(*np.nonzero(near), strict=True) if a < b]
    good_start = {}
    for i in idx:
        mk = p[i] + MARKER_OFFSET * _tangent_out(p, i, s, first=True)
        good_start[i] = ok_point(p[i], m) and ok_point(mk, m) and free(p[i]) and free(mk)
    best, bl = None, 0.0
    for a in idx:
        if not good_start[a]:
            continue
        for b in idx[::-1]:
            L = s[b] - s[a]
            if L < max(min_len, bl) or L > max_len:
                continue
            mk = p[b] + MARKER_OFFSET * _tangent_out(p, b, s, first=False)
            if not (ok_point(p[b], m) and ok_point(mk, m) and free(p[b]) and free(mk)):
                continue
            if np.hypot(*(p[b] - p[a])) < 0.5 * L:
                continue
            if not all(ok_point(q, 2) for q in p[a:b + 1:4]):
                continue
            if any((a <= i <= b) != (a <= j <= b) for i, j in close):  # (kept near a painted-out part)
                continue
            best, bl = (int(a), int(b)), L
            break
    return best


def cut_case(image: np.ndarray, p: np.ndarray, mask: np.ndarray, ij: tuple[int, int], width: float,
             radius: int = 5, grow: float = 5.0,
             others: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(painted image, the stretch's polyline, its mask): the cable's pixels off the stretch
    p[i..j] (those whose nearest point of the whole polyline lies outside it), grown by `grow` px
    (labels are often a little thinner than the cable, and its rim and shadow go with it) but not
    into the stretch or the `others` (bool H×W: the other cables' pixels), are painted out with
    `cv2.inpaint` (Telea); the stretch's own pixels stay."""
    i, j = ij
    h, w = mask.shape
    ys, xs = np.nonzero(mask)
    q = np.stack([xs, ys], axis=1).astype(np.float32)
    dense = p.astype(np.float32)
    near = np.empty(len(q), np.int64)
    for k in range(0, len(q), 20000):  # nearest polyline point of each mask pixel
        d2 = ((q[k:k + 20000, None, :] - dense[None, :, :]) ** 2).sum(-1)
        near[k:k + 20000] = d2.argmin(axis=1)
    inside = (near >= i) & (near <= j)
    kept = np.zeros((h, w), np.uint8)
    kept[ys[inside], xs[inside]] = 255
    # the stretch's band: its own pixels near the cut ends stay, cut square
    band = np.zeros((h, w), np.uint8)
    poly = np.round(p[i:j + 1] * 16).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(band, [poly], False, 255, int(np.ceil(width)) + 3, cv2.LINE_8, 4)
    keep = np.asarray(cv2.bitwise_and(kept, band))
    out = np.zeros((h, w), np.uint8)
    out[ys[~inside], xs[~inside]] = 255
    g = 2 * int(np.ceil(grow)) + 1
    grown = cv2.dilate(out, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (g, g)))
    off = np.asarray(cv2.subtract(grown, cv2.dilate(keep, np.ones((3, 3), np.uint8))))
    if others is not None:  # (the other cables stay as they are)
        off[others] = 0
    painted = cv2.inpaint(image, off, radius, cv2.INPAINT_TELEA)
    return painted, p[i:j + 1].copy(), keep > 0


def table_texture(image: np.ndarray, cables: np.ndarray, radius: int = 5) -> np.ndarray:
    """The photograph with every cable painted out (`cables`: bool H×W, grown by 4 px)."""
    m = cv2.dilate(cables.astype(np.uint8) * 255, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (9, 9)))
    return cv2.inpaint(image, m, radius, cv2.INPAINT_TELEA)


# --------------------------------------------------------------------------------------------
# dataset layouts


def ewd_instances(label: np.ndarray) -> list[np.ndarray]:
    """bool masks of the instances of an EWD label image (one BGR(A) colour per instance, black = none)."""
    bgr = label[:, :, :3] if label.ndim == 3 else cv2.cvtColor(label, cv2.COLOR_GRAY2BGR)
    flat = bgr.reshape(-1, 3)
    cols, inv, cnt = np.unique(flat, axis=0, return_inverse=True, return_counts=True)
    out = []
    for k, c in enumerate(cols):
        if c.max() < 10 or cnt[k] < 200:
            continue
        out.append(inv.reshape(bgr.shape[:2]) == k)
    return out


def mbest_instances(label: np.ndarray) -> list[np.ndarray]:
    """bool masks of the instances of an mBEST label array (0 = none, 1..K)."""
    return [label == k for k in np.unique(label) if k != 0 and (label == k).sum() >= 200]


def _width_of(mask: np.ndarray) -> float:
    dt = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 3)
    ridge = dt[(dt > 0) & (dt >= cv2.dilate(dt, np.ones((3, 3), np.uint8)))]
    return float(2.0 * np.median(ridge)) if ridge.size else 4.0


def write_case(dst: Path, name: str, image: np.ndarray, polylines: list[np.ndarray], masks: list[np.ndarray],
               cases: list[int] | None, header: list[str] | None = None) -> None:
    dst.mkdir(parents=True, exist_ok=True)
    if not write_image(dst / f"{name}.png", image):
        raise OSError(f"cannot write {dst / name}.png")
    lines = list(header or [])
    if cases is not None:
        lines.append("# cases: " + " ".join(str(k) for k in cases))
    for p in polylines:
        lines.append(f"{len(p)} " + " ".join(f"{x:.1f} {y:.1f}" for x, y in p))
    (dst / f"{name}.txt").write_text("\n".join(lines) + "\n")
    for k, m in enumerate(masks):
        write_image(dst / f"{name}_mask_{k}.png", m.astype(np.uint8) * 255)


def convert(fmt: str, src: Path, dst: Path, cut: bool = True, whole: bool = True, prefix: str = "",
            names: list[str] | None = None, log=print) -> dict:
    """Write the photographs of `src` (layout `fmt`) as labelled cases into `dst` (module
    docstring): each photograph with its traced polylines (`whole`), and one cut case per cable
    whose ends leave the frame (`cut`). Returns counts."""
    from rodservo.bench.photos import read_labels, usable

    items: list[tuple[str, Path, Path | None]] = []
    if fmt == "cables":
        for img in sorted(src.glob("*.jpg")) + sorted(src.glob("*.png")):
            if "_mask" in img.stem or not img.with_suffix(".txt").is_file():
                continue
            items.append((img.stem, img, None))
    elif fmt == "mbest":
        def number(f: Path) -> int:
            return int("".join(c for c in f.stem if c.isdigit()) or 0)

        for img in sorted((src / "images").glob("*.jpg"), key=number):
            lab = src / "gt_labels" / f"{img.stem}.npy"
            if lab.is_file():
                items.append((img.stem, img, lab))
    elif fmt == "ewd":
        for img in sorted((src / "test_imgs").glob("*.png")):
            lab = src / "test_labels" / img.name
            if lab.is_file():
                items.append((img.stem, img, lab))
    else:
        raise ValueError(f"unknown format {fmt!r}; one of cables, mbest, ewd")
    if names:
        items = [it for it in items if it[0] in names]
    counts = {"photographs": 0, "whole": 0, "cut": 0, "no_cut": 0}
    for stem, img_path, lab_path in items:
        image = read_image(img_path, cv2.IMREAD_COLOR)
        if image is None:
            continue
        h, w = image.shape[:2]
        if fmt == "cables":
            polys = read_labels(img_path.with_suffix(".txt"))
            masks = []
            for k in range(len(polys)):
                mp = img_path.with_name(f"{stem}_mask_{k}.png")
                mm = read_image(mp, cv2.IMREAD_GRAYSCALE) if mp.is_file() else None
                masks.append(mm > 0 if mm is not None and mm.shape == (h, w) else np.zeros((h, w), bool))
        else:
            if lab_path is None:
                continue
            if fmt == "mbest":
                masks = mbest_instances(np.load(lab_path))
            else:
                label = read_image(lab_path, cv2.IMREAD_UNCHANGED)
                if label is None:
                    continue
                masks = ewd_instances(label)
            polys = []
            keep = []
            for mk in masks:
                wd = _width_of(mk)
                p = trace_centerline(mk, wd)
                # (a trace much shorter than the mask is long stopped at a crossing it could not read: no label)
                if p is not None and polyline_length(p) > max(60.0, 0.8 * float(mk.sum()) / max(wd, 1.0)):
                    polys.append(p)
                    keep.append(mk)
            masks = keep
        counts["photographs"] += 1
        if whole and fmt != "cables":
            write_case(dst, f"{prefix}{stem}", image, polys, masks, None)
            counts["whole"] += 1
        if not cut:
            continue
        for k, p in enumerate(polys):
            if usable(p, (w, h))[0] or not masks[k].any():
                continue
            others_u8 = np.zeros((h, w), np.uint8)
            for j, mj in enumerate(masks):
                if j != k:
                    others_u8 |= mj.astype(np.uint8)
            others = cv2.dilate(others_u8, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (41, 41))) > 0
            width = _width_of(masks[k])
            ij = cut_stretch(p, (w, h), others)
            if ij is None:
                counts["no_cut"] += 1
                continue
            near_others = np.zeros((h, w), bool)
            for j, mj in enumerate(masks):
                if j != k:
                    near_others |= mj
            painted, stretch, smask = cut_case(image, p, masks[k], ij, width, others=near_others,
                                               grow=max(5.0, 1.2 * width))
            polys2 = [stretch] + [q for j, q in enumerate(polys) if j != k]
            masks2 = [smask] + [mj for j, mj in enumerate(masks) if j != k]
            write_case(dst, f"{prefix}{stem}_cut{k}", painted, polys2, masks2, [0])
            counts["cut"] += 1
        log(f"{stem}: {len(polys)} cables, {counts['cut']} cut cases so far")
    return counts


# --------------------------------------------------------------------------------------------
# frames of the simulated webcam on real tables


ROD_COLOURS = {  # BGR: dark and light, grey and coloured, as a lab's rods come
    "black": (35, 35, 38), "white": (225, 228, 230), "grey": (120, 120, 122), "red": (40, 40, 190),
    "blue": (170, 90, 40), "green": (60, 130, 50), "yellow": (40, 200, 215), "tan": (110, 160, 195),
    "orange": (30, 110, 225), "dark green": (40, 70, 35),
}


def textures_of(folder: Path, size=(640, 480), limit: int = 0) -> list[tuple[str, np.ndarray]]:
    """[(name, H×W×3 table)] of a labelled folder's photographs with every cable painted out
    (`table_texture`; its masks, grown by 4 px), scaled to cover `size` and cropped at the centre."""
    from rodservo.bench.photos import photographs, read_labels

    out = []
    w, h = size
    for img_path, txt in photographs(folder):
        if "_cut" in img_path.stem:
            continue
        image = read_image(img_path, cv2.IMREAD_COLOR)
        if image is None:
            continue
        H, W = image.shape[:2]
        cables = np.zeros((H, W), bool)
        for k in range(len(read_labels(txt))):
            mp = img_path.with_name(f"{img_path.stem}_mask_{k}.png")
            m = read_image(mp, cv2.IMREAD_GRAYSCALE) if mp.is_file() else None
            if m is not None and m.shape == (H, W):
                cables |= m > 0
        grown = cv2.dilate(cables.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (9, 9))) > 0
        tex = table_texture(image, grown)
        s = max(w / W, h / H)
        tex = cv2.resize(tex, (int(np.ceil(W * s)), int(np.ceil(H * s))), interpolation=cv2.INTER_AREA)
        y0, x0 = (tex.shape[0] - h) // 2, (tex.shape[1] - w) // 2
        out.append((img_path.stem, np.ascontiguousarray(tex[y0:y0 + h, x0:x0 + w])))
        if limit and len(out) >= limit:
            break
    return out


def render_frame(texture: np.ndarray, rod_colour, width_px: float, seed: int, steps: int = 60):
    """(frame, true centerline (100 points), rod mask) of the simulated webcam (the dry run's
    `webcam` preset: grippers, markers on them, shadows, light, noise, MJPG) looking at the rod
    held by the arms from random start poses in their workspaces after `steps` frames of random
    arm motion, on the table `texture`."""
    from rodservo.config import load_config
    from rodservo.session import sim_rig

    cfg = load_config(None)
    cfg.perception.source = "image"
    cfg.perception.n_points = 100
    cam = cfg.camera.sim
    cam.preset = "webcam"
    cam.rod_color = [int(c) for c in rod_colour]
    cam.rod_width_px = float(width_px)
    cam.background = [int(c) for c in np.median(texture.reshape(-1, 3), axis=0)]
    cam.seed = int(seed)
    rng = np.random.default_rng(seed)
    for arm in cfg.robot.arms:  # a random shape: the grippers anywhere in their workspaces
        lo, hi = np.asarray(arm.workspace_min, float), np.asarray(arm.workspace_max, float)
        arm.start_pose = [float(x) for x in lo + (hi - lo) * rng.uniform(0.1, 0.9, 3)]
    clock, rig, _ = sim_rig(cfg)
    rig.robot.connect()
    renderer = rig.camera._webcam()
    renderer.table = np.ascontiguousarray(texture)
    renderer._backgrounds = None
    rig.camera.connect()
    v = rng.uniform(-1, 1, 6) * np.array([0.01, 0.01, 0.1, 0.01, 0.01, 0.1])
    frame = None
    try:
        for k in range(steps):
            clock.advance(1 / 30)
            rig.robot.read()
            if k % 15 == 0:
                v = rng.uniform(-1, 1, 6) * np.array([0.01, 0.01, 0.1, 0.01, 0.01, 0.1])
            rig.robot.send(v)
        for _ in range(3):  # (the camera renders on a read: the newest frame once the arms have moved)
            clock.advance(1 / 30)
            rig.robot.read()
            rig.robot.send(np.zeros(6))
            f = rig.camera.read_latest()
            if f is not None and f.image is not None:
                frame = f
    finally:
        rig.camera.disconnect()
        rig.robot.disconnect()
    if frame is None:
        return None
    mask = np.zeros(frame.image.shape[:2], np.uint8)
    poly = np.round(np.asarray(frame.truth) * 16).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(mask, [poly], False, 255, max(1, int(round(width_px))), cv2.LINE_8, 4)
    return frame.image, np.asarray(frame.truth, float), mask > 0


def render_set(src: Path, dst: Path, per_texture: int = 3, textures: int = 0, seed: int = 0, log=print) -> dict:
    """Frames of the simulated webcam on the tables of the labelled folder `src` (its cables
    painted out), `per_texture` rods each (colours and widths drawn from `ROD_COLOURS`, 6-12 px),
    written to `dst` as cases whose markers are in the frame (``# markers: in frame``)."""
    rng = np.random.default_rng(seed)
    names = list(ROD_COLOURS)
    n = 0
    for name, tex in textures_of(src, limit=textures):
        for j in range(per_texture):
            colour = names[int(rng.integers(len(names)))]
            width = float(rng.uniform(6.0, 12.0))
            out = render_frame(tex, ROD_COLOURS[colour], width, int(rng.integers(1 << 30)))
            if out is None:
                continue
            img, truth, mask = out
            dst.mkdir(parents=True, exist_ok=True)
            stem = f"{name}_r{j}_{colour.replace(' ', '_')}"
            write_case(dst, stem, img, [truth], [mask], None, header=["# markers: in frame"])
            n += 1
        log(f"{name}: {n} frames so far")
    return {"frames": n}
