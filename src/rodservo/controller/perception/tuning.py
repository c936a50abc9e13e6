"""Marker and rod settings from one camera frame (`rodservo snapshot --tune`), so that a lab
needs no hand-tuning.

Markers: the red, saturated, compact blobs of the frame (hue within 12 of 0/180 — a wooden
or orange table lies at 15-20 —, saturation ≥ 80, value ≥ 0.3 × the table's around it, at
most 1 % of the image), the two largest taken as the markers. Their pixels give the hue range
(2nd-98th percentile widened by 5, at least ±8 around the median, wrapping at 180), the
saturation bound (0.6 × the markers' 20th percentile, and above the table's 95th), a low value
floor (a tenth of the markers') and the value bound relative to the table (half the markers'
20th percentile, so that a marker in a shadow at ~0.3× or a room at 0.5× is still found).

Rod: the rod is what joins the markers. Only the region a rod held by the two grippers can
occupy is looked at (the ellipse with the markers as foci and twice their distance as major
axis: the rig holds the rod's ends at least half its length apart). For each channel
(`segmentation.CHANNELS`) and each polarity (a rod darker or lighter than the table), that
region is background-normalised (`segmentation.table_background`) and split by Otsu's method,
and the path through the split from one marker to the other is sought (`rodpath.marker_path`).
Where there is one, the rod's contrast is the median ratio of its core along it and the score its
separation from the table around it, |log contrast| over the spread of the table's log ratio
(in units of noise). The table's edge, the floor, knots in the wood, paper edges, end sleeves
and other objects off that path play no part. The candidates are then run through the real
image pipeline (a cold start that has learned nothing) with the proposed settings, best score
first (then each again with its contrast 1.5× farther from the table's in log terms: a stricter
threshold, where lighter clutter crossing the rod's path passes the first); the first valid one wins, its width and
length measured (the config keeps them: later
cold starts search the ellipse they allow), the closing's kernel set to about twice the width,
and the pipeline run once more with everything proposed (that result is what the annotated image
shows). `TuneResult.seen` says what it saw: the rod's and the table's colour, the contrast and
the clutter that was ignored.

Pure: arrays in, settings and masks out (no I/O).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from rodservo.config.perception_schema import PerceptionConfig
from rodservo.controller.perception.centerline import CenterlineResult
from rodservo.controller.perception.image_pipeline import ImagePipeline, colour_ratio
from rodservo.controller.perception.rodpath import band, marker_path
from rodservo.controller.perception.segmentation import (
    CHANNELS,
    channel_image,
    chroma_gate,
    marker_blobs,
    marker_mask,
    table_background,
)
from rodservo.errors import InputError
from rodservo.geometry import polyline_length, resample_polyline


class TuneError(InputError):
    """The frame does not show what tuning needs (two markers, a rod); one line saying what (exit 2)."""


@dataclass
class TuneResult:
    settings: dict  # perception keys → proposed values (see `yaml_text`)
    config: PerceptionConfig  # the given config with the settings applied
    result: CenterlineResult  # the pipeline's result on the frame with them
    marker_mask: np.ndarray  # H×W uint8: the pixels the proposed marker bounds select
    candidates: list = field(default_factory=list)  # [(channel, contrast, score, verdict)], best first
    notes: list = field(default_factory=list)  # warnings worth printing
    seen: dict = field(default_factory=dict)  # what it saw: rod / table colour, contrast, clutter ignored (`seen_in`)


KEYS = ("marker_hsv_low", "marker_hsv_high", "marker_hue_wrap", "marker_value_min_rel", "rod_segmentation",
        "rod_channel", "rod_contrast", "rod_threshold", "rod_threshold_ratio", "rod_chroma_box", "background_kernel_px",
        "expected_width_px", "expected_length_px", "expected_end_distance_px", "rod_colour_ratio")


METHOD_VARIANTS: dict[str, dict] = {
    "default": {},
    # tighter: the ends held closer to where tuning saw them, the rod's colour closer to its own
    "strict": {"validity.max_end_shift_px": 10.0, "validity.max_end_asymmetry_px": 15.0,
               "validity.max_colour_shift": 0.4},
    # looser: ends less alike, more colour change, crossings at shallower angles followed through
    "tolerant": {"validity.max_end_asymmetry_px": 25.0, "validity.max_colour_shift": 0.7,
                 "validity.min_crossing_deg": 28.0},
}
"""The method's free choices that `rodservo bench photos --folds` picks per fold on the other
folds (dotted perception keys → values, over the defaults): the held-apart evaluation scores each
fold with the variant that did best on the rest, so no fold's own figures choose its settings."""


def variant_config(variant: dict | None, base: PerceptionConfig | None = None) -> PerceptionConfig:
    """`base` (default: the defaults) with a variant's dotted keys (``validity.max_end_shift_px``) set."""
    cfg = base or PerceptionConfig()
    for key, value in (variant or {}).items():
        head, _, rest = key.partition(".")
        if rest:
            cfg = dataclasses.replace(cfg, **{head: dataclasses.replace(getattr(cfg, head), **{rest: value})})
        else:
            cfg = dataclasses.replace(cfg, **{head: value})
    return cfg


def _hue_range(h: np.ndarray) -> tuple[int, int, int]:
    """(low, high, wrap) of red hues (OpenCV 0..180) as `marker_hsv_low[0]`, `marker_hsv_high[0]`
    and `marker_hue_wrap`: [low, high] ∪ [wrap, 180]."""
    h = np.asarray(h, float)
    signed = np.where(h >= 90, h - 180.0, h)  # red around 0: −90..90
    lo, med, hi = np.percentile(signed, [2, 50, 98])
    lo, hi = min(lo - 5.0, med - 8.0), max(hi + 5.0, med + 8.0)  # (a webcam's white balance drifts)
    if lo < 0:
        return 0, int(np.clip(np.ceil(max(hi, 0.0)), 0, 179)), int(np.clip(np.floor(180 + lo), 90, 180))
    return int(np.floor(lo)), int(np.ceil(hi)), 180


def _round_pair(mask: np.ndarray, blobs: list, fill: float = 0.65) -> bool:
    """Whether the first two blobs are round (each fills `fill` of its enclosing circle) and of
    about one size (areas within 2x): a pair of markers, not the pieces of a print."""
    if len(blobs) < 2 or blobs[0][0] > 2.0 * blobs[1][0]:
        return False
    n, labels = cv2.connectedComponents(mask)
    for a, (cu, cv_), _ in blobs[:2]:
        lab = labels[int(round(cv_)), int(round(cu))]
        if lab == 0:
            return False
        ys, xs = np.nonzero(labels == lab)
        _, rad = cv2.minEnclosingCircle(np.stack([xs, ys], axis=1).astype(np.float32))
        if a < fill * np.pi * (rad + 0.5) ** 2:
            return False
    return True


def tune_markers(image: np.ndarray, kernel_px: int = 17) -> tuple[dict, np.ndarray, list]:
    """(marker settings, (2, 2) marker centres, notes) from the two largest red compact blobs."""
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    max_area = 0.01 * image.shape[0] * image.shape[1]  # (a warm-coloured table is not a marker)
    # a marker's own red first (an orange or red print beside it then stays apart from it), then any red
    for lo, hi, wrap in (((0, 150, 60), (5, 255, 255), 175), ((0, 80, 10), (12, 255, 255), 166)):
        loose = marker_mask(hsv, lo, hi, wrap, 0.3, kernel_px)
        blobs = [b for b in marker_blobs(loose, 20.0, 0.35) if b[0] <= max_area]
        if len(blobs) >= 2 and _round_pair(loose, blobs):
            break
    if len(blobs) < 2:
        raise TuneError(f"markers: {len(blobs)} red compact blob(s) of >= 20 px found, 2 needed (one red disc "
                        "beside each gripper, both in view)")
    n, labels = cv2.connectedComponents(loose)
    if len(blobs) > 2 and blobs[2][0] > 0.5 * blobs[1][0]:
        notes = [f"markers: {len(blobs)} red blobs, the two largest round ones taken ({blobs[0][0]:.0f}, "
                 f"{blobs[1][0]:.0f} px; next {blobs[2][0]:.0f} px): check the annotated image"]
    else:
        notes = []
    centres = np.array([b[1] for b in blobs[:2]])
    sel = np.zeros(loose.shape, bool)
    for c in centres:
        lab = labels[int(round(c[1])), int(round(c[0]))]
        if lab == 0:  # (a ring-shaped blob: its centroid is off it) → the pixels within its radius
            lab = None
        if lab is not None:
            sel |= labels == lab
    px = hsv[sel] if sel.any() else hsv[loose > 0]
    v = np.ascontiguousarray(hsv[:, :, 2])
    bg = table_background(v, kernel_px, True, 1)
    rel = px[:, 2].astype(float) / np.maximum(bg[sel].astype(float), 1.0) if sel.any() else np.ones(len(px))
    hlo, hhi, wrap = _hue_range(px[:, 0])
    hhi = min(hhi, 14)  # (never up to the table's orange)
    s_markers = float(np.percentile(px[:, 1], 20))  # (not the anti-aliased rim)
    near = cv2.dilate(loose, np.ones((15, 15), np.uint8)) == 0
    s_table = float(np.percentile(hsv[:, :, 1][near], 95)) if near.any() else 0.0  # (not the rod's: < 5 %)
    s_lo = int(np.clip(max(0.6 * s_markers, s_table + 15.0), 40, 250))
    s_lo = min(s_lo, int(max(40.0, 0.9 * float(np.percentile(px[:, 1], 10)))))  # (never above the markers' own)
    if s_lo > 0.8 * s_markers:
        notes.append(f"markers: saturation {s_markers:.0f} barely above the table's {s_table:.0f}: "
                     "the markers may be confused with the table; more saturated markers help")
    settings = {
        "marker_hsv_low": [hlo, s_lo, int(np.clip(0.1 * np.percentile(px[:, 2], 5), 10, 40))],
        "marker_hsv_high": [hhi, 255, 255],
        "marker_hue_wrap": wrap,
        "marker_value_min_rel": round(float(np.clip(0.5 * np.percentile(rel, 20), 0.15, 1.0)), 2),
    }
    return settings, centres, notes


def _roi_between(markers: np.ndarray, shape, margin: float = 30.0) -> tuple[int, int, int, int]:
    """(u0, v0, u1, v1): the ellipse with the markers as foci that holds a rod up to twice their
    distance long (the rig holds the rod's ends at least half its length apart), + `margin`."""
    h, w = shape[:2]
    c = markers.mean(axis=0)
    d = markers[0] - markers[1]
    half_d = 0.5 * float(np.hypot(*d))
    a = 2.0 * half_d + margin
    b = np.sqrt(max(a * a - half_d * half_d, 0.0)) + margin
    th = np.arctan2(d[1], d[0])
    ex = np.sqrt((a * np.cos(th)) ** 2 + (b * np.sin(th)) ** 2)
    ey = np.sqrt((a * np.sin(th)) ** 2 + (b * np.cos(th)) ** 2)
    u0, v0 = max(0, int(c[0] - ex)), max(0, int(c[1] - ey))
    u1, v1 = min(w, int(np.ceil(c[0] + ex)) + 1), min(h, int(np.ceil(c[1] + ey)) + 1)
    return u0, v0, u1, v1


def _path_candidate(m0: np.ndarray, r8: np.ndarray, crop: np.ndarray, keep: np.ndarray, off, markers: np.ndarray,
                    reach_px: float, box: list | None = None, refine: bool = True):
    """(contrast ratio of the rod's side, score, chroma box) of the rod's path through the split
    `m0` (uint8 0/255 of the ROI `crop`; `r8` its ratio image, 128 = the table, the rod's side low),
    or None when no path joins the markers: the path (`rodpath.marker_path`), the rod's colour along
    it where that tells it from the table beside it (`chroma_box_of`, when `refine` and no `box` is
    given), the path again in the split gated by that colour, and the rod's median ratio along the
    path and its separation from the table around it (|log ratio| over the spread of the table's)."""
    m = m0 if box is None else cv2.bitwise_and(m0, chroma_gate(crop, box))
    found = None
    for _ in range(2):  # the path, the rod's colour along it, the path in that colour
        rp = marker_path(m, off, markers, reach_px, scale=2)
        if rp.path is None:
            break
        plen = float(np.linalg.norm(np.diff(rp.path, axis=0), axis=1).sum())
        near_rod = cv2.bitwise_and(m, band(m.shape, rp.path, off, 12.0))
        hw = float(np.clip(0.5 * cv2.countNonZero(near_rod) / max(plen, 1.0), 1.0, 15.0))
        rod = cv2.bitwise_and(m, band(m.shape, rp.path, off, hw + 2.0))
        core = cv2.erode(rod, np.ones((3, 3), np.uint8)) > 0  # the rod's core along its path
        on_path = core if np.count_nonzero(core) >= 30 else rod > 0
        if np.count_nonzero(on_path) < 30:
            break
        found = (rp.path, on_path, m, box)
        if not refine or box is not None:
            break
        ring = (band(m.shape, rp.path, off, hw + 12.0) > 0) & ~(band(m.shape, rp.path, off, hw + 3.0) > 0)
        box = chroma_box_of(crop, on_path, ring & (keep > 0) & (m0 == 0))
        if box is None:
            break
        m = cv2.bitwise_and(m0, chroma_gate(crop, box))
    if found is None:
        return None
    path, on_path, m, box = found
    ratio = r8.astype(float) / 128.0
    r_rod = float(np.median(ratio[on_path]))
    near = band(m.shape, path, off, 25.0) > 0
    table = near & (cv2.dilate(m0, np.ones((7, 7), np.uint8)) == 0) & (keep > 0)
    if np.count_nonzero(table) < 30 or r_rod <= 0 or r_rod >= 0.8:
        return None
    lt = np.log(np.maximum(ratio[table], 1.0 / 128.0))
    spread = max(1.4826 * float(np.median(np.abs(lt - np.median(lt)))), 0.01)
    return r_rod, float(abs(np.log(r_rod)) / spread), box


def _ratio8(ch: np.ndarray, kernel_px: int, dark: bool) -> np.ndarray:
    """uint8 ratio of a (smoothed) channel to the table's brightness, 128 = the table, the rod's side low."""
    bg = table_background(ch, kernel_px, dark, 1)
    num, den = (ch, bg) if dark else (bg, ch)
    return cv2.divide(num, cv2.max(den, 1), scale=128.0)


def _end_colours(crop: np.ndarray, keep: np.ndarray, markers_roi: np.ndarray, radii, reach_px: float,
                 limit: int = 4) -> list[list]:
    """Chroma boxes of the colours found around both markers (within `reach_px` of each, the
    markers themselves left out): the rod's two ends are there, so the rod's colour is among them
    (with the table's and a busy print's). [b/r low, b/r high, g/r low, g/r high] per colour (a
    3 x 3 block of 32 x 32 chroma bins), the ones with the most pixels at the sparser end first, at
    most `limit`."""
    from rodservo.controller.perception.segmentation import CHROMA_SCALE

    br = channel_image(crop, "blue/red") >> 3  # 32 x 32 bins of chroma
    gr = channel_image(crop, "green/red") >> 3
    idx = (br.astype(np.int32) << 5) | gr.astype(np.int32)
    valid = keep > 0
    both = None
    for mu, mv in markers_roi:
        disc = np.zeros(crop.shape[:2], np.uint8)
        cv2.circle(disc, (int(round(mu)), int(round(mv))), int(reach_px), 255, -1)
        sel = (disc > 0) & valid
        if np.count_nonzero(sel) < 50:
            return []
        hist = np.bincount(idx[sel], minlength=1024).astype(float).reshape(32, 32)
        hist = cv2.blur(hist, (3, 3), borderType=cv2.BORDER_CONSTANT) * 9.0  # (a colour spreads over a few bins)
        both = hist if both is None else np.minimum(both, hist)
    assert both is not None  # (two markers)
    out: list[list] = []
    taken = np.zeros((32, 32), bool)
    for k in np.argsort(-both.reshape(-1)):
        i, j = divmod(int(k), 32)
        if both[i, j] < 25 or len(out) >= limit:
            break
        if taken[i, j]:
            continue
        i0, i1, j0, j1 = max(0, i - 1), min(31, i + 1), max(0, j - 1), min(31, j + 1)
        taken[max(0, i - 2):i + 3, max(0, j - 2):j + 3] = True
        s = 8.0 / CHROMA_SCALE  # (a bin in ratio units)
        out.append([round(i0 * s, 3), round((i1 + 1) * s, 3), round(max(j0 * s, 0.01), 3), round((j1 + 1) * s, 3)])
    return out


def _rod_candidates(image: np.ndarray, markers: np.ndarray, radii, kernel_px: int,
                    reach_px: float = 60.0) -> list[tuple[str, float, float, list | None]]:
    """[(channel, contrast, score, chroma box)] best score first (see module docstring): for each
    channel and polarity, the Otsu split of the ratio image in the region the rod can occupy, and
    the rod's own path through it from one marker to the other (`_path_candidate`): the contrast
    is the median ratio along that path, the score its separation from the table around the path
    in units of the table's noise. Channels in which no path joins the markers are not candidates
    (the table's edge, the floor, other objects play no part). The rod's colour along the path,
    where it tells the rod from the table beside it, gates the split and the path is sought again
    in what is left: on a busy table most of what one channel takes for rod is not the rod's
    colour. Last, the colours found around both markers (`_end_colours`: where the rod's ends are)
    are tried as gates first, each with the brightness channel that tells it from the table best."""
    u0, v0, u1, v1 = _roi_between(markers, image.shape)
    crop = image[v0:v1, u0:u1]
    off = (u0, v0)
    keep = np.full(crop.shape[:2], 255, np.uint8)
    for c, r in zip(markers, radii, strict=False):
        cv2.circle(keep, (int(round(c[0] - u0)), int(round(c[1] - v0))), int(np.ceil(r * 1.6 + 4)), 0, -1)
    opening = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
    out, splits = [], {}
    for name in CHANNELS:
        ch = cv2.blur(channel_image(crop, name), (3, 3))
        for dark in (True, False):
            r8 = _ratio8(ch, kernel_px, dark)
            t, m0 = cv2.threshold(r8, 0, 255, cv2.THRESH_BINARY_INV + cv2.THRESH_OTSU)
            m0 = cv2.morphologyEx(cv2.bitwise_and(m0, keep), cv2.MORPH_OPEN, opening)
            splits[(name, dark)] = r8
            found = _path_candidate(m0, r8, crop, keep, off, markers, reach_px)
            if found is None:
                continue
            r_rod, score, box = found
            out.append((name, float(r_rod if dark else 1.0 / r_rod), score, box))
    mk = np.asarray(markers, float) - np.array(off, float)
    for box in _end_colours(crop, keep, mk, radii, reach_px):
        gate = cv2.bitwise_and(chroma_gate(crop, box), keep)
        if cv2.countNonZero(gate) < 60:
            continue
        best = None
        for (name, dark), r8 in splits.items():  # the brightness channel the gated colour differs most in
            if name not in LIGHTNESS:
                continue
            vals = r8[gate > 0]
            med = float(np.median(vals)) / 128.0
            if 0.0 < med < 0.8 and (best is None or med < best[2]):
                best = (name, dark, med)
        if best is None:
            continue
        name, dark, med = best
        r8 = splits[(name, dark)]
        # (halfway to the colour's; cv2.compare takes a scalar for src2: its stubs know arrays only)
        m0 = cv2.bitwise_and(cv2.compare(r8, int(64 + 64 * med), cv2.CMP_LE), keep)  # type: ignore[call-overload]
        m0 = cv2.morphologyEx(m0, cv2.MORPH_OPEN, opening)
        found = _path_candidate(m0, r8, crop, keep, off, markers, reach_px, box=box)
        if found is None:
            continue
        r_rod, score, _ = found
        out.append((name, float(r_rod if dark else 1.0 / r_rod), score, box))
    out.sort(key=lambda c: -c[2])
    return out


LIGHTNESS = ("value", "gray", "min", "blue", "green", "red")  # (the channels a shadow darkens)


_COLOURS = {"black": (30, 30, 30), "grey": (128, 128, 128), "white": (235, 235, 235), "red": (40, 40, 200),
            "orange": (30, 120, 230), "yellow": (40, 210, 220), "green": (60, 150, 50), "blue": (180, 90, 30),
            "brown": (40, 70, 120), "purple": (140, 50, 120)}


def colour_name(bgr) -> str:
    """A plain name for a BGR colour (the nearest of a few, by hue, saturation and value)."""
    px = np.array([[np.clip(np.asarray(bgr, float), 0, 255)]], dtype=np.uint8)
    h, s_, v = (float(x) for x in cv2.cvtColor(px, cv2.COLOR_BGR2HSV)[0, 0])
    if v < 60:
        return "black"
    if s_ < 45:
        return "white" if v > 190 else "grey"
    best, bd = "grey", 1e9
    for name, ref in _COLOURS.items():
        if name in ("black", "grey", "white"):
            continue
        rh, rs, rv = (float(x) for x in cv2.cvtColor(np.array([[ref]], dtype=np.uint8), cv2.COLOR_BGR2HSV)[0, 0])
        dh = min(abs(h - rh), 180 - abs(h - rh))
        d = dh * 3 + abs(v - rv) * 0.3
        if d < bd:
            best, bd = name, d
    return best


def seen_in(image: np.ndarray, res: CenterlineResult, contrast: float, score: float) -> dict:
    """What tuning saw: the rod's and the table's colour (median B, G, R and a name; the table
    within 25 px of the rod), the contrast, and the clutter ignored (pieces of the mask off the
    rod's path)."""
    out: dict[str, object] = {"rod_contrast": round(float(contrast), 3), "separation": round(float(score), 1),
           "clutter_pieces": int(res.clutter_pieces), "clutter_px": 0}
    if res.roi is None or res.mask is None:
        return out
    u0, v0, u1, v1 = res.roi
    crop = image[v0:v1, u0:u1]
    rod = res.mask > 0
    if rod.any():
        core = cv2.erode(res.mask, np.ones((3, 3), np.uint8)) > 0
        px = crop[core if core.sum() >= 20 else rod]
        out["rod_bgr"] = [int(x) for x in np.median(px, axis=0)]
        out["rod_colour"] = colour_name(out["rod_bgr"])
    other = cv2.dilate(res.mask, np.ones((9, 9), np.uint8)) == 0  # the table: beside the rod, not under it
    if res.points is not None:
        other &= band(res.mask.shape, res.points, (u0, v0), 25.0) > 0
    if res.clutter is not None:
        other &= res.clutter == 0
        out["clutter_px"] = int(cv2.countNonZero(res.clutter))
    if other.any():
        out["table_bgr"] = [int(x) for x in np.median(crop[other][::5], axis=0)]
        out["table_colour"] = colour_name(out["table_bgr"])
    return out


def _tuning_pipeline(cfg: PerceptionConfig, w: int, h: int) -> ImagePipeline:
    """An image pipeline that picks the rod out of clutter before its length is known."""
    pipe = ImagePipeline(cfg, w, h)
    pipe.tuning = True
    return pipe


def _chain_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Mean symmetric distance between two chains [px] (each point to the other's nearest point,
    both resampled about 1 px apart)."""
    a, b = (resample_polyline(c, max(20, int(polyline_length(c)))) for c in (a, b))
    d = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))
    return 0.5 * (float(d.min(axis=1).mean()) + float(d.min(axis=0).mean()))


def _paths_apart(a: np.ndarray, b: np.ndarray, half_width: float) -> float:
    """How far apart two chains run along their middles [px] (0 when within `half_width` or 3 px):
    the 80th percentile of each chain's points (but its first and last tenth, where one may stop
    short of the other at an end sleeve) to the other chain, the larger of the two."""
    a, b = (resample_polyline(c, max(20, int(polyline_length(c)))) for c in (a, b))  # (about 1 px apart)
    k = max(1, len(a) // 10)
    d = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))
    far = max(float(np.percentile(d[k:-k].min(axis=1), 80)), float(np.percentile(d[:, k:-k].min(axis=0), 80)))
    return far if far > max(3.0, half_width) else 0.0


def _is_shadow_of(dark: dict, light: dict, image: np.ndarray) -> bool:
    """True when the valid candidate `dark` (darker than the table, in a brightness channel) is the
    shadow of `light` (lighter than the table): its chain runs beside the other's, within a few
    widths, and its pixels have the table's own colour at less light (B, G, R darkened alike)."""
    if dark["name"] not in LIGHTNESS or dark["contrast"] >= 1.0 or light["contrast"] <= 1.0:
        return False
    hw = max(dark["res"].half_width_px, light["res"].half_width_px)
    if _chain_distance(dark["res"].points, light["res"].points) > 3.0 * (2.0 * hw) + 6.0:
        return False
    r = colour_ratio(image, dark["res"].points, dark["res"].half_width_px)
    return r is not None and float(r.max()) < 1.0 and float(r.max() / max(float(r.min()), 1e-3)) < 1.25


def _threshold_between(image: np.ndarray, res: CenterlineResult, cfg: PerceptionConfig) -> float | None:
    """A rod threshold ratio between the rod and the darkest other things around it (a shadow, a
    gripper's gap, the table's darkest grain), when halfway to the rod's contrast would come close
    to them; None when halfway keeps well clear of them (or nothing lies between the two).

    Ratios are taken as the pipeline takes them (`segmentation.normalised_mask`): the channel over
    the table's brightness, the rod's side below 1. The rod: its core along the chain (80th
    percentile: its palest pixels but the rim). The rest: every pixel of the region the rod was
    sought in but the rod (2 px beyond its edge), the markers and other objects' pixels (the
    clutter), at its 0.2th percentile: the rod moves over all of it, beside the grippers too. The
    threshold is their geometric mean (not closer to the rod than 0.02, never beyond halfway)."""
    from rodservo.controller.perception.segmentation import ratio_threshold

    if res.roi is None or res.mask is None or res.points is None:
        return None
    u0, v0, u1, v1 = res.roi
    crop = image[v0:v1, u0:u1]
    dark = cfg.rod_contrast < 1.0
    ch = channel_image(crop, cfg.rod_channel)
    bg = table_background(cv2.blur(ch, (3, 3)), cfg.background_kernel_px, dark, cfg.background_scale)
    chf, bgf = ch.astype(np.float32) + 0.5, bg.astype(np.float32) + 0.5
    ratio = chf / bgf if dark else bgf / chf
    hw = max(res.half_width_px, 1.0)
    shape = res.mask.shape
    core = cv2.bitwise_and(cv2.erode(res.mask, np.ones((3, 3), np.uint8)), band(shape, res.points, (u0, v0), hw)) > 0
    if np.count_nonzero(core) < 30:
        core = res.mask > 0
    rest = ~(band(shape, res.points, (u0, v0), hw + 2.0) > 0)
    if res.clutter is not None:
        rest &= cv2.dilate(res.clutter, np.ones((5, 5), np.uint8)) == 0
    if res.markers is not None:
        keep = np.full(shape, 255, np.uint8)
        for m in np.asarray(res.markers).reshape(-1, 2):
            cv2.circle(keep, (int(round(m[0] - u0)), int(round(m[1] - v0))), 20, 0, -1)
        rest &= keep > 0
    if np.count_nonzero(rest) < 500 or np.count_nonzero(core) < 10:
        return None
    rod_hi = float(np.percentile(ratio[core], 80))
    other_lo = float(np.percentile(ratio[rest], 0.2))
    c = cfg.rod_contrast if dark else 1.0 / cfg.rod_contrast
    half = ratio_threshold(c)
    if other_lo >= half + 0.1 or other_lo <= rod_hi + 0.06:
        return None
    t = float(np.clip(np.sqrt(rod_hi * other_lo), rod_hi + 0.02, half - 0.01))
    if t <= c or half - t < 0.02:
        return None
    return round(t if dark else 1.0 / t, 3)


def chroma_box_of(crop: np.ndarray, rod: np.ndarray, table: np.ndarray, margin: float = 1.15) -> list | None:
    """[b/r low, b/r high, g/r low, g/r high] (`segmentation.chroma_gate`): the chroma of the `rod`
    pixels of `crop` (bool masks; 3rd to 97th percentile, widened by `margin` either way, on the
    table's side halfway to the table's median in log terms, as the brightness threshold sits
    halfway: the rod's anti-aliased rim is rod, and on the other side to 1.5x: a dark channel's
    noise, where no table lies), or None when it does not tell the rod from the
    `table` pixels (40 % or more of them fall inside)."""
    from rodservo.controller.perception.segmentation import CHROMA_DARK, CHROMA_OFFSET

    if np.count_nonzero(rod) < 30 or np.count_nonzero(table) < 50:
        return None

    def chroma(px):  # (as the chroma channels have it: a dark pixel neutral)
        f = np.minimum(px.astype(np.float32) + CHROMA_OFFSET, 255.0)
        out = f[:, :2] / f[:, 2:3]
        out[px.max(axis=1) < CHROMA_DARK] = 1.0
        return out[:, 0], out[:, 1]

    br, gr = chroma(crop[rod])
    lo1, hi1 = np.percentile(br, [3, 97])
    lo2, hi2 = np.percentile(gr, [3, 97])
    box = [float(lo1) / margin, float(hi1) * margin, float(lo2) / margin, float(hi2) * margin]
    tb, tg = chroma(crop[table])
    far = 1.5 / margin  # (away from the table: a dark channel's noise, MJPG; the table is not there)
    for k, t in ((0, float(np.median(tb))), (2, float(np.median(tg)))):  # halfway (in log terms) to the
        if t < box[k]:                                                     # table's: the rod's rim, half
            box[k] = float(np.sqrt(box[k] * t))                            # rod and half table, is rod
            box[k + 1] *= far
        elif t > box[k + 1]:
            box[k + 1] = float(np.sqrt(box[k + 1] * t))
            box[k] /= far
    inside = (tb >= box[0]) & (tb <= box[1]) & (tg >= box[2]) & (tg <= box[3])
    if float(inside.mean()) >= 0.4:
        return None
    return [round(x, 3) for x in box]


def _chroma_box(image: np.ndarray, res: CenterlineResult, margin: float = 1.15) -> list | None:
    """`chroma_box_of` the rod's core along the chain against the table 3-12 px off its edge
    (other objects' pixels left out)."""
    if res.roi is None or res.mask is None or res.points is None:
        return None
    u0, v0, u1, v1 = res.roi
    hw = max(res.half_width_px, 1.0)
    shape = res.mask.shape
    core = cv2.bitwise_and(cv2.erode(res.mask, np.ones((3, 3), np.uint8)), band(shape, res.points, (u0, v0), hw)) > 0
    ring = (band(shape, res.points, (u0, v0), hw + 12.0) > 0) & ~(band(shape, res.points, (u0, v0), hw + 3.0) > 0)
    if res.clutter is not None:
        ring &= cv2.dilate(res.clutter, np.ones((5, 5), np.uint8)) == 0
    return chroma_box_of(image[v0:v1, u0:u1], core, ring, margin)


def end_angle(points: np.ndarray, markers: np.ndarray, k: int, back_px: float = 20.0) -> float:
    """Angle [deg] between the chain's last `back_px` at end `k` (0: the first point, the right
    marker's; 1: the last) and the line from that end to its marker: about 0 where the rod runs
    into its gripper, large where the chain left the rod for something else near the marker."""
    q = np.asarray(points, float) if k == 0 else np.asarray(points, float)[::-1]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))])
    j = min(int(np.searchsorted(s, back_px)), len(q) - 1)
    t = q[0] - q[j]
    d = np.asarray(markers, float)[k] - q[0]
    nt, nd = float(np.hypot(*t)), float(np.hypot(*d))
    if nt < 1e-9 or nd < 1e-9:
        return 0.0
    return float(np.degrees(np.arccos(np.clip(float(t @ d) / (nt * nd), -1.0, 1.0))))


def _sequence_score(cfg: PerceptionConfig, frames: list, w: int, h: int) -> tuple[int, float, float]:
    """(valid frames, mean confidence, lowest confidence) of one pipeline over the frames in turn
    (a cold start, then warm ones), as the loop would see them."""
    pipe = ImagePipeline(cfg, w, h)
    conf = []
    for f in frames:
        r = pipe.extract(f)
        conf.append(float(r.confidence) if r.valid else 0.0)
    c = np.asarray(conf)
    return int((c > 0).sum()), float(c.mean()), float(c.min())


def _worse(a: tuple, b: tuple) -> bool:
    """Whether `a` (valid, mean, min confidence) does worse than `b` on the same frames."""
    return a[0] < b[0] or a[1] < b[1] - 0.01 or a[2] < b[2] - 0.02


def tune(image: np.ndarray, base: PerceptionConfig | None = None, max_candidates: int = 6,
         frames: list | None = None) -> TuneResult:
    """Proposed marker and rod settings for the scene in `image` (BGR uint8), checked by running
    the image pipeline with them; raises `TuneError` when the frame does not allow it.

    After the best candidate gives a valid centerline, the next ones are run too: another valid
    candidate whose chain runs elsewhere (more than 3 px apart on average) makes the rod ambiguous
    and the frame is refused, unless it is the rod's shadow beside it (`_is_shadow_of`: the rod is
    the lighter one). Then: the threshold placed below a shadow beside the rod (`_threshold_between`),
    the rod's width, length, its ends' distances to the markers (which must be alike: the rig
    holds both ends the same way: where they differ, the farther end must point at its marker,
    `validity.max_end_asymmetry_px`, `max_end_angle_deg`) and its colour against the table
    (`image_pipeline.colour_ratio`). Last, the proposal is run with `base` (the settings it would
    replace) on `image` and `frames` (more frames of the same scene, in turn): where it does worse
    than `base` (fewer valid frames, lower confidence) the rod's segmentation is kept as `base` has it."""
    base = base or PerceptionConfig()
    h, w = image.shape[:2]
    mk_settings, centres, notes = tune_markers(image)
    cfg_m = dataclasses.replace(base, source="image", **mk_settings)
    probe = _tuning_pipeline(cfg_m, w, h)
    markers = probe.find_markers(image)
    if len(markers) < 2:
        raise TuneError(f"markers: the proposed bounds find {len(markers)} of 2 markers (check the annotated image)")
    d = np.linalg.norm(markers[:, None, :] - centres[None, :, :], axis=2).min(axis=1)
    if float(d.max()) > 4.0:
        k = int(np.argmax(d))
        raise TuneError(f"markers: with the proposed bounds another red blob, at ({markers[k][0]:.0f}, "
                        f"{markers[k][1]:.0f}), would be taken for a marker (it is larger than the round pair at "
                        f"({centres[0][0]:.0f}, {centres[0][1]:.0f}) and ({centres[1][0]:.0f}, {centres[1][1]:.0f})): "
                        "larger markers, or red things out of view")
    cands = _rod_candidates(image, markers, probe.marker_radii, base.background_kernel_px,
                            base.validity.max_end_distance_px)
    if not cands:
        raise TuneError("rod: in no channel does a rod run from one marker to the other (darker or lighter than "
                        f"the table, its ends within validity.max_end_distance_px "
                        f"{base.validity.max_end_distance_px:g} px of the markers)")
    # each candidate as measured, then (if none of those is valid) with a contrast 1.5x farther from
    # the table's in log terms: a stricter threshold, for a rod whose path crosses lighter clutter
    first = cands[:max_candidates]
    for kind in (lambda c: c[1] < 1.0, lambda c: c[1] > 1.0, lambda c: c[0] not in LIGHTNESS):
        extra = next((c for c in cands if kind(c)), None)  # (the best darker, lighter, and colour one: always
        if extra is not None and extra not in first:       # looked at, so that a shadow or another path shows)
            first.append(extra)
    order = first + [(n, float(c) ** 1.5, sc, bx) for n, c, sc, bx in first]
    tried: list[tuple[str, float, float, str]] = []  # (channel, contrast, score, verdict)
    valid: list[dict[str, Any]] = []  # name, contrast, score, res (the pipeline's result), rod (its settings)
    for i, (name, contrast, score, box) in enumerate(order):
        if valid and i >= len(first):
            break  # (the stricter ones only when none was valid)
        rod_settings = {"rod_segmentation": "normalised", "rod_channel": name,
                        "rod_contrast": round(contrast, 3), "rod_threshold": "contrast", "rod_threshold_ratio": None,
                        "rod_chroma_box": box}
        cfg = dataclasses.replace(cfg_m, expected_length_px=None, expected_width_px=None,
                                  expected_end_distance_px=None, rod_colour_ratio=None, **rod_settings)
        res = _tuning_pipeline(cfg, w, h).extract(image)
        if not res.valid and box is not None:  # (the colour learned along a path through clutter: without it)
            tried.append((name, contrast, score, f"with its colour gate: {res.reason}"))
            rod_settings["rod_chroma_box"] = None
            res = _tuning_pipeline(dataclasses.replace(cfg, rod_chroma_box=None), w, h).extract(image)
        tried.append((name, contrast, score, "valid" if res.valid else res.reason))
        if res.valid:
            valid.append({"name": name, "contrast": contrast, "score": score, "res": res, "rod": rod_settings})
    if not valid:
        lines = "; ".join(f"{n} {c:.2f}: {v}" for n, c, s, v in tried[:3])
        raise TuneError(f"rod: no candidate gives a valid centerline ({lines})")
    best = valid[0]
    for other in valid[1:]:
        d = _paths_apart(best["res"].points, other["res"].points,
                         max(best["res"].half_width_px, other["res"].half_width_px))
        if d == 0.0:
            continue
        if _is_shadow_of(best, other, image):
            notes.append(f"rod: a shadow beside the rod ({best['name']}, darker) left out; the rod is the lighter "
                         f"path ({other['name']})")
            best = other
            continue
        if _is_shadow_of(other, best, image):
            continue
        p = other["res"].points[int(np.argmax(np.sqrt(((other["res"].points[:, None] - best["res"].points[None])
                                                        ** 2).sum(-1)).min(axis=1)))]
        raise TuneError(f"rod: two different paths join the markers ({best['name']} and {other['name']}, "
                        f"{d:.0f} px apart along most of them, farthest at ({p[0]:.0f}, {p[1]:.0f})): another object "
                        "or a "
                        "shadow beside the rod; clear the table around the rod, or a rod that differs more from "
                        "the table, then tune again")
    # the brightness channel first (it needs the table's light, measured; the rod's colour then gates it,
    # `_chroma_box`), where one gives the same rod
    same = [v for v in valid if v["name"] in LIGHTNESS
            and _paths_apart(v["res"].points, best["res"].points, best["res"].half_width_px) == 0.0]
    if best["name"] not in LIGHTNESS and same:
        best = same[0]
    name, contrast, score, res, rod_settings = best["name"], best["contrast"], best["score"], best["res"], \
        dict(best["rod"])
    width = 2.0 * res.half_width_px
    kernel = int(np.clip(2 * int(np.ceil(width)) + 1, 7, 255)) | 1
    rod_settings.update(background_kernel_px=kernel)
    t = _threshold_between(image, res, dataclasses.replace(cfg_m, **rod_settings))
    if t is not None:
        rod_settings["rod_threshold_ratio"] = t
    cfg_t = dataclasses.replace(cfg_m, expected_length_px=None, expected_width_px=None, expected_end_distance_px=None,
                                rod_colour_ratio=None, **rod_settings)
    res_t = _tuning_pipeline(cfg_t, w, h).extract(image)  # (the width with the threshold: the mask's own)
    if not res_t.valid:
        tried.append((name, contrast, score, f"valid, but not with kernel {kernel} and threshold {t}: {res_t.reason}"))
        if t is None:
            raise TuneError(f"rod: {name} {contrast:.2f} gives a valid centerline, but not with the closing's kernel "
                            f"set to {kernel} px: {res_t.reason}")
        rod_settings["rod_threshold_ratio"] = None
        cfg_t = dataclasses.replace(cfg_t, rod_threshold_ratio=None)
        res_t = _tuning_pipeline(cfg_t, w, h).extract(image)
        if not res_t.valid:
            raise TuneError(f"rod: {name} {contrast:.2f} gives a valid centerline, but not with the closing's kernel "
                            f"set to {kernel} px: {res_t.reason}")
    points = res_t.points
    assert points is not None  # (valid: a chain)
    box = None if rod_settings.get("rod_chroma_box") is not None else _chroma_box(image, res_t)
    if box is not None:
        res_b = _tuning_pipeline(dataclasses.replace(cfg_t, rod_chroma_box=box), w, h).extract(image)
        if res_b.valid and res_b.points is not None and _paths_apart(res_b.points, points,
                                                                     res_t.half_width_px) == 0.0:
            rod_settings["rod_chroma_box"] = box
            res_t, points = res_b, res_b.points
        else:
            tried.append((name, contrast, score, f"valid, but not with the rod's colour as a gate: {res_b.reason}"))
    width = 2.0 * res_t.half_width_px
    rod_settings.update(expected_width_px=round(width, 1), expected_length_px=round(float(res_t.length_px), 1))
    ends = ImagePipeline._end_marker(points, markers)
    tol, max_angle = base.validity.max_end_asymmetry_px, base.validity.max_end_angle_deg
    asym = abs(float(ends[0] - ends[1]))
    angles = [end_angle(points, markers, j) for j in (0, 1)]
    k = int(np.argmax(ends))
    if max(angles) > 3.0 * max_angle:  # (an end that turns away from its marker: not the rod into its gripper)
        k = int(np.argmax(angles))
    angle = angles[k]
    if asym > 2.0 * tol or (asym > tol and angle > max_angle) or angle > 3.0 * max_angle:
        e = points[0 if k == 0 else -1]
        raise TuneError(f"rod: its ends lie {ends[0]:.0f} px (right) and {ends[1]:.0f} px (left) from their markers, "
                        f"the {'right' if k == 0 else 'left'} one at ({e[0]:.0f}, {e[1]:.0f}) {angle:.0f} deg off the "
                        f"line to its marker; the rig holds both alike (validity.max_end_asymmetry_px {tol:g}, "
                        f"max_end_angle_deg {max_angle:g}): that end is not the rod's (the chain left it for another "
                        "path), or a marker sits elsewhere on its gripper")
    rod_settings["expected_end_distance_px"] = [round(float(x), 1) for x in ends]
    cr = colour_ratio(image, points, res_t.half_width_px)
    if cr is not None:
        rod_settings["rod_colour_ratio"] = [round(float(x), 3) for x in cr]
    final_cfg = dataclasses.replace(cfg_m, **rod_settings)
    final = ImagePipeline(final_cfg, w, h).extract(image)  # (the length known now: as the loop will run)
    if not final.valid:
        tried[-1] = (name, contrast, score, f"valid, but not with kernel {kernel}: {final.reason}")
        raise TuneError(f"rod: {name} {contrast:.2f} gives a valid centerline, but not with the proposed sizes: "
                        f"{final.reason}")
    # never worse than the settings it replaces, on this frame and the others given
    seq = [image] + list(frames or [])
    old = _sequence_score(base, seq, w, h)
    new = _sequence_score(final_cfg, seq, w, h)
    if _worse(new, old):
        seg = {k: getattr(base, k) for k in ("rod_segmentation", "rod_channel", "rod_contrast", "rod_threshold",
                                             "rod_threshold_ratio", "rod_chroma_box", "background_kernel_px")}
        kept = dataclasses.replace(final_cfg, **seg)
        kept_score = _sequence_score(kept, seq, w, h)
        if not _worse(kept_score, old):
            notes.append(f"rod: the current segmentation ({base.rod_channel} {base.rod_contrast:g}) does as well as "
                         f"{name} {contrast:.3f} here (valid {old[0]}/{len(seq)}, confidence {old[1]:.2f} against "
                         f"{new[1]:.2f}): kept")
            rod_settings.update(seg)
            final_cfg = kept
            final = ImagePipeline(final_cfg, w, h).extract(image)
        else:
            raise TuneError(f"rod: the proposed settings ({name} {contrast:.2f}) do worse than the current ones on "
                            f"these {len(seq)} frames (valid {new[0]} against {old[0]}, confidence {new[1]:.2f} "
                            f"against {old[1]:.2f}, lowest {new[2]:.2f} against {old[2]:.2f}): the current ones stay")
    settings = {**mk_settings, **rod_settings}
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    msel = marker_mask(hsv, final_cfg.marker_hsv_low, final_cfg.marker_hsv_high, final_cfg.marker_hue_wrap,
                       final_cfg.marker_value_min_rel, final_cfg.background_kernel_px)
    if final.roi is not None and final.mask is not None:
        u0, v0, u1, v1 = final.roi
        red_on_rod = cv2.countNonZero(cv2.bitwise_and(msel[v0:v1, u0:u1], final.mask))
        if red_on_rod > 0.2 * max(final.area_px, 1):
            notes.append("rod: much of the rod passes the marker colour bounds (a red rod?): markers are told "
                         "apart by shape only; a rod of another colour is safer")
    if score < 8.0:
        notes.append(f"rod: weak contrast ({name}: ratio {contrast:.2f}, {score:.1f}x the table's noise); "
                     "a rod that differs more from the table is safer")
    return TuneResult(settings, final_cfg, final, msel, tried, notes, seen_in(image, final, contrast, score))


def yaml_text(settings: dict) -> str:
    """The settings as a `perception:` YAML block to paste into the config (lists inline)."""
    lines = ["perception:"]
    for k in KEYS:
        if k not in settings:
            continue
        lines.append(f"  {k}: {yaml_value(settings[k])}")
    return "\n".join(lines) + "\n"


def yaml_value(v) -> str:
    """A setting's value as YAML text: lists inline, floats short, None as null."""
    if v is None:
        return "null"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(yaml_value(x) for x in v) + "]"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, float):
        return f"{v:g}" if abs(v) < 1e15 else repr(v)
    return str(v)


def seen_line(seen: dict) -> str:
    """`TuneResult.seen` in one line: 'rod black (40, 40, 40) on a white table (229, 232, 235),
    contrast 0.17 (176x the table's noise), 2 pieces of clutter ignored (1439 px)'."""
    def bgr(k):
        v = seen.get(k)
        return f" ({v[0]}, {v[1]}, {v[2]} BGR)" if v else ""
    text = (f"rod {seen.get('rod_colour', '?')}{bgr('rod_bgr')} on a {seen.get('table_colour', '?')} table"
            f"{bgr('table_bgr')}, contrast {seen.get('rod_contrast', float('nan')):g} "
            f"({seen.get('separation', float('nan')):g}x the table's noise)")
    n = seen.get("clutter_pieces", 0)
    return text + (f", {n} piece{'s' if n != 1 else ''} of clutter ignored ({seen.get('clutter_px', 0)} px)" if n
                   else ", no clutter")


def draw_tuning(image: np.ndarray, tr: TuneResult) -> np.ndarray:
    """The frame with what the settings select: marker pixels magenta, rod mask green, ignored
    clutter orange, the ROI, the centerline and the verdict (`ImagePipeline.draw`), and the main
    settings and what tuning saw written below."""
    out = ImagePipeline.draw(image, tr.result)
    on = tr.marker_mask > 0
    out[on] = (0.4 * out[on] + 0.6 * np.array([255, 0, 255])).astype(np.uint8)
    s = tr.settings
    lines = [f"markers: H {s['marker_hsv_low'][0]}-{s['marker_hsv_high'][0]}"
             f"{' + ' + str(s['marker_hue_wrap']) + '-180' if s['marker_hue_wrap'] < 180 else ''}, "
             f"S >= {s['marker_hsv_low'][1]}, V >= {s['marker_hsv_low'][2]} and >= "
             f"{s['marker_value_min_rel']:g} x table",
             f"rod: {s['rod_channel']} / table = {s['rod_contrast']:g}, width {s['expected_width_px']:g} px, "
             f"length {s['expected_length_px']:g} px, kernel {s['background_kernel_px']}",
             "saw: " + seen_line(tr.seen)[:95]]
    y = out.shape[0] - 10 - 18 * (len(lines) - 1)
    for line in lines:
        (tw, th), _ = cv2.getTextSize(line, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
        cv2.rectangle(out, (4, y - th - 4), (12 + tw, y + 4), (0, 0, 0), -1)
        cv2.putText(out, line, (8, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        y += 18
    return out
