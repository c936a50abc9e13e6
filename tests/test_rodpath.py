"""`rodpath`'s faster forms give the very pixels and numbers of the plain ones they replaced
(issue 23, frame → centerline ≤ 5 ms): the crossing zones drawn in a window, not on the whole ROI."""
from __future__ import annotations

import cv2
import numpy as np

from rodservo.controller.perception import rodpath


def _through_crossings_whole_roi(rod, chain, junctions, offset, half_width):
    """The plain form: each crossing's zone and line drawn on an ROI-sized image."""
    c = rodpath._chain50(chain)
    R = 2.0 * half_width + 6.0
    out = rod.copy()
    off = np.asarray(offset, float)
    for u, v, _, _ in junctions:
        inside = np.flatnonzero(np.hypot(c[:, 0] - u, c[:, 1] - v) < R)
        if len(inside) == 0:
            continue
        a, b = max(int(inside[0]) - 1, 0), min(int(inside[-1]) + 1, len(c) - 1)
        zone = np.zeros(rod.shape, np.uint8)
        cv2.circle(zone, (int(round(u - off[0])), int(round(v - off[1]))), int(np.ceil(R)), 255, -1)
        line = rodpath.band(rod.shape, np.array([c[a], c[b]]), offset, half_width + 1.5)
        out = cv2.subtract(out, cv2.subtract(zone, line))
    return out


def test_through_crossings_in_a_window_is_the_whole_roi_drawing():
    """Random chains (also running out of the ROI, where OpenCV clips the lines), rods and crossings."""
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 1.0, 50)[:, None]
    for _ in range(400):
        h, w = rng.integers(40, 300, 2)
        off = rng.integers(0, 200, 2).astype(float)
        p0, p1, pc = (rng.uniform(-20, [w + 20, h + 20]) for _ in range(3))
        chain = (1 - t) ** 2 * p0 + 2 * t * (1 - t) * pc + t ** 2 * p1 + off
        rod = np.where(rng.random((h, w)) < 0.5, 255, 0).astype(np.uint8)
        hw = rng.uniform(1.0, 8.0)
        js = [(*(chain[rng.integers(0, 50)] + rng.normal(0, 3, 2)), 60.0, 1) for _ in range(rng.integers(1, 4))]
        np.testing.assert_array_equal(rodpath.through_crossings(rod, chain, js, off, hw),
                                      _through_crossings_whole_roi(rod, chain, js, off, hw))


def test_squared_distances_are_the_broadcast_ones():
    rng = np.random.default_rng(1)
    for _ in range(200):
        a = (rng.random((rng.integers(1, 700), 2)) * 600).astype(np.float32)
        b = (rng.random((rng.integers(1, 50), 2)) * 600).astype(np.float32)
        np.testing.assert_array_equal(rodpath._sq_dist(a, b), ((a[:, None, :] - b[None]) ** 2).sum(-1))


def _straight_fit(u0, u1, v, hw):
    """A SOM fit of a straight horizontal rod of half-width `hw` from u0 to u1 at row v."""
    from rodservo.controller.perception.centerline import mask_points, som_fit

    m = np.zeros((200, 300), np.uint8)
    cv2.line(m, (u0, v), (u1, v), 255, 2 * hw + 1)
    pts = mask_points(m)
    init = np.stack([np.linspace(u1, u0, 50), np.full(50, float(v))], axis=1)
    return m, som_fit(pts, 50, init, iterations=2, expected_half_width=float(hw))


def test_the_edge_check_of_a_rod_picked_out_of_clutter_counts_only_the_rods_pixels():
    """The band that cuts the rod out around the previous chain is a few px wider than the rod: a
    piece of clutter beside the rod's end can run off the image inside it. Only the mask pixels
    near the fitted chain count at the edge; a rod that itself runs off the image is still refused."""
    from rodservo.controller.perception.image_pipeline import ImagePipeline

    pipe = ImagePipeline(width=300, height=200)
    roi = (0, 0, 300, 200)
    # the rod ends 12 px from the left edge; a dark piece beside its end reaches the edge, 7 px off the chain
    rod, fit = _straight_fit(12, 250, 100, 4)
    mask = rod.copy()
    mask[107:110, 0:20] = 255
    ok, reason, _ = pipe._check_mask(mask, roi, fit, 1.0)
    assert not ok and "left edge" in reason  # the whole band's pixels: the clutter counts
    ok, reason, _ = pipe._check_mask(mask, roi, fit, 1.0, edge_radius=4 + 2.0)
    assert ok, reason
    # a rod running off the image at the left: refused either way
    rod, fit = _straight_fit(0, 250, 100, 4)
    ok, reason, _ = pipe._check_mask(rod, roi, fit, 1.0, edge_radius=4 + 2.0)
    assert not ok and "runs off the image at the left edge" in reason
