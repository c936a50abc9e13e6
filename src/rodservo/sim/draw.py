"""Drawing primitives of the simulated camera, in pixels: anti-aliased rods and discs (coverage
arrays over their bounding boxes, exactly anti-aliased), fixed-point polygons, occluders, soft
`Shadow` regions, and the markers' table positions. Shared by the ideal renderer
(`rodservo.sim.camera`) and the webcam renderer (`rodservo.sim.webcam`); pure, no I/O.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

_SHIFT = 4  # fixed-point bits for sub-pixel drawing
_SCALE = float(1 << _SHIFT)


def marker_points_xy(grippers, offset: float) -> np.ndarray:
    """(2, 2) table positions of the markers behind each gripper pose (x, y, phi)."""
    g = np.asarray(grippers, dtype=float).reshape(-1, 3)
    return g[:, :2] - offset * np.stack([np.cos(g[:, 2]), np.sin(g[:, 2])], axis=1)


@dataclass
class Shadow:
    """A soft-edged shadow: image pixels inside `polygon_px` are multiplied by `factor`."""

    polygon_px: np.ndarray  # (K, 2) pixels
    factor: float = 0.7
    blur_px: float = 6.0


def _fix(uv: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(uv, dtype=float) * _SCALE).astype(np.int32).reshape(-1, 1, 2)


def _densify(poly: np.ndarray, max_len: float) -> np.ndarray:
    """Split segments longer than `max_len` (same geometry)."""
    p = np.asarray(poly, float)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    k = np.maximum(1, np.ceil(seg / max_len).astype(int))
    i = np.repeat(np.arange(len(seg)), k)
    f = (np.arange(len(i)) - np.repeat(np.cumsum(k) - k, k)) / np.repeat(k, k)
    return np.concatenate([p[i] + (p[i + 1] - p[i]) * f[:, None], p[-1:]], axis=0)


def polyline_distance_px(width: int, height: int, poly_px: np.ndarray, radius: float,
                         box: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """Exact distance [px] of pixel centres to a polyline, where it is below `radius` (+1);
    elsewhere +inf. float32 array over `box` = (u0, v0, u1, v1) (default: the whole image)."""
    u0, v0, u1, v1 = box if box is not None else (0, 0, width, height)
    bw, bh = u1 - u0, v1 - v0
    dist = np.full(bh * bw, np.inf, np.float32)
    p = np.asarray(poly_px, float).reshape(-1, 2)
    if len(p) == 1:
        p = np.concatenate([p, p])
    p = _densify(p, 3.0)
    a, b = p[:-1], p[1:]
    r = float(radius) + 1.0
    K = int(np.ceil(3.0 + 2 * r)) + 2
    corner = np.floor(np.minimum(a, b) - r).astype(np.int32)  # (S, 2)
    off = np.arange(K, dtype=np.int32)
    gu = corner[:, 0, None, None] + off[None, None, :]  # (S, 1, K)
    gv = corner[:, 1, None, None] + off[None, :, None]  # (S, K, 1)
    d = (b - a).astype(np.float32)
    l2 = np.maximum((d ** 2).sum(1), 1e-12)[:, None, None]
    ax, ay = a[:, 0, None, None].astype(np.float32), a[:, 1, None, None].astype(np.float32)
    dx, dy = d[:, 0, None, None], d[:, 1, None, None]
    ru, rv = gu - ax, gv - ay
    t = np.clip((ru * dx + rv * dy) / l2, 0.0, 1.0)
    du, dv = ru - t * dx, rv - t * dy
    dd = np.sqrt(du * du + dv * dv)
    gu, gv = np.broadcast_arrays(gu, gv)
    ok = (gu >= u0) & (gu < u1) & (gv >= v0) & (gv < v1) & (dd <= r)
    idx = ((gv[ok] - v0) * bw + (gu[ok] - u0)).astype(np.intp)  # intp: the fast path of ufunc.at
    np.minimum.at(dist, idx, dd[ok].astype(np.float32))
    return dist.reshape(bh, bw)


def _blend(img: np.ndarray, coverage: np.ndarray, color) -> None:
    ys, xs = np.nonzero(coverage > 0)
    if len(ys) == 0:
        return
    a = coverage[ys, xs][:, None]
    img[ys, xs] = np.round(img[ys, xs] * (1.0 - a) + np.asarray(color, float) * a).astype(np.uint8)


def _rod_box(width: int, height: int, rods_px, half: float):
    """(the polylines as (K, 2) arrays, the (u0, v0, u1, v1) box around them and `half` px; None outside the image)."""
    rods = [np.asarray(p, float).reshape(-1, 2) for p in rods_px]
    allp = np.concatenate(rods)
    lo = np.floor(allp.min(axis=0) - half - 2).astype(int)
    hi = np.ceil(allp.max(axis=0) + half + 3).astype(int)
    box = (max(0, lo[0]), max(0, lo[1]), min(width, hi[0]), min(height, hi[1]))
    return rods, (box if box[0] < box[2] and box[1] < box[3] else None)


def rod_coverage_px(width: int, height: int, rods_px, width_px: float):
    """(coverage, box) of a rod of `width_px` drawn along each polyline of `rods_px` (round ends,
    exact anti-aliasing: coverage = clip(width/2 + 0.5 − distance, 0, 1)), averaged over the
    polylines (one = a still rod; several = its motion during an exposure); box = (u0, v0, u1, v1)
    of the float32 coverage array. None when the rod is outside the image."""
    half = 0.5 * float(width_px)
    rods, box = _rod_box(width, height, rods_px, half)
    if box is None:
        return None
    cov = None
    for p in rods:
        c = np.clip(half + 0.5 - polyline_distance_px(width, height, p, half + 1.0, box), 0.0, 1.0)
        cov = c if cov is None else cov + c
    if len(rods) > 1:
        cov /= np.float32(len(rods))
    return cov, box


FILL_SUPERSAMPLE = 4  # the webcam rod's outline is filled at 4× resolution and area-averaged: 1/16 px² coverage steps
FILL_LEVEL = 240  # a filled sub-pixel's value: 16 × 15, so the two exact 2× area steps give 15 per covered sub-pixel


def rod_outline_px(poly_px: np.ndarray, half: float, cap_points: int = 9) -> np.ndarray:
    """Closed outline of the band within `half` px of a smooth polyline, with round ends: both
    sides offset along the vertices' normals, joined by half circles."""
    p = np.asarray(poly_px, float).reshape(-1, 2)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(p, axis=0), axis=1) > 1e-9])
    p = p[keep]
    if len(p) < 2:
        a = np.linspace(0.0, 2 * np.pi, 2 * cap_points, endpoint=False)
        return p[:1] + half * np.stack([np.cos(a), np.sin(a)], axis=1)
    d = np.gradient(p, axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    n = np.stack([-d[:, 1], d[:, 0]], axis=1)
    arc = np.linspace(0.0, np.pi, cap_points)[1:-1]

    def cap(c, normal):
        a0 = np.arctan2(normal[1], normal[0])
        return c + half * np.stack([np.cos(a0 - arc), np.sin(a0 - arc)], axis=1)

    return np.concatenate([p + half * n, cap(p[-1], n[-1]), (p - half * n)[::-1], cap(p[0], -n[0])])


def rod_fill_levels_px(width: int, height: int, rods_px, width_px: float):
    """(levels, box): the rod's coverage as in `rod_fill_coverage_px`, as uint8 levels (coverage
    × `FILL_LEVEL`, exact: 15 per covered sub-pixel) when one polyline is given, else float32
    levels averaged over the polylines; box = (u0, v0, u1, v1). None outside the image.

    Each outline is filled at `FILL_SUPERSAMPLE`× resolution with `FILL_LEVEL` and brought down
    by two 2× area averages (exact: every step's sums divide evenly), ≈ 8× cheaper than one 4×
    area resize and the same coverage to 1/510."""
    half = 0.5 * float(width_px)
    rods, box = _rod_box(width, height, rods_px, half)
    if box is None:
        return None
    k = FILL_SUPERSAMPLE
    bw, bh = box[2] - box[0], box[3] - box[1]
    o = np.array(box[:2], float) - 0.5 + 0.5 / k  # pixel centres at integers: sub-pixel centres at (i + 0.5) / k - 0.5
    layer = np.zeros((bh * k, bw * k), np.uint8)
    cov: np.ndarray | None = None
    for p in rods:
        if cov is not None:
            layer[:] = 0
        cv2.fillPoly(layer, [_fix((rod_outline_px(p, half - 0.5 / k) - o) * k)], FILL_LEVEL, cv2.LINE_8, _SHIFT)  # (a
        # fill takes the sub-pixels its edge touches: half of one more each side)
        c = cv2.resize(cv2.resize(layer, (2 * bw, 2 * bh), interpolation=cv2.INTER_AREA), (bw, bh),
                       interpolation=cv2.INTER_AREA)
        if len(rods) == 1:
            return c, box
        cov = c.astype(np.float32) if cov is None else cv2.add(cov, c, dtype=cv2.CV_32F)
    cov *= np.float32(1.0 / len(rods))
    return cov, box


def rod_fill_coverage_px(width: int, height: int, rods_px, width_px: float):
    """(coverage, box) as `rod_coverage_px`, from each polyline's outline (`rod_outline_px`)
    filled at `FILL_SUPERSAMPLE`× resolution and averaged down (the area of each pixel the rod
    covers: the same width at every angle, the same edge position): a fraction of the exact
    sweep's cost, for the webcam renderer (the ideal renderer keeps the exact sweep, bit for
    bit). Smooth rods only (a bend tighter than half the width would fold the outline)."""
    drawn = rod_fill_levels_px(width, height, rods_px, width_px)
    if drawn is None:
        return None
    levels, box = drawn
    return levels.astype(np.float32) * np.float32(1.0 / FILL_LEVEL), box


def draw_rod_px(image: np.ndarray, rod_px: np.ndarray, width_px: float, color) -> None:
    """Draw the rod in place: pixels within width/2 of the polyline (round ends), exact
    anti-aliasing (coverage = clip(width/2 + 0.5 − distance, 0, 1))."""
    h, w = image.shape[:2]
    drawn = rod_coverage_px(w, h, [rod_px], width_px)
    if drawn is not None:
        cov, box = drawn
        _blend(image[box[1]:box[3], box[0]:box[2]], cov, color)


def disc_coverage_px(width: int, height: int, centers_px, radius_px: float):
    """(coverage, (u0, v0, u1, v1)) of an anti-aliased disc, averaged over its `centers_px`
    (one = still; several = moving during an exposure); None outside the image."""
    cs = np.atleast_2d(np.asarray(centers_px, float))
    r = float(radius_px)
    u0, v0 = max(0, int(np.floor(cs[:, 0].min() - r - 2))), max(0, int(np.floor(cs[:, 1].min() - r - 2)))
    u1, v1 = min(width, int(np.ceil(cs[:, 0].max() + r + 3))), min(height, int(np.ceil(cs[:, 1].max() + r + 3)))
    if u0 >= u1 or v0 >= v1:
        return None
    vv, uu = np.mgrid[v0:v1, u0:u1]
    cov = np.clip(r + 0.5 - np.hypot(uu - cs[0, 0], vv - cs[0, 1]), 0.0, 1.0)
    for c in cs[1:]:
        cov = cov + np.clip(r + 0.5 - np.hypot(uu - c[0], vv - c[1]), 0.0, 1.0)
    if len(cs) > 1:
        cov = cov / len(cs)
    return cov, (u0, v0, u1, v1)


def draw_disc_px(image: np.ndarray, center_px, radius_px: float, color) -> None:
    """A filled anti-aliased disc, in place."""
    h, w = image.shape[:2]
    drawn = disc_coverage_px(w, h, [center_px], radius_px)
    if drawn is not None:
        cov, (u0, v0, u1, v1) = drawn
        _blend(image[v0:v1, u0:u1], cov, color)


def draw_overlays(img: np.ndarray, style, occluders=None, shadows=None) -> np.ndarray:
    """Occluders drawn on top (in place), then `Shadow` regions and the defocus blur (`blur_px`);
    returns the image (a new array when shadows or blur apply)."""
    for occ in occluders or ():
        _draw_occluder(img, occ, style.occluder_color)
    if shadows:
        img = apply_shadows(img, shadows)
    if style.blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), style.blur_px)
    return img


def apply_shadows(img: np.ndarray, shadows) -> np.ndarray:
    """The image darkened by `Shadow` regions (a new array)."""
    height, width = img.shape[:2]
    gain = np.ones((height, width), np.float32)
    for sh in shadows:
        layer: np.ndarray = np.zeros((height, width), np.float32)
        cv2.fillPoly(layer, [_fix(sh.polygon_px)], 1.0, cv2.LINE_AA, _SHIFT)
        if sh.blur_px > 0:
            layer = cv2.GaussianBlur(layer, (0, 0), sh.blur_px)
        gain *= 1.0 - (1.0 - sh.factor) * layer
    return np.clip(img.astype(np.float32) * gain[..., None], 0, 255).astype(np.uint8)


def _draw_occluder(img: np.ndarray, occ, default_color) -> None:
    """An occluder: a (K, 2) pixel polygon, or a dict {'center': (u, v), 'radius': r[, 'color']}
    or {'polygon': (K, 2)[, 'color']}."""
    if isinstance(occ, dict):
        color = occ.get("color", default_color)
        if "polygon" in occ:
            cv2.fillPoly(img, [_fix(occ["polygon"])], tuple(int(c) for c in color), cv2.LINE_AA, _SHIFT)
        else:
            draw_disc_px(img, occ["center"], float(occ["radius"]), color)
    else:
        cv2.fillPoly(img, [_fix(occ)], tuple(int(c) for c in default_color), cv2.LINE_AA, _SHIFT)
