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

import cv2
import numpy as np

from rodservo.config.perception_schema import PerceptionConfig
from rodservo.controller.perception.centerline import CenterlineResult
from rodservo.controller.perception.image_pipeline import ImagePipeline
from rodservo.controller.perception.rodpath import band, marker_path
from rodservo.controller.perception.segmentation import (
    CHANNELS,
    channel_image,
    marker_blobs,
    marker_mask,
    table_background,
)
from rodservo.errors import InputError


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
        "rod_channel", "rod_contrast", "rod_threshold", "background_kernel_px", "expected_width_px",
        "expected_length_px")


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


def tune_markers(image: np.ndarray, kernel_px: int = 17) -> tuple[dict, np.ndarray, list]:
    """(marker settings, (2, 2) marker centres, notes) from the two largest red compact blobs."""
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    loose = marker_mask(hsv, (0, 80, 10), (12, 255, 255), 166, 0.3, kernel_px)
    max_area = 0.01 * image.shape[0] * image.shape[1]  # (a warm-coloured table is not a marker)
    blobs = [b for b in marker_blobs(loose, 20.0, 0.35) if b[0] <= max_area]
    if len(blobs) < 2:
        raise TuneError(f"markers: {len(blobs)} red compact blob(s) of >= 20 px found, 2 needed (one red disc "
                        "beside each gripper, both in view)")
    if len(blobs) > 2 and blobs[2][0] > 0.5 * blobs[1][0]:
        notes = [f"markers: {len(blobs)} red blobs, the two largest taken ({blobs[0][0]:.0f}, {blobs[1][0]:.0f} px; "
                 f"next {blobs[2][0]:.0f} px): check the annotated image"]
    else:
        notes = []
    n, labels = cv2.connectedComponents(loose)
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
    if s_lo > 0.9 * s_markers:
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


def _rod_candidates(image: np.ndarray, markers: np.ndarray, radii, kernel_px: int,
                    reach_px: float = 60.0) -> list[tuple[str, float, float]]:
    """[(channel, contrast, score)] best score first (see module docstring): for each channel
    and polarity, the Otsu split of the ratio image in the region the rod can occupy, and the
    rod's own path through it from one marker to the other (`rodpath.marker_path`): the
    contrast is the median ratio along that path, the score its separation from the table
    around the path in units of the table's noise. Channels in which no path joins the markers
    are not candidates (the table's edge, the floor, other objects play no part)."""
    u0, v0, u1, v1 = _roi_between(markers, image.shape)
    crop = image[v0:v1, u0:u1]
    off = (u0, v0)
    keep = np.full(crop.shape[:2], 255, np.uint8)
    for c, r in zip(markers, radii, strict=False):
        cv2.circle(keep, (int(round(c[0] - u0)), int(round(c[1] - v0))), int(np.ceil(r * 1.6 + 4)), 0, -1)
    opening = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
    out = []
    for name in CHANNELS:
        ch = cv2.blur(channel_image(crop, name), (3, 3))
        for dark in (True, False):
            bg = table_background(ch, kernel_px, dark, 1)
            num, den = (ch, bg) if dark else (bg, ch)
            r8 = cv2.divide(num, cv2.max(den, 1), scale=128.0)  # rod side low
            t, m = cv2.threshold(r8, 0, 255, cv2.THRESH_BINARY_INV + cv2.THRESH_OTSU)
            m = cv2.morphologyEx(cv2.bitwise_and(m, keep), cv2.MORPH_OPEN, opening)
            rp = marker_path(m, off, markers, reach_px, scale=2)
            if rp.path is None:
                continue
            plen = float(np.linalg.norm(np.diff(rp.path, axis=0), axis=1).sum())
            near_rod = cv2.bitwise_and(m, band(m.shape, rp.path, off, 12.0))
            hw = float(np.clip(0.5 * cv2.countNonZero(near_rod) / max(plen, 1.0), 1.0, 15.0))
            rod = cv2.bitwise_and(m, band(m.shape, rp.path, off, hw + 2.0))
            core = cv2.erode(rod, np.ones((3, 3), np.uint8)) > 0  # the rod's core along its path
            on_path = core if np.count_nonzero(core) >= 30 else rod > 0
            if np.count_nonzero(on_path) < 30:
                continue
            ratio = r8.astype(float) / 128.0
            r_rod = float(np.median(ratio[on_path]))
            near = band(m.shape, rp.path, off, 25.0) > 0
            table = near & (cv2.dilate(m, np.ones((7, 7), np.uint8)) == 0) & (keep > 0)
            if np.count_nonzero(table) < 30 or r_rod <= 0 or r_rod >= 0.8:
                continue
            lt = np.log(np.maximum(ratio[table], 1.0 / 128.0))
            spread = max(1.4826 * float(np.median(np.abs(lt - np.median(lt)))), 0.01)
            contrast = r_rod if dark else 1.0 / r_rod
            out.append((name, float(contrast), float(abs(np.log(r_rod)) / spread)))
    out.sort(key=lambda c: -c[2])
    return out


_COLOURS = {"black": (30, 30, 30), "grey": (128, 128, 128), "white": (235, 235, 235), "red": (40, 40, 200),
            "orange": (30, 120, 230), "yellow": (40, 210, 220), "green": (60, 150, 50), "blue": (180, 90, 30),
            "brown": (40, 70, 120), "purple": (140, 50, 120)}


def colour_name(bgr) -> str:
    """A plain name for a BGR colour (the nearest of a few, by hue, saturation and value)."""
    px = np.uint8([[np.clip(np.asarray(bgr, float), 0, 255)]])
    h, s_, v = (float(x) for x in cv2.cvtColor(px, cv2.COLOR_BGR2HSV)[0, 0])
    if v < 60:
        return "black"
    if s_ < 45:
        return "white" if v > 190 else "grey"
    best, bd = "grey", 1e9
    for name, ref in _COLOURS.items():
        if name in ("black", "grey", "white"):
            continue
        rh, rs, rv = (float(x) for x in cv2.cvtColor(np.uint8([[ref]]), cv2.COLOR_BGR2HSV)[0, 0])
        dh = min(abs(h - rh), 180 - abs(h - rh))
        d = dh * 3 + abs(v - rv) * 0.3
        if d < bd:
            best, bd = name, d
    return best


def seen_in(image: np.ndarray, res: CenterlineResult, contrast: float, score: float) -> dict:
    """What tuning saw: the rod's and the table's colour (median B, G, R and a name; the table
    within 25 px of the rod), the contrast, and the clutter ignored (pieces of the mask off the
    rod's path)."""
    out = {"rod_contrast": round(float(contrast), 3), "separation": round(float(score), 1),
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


def tune(image: np.ndarray, base: PerceptionConfig | None = None, max_candidates: int = 6) -> TuneResult:
    """Proposed marker and rod settings for the scene in `image` (BGR uint8), checked by running
    the image pipeline with them; raises `TuneError` when the frame does not allow it."""
    base = base or PerceptionConfig()
    h, w = image.shape[:2]
    mk_settings, centres, notes = tune_markers(image)
    cfg_m = dataclasses.replace(base, source="image", **mk_settings)
    probe = _tuning_pipeline(cfg_m, w, h)
    markers = probe.find_markers(image)
    if len(markers) < 2:
        raise TuneError(f"markers: the proposed bounds find {len(markers)} of 2 markers (check the annotated image)")
    cands = _rod_candidates(image, markers, probe.marker_radii, base.background_kernel_px,
                            base.validity.max_end_distance_px)
    if not cands:
        raise TuneError("rod: in no channel does a rod run from one marker to the other (darker or lighter than "
                        f"the table, its ends within validity.max_end_distance_px "
                        f"{base.validity.max_end_distance_px:g} px of the markers)")
    # each candidate as measured, then (if none of those is valid) with a contrast 1.5x farther from
    # the table's in log terms: a stricter threshold, for a rod whose path crosses lighter clutter
    order = cands[:max_candidates] + [(n, float(c) ** 1.5, sc) for n, c, sc in cands[:max_candidates]]
    tried = []
    for name, contrast, score in order:
        rod_settings = {"rod_segmentation": "normalised", "rod_channel": name,
                        "rod_contrast": round(contrast, 3), "rod_threshold": "contrast"}
        cfg = dataclasses.replace(cfg_m, expected_length_px=None, expected_width_px=None, **rod_settings)
        res = _tuning_pipeline(cfg, w, h).extract(image)
        tried.append((name, contrast, score, "valid" if res.valid else res.reason))
        if not res.valid:
            continue
        width = 2.0 * res.half_width_px
        kernel = int(np.clip(2 * int(np.ceil(width)) + 1, 7, 255)) | 1
        rod_settings.update(background_kernel_px=kernel, expected_width_px=round(width, 1),
                            expected_length_px=round(float(res.length_px), 1))
        final_cfg = dataclasses.replace(cfg_m, **rod_settings)
        final = ImagePipeline(final_cfg, w, h).extract(image)  # (the length known now: as the loop will run)
        if not final.valid:
            tried[-1] = (name, contrast, score, f"valid, but not with kernel {kernel}: {final.reason}")
            continue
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
    lines = "; ".join(f"{n} {c:.2f}: {v}" for n, c, s, v in tried[:3])
    raise TuneError(f"rod: no candidate gives a valid centerline ({lines})")


def yaml_text(settings: dict) -> str:
    """The settings as a `perception:` YAML block to paste into the config (lists inline)."""
    lines = ["perception:"]
    for k in KEYS:
        if k not in settings:
            continue
        v = settings[k]
        if isinstance(v, (list, tuple)):
            text = "[" + ", ".join(str(int(x)) for x in v) + "]"
        elif isinstance(v, float):
            text = f"{v:g}"
        else:
            text = str(v)
        lines.append(f"  {k}: {text}")
    return "\n".join(lines) + "\n"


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
