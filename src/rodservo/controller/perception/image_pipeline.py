"""Camera frame → rod centerline (paper Section V-A), stateful, warm-started, with a verdict.

Steps, each timed (`CenterlineResult.timings`, seconds):

1. ``markers``: HSV segmentation of the red markers beside the grippers (on an image shrunk by
   `marker_search_scale`; hue and saturation bounds, and a value bound relative to the table
   around each blob, `segmentation.marker_mask`), the two largest compact blobs → two marker
   points, told apart as right (larger u, or nearest the previous right marker) and left.
2. ``segment``: the ROI that can hold the rod — around the previous chain when there is a
   valid one, else the ellipse with the markers as foci and the expected rod length (+ margin)
   as major axis, else the whole image — and the rod pixels in it: by default
   background-normalised (`rod_channel` divided by the table's brightness there, beyond
   halfway to `rod_contrast`: holds under gradients, shadows and dimming, see
   `segmentation.py`), or darker than `rod_value_max`, or inside an HSV range; the markers'
   discs are left out.
3. ``opening``: morphological opening, then connected components: specks are dropped, more than
   `validity.max_components` large pieces = a rod cut in two (occlusion). On a warm start the
   pieces that lie along the previous chain count as one (a rod cut in two by an occluder).
4. ``som``: the batch SOM (`controller.centerline.som_fit`), warm-started from the previous
   valid chain; oriented so that the first point is the one nearest the right marker.
5. ``checks``: `assess_centerline` (area, width bound, gaps, folds, length, width overall and
   per node, jump), the mask against the chain (`_check_mask`: at most
   `validity.max_outside_fraction` of the mask away from the chain, no rod running off the
   image), the chain against two things side by side (`_check_bands`: a rod and its shadow as
   dark and as neutral as it, segmented together) and the distance of each end to its marker; a
   warm start that fails the checks is
   retried once from a cold start. Never confidently wrong: a mask that holds more than the rod
   (a shadow, a dark object beside it) or less (a rod cut short) is invalid, also on the very
   first frame, before any size is learned.

Occlusion (a hand or a tool over part of the rod): on a warm start, the previous chain's nodes
with no rod pixel near them are *hidden*: they keep the previous chain's shape, moved with
their visible neighbours, and an occluded end stays where it was. This is accepted when the
hidden part is at most `validity.max_hidden_fraction` of the chain and the image over it is not
the table (`validity.occluder_min_contrast`; the table colour is the median of the ROI's
non-rod pixels) — table there means the rod was cut or moved. A cold start cannot bridge
anything: a rod in pieces is invalid, and a hidden end shows as a chain end off its usual
distance to the marker (`validity.max_end_shift_px`, learned at the first unoccluded frame).
`confidence` = the fraction of the chain seen × the checks' margin, so a partly hidden rod
gives a valid, continuous, but low-confidence centerline (the loop holds below
`perception.min_confidence`).

Clutter (beyond the paper, which segments a bare table): when the mask is in several pieces, or
one piece that is not the rod alone (the checks refuse it), the rod is the path through the
mask that joins the markers (`rodpath.marker_path` on a cold start; the band around the previous
chain on a warm one), the mask within the rod's width of it is the rod, and the rest is clutter:
counted (`CenterlineResult.clutter_pieces`), returned (`clutter`, drawn orange) and ignored.
Where clutter touches the rod (`junctions`) the rod is followed through when the other object
crosses it at a clear angle; another object meeting it at less than `validity.min_crossing_deg`,
or one object touching it in two places, is refused with the place named. Each chain end must lie
within reach of its marker (`validity.max_end_distance_px`, then the learned end distances). This
needs the rod's length: before it is known (configured, or learned from a clean frame) a mask in
pieces is refused as before, since a path to a red object that is not a marker could be a
confident, truncated centerline; `tuning.tune` (whose annotated image the user checks) sets
`tuning` to pick the rod out of clutter on the first frame and propose the length.

The expected rod length and width in pixels come from the config (`expected_length_px`,
`expected_width_px`: `rodservo snapshot --tune` proposes them) or are learned at the first
valid unoccluded frame (`reset(forget=True)` forgets them), as are the end-to-marker distances.
"""
from __future__ import annotations

import time

import cv2
import numpy as np

from rodservo.config.perception_schema import PerceptionConfig
from rodservo.controller.perception.centerline import (
    CenterlineResult,
    SOMFit,
    _margin,
    assess_centerline,
    chain_band,
    mask_outside_chain,
    mask_points,
    orient_chain,
    som_fit,
)
from rodservo.controller.perception.rodpath import marker_path, split, through_crossings
from rodservo.controller.perception.segmentation import (
    channel_image,
    gate_by_chroma,
    marker_blobs,
    marker_mask,
    normalised_mask,
)
from rodservo.geometry import polyline_length, resample_polyline

_perf = time.perf_counter


class ImagePipeline:
    """frame → markers → ROI → mask → opening → SOM → oriented, checked centerline."""

    def __init__(self, cfg: PerceptionConfig | None = None, width: int = 640, height: int = 480):
        self.cfg = cfg or PerceptionConfig()
        self.width, self.height = int(width), int(height)
        self._rings: dict = {}  # ring masks about a marker, by (inner, outer) radius (fill_markers)
        k = int(self.cfg.opening_px)
        self._kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)) if k >= 2 else None
        self.expected_length: float | None = self.cfg.expected_length_px
        self.expected_half_width: float | None = self._configured_half_width()
        self.marker_radii = np.zeros(0)  # (K,) px, of the markers `find_markers` returned last
        self.background: np.ndarray | None = None  # ROI-sized table brightness of the last `segment` ('normalised')
        self._channel: np.ndarray | None = None  # ROI-sized rod channel of the last `segment` ('normalised')
        self.expected_end_marker: np.ndarray | None = self._configured_end_distance()  # (2,) px: right end ↔ right
        # marker, left ↔ left (perception.expected_end_distance_px, else learned)
        self.tuning = False  # `tuning.tune`: pick the rod out of clutter before its length is known
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self, forget: bool = False) -> None:
        """Drop the warm start (next frame is a cold start); `forget` also drops learned sizes."""
        self._prev: np.ndarray | None = None  # last valid chain
        self._prev_markers: np.ndarray | None = None
        self._invalid_streak = 0
        self._via_path = False  # the last valid chain came from `_attempt_path` (clutter in view)
        if forget:
            self.expected_length = self.cfg.expected_length_px
            self.expected_half_width = self._configured_half_width()
            self.expected_end_marker = self._configured_end_distance()

    def _configured_half_width(self) -> float | None:
        w = self.cfg.expected_width_px
        return None if w is None else 0.5 * float(w)

    def _configured_end_distance(self) -> np.ndarray | None:
        d = self.cfg.expected_end_distance_px
        return None if d is None else np.asarray(d, float).copy()

    @property
    def previous(self) -> np.ndarray | None:
        return None if self._prev is None else self._prev.copy()

    # ------------------------------------------------------------------ steps
    def find_markers(self, image: np.ndarray) -> np.ndarray:
        """(K, 2) marker pixels, K ≤ 2, largest blobs first; with 2: row 0 right, row 1 left.

        With two markers found last time, each is first sought in a window around where it was
        (`validity.max_jump_px` + its diameter + the closing's kernel): the same pixels and the
        same rules as the whole image, at a fraction of the cost. The whole image is searched
        when a window holds no marker, two blobs of similar size, or one of a different size."""
        near = self._markers_near_previous(image)
        if near is not None:
            self.marker_radii = near[1]
            return near[0]
        c = self.cfg
        s = int(c.marker_search_scale)
        small = image if s == 1 else cv2.resize(image, (image.shape[1] // s, image.shape[0] // s),
                                                interpolation=cv2.INTER_NEAREST)
        hsv = cv2.cvtColor(small, cv2.COLOR_BGR2HSV)
        min_area = max(1.0, c.validity.min_marker_area_px / (s * s))
        m = marker_mask(hsv, c.marker_hsv_low, c.marker_hsv_high, c.marker_hue_wrap, c.marker_value_min_rel,
                        c.background_kernel_px / s, min_area)
        blobs = marker_blobs(m, min_area, c.validity.min_marker_fill)[:2]
        pts = np.array([b[1] for b in blobs], float).reshape(-1, 2) * s + (s - 1) / 2.0
        radii = np.array([b[2] for b in blobs], float) * s
        if len(pts) == 2:
            if self._prev_markers is not None:
                keep = np.linalg.norm(pts - self._prev_markers, axis=1).sum()
                swap = np.linalg.norm(pts[::-1] - self._prev_markers, axis=1).sum()
                if swap < keep:
                    pts, radii = pts[::-1], radii[::-1]
            elif pts[1, 0] > pts[0, 0]:
                pts, radii = pts[::-1], radii[::-1]
        self.marker_radii = radii
        return pts

    def _markers_near_previous(self, image: np.ndarray):
        """(points, radii) of the two markers found in windows around the previous ones, or None."""
        prev, radii = self._prev_markers, self.marker_radii
        if prev is None or len(prev) != 2 or len(radii) != 2:
            return None
        c = self.cfg
        s = int(c.marker_search_scale)
        h, w = image.shape[:2]
        min_area = max(1.0, c.validity.min_marker_area_px / (s * s))
        found: list[tuple[float, float]] = []
        rads: list[float] = []
        for (mu, mv), r in zip(prev, radii, strict=False):
            half = c.validity.max_jump_px + 2.0 * r + c.background_kernel_px + 2 * s
            u0, v0 = max(0, int(mu - half)) // s * s, max(0, int(mv - half)) // s * s
            u1, v1 = min(w, int(mu + half) + 1), min(h, int(mv + half) + 1)
            if u1 - u0 < 4 * s or v1 - v0 < 4 * s:
                return None
            if s == 1:
                small = image[v0:v1, u0:u1]
            else:  # (u0, v0 on the grid of s: the same pixels as the whole image's INTER_NEAREST shrink)
                nu, nv = (u1 - u0) // s, (v1 - v0) // s
                small = cv2.resize(image[v0:v0 + nv * s, u0:u0 + nu * s], (nu, nv), interpolation=cv2.INTER_NEAREST)
            hsv = cv2.cvtColor(small, cv2.COLOR_BGR2HSV)
            m = marker_mask(hsv, c.marker_hsv_low, c.marker_hsv_high, c.marker_hue_wrap, c.marker_value_min_rel,
                            c.background_kernel_px / s, min_area)
            blobs = marker_blobs(m, min_area, c.validity.min_marker_fill, need=1)
            if not blobs or (len(blobs) > 1 and blobs[1][0] > 0.5 * blobs[0][0]):
                return None
            a, (bu, bv), br = blobs[0]
            if not 0.5 <= (br * s) / max(r, 1e-9) <= 2.0:
                return None
            found.append((bu * s + u0 + (s - 1) / 2.0, bv * s + v0 + (s - 1) / 2.0))
            rads.append(br * s)
        pts = np.array(found, float)
        if np.hypot(*(pts[0] - pts[1])) < 2.0 * max(rads):  # (both windows found the same blob)
            return None
        return pts, np.array(rads, float)

    def roi(self, markers: np.ndarray, use_previous: bool = True) -> tuple[int, int, int, int]:
        """(u0, v0, u1, v1) of the region that can hold the rod (see module docstring)."""
        margin = float(self.cfg.roi_margin_px)
        if use_previous and self._prev is not None:
            pts = np.concatenate([self._prev, markers])
            lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
        elif self.expected_length and len(markers) == 2:
            c = markers.mean(axis=0)
            d = markers[0] - markers[1]
            half_d = 0.5 * float(np.hypot(*d))
            a = max(0.5 * self.expected_length, half_d) + margin
            b = np.sqrt(max(a * a - half_d * half_d, 0.0)) + margin
            th = np.arctan2(d[1], d[0])
            ex = np.sqrt((a * np.cos(th)) ** 2 + (b * np.sin(th)) ** 2)
            ey = np.sqrt((a * np.sin(th)) ** 2 + (b * np.cos(th)) ** 2)
            lo, hi = c - (ex, ey), c + (ex, ey)
        else:
            return 0, 0, self.width, self.height
        u0, v0 = max(0, int(np.floor(lo[0]))), max(0, int(np.floor(lo[1])))
        u1, v1 = min(self.width, int(np.ceil(hi[0])) + 1), min(self.height, int(np.ceil(hi[1])) + 1)
        return u0, v0, max(u0 + 1, u1), max(v0 + 1, v1)

    def segment(self, image: np.ndarray, roi, markers: np.ndarray | None = None) -> np.ndarray:
        """uint8 0/255 rod mask of the ROI crop (before opening); the `markers`' discs (as found
        by `find_markers`) are left out."""
        u0, v0, u1, v1 = roi
        crop = image[v0:v1, u0:u1]
        c = self.cfg
        self.background = None
        self._channel = None
        if c.rod_segmentation == "normalised":
            ch = self.fill_markers(channel_image(crop, c.rod_channel), roi, markers)
            self._channel = ch
            mask, self.background, _ = normalised_mask(ch, c.rod_contrast, c.background_kernel_px,
                                                       c.background_scale, otsu=c.rod_threshold == "otsu",
                                                       threshold=c.rod_threshold_ratio)
            if c.rod_chroma_box is not None:  # and of the rod's own colour (the table, shadows, other hues: not)
                gate_by_chroma(mask, crop, c.rod_chroma_box)
        elif c.rod_segmentation == "dark":
            t = int(c.rod_value_max)
            mask = cv2.inRange(crop, (0, 0, 0), (t, t, t))
        else:
            hsv = cv2.cvtColor(crop, cv2.COLOR_BGR2HSV)
            mask = cv2.inRange(hsv, np.array(c.rod_hsv_low, np.uint8), np.array(c.rod_hsv_high, np.uint8))
        return self.erase_markers(mask, roi, markers)

    def _marker_discs(self, roi, markers: np.ndarray | None):
        """(u, v, r) in ROI pixels of each marker's disc as `find_markers` found it, + 3 px."""
        if markers is None or not len(markers) or len(self.marker_radii) != len(markers):
            return
        for (mu, mv), r in zip(np.asarray(markers, float), self.marker_radii, strict=False):
            yield int(round(mu - roi[0])), int(round(mv - roi[1])), int(np.ceil(r + 3))

    def fill_markers(self, ch: np.ndarray, roi, markers: np.ndarray | None) -> np.ndarray:
        """Channel `ch` of the ROI crop with each marker's disc (+ 3 px) painted in the median of
        the 4 px ring just outside it (in place: `segment` passes the channel image it has just
        made). A marker is bright in the rod channels; on a gripper's dark housing it would lift
        the table-brightness estimate (a closing) around it, and a ring of housing would then
        pass for rod."""
        h, w = ch.shape[:2]
        for cu, cv_, r_in in self._marker_discs(roi, markers):
            r_out = r_in + 4
            u0, u1 = max(cu - r_out, 0), min(cu + r_out + 1, w)
            v0, v1 = max(cv_ - r_out, 0), min(cv_ + r_out + 1, h)
            if u0 >= u1 or v0 >= v1:
                continue
            ring = self._ring(r_in, r_out)[v0 - cv_ + r_out:v1 - cv_ + r_out, u0 - cu + r_out:u1 - cu + r_out]
            vals = ch[v0:v1, u0:u1][ring]
            if vals.size:
                cv2.circle(ch, (cu, cv_), r_in, int(np.partition(vals, vals.size // 2)[vals.size // 2]), -1)
        return ch

    def _ring(self, r_in: int, r_out: int) -> np.ndarray:
        """Boolean (2 r_out + 1)² mask of the ring r_in < d ≤ r_out about its centre (cached)."""
        key = (r_in, r_out)
        ring = self._rings.get(key)
        if ring is None:
            yy, xx = np.mgrid[-r_out:r_out + 1, -r_out:r_out + 1]
            d2 = xx * xx + yy * yy
            ring = self._rings[key] = (d2 > r_in * r_in) & (d2 <= r_out * r_out)
        return ring

    def erase_markers(self, mask: np.ndarray, roi, markers: np.ndarray | None) -> np.ndarray:
        """The ROI mask with the markers' discs (as `find_markers` found them, + 3 px) cleared."""
        for cu, cv_, r in self._marker_discs(roi, markers):
            cv2.circle(mask, (cu, cv_), r, 0, -1)
        return mask

    def clean(self, mask: np.ndarray, corridor=None) -> tuple[np.ndarray, int]:
        """Opening, then keep the largest piece; returns (mask, number of large pieces).

        `corridor` (a function returning the ROI-sized uint8 mask of the previous chain drawn
        thick; called only when there are two or more large pieces): the large pieces lying
        (≥ 80 % of their pixels) in it are all kept and count as one piece — a rod cut in two
        by an occluder; whether that gap is acceptable is for the checks to say."""
        if self._kernel is not None:
            mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, self._kernel)
        self._opened = mask  # (the whole mask after the opening: `_attempt_path` picks the rod out of it)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        if len(contours) <= 1:
            return mask, len(contours)
        areas = np.array([max(cv2.contourArea(cnt), 0.5 * len(cnt)) for cnt in contours])
        best = int(np.argmax(areas))
        big = areas >= max(self.cfg.validity.min_component_fraction * areas[best], 1.0)
        keep = np.zeros_like(mask)
        if corridor is not None and big.sum() >= 2:
            corridor = corridor()
            along: list[int] = []
            for i in np.flatnonzero(big):
                one = np.zeros_like(mask)
                cv2.drawContours(one, contours, int(i), 255, -1)
                one = cv2.bitwise_and(mask, one)
                n_all = cv2.countNonZero(one)
                n_in = cv2.countNonZero(cv2.bitwise_and(one, corridor))
                if n_all and n_in >= 0.8 * n_all:
                    along.append(int(i))
            if len(along) >= 2:
                for k in along:
                    cv2.drawContours(keep, contours, k, 255, -1)
                return cv2.bitwise_and(mask, keep), int(big.sum()) - len(along) + 1
        cv2.drawContours(keep, contours, best, 255, -1)
        return cv2.bitwise_and(mask, keep), int(big.sum())

    def table_colour(self, crop: np.ndarray, raw: np.ndarray, background: np.ndarray | None = None):
        """Median B, G, R of the non-rod pixels of an ROI crop (every 6th pixel), or None. With
        the ROI's `background` (the table's brightness, `segment` in 'normalised' mode): the
        colour per unit of that brightness, and the median brightness: (colour, level)."""
        sub, m = crop[::6, ::6], raw[::6, ::6]
        px = sub[m == 0]
        if len(px) < 20:
            return None
        if background is None:
            return np.median(px.reshape(-1, 3), axis=0)
        b = np.maximum(background[::6, ::6][m == 0].astype(float), 1.0)
        return np.median(px.reshape(-1, 3) / b[:, None], axis=0), float(np.median(b))

    def occluder_explains(self, image: np.ndarray, points: np.ndarray, table, background=None, roi=None) -> bool:
        """True when the image at the hidden chain `points` is not the table (something covers
        the rod there); False when most of it shows the table or lies outside the image.

        With the ROI's `background` (and `table` = (colour per unit brightness, level) from
        `table_colour`), the table expected at a point is that colour × the local brightness
        and the contrast bound scales with it too: a shadowed or dimly lit stretch of bare table
        is still table; so is a grey object (indistinguishable from a shadow: the safe side)."""
        if table is None or len(points) == 0:
            return False
        q = np.round(points).astype(int)
        h, w = image.shape[:2]
        inside = (q[:, 0] >= 0) & (q[:, 0] < w) & (q[:, 1] >= 0) & (q[:, 1] < h)
        if not inside.all():
            return False
        col = image[q[:, 1], q[:, 0]].astype(float)
        bound = self.cfg.validity.occluder_min_contrast
        if background is not None and roi is not None:
            unit, level = table
            bu = np.clip(q[:, 0] - roi[0], 0, background.shape[1] - 1)
            bv = np.clip(q[:, 1] - roi[1], 0, background.shape[0] - 1)
            b = background[bv, bu].astype(float)
            expected = unit[None, :] * b[:, None]
            bound = np.maximum(bound * b / max(level, 1.0), 0.25 * bound)
        else:
            expected = np.asarray(table, float)[None, :]
        is_table = np.abs(col - expected).max(axis=1) < bound
        return bool(is_table.mean() <= 0.25)

    # ------------------------------------------------------------------ main
    def extract(self, image: np.ndarray, timestamp: float | None = None) -> CenterlineResult:
        """One frame (H×W×3 BGR uint8) → `CenterlineResult` (check `.valid` before use)."""
        v = self.cfg.validity
        tm: dict[str, float] = {}
        t0 = _perf()
        markers = self.find_markers(image)
        t1 = _perf()
        tm["markers"] = t1 - t0
        if len(markers) < 2:
            tm["total"] = _perf() - t0
            result = self._result(f"markers: {len(markers)} of 2 red markers found", markers, None, None, tm, timestamp)
            self._note_invalid()
            return result
        warm = self._prev is not None
        if warm and self._prev_markers is not None and len(self._prev_markers) == 2:
            if np.abs(markers - self._prev_markers).max() > v.max_jump_px:
                warm = False  # the grippers jumped: search the whole region again
        result = self._attempt(image, markers, warm, tm, t0, t1, timestamp)
        if warm and not result.valid:  # the rod may have left the tight ROI: retry from cold
            tm2: dict[str, float] = {"markers": tm["markers"]}
            tr = _perf()
            cold = self._attempt(image, markers, False, tm2, t0, tr, timestamp)
            cold.timings["retry"] = _perf() - tr  # seconds spent on the cold retry
            cold.timings["total"] = _perf() - t0
            if cold.valid or cold.points is not None or result.points is None:
                result = cold
        self._prev_markers = markers
        if result.valid:
            self._prev = result.points
            self._via_path = result.clutter is not None and cv2.countNonZero(result.clutter) > 0
            self._invalid_streak = 0
            if result.support >= 1.0:  # learn sizes from an unoccluded frame only
                if self.expected_length is None:
                    self.expected_length = result.length_px
                if self.expected_half_width is None:
                    self.expected_half_width = result.half_width_px
                if (self.expected_end_marker is None and self.cfg.orient == "right_marker"
                        and result.points is not None):  # (a valid result has its points)
                    self.expected_end_marker = self._end_marker(result.points, markers)
        else:
            self._note_invalid()
        return result

    def _note_invalid(self) -> None:
        """One more invalid frame; after `jump_reset_frames` in a row the warm start is dropped."""
        self._invalid_streak += 1
        if self._invalid_streak >= self.cfg.validity.jump_reset_frames:
            self._prev = None

    def _attempt(self, image, markers, warm, tm, t0, t1, timestamp) -> CenterlineResult:
        v = self.cfg.validity
        roi = self.roi(markers, use_previous=warm)
        raw = self.segment(image, roi, markers)
        t2 = _perf()
        tm["segment"] = t2 - t1
        occl = warm and v.max_hidden_fraction > 0 and self._prev is not None
        def corridor():
            hw = self.expected_half_width or 0.5 * self.cfg.opening_px + 4.0
            return chain_band(raw.shape, self._prev, roi[:2], hw + v.max_gap_px + 4)

        if warm and self._via_path:
            # the last valid chain came from the path between the markers (clutter in view): so does this
            # one, from the band around it (the pieces of the mask are not needed)
            self._opened = cv2.morphologyEx(raw, cv2.MORPH_OPEN, self._kernel) if self._kernel is not None else raw
            t3 = _perf()
            tm["opening"] = t3 - t2
            return self._attempt_path(image, markers, warm, roi, tm, t0, t3, timestamp,
                                      self._result("clutter in view", markers, roi, self._opened, tm, timestamp))
        mask, pieces = self.clean(raw, corridor if occl else None)
        t3 = _perf()
        tm["opening"] = t3 - t2
        pts = mask_points(mask, roi[:2])
        if len(pts) < v.min_area_px:
            tm["total"] = _perf() - t0
            return self._result(f"no rod: mask area {len(pts)} px < {v.min_area_px}", markers, roi, mask, tm,
                                timestamp, area=len(pts))
        if pieces > v.max_components:  # the rod is the piece that joins the markers; the rest is clutter
            simple = self._result(f"rod mask in {pieces} pieces (cut in two or occluded)", markers, roi, mask, tm,
                                  timestamp, area=len(pts))
            return self._attempt_path(image, markers, warm, roi, tm, t0, t3, timestamp, simple)
        prev = self._prev if self._invalid_streak < v.jump_reset_frames else None
        u0, v0, u1, v1 = roi
        bg = self.background
        explain = (lambda hidden_pts: self.occluder_explains(
            image, hidden_pts, self.table_colour(image[v0:v1, u0:u1], raw, bg), bg, roi)) if occl else None
        fit, ok, reason, conf = self._fit_and_check(pts, self._prev if warm else None, markers[0], prev,
                                                    occlusion=occl, explain=explain, mask=mask, offset=roi[:2])
        if ok:
            ok, reason, conf = self._check_mask(mask, roi, fit, conf)
        if ok:
            ok, reason, conf = self._check_bands(mask, roi, fit, conf, warm)
        if ok:
            ok, reason, conf = self._check_ends(fit.points, markers, reason, conf)
        if ok:
            ok, reason, conf = self._check_colour(image, fit, conf)
        t4 = _perf()
        tm["som"] = t4 - t3
        tm["total"] = t4 - t0
        result = CenterlineResult(points=fit.points, valid=ok, reason=reason, confidence=conf,
                                  support=float(fit.support), length_px=polyline_length(fit.points), area_px=fit.area,
                                  half_width_px=fit.half_width, warm=warm, markers=markers, roi=roi, mask=mask,
                                  timings=tm, timestamp=timestamp)
        if ok or pieces > v.max_components or fit.hidden is not None:
            return result
        return self._attempt_path(image, markers, warm, roi, tm, t0, t3, timestamp, result)

    def _reach(self) -> float:
        """How far from its marker a rod end may lie [px] (learned distance + shift, else the bound)."""
        v = self.cfg.validity
        if self.expected_end_marker is not None and v.max_end_shift_px is not None:
            return float(self.expected_end_marker.max() + v.max_end_shift_px + 4.0)
        return float(v.max_end_distance_px)

    def _check_ends(self, points, markers, reason, conf) -> tuple[bool, str, float]:
        """The rod is what joins the markers: each chain end within `_reach` of its marker, and
        (once learned) at its usual distance to it within `validity.max_end_shift_px`."""
        v = self.cfg.validity
        d = self._end_marker(points, markers)
        k = int(np.argmax(d))
        reach = self._reach()
        if d[k] > reach:
            return False, (f"{'right' if k == 0 else 'left'} end of the chain at "
                           f"({points[0 if k == 0 else -1][0]:.0f}, "
                           f"{points[0 if k == 0 else -1][1]:.0f}) is {d[k]:.0f} px from its marker (max {reach:.0f}): "
                           "not the rod that joins the markers"), 0.0
        if self.expected_end_marker is not None and v.max_end_shift_px is not None:
            shift = np.abs(d - self.expected_end_marker)
            k = int(np.argmax(shift))
            if shift[k] > v.max_end_shift_px:
                return False, (f"{'right' if k == 0 else 'left'} end {shift[k]:.0f} px off its usual distance to the "
                               f"marker (max {v.max_end_shift_px:g}): end hidden, or the rod slipped"), 0.0
        return True, reason, conf

    def _check_colour(self, image, fit, conf) -> tuple[bool, str, float]:
        """The pixels under the chain must be the rod's colour relative to the table beside them
        (`perception.rod_colour_ratio`, measured by `tuning.tune`; `colour_ratio`): a chain on the
        rod's shadow beside it, or on another cable it left the rod for, is refused."""
        ref = self.cfg.rod_colour_ratio
        if ref is None:
            return True, "", conf
        hw = self.expected_half_width or fit.half_width
        ratio = colour_ratio(image, fit.points, hw, fit.point_support)
        if ratio is None:
            return True, "", conf
        v = self.cfg.validity
        shift = np.abs(np.log(ratio / np.asarray(ref, float)))
        k = int(np.argmax(shift))
        if shift[k] > v.max_colour_shift:
            name = ("blue", "green", "red")[k]
            return False, (f"the chain's pixels are not the rod's colour: {name} {ratio[k]:.2f}x the table beside "
                           f"them, the rod's {ref[k]:.2f}x (validity.max_colour_shift {v.max_colour_shift:g}): a "
                           "shadow beside the rod, or another object"), 0.0
        if side_colours_differ(image, fit.points, hw, fit.point_support):
            p = fit.points[len(fit.points) // 2]
            return False, (f"the chain's two sides differ in colour all along it (at ({p[0]:.0f}, {p[1]:.0f})): it "
                           "runs on one stripe of a two-tone rod, or beside another object, not on the rod's "
                           "middle"), 0.0
        return True, "", min(conf, _margin(float(shift[k]) / v.max_colour_shift))

    def _attempt_path(self, image, markers, warm, roi, tm, t0, t3, timestamp, simple) -> CenterlineResult:
        """The rod as the path through the mask that joins the markers (`rodpath`); the rest of
        the mask is clutter. Used when the mask is in several pieces, or one piece that is not
        the rod alone. `simple` = the plain attempt's (invalid) result."""
        v, c = self.cfg.validity, self.cfg
        if self.expected_length is None and not self.tuning:
            return simple  # clutter is ignored only once the rod's length is known (see the module docstring)
        mask = self._opened
        off = roi[:2]
        if warm and self._prev is not None:  # the rod is near where it was: the band around the previous chain
            path = self._prev
        else:
            rp = marker_path(mask, off, markers, self._reach(), scale=2, half_width=self.expected_half_width)
            if rp.path is None:
                tm["total"] = _perf() - t0
                if simple.points is not None and "pieces" not in simple.reason:
                    return simple
                return self._result(f"rod mask in pieces, and {rp.reason}", markers, roi, mask, tm, timestamp,
                                    area=cv2.countNonZero(mask))
            path = rp.path
        plen = polyline_length(path)
        hw = self.expected_half_width
        if hw is None:  # the rod's width from the mask along the path (clutter crossing it adds little)
            near = cv2.countNonZero(cv2.bitwise_and(mask, chain_band(mask.shape, path, off, 12.0)))
            hw = float(np.clip(0.5 * near / max(plen, 1.0), 1.0, 0.5 * v.max_width_px))
        min_piece = max(int(c.opening_px) ** 2 * 3, 12)
        s = c.som
        if warm:  # the previous chain is a good start: the rod near it (it moves a few px per frame)
            init = path
        else:  # a first fit on the band around the path (which may cut corners through the rod's mask)
            sel = split(mask, path, off, 1.6 * hw + 3.0, min_piece, junctions=False)
            pts = mask_points(sel.rod, off)
            if len(pts) < v.min_area_px:
                tm["total"] = _perf() - t0
                return self._result(f"no rod: {len(pts)} px along the path between the markers < {v.min_area_px}",
                                    markers, roi, sel.rod, tm, timestamp, area=len(pts))
            init = som_fit(pts, c.n_points, resample_polyline(path, c.n_points), warm_iterations=4,
                           max_samples=s.max_samples, sigma_start=s.sigma_start, sigma_end=s.sigma_end,
                           end_correction=s.end_correction, end_inset=s.end_inset,
                           expected_half_width=self.expected_half_width, mask=sel.rod, offset=off).points
            hw = self.expected_half_width or 0.5 * len(pts) / max(polyline_length(init), 1.0)
        hw2 = self.expected_half_width or hw
        sel = split(mask, init, off, hw2 + (4.0 if warm else 2.0), min_piece, junctions=True)
        sel.rod = through_crossings(sel.rod, init, sel.junctions, off, hw2)
        pts = mask_points(sel.rod, off)
        if len(pts) < v.min_area_px:
            tm["total"] = _perf() - t0
            return self._result(f"no rod: {len(pts)} px along the path between the markers < {v.min_area_px}",
                                markers, roi, sel.rod, tm, timestamp, area=len(pts))
        prev = self._prev if self._invalid_streak < v.jump_reset_frames else None
        fit, ok, reason, conf = self._fit_and_check(pts, init, markers[0], prev, iterations=2,
                                                    junctions=sel.junctions, mask=sel.rod, offset=off)
        if ok and fit.point_support is not None:  # the rod along the whole chain: no stretch bridged
            run = np.convolve((~fit.point_support).astype(int), np.ones(2, int), mode="valid")
            if run.size and run.max() >= 2:
                k = int(np.argmax(run))
                ok, conf = False, 0.0
                reason = (f"gap in the rod at ({fit.points[k][0]:.0f}, {fit.points[k][1]:.0f}): the chain between the "
                          "markers runs off the rod's pixels there (cut, covered, or not the rod)")
        if ok:
            ok, reason, conf = self._check_junctions(sel)
        if ok:
            ok, reason, conf2 = self._check_mask(sel.rod, roi, fit, conf, edge_radius=hw2 + 2.0)
            conf = min(conf, conf2)
        if ok:
            ok, reason, conf = self._check_bands(sel.rod, roi, fit, conf, warm)
        if ok:
            ok, reason, conf = self._check_ends(fit.points, markers, reason, conf)
        if ok:
            ok, reason, conf = self._check_colour(image, fit, conf)
        t4 = _perf()
        tm["som"] = t4 - t3
        tm["total"] = t4 - t0
        return CenterlineResult(points=fit.points, valid=ok, reason=reason, confidence=conf,
                                support=float(fit.support), length_px=polyline_length(fit.points), area_px=fit.area,
                                half_width_px=fit.half_width, warm=warm, markers=markers, roi=roi, mask=sel.rod,
                                timings=tm, timestamp=timestamp, clutter=sel.clutter,
                                clutter_pieces=sel.clutter_pieces, junctions=sel.junctions)

    def _check_junctions(self, sel) -> tuple[bool, str, float]:
        """Clutter that touches the rod must leave its course clear: no object meeting it at a
        shallow angle, no piece touching it in two places apart."""
        v = self.cfg.validity
        for u, vv, ang, _ in sel.junctions:
            if ang < v.min_crossing_deg:
                return False, (f"another object meets the rod at ({u:.0f}, {vv:.0f}) at {ang:.0f} deg (min "
                               f"{v.min_crossing_deg:g}): cannot tell which of the two is the rod"), 0.0
        by_piece: dict = {}
        for u, vv, _, lab in sel.junctions:
            by_piece.setdefault(lab, []).append((u, vv))
        for places in by_piece.values():
            if len(places) >= 2:
                (u1, v1), (u2, v2) = places[0], places[-1]
                return False, (f"one object touches the rod at ({u1:.0f}, {v1:.0f}) and at ({u2:.0f}, {v2:.0f}): "
                               "the rod over itself, or another path between the markers"), 0.0
        return True, "", 1.0

    __call__ = extract

    def _check_mask(self, mask, roi, fit, conf, edge_radius: float | None = None) -> tuple[bool, str, float]:
        """The mask against the chain: it must be the band around the chain that a rod makes
        (`validity.max_outside_fraction` of it at most farther than half-width + max_gap_px), and
        must not run off the image (a rod partly out of view has an unknown end). `edge_radius`
        (the rod picked out of clutter, `_attempt_path`): only the mask pixels within that radius
        of the fitted chain count at the image's edge (the band that cut the rod out around the
        previous chain is a few px wider, and can hold a piece of clutter that runs off the image
        beside the rod)."""
        v = self.cfg.validity
        u0, v0, u1, v1 = roi
        at_edge = mask
        if edge_radius is not None and (u0 == 0 or v0 == 0 or u1 == self.width or v1 == self.height):
            at_edge = cv2.bitwise_and(mask, chain_band(mask.shape, fit.points, roi[:2], edge_radius))
        edges = []
        if u0 == 0:
            edges.append(("left", at_edge[:, 0]))
        if v0 == 0:
            edges.append(("top", at_edge[0, :]))
        if u1 == self.width:
            edges.append(("right", at_edge[:, -1]))
        if v1 == self.height:
            edges.append(("bottom", at_edge[-1, :]))
        for name, line in edges:
            if np.count_nonzero(line) >= 2:
                return False, f"rod mask runs off the image at the {name} edge (rod partly out of view)", 0.0
        hw = self.expected_half_width or fit.half_width
        out = mask_outside_chain(mask, roi[:2], fit.points, hw + v.max_gap_px)
        frac = out / max(fit.area, 1)
        if frac > v.max_outside_fraction:
            return False, (f"{frac * 100:.0f}% of the mask lies away from the chain (more than half-width + "
                           f"{v.max_gap_px:g} px; max {v.max_outside_fraction * 100:.0f}%): the mask holds more than "
                           "the rod (a shadow edge, another object) or the chain missed part of it"), 0.0
        if v.max_outside_fraction > 0:  # one more of the checks' margins (confidence = support × the smallest)
            conf = min(conf, min(max(float(fit.support), 0.0), 1.0) * _margin(frac / v.max_outside_fraction))
        return True, "", conf

    def _check_bands(self, mask: np.ndarray, roi, fit: SOMFit, conf: float,
                     warm: bool = False) -> tuple[bool, str, float]:
        """The chain must run along one thing, not between two side by side (`side_by_side`, on the
        profiles across it of the rod channel over the table's brightness, `cross_profiles`): over
        more than `validity.max_two_band_fraction` of its nodes two bands, both with their middles
        `validity.two_band_offset_px` or more off the chain, is refused. A rod and its shadow as dark
        and as neutral as the rod are segmented together and the chain runs between them; the rod's
        width measured then is theirs together, so no width check can tell (issue #31's
        ewd_plain/c1_36_cut0). 'normalised' segmentation only (it has the table's brightness).

        A warm start whose mask is no wider than the rod's known width (+ 10 %) is not looked at:
        the frame it follows passed the check, and two things side by side are wider than one."""
        v = self.cfg.validity
        if self.background is None or self._channel is None or len(fit.points) < 9:
            return True, "", conf
        if warm and self.expected_half_width and fit.half_width <= 1.1 * self.expected_half_width:
            return True, "", conf
        hw = max(self.expected_half_width or 0.0, float(fit.half_width))
        rows = slice(3, len(fit.points) - 3, 2)  # (every other interior point: the ends taper)
        t, prof, m = cross_profiles(self._channel, self.background, mask, fit.points, roi[:2], 2.0 * hw + 6.0,
                                    self.cfg.rod_contrast < 1.0, rows=rows)
        codes = side_by_side(t, prof, m, min_offset=v.two_band_offset_px)
        n = max(len(codes), 1)
        step = max(int(np.count_nonzero(codes == 1)), int(np.count_nonzero(codes == -1)))
        frac = (step + int(np.count_nonzero(codes == 2))) / n
        if frac > v.max_two_band_fraction:
            hits = np.flatnonzero(codes != 0)
            p = fit.points[3 + 2 * int(hits[len(hits) // 2])]
            return False, (f"the chain runs between two things side by side over {frac * 100:.0f}% of it (at "
                           f"({p[0]:.0f}, {p[1]:.0f}); max {v.max_two_band_fraction * 100:.0f}%): the rod and its "
                           "shadow, or another object alongside it, segmented together"), 0.0
        return True, "", min(conf, _margin(frac / v.max_two_band_fraction))

    @staticmethod
    def _end_marker(points: np.ndarray, markers: np.ndarray) -> np.ndarray:
        """(2,) distances: first chain point ↔ right marker, last ↔ left marker [px]."""
        return np.array([np.hypot(*(points[0] - markers[0])), np.hypot(*(points[-1] - markers[1]))])

    def _fit_and_check(self, pts, init, right_marker, prev, occlusion=False, explain=None, iterations=None,
                       junctions=None, mask=None, offset=(0, 0)):
        c, v, s = self.cfg, self.cfg.validity, self.cfg.som
        fit = som_fit(pts, c.n_points, init, iterations=iterations, warm_iterations=s.warm_iterations,
                      cold_iterations=s.cold_iterations,
                      max_samples=s.max_samples, sigma_start=s.sigma_start, sigma_end=s.sigma_end,
                      end_correction=s.end_correction, end_inset=s.end_inset, occlusion=occlusion,
                      support_radius=(self.expected_half_width + v.max_gap_px) if self.expected_half_width else None,
                      expected_half_width=self.expected_half_width, mask=mask, offset=offset)
        flip = False
        if c.orient == "right_marker":
            oriented = orient_chain(fit.points, right_marker)
            flip = oriented is not fit.points
            fit.points = oriented
        elif init is None:
            oriented = orient_chain(fit.points)
            flip = oriented is not fit.points
            fit.points = oriented
        if flip and fit.point_support is not None:
            fit.point_support = fit.point_support[::-1].copy()
        explains = None
        if fit.hidden is not None and explain is not None and fit.point_support is not None:
            explains = explain(fit.points[~fit.point_support])
        skip = None
        if junctions:  # nodes where another object crosses: left out of the local width check
            hw = self.expected_half_width or fit.half_width
            j = np.array([[u, vv] for u, vv, _, _ in junctions], float)
            d = np.sqrt(((fit.nodes[:, None, :] - j[None, :, :]) ** 2).sum(-1)).min(axis=1)
            skip = d < 4.0 * hw + 6.0
        ok, reason, conf = assess_centerline(
            fit, expected_length=self.expected_length, expected_half_width=self.expected_half_width,
            previous=prev, min_area=v.min_area_px, length_tolerance=v.length_tolerance, max_gap_px=v.max_gap_px,
            max_turn=v.max_turn_deg, max_jump_px=v.max_jump_px,
            max_hidden_fraction=v.max_hidden_fraction if occlusion else 0.0, occluder_explains=explains,
            width_tolerance=v.width_tolerance, max_width_px=v.max_width_px, skip_local=skip)
        return fit, ok, reason, conf

    @staticmethod
    def _result(reason, markers, roi, mask, tm, timestamp, area=0) -> CenterlineResult:
        return CenterlineResult(points=None, valid=False, reason=reason, markers=markers, roi=roi, mask=mask,
                                area_px=int(area), timings=tm, timestamp=timestamp)

    # ------------------------------------------------------------------ drawing
    @staticmethod
    def draw(image: np.ndarray, result: CenterlineResult) -> np.ndarray:
        """A copy of `image` with the ROI (blue), mask (green tint), markers (green), the chain
        (yellow, first point red) and the verdict written on it."""
        out = image.copy()
        if result.roi is not None:
            u0, v0, u1, v1 = result.roi
            if result.mask is not None and result.mask.shape == (v1 - v0, u1 - u0):
                sub = out[v0:v1, u0:u1]
                on = result.mask > 0
                sub[on] = (0.5 * sub[on] + 0.5 * np.array([0, 200, 0])).astype(np.uint8)
            if result.clutter is not None and result.clutter.shape == (v1 - v0, u1 - u0):
                sub = out[v0:v1, u0:u1]
                on = result.clutter > 0  # ignored pieces: orange
                sub[on] = (0.3 * sub[on] + 0.7 * np.array([0, 140, 255])).astype(np.uint8)
            cv2.rectangle(out, (u0, v0), (u1 - 1, v1 - 1), (255, 128, 0), 1)
        if result.markers is not None:
            for i, m in enumerate(np.asarray(result.markers).reshape(-1, 2)):
                cv2.circle(out, (int(round(m[0])), int(round(m[1]))), 6, (0, 255, 0), 2)
                cv2.putText(out, "R" if i == 0 else "L", (int(m[0]) + 8, int(m[1]) - 8), cv2.FONT_HERSHEY_SIMPLEX,
                            0.5, (0, 255, 0), 1, cv2.LINE_AA)
        if result.points is not None:
            p = np.round(result.points * 16).astype(np.int32).reshape(-1, 1, 2)
            color = (0, 230, 255) if result.valid else (0, 0, 255)
            cv2.polylines(out, [p], False, color, 1, cv2.LINE_AA, 4)
            for q in result.points:
                cv2.circle(out, (int(round(q[0])), int(round(q[1]))), 2, color, -1)
            q0 = result.points[0]
            cv2.circle(out, (int(round(q0[0])), int(round(q0[1]))), 4, (0, 0, 255), -1)
        text = "valid" if result.valid else f"INVALID: {result.reason}"
        if result.valid:
            text += f"  conf {result.confidence:.2f}  seen {result.support * 100:.0f}%  L {result.length_px:.0f}px"
            if result.clutter_pieces:
                text += f"  clutter {result.clutter_pieces} ignored"
        if "total" in result.timings:
            text += f"  {result.timings['total'] * 1e3:.1f} ms"
        text = text[:100]
        (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
        cv2.rectangle(out, (4, 4), (12 + tw, 12 + th), (0, 0, 0), -1)
        cv2.putText(out, text, (8, 8 + th), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (255, 255, 255) if result.valid else (80, 80, 255), 1, cv2.LINE_AA)
        return out


CenterlineExtractor = ImagePipeline


def chain_directions(p: np.ndarray) -> np.ndarray:
    """(N, 2) the chain's direction at each of its N >= 2 points `p` (central differences; one-sided at
    the ends), not normalised, in `p`'s dtype."""
    t = np.empty_like(p)
    t[1:-1] = p[2:] - p[:-2]
    t[0] = p[1] - p[0]
    t[-1] = p[-1] - p[-2]
    return t


def _chain_samples(image: np.ndarray, points: np.ndarray, half_width: float, support: np.ndarray | None,
                   gap: float):
    """(on, side a, side b) float32 B, G, R (+1) under each of the chain's points and `half_width` +
    `gap` px off it on either side, the points whose three pixels lie in the image; None when fewer
    than 10 do. `support` (per point, bool): the points seen (the rest are left out)."""
    p = np.asarray(points, float)
    if len(p) < 3:
        return None
    t = chain_directions(p)
    scale = (half_width + gap) / np.maximum(np.hypot(t[:, 0], t[:, 1]), 1e-9)
    nu, nv = -t[:, 1] * scale, t[:, 0] * scale  # the normal, half_width + gap long
    if support is not None and len(support) == len(p) and int(np.count_nonzero(support)) >= 10:
        keep = np.asarray(support, bool)
        p, nu, nv = p[keep], nu[keep], nv[keep]
    m = len(p)
    h, w = image.shape[:2]
    uu = np.rint(np.concatenate([p[:, 0], p[:, 0] + nu, p[:, 0] - nu])).astype(np.intp)
    vv = np.rint(np.concatenate([p[:, 1], p[:, 1] + nv, p[:, 1] - nv])).astype(np.intp)
    inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
    ok = inside[:m] & inside[m:2 * m] & inside[2 * m:]
    if int(np.count_nonzero(ok)) < 10:
        return None
    np.clip(uu, 0, w - 1, out=uu)
    np.clip(vv, 0, h - 1, out=vv)
    px = image[vv, uu].astype(np.float32)
    px += 1.0
    return px[:m][ok], px[m:2 * m][ok], px[2 * m:][ok]


def colour_ratio(image: np.ndarray, points: np.ndarray, half_width: float, support: np.ndarray | None = None,
                 gap: float = 5.0) -> np.ndarray | None:
    """(3,) median over the chain's points of the B, G, R under each point over the table's beside
    it (the brighter of the two pixels `half_width` + `gap` px off the chain on either side: a
    shadow darkens one side only), or None when fewer than 10 points lie in the image. `support`
    (per point, bool): the points seen (the rest, hidden by an occluder, are left out)."""
    got = _chain_samples(image, points, half_width, support, gap)
    if got is None:
        return None
    on, a, b = got
    side = np.where((a.sum(axis=1) >= b.sum(axis=1))[:, None], a, b)
    r = on / side
    k = len(r) // 2
    return np.partition(r, k, axis=0)[k]  # (the upper median: as good, and cheaper than np.median)


def side_colours_differ(image: np.ndarray, points: np.ndarray, half_width: float,
                        support: np.ndarray | None = None, gap: float = 3.0, bound: float = 0.25) -> bool:
    """True when the two sides of the chain have different colours along it: the median over its
    points of the difference of log chroma (B over R, G over R) between the pixels `half_width` +
    `gap` px off it on the one side and on the other exceeds `bound` (1.28x). The table lies on
    both sides of a rod; an object of another colour all along one side (the rest of a two-tone
    cable the chain runs on a stripe of, a cable lying alongside, a paper's edge) means the chain is
    not on the rod's middle. A shadow beside the rod has the table's colour: it does not count."""
    got = _chain_samples(image, points, half_width, support, gap)
    if got is None:
        return False
    _, a, b = got
    ca = np.log(a[:, (0, 1)] / a[:, 2:3])
    cb = np.log(b[:, (0, 1)] / b[:, 2:3])
    d = ca - cb
    k = len(d) // 2
    med = np.partition(d, k, axis=0)[k]
    return bool(np.abs(med).max() > bound)


def cross_profiles(channel: np.ndarray, background: np.ndarray, mask: np.ndarray, points: np.ndarray, offset,
                   reach: float, dark: bool, step: float = 0.5,
                   rows: slice | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t (K,), log ratio (N, K), mask (N, K)) across the chain: at each of its N `points` (image
    pixels; `rows`: those of them only), along the normal, at t = -`reach` .. `reach` px every
    `step` (bilinear), the log of the ROI's `channel` over its `background` (the table's
    brightness: 0 = the table, the rod's side negative: for a light rod, `dark` False, the inverse
    ratio) and the ROI's `mask` (0..1). `offset` = the ROI's (u0, v0)."""
    p = np.asarray(points, np.float32) - np.asarray(offset, np.float32)
    tan = chain_directions(p)
    if rows is not None:
        p, tan = p[rows], tan[rows]
    tan /= np.maximum(np.hypot(tan[:, 0], tan[:, 1]), 1e-6)[:, None]
    t = np.arange(-reach, reach + 0.5 * step, step, dtype=np.float32)
    xs = np.ascontiguousarray(p[:, :1] - tan[:, 1:2] * t[None, :])
    ys = np.ascontiguousarray(p[:, 1:2] + tan[:, :1] * t[None, :])
    ch = cv2.remap(channel, xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float32)
    bg = cv2.remap(background, xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float32)
    m = cv2.remap(mask, xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    num, den = (ch, bg) if dark else (bg, ch)
    return t, np.log((num + 1.0) / (den + 1.0)), m.astype(np.float32) / 255.0


def side_by_side(t: np.ndarray, profile: np.ndarray, mask: np.ndarray, min_offset: float = 3.5,
                 min_step: float = 0.3, min_explained: float = 0.7, trim: float = 1.5,
                 gap_level: float = 0.2, min_band: float = 2.5, min_apart: float = 8.0) -> np.ndarray:
    """(N,) int per node of `cross_profiles`: 0, or the node's cross-section is two things side by
    side, each with its middle at least `min_offset` px from the chain's: +1 / -1 two bands of
    different darkness (the darker on the side of +t / -t: a rod and its shadow, as dark as each
    other or not, but not alike), 2 two dark bands with the table between them under the chain
    (the mask closed over the gap between a rod and its shadow). Whichever of the two is the rod,
    the chain runs `min_offset` px or more beside it.

    The mask's run across the node (the samples of `mask` > 0.5 joined to t = 0) is split in two
    where the log ratio is best fitted by two levels (the run's first and last `trim` px left out:
    its edges); a step is two bands when the levels differ by `min_step` or more (natural log:
    0.3 = 1.35x), the split explains `min_explained` of the run's variance (a rod's own shading is
    smooth; a highlight is a peak), and each band is at least 2 `min_offset` wide. A gap: the
    darkest the profile gets on each side, the lighter of the two `ref`, and the chain's own
    pixels (|t| <= 1 px) brighter than `gap_level` x `ref` (nearly the table: a highlight on a
    glossy rod is darker than that), the bands beside the gap (down to half of `ref`) with their
    middles `min_offset` or more off the chain."""
    n, k = profile.shape
    step = float(t[1] - t[0])
    c = int(np.argmin(np.abs(t)))
    on = mask > 0.5
    out = np.zeros(n, np.int8)
    left = on[:, c::-1]  # from the chain outwards
    right = on[:, c:]
    nl = np.where(left.all(axis=1), left.shape[1], np.argmin(left, axis=1))
    nr = np.where(right.all(axis=1), right.shape[1], np.argmin(right, axis=1))
    a, b = c - nl + 1, c + nr - 1  # the run [a, b] of mask samples joined to the chain (empty: nl = 0)
    idx = np.arange(k)[None, :]
    tr = int(round(trim / step))
    lo, hi = (a + tr)[:, None], (b - tr)[:, None]
    inside = (idx >= lo) & (idx <= hi) & (nl > 0)[:, None]
    q = np.where(inside, profile, 0.0)
    cs, cs2, cn = np.cumsum(q, axis=1), np.cumsum(q * q, axis=1), np.cumsum(inside, axis=1)
    tot, tot2, ntot = cs[:, -1:], cs2[:, -1:], cn[:, -1:]
    # split before sample s: left = [lo, s-1], right = [s, hi]; each band (edges included) >= 2 min_offset
    s1, s1b, n1 = cs[:, :-1], cs2[:, :-1], cn[:, :-1]  # sums up to s-1 for s = 1..k-1
    n2 = ntot - n1
    w_left = (idx[:, 1:] - a[:, None]) * step
    w_right = (b[:, None] + 1 - idx[:, 1:]) * step
    ok = (n1 >= 2) & (n2 >= 2) & (w_left >= 2.0 * min_offset) & (w_right >= 2.0 * min_offset)
    with np.errstate(divide="ignore", invalid="ignore"):
        sse = (s1b - s1 * s1 / n1) + ((tot2 - s1b) - (tot - s1) ** 2 / n2)
        sse0 = tot2 - tot * tot / np.maximum(ntot, 1)
        sse = np.where(ok, sse, np.inf)
        j = np.argmin(sse, axis=1)
        rows = np.arange(n)
        best = sse[rows, j]
        d = (tot[:, 0] - s1[rows, j]) / n2[rows, j] - s1[rows, j] / n1[rows, j]  # right level - left level
        explained = 1.0 - best / np.maximum(sse0[:, 0], 1e-12)
    two = np.isfinite(best) & (np.abs(d) >= min_step) & (explained >= min_explained)
    out[two] = np.where(d[two] < 0, 1, -1)  # (darker on the +t side: +1)
    # two dark bands apart: the mask's samples darker than `gap_level` x the node's darkest, in runs
    # (holes of one sample closed) of `min_band` px or more; two or more runs = two things across the chain
    low = np.where(on, profile, np.inf).min(axis=1)
    dark = on & (profile < gap_level * low[:, None]) & (low < -0.1)[:, None]
    dark[:, 1:-1] |= dark[:, :-2] & dark[:, 2:]
    starts = dark & ~np.concatenate([np.zeros((n, 1), bool), dark[:, :-1]], axis=1)
    ids = np.cumsum(starts, axis=1) + (np.arange(n) * (k + 1))[:, None]
    lengths = np.bincount(ids[dark], minlength=n * (k + 1))
    first = np.bincount(ids[dark], weights=np.broadcast_to(idx, dark.shape)[dark], minlength=n * (k + 1))
    long_runs = np.flatnonzero(lengths * step >= min_band)
    if len(long_runs):
        mid = t[0] + step * (first[long_runs] / lengths[long_runs])  # each run's middle [px]
        row = long_runs // (k + 1)
        far = np.full(n, -np.inf)
        near_ = np.full(n, np.inf)
        np.maximum.at(far, row, mid)
        np.minimum.at(near_, row, mid)
        out[(far - near_ >= min_apart) & ~two] = 2  # (two runs whose middles lie min_apart or more apart)
    return out
