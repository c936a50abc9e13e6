"""Rod and marker pixels that hold under uneven light: background-normalised segmentation.

Beyond the paper (Section V-A: a fixed HSV range for the markers and for the rod), which
assumes even light. Under a lighting gradient, a shadow or a dimmed room a fixed threshold
either loses the rod or takes the shadowed table for it. Light acts on the image as a
*gain*: a pixel is (local illumination) × (surface reflectance), and a webcam's gamma
keeps it a gain. So a surface's brightness divided by the table's brightness at the same
place does not depend on the light, and that ratio is what is thresholded here.

The table's brightness at every pixel, with the rod removed, is a grey-level *closing* of the
chosen channel (dilation then erosion with a square kernel wider than the rod: a thin dark
rod is filled with the table around it, while a shadow, a gradient or anything else larger
than the kernel is kept with its edges, hard or soft) — an *opening* for a rod lighter than
the table. It is computed on the image shrunk by `background_scale` and resized back.

Rod pixels are those whose ratio to that background lies beyond the halfway point between 1
(the table) and the rod's own ratio `rod_contrast` (0.2 = a rod a fifth as bright as the
table): the threshold sits at half coverage of an anti-aliased edge, so the mask has the
rod's width whatever the light. With ``rod_threshold: otsu`` the threshold is chosen per
frame instead (Otsu's method on the ratio image of the region of interest, kept within the
halfway interval between the table and the rod's contrast).

Markers (red discs): hue and saturation bounds (both independent of the light, within the
camera's noise) and a value bound *relative to the scene*: a marker pixel is at least
`marker_value_min_rel` times as bright (HSV value) as the table around it (closing of the
value channel, as above). Dark, noisy pixels (the rod in a shadow, whose hue and saturation are
noise) are not markers; a marker in a shadow at 0.3× still is. Blobs must be compact (a disc
fills much of its enclosing circle, an elongated red object does not).

Everything here is pure (numpy / OpenCV on arrays), no I/O.
"""
from __future__ import annotations

import cv2
import numpy as np

CHANNELS = ("value", "gray", "min", "blue", "green", "red", "blue/red", "green/red", "blue/green")
"""Image channels the rod may be told apart in: value = max(B, G, R) (HSV value; the red
markers, skin and most coloured objects are bright in it), gray (luma), min = min(B, G, R) (a
saturated colour is dark in it), one of B, G, R, or a ratio of two of them (*chroma*, `CHROMA`)."""

CHROMA = {"blue/red": (0, 2), "green/red": (1, 2), "blue/green": (0, 1)}
"""Chroma channels: 64 × (X + 8) / (Y + 8) of two of B, G, R (saturated at 255, a ratio of 4): a
colour told apart from the table by its hue (a tan rod on a blue table, a green one on dark
paper), not its brightness. Light acts as a gain on both, so the ratio does not see it: a shadow
(the table under less light, the same chroma) is not in these channels at all."""

CHROMA_OFFSET = 8  # (grey levels added to both: a dark pixel's ratio is not its noise)
CHROMA_SCALE = 64.0
CHROMA_DARK = 40  # a pixel whose B, G and R are all below this has no colour to speak of: neutral (64)


def channel_image(bgr: np.ndarray, name: str) -> np.ndarray:
    """uint8 H×W channel `name` (see `CHANNELS`) of a BGR uint8 image."""
    if name == "gray":
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    if name in ("blue", "green", "red"):
        return np.ascontiguousarray(bgr[:, :, ("blue", "green", "red").index(name)])
    if name in CHROMA:
        i, j = CHROMA[name]
        num = cv2.add(cv2.extractChannel(bgr, i), CHROMA_OFFSET)
        den = cv2.add(cv2.extractChannel(bgr, j), CHROMA_OFFSET)
        out = cv2.divide(num, den, scale=CHROMA_SCALE)
        # (cv2.compare takes a scalar for src2; its stubs know arrays only)
        dark = cv2.compare(channel_image(bgr, "value"), CHROMA_DARK, cv2.CMP_LT)  # type: ignore[call-overload]
        out[dark > 0] = int(CHROMA_SCALE)  # (a dark pixel's ratio is its noise: neutral, as a table's)
        return out
    if name in ("value", "min"):
        # max / min over each pixel's B, G, R: a 1×3 dilation / erosion of the H × 3W array, read
        # at the G columns (3× faster than splitting the channels)
        h, w = bgr.shape[:2]
        if bgr.strides[1:] != (3, 1):
            bgr = np.ascontiguousarray(bgr)
        flat = bgr.reshape(h, 3 * w)  # (a view, also of a crop: its rows need not be contiguous)
        op = cv2.dilate if name == "value" else cv2.erode
        return cv2.extractChannel(op(flat, _ROW3).reshape(h, w, 3), 1)
    raise ValueError(f"unknown channel {name!r}; one of {', '.join(CHANNELS)}")


_ROW3 = np.ones((1, 3), np.uint8)


def table_background(ch: np.ndarray, kernel_px: float, dark_rod: bool = True, scale: int = 1,
                     with_nearby: bool = False):
    """uint8 H×W estimate of the table's brightness at every pixel of channel `ch`, the rod
    removed: grey closing (`dark_rod`; opening for a light rod) with a square kernel of
    `kernel_px` (wider than the rod), on the image shrunk by `scale` and resized back.
    Structures larger than the kernel (shadows, gradients, occluders) are kept with their
    edges. With `with_nearby` returns (background, nearby): `nearby` = the first half of the
    closing, the brightest pixel within the kernel (the darkest for a light rod)."""
    h, w = ch.shape[:2]
    s = max(1, int(scale))
    shrink = s > 1 and min(h, w) >= 4 * s
    small = cv2.resize(ch, (max(1, w // s), max(1, h // s)), interpolation=cv2.INTER_AREA) if shrink else ch
    k = max(3, int(round(kernel_px / (s if shrink else 1))) | 1)
    kernel = _square(k)
    near = cv2.dilate(small, kernel) if dark_rod else cv2.erode(small, kernel)
    bg = cv2.erode(near, kernel) if dark_rod else cv2.dilate(near, kernel)
    nearby: np.ndarray | None = near
    if shrink:
        bg = cv2.resize(bg, (w, h), interpolation=cv2.INTER_LINEAR)
        nearby = cv2.resize(near, (w, h), interpolation=cv2.INTER_LINEAR) if with_nearby else None
    return (bg, nearby) if with_nearby else bg


_SQUARES: dict[int, np.ndarray] = {}


def _square(k: int) -> np.ndarray:
    """The k×k rectangular structuring element (cached)."""
    el = _SQUARES.get(k)
    if el is None:
        el = cv2.getStructuringElement(cv2.MORPH_RECT, (k, k))
        if len(_SQUARES) < 64:
            _SQUARES[k] = el
    return el


def ratio_threshold(contrast: float) -> float:
    """Ratio (pixel ÷ table) at half coverage of a rod of ratio `contrast`: (1 + contrast) / 2."""
    return 0.5 * (1.0 + float(contrast))


def _beyond(ch: np.ndarray, ref: np.ndarray, t: float, dark: bool) -> np.ndarray:
    """ch ≤ t × ref (dark) or ch ≥ t × ref (light; nothing where t × ref saturates)."""
    lim = cv2.convertScaleAbs(ref, alpha=float(t))  # rounded, saturated at 255
    m = cv2.compare(ch, lim, cv2.CMP_LE if dark else cv2.CMP_GE)
    if not dark and t * 255.0 > 255.0:
        m[lim >= 255] = 0
    return m


def normalised_mask(ch: np.ndarray, contrast: float, kernel_px: float, scale: int = 1,
                    otsu: bool = False, threshold: float | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """(uint8 0/255 rod mask, table background, ratio threshold used) of channel `ch`.

    Rod pixels: darker than t × the table's brightness there (`table_background`; brighter for
    a light rod, `contrast` > 1), t halfway between 1 and `contrast` (or `threshold` itself: the
    ratio `tuning.tune` places between the rod and the darkest other things beside it, a shadow or
    a gripper's gap), or with `otsu` chosen on this image's ratio histogram within the middle half
    of that interval. Where the rod
    touches a larger dark region (it lies along a shadow's edge), the closing takes the rod for
    part of that region; there a pixel is rod too when it is beyond t × the brightest table
    next to it (`nearby`) and beyond (1 + t) / 2 × the closing (darker than the shadow it
    touches: the shadowed table itself is at ratio 1). Every rod pixel must also be beyond that
    (1 + t) / 2 on the channel smoothed 3×3 (the smoothed channel gives the background; a raw
    pixel just inside a hard shadow edge is not rod). A cut of a few pixels (where the rod
    crosses a hard shadow edge, the rod on one side and the table on the other can be equally
    bright) is closed (a 5×5 closing of the mask)."""
    c = float(contrast)
    dark = c < 1.0
    # the background and the rule along dark regions on the channel smoothed 3x3 (camera noise and
    # MJPG ringing / 3: a closing of a noisy image is biased towards its noise peaks); the main
    # threshold on the channel itself (smoothing would round off the rod's tips)
    sm = cv2.blur(ch, (3, 3))
    bg, nearby = table_background(sm, kernel_px, dark, scale, with_nearby=True)
    t = ratio_threshold(c) if threshold is None else float(threshold)
    if otsu:
        num, den = (ch, bg) if dark else (bg, ch)  # ratio in 1/128 steps, the rod side low
        r8 = cv2.divide(num, cv2.max(den, 1), scale=128.0)
        to, _ = cv2.threshold(r8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        r_rod = c if dark else 1.0 / c
        tr = float(np.clip(to / 128.0, r_rod + 0.25 * (1.0 - r_rod), 1.0 - 0.25 * (1.0 - r_rod)))
        t = tr if dark else 1.0 / tr
    t2 = 0.5 * (1.0 + t)
    loose = _beyond(sm, bg, t2, dark)  # (a raw pixel at a hard shadow edge against the smoothed background: not rod)
    mask = cv2.bitwise_and(cv2.bitwise_or(_beyond(ch, bg, t, dark), _beyond(sm, nearby, t, dark)), loose)
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, _GAP_KERNEL)
    return mask, bg, t


_GAP_KERNEL = cv2.getStructuringElement(cv2.MORPH_RECT, (5, 5))


def gate_by_chroma(mask: np.ndarray, bgr: np.ndarray, box) -> np.ndarray:
    """`mask` (uint8 0/255, of the image `bgr`) with its pixels outside the chroma `box` cleared, in
    place: the same pixels as ``mask & chroma_gate(bgr, box)``, computed at the mask's pixels only
    (a few thousand, not the whole ROI: the warm frame's budget)."""
    nz = cv2.findNonZero(mask)
    if nz is None:
        return mask
    xy: np.ndarray = nz.reshape(-1, 2)  # int32 (u, v) (cv2's stubs: any number type)
    raw = bgr[xy[:, 1], xy[:, 0]].astype(np.int32)
    px = np.minimum(raw + CHROMA_OFFSET, 255)  # (cv2.add saturates)
    s = CHROMA_SCALE
    # the channel values as `channel_image` has them (cv2.divide: round(64 x num / den), saturated; dark: 64)
    den = 1.0 / px[:, 2]
    br = np.minimum(np.rint(px[:, 0] * s * den), 255.0)
    gr = np.minimum(np.rint(px[:, 1] * s * den), 255.0)
    dark = raw.max(axis=1) < CHROMA_DARK
    br[dark] = s
    gr[dark] = s
    lo1, hi1 = int(np.floor(box[0] * s)), int(min(255, np.ceil(box[1] * s)))
    lo2, hi2 = int(np.floor(box[2] * s)), int(min(255, np.ceil(box[3] * s)))
    out = (br < lo1) | (br > hi1) | (gr < lo2) | (gr > hi2)
    if out.any():
        bad = xy[out]
        mask[bad[:, 1], bad[:, 0]] = 0
    return mask


def chroma_gate(bgr: np.ndarray, box) -> np.ndarray:
    """uint8 0/255: the pixels whose chroma (B over R, G over R, as the `CHROMA` channels have
    them: (X + 8) / (Y + 8)) lies in `box` = [b/r low, b/r high, g/r low, g/r high]: the rod's own
    colour, learned by `tuning.tune`. Light is a gain on B, G and R alike, so the gate does not
    move with it; a table, a shadow or another object of another hue falls outside."""
    br = channel_image(bgr, "blue/red")
    gr = channel_image(bgr, "green/red")
    s = CHROMA_SCALE
    g1 = cv2.inRange(br, int(np.floor(box[0] * s)), int(min(255, np.ceil(box[1] * s))))
    g2 = cv2.inRange(gr, int(np.floor(box[2] * s)), int(min(255, np.ceil(box[3] * s))))
    return cv2.bitwise_and(g1, g2)


def marker_mask(hsv: np.ndarray, low, high, hue_wrap: int, value_min_rel: float, kernel_px: float,
                min_area: float = 1.0) -> np.ndarray:
    """uint8 0/255 marker pixels of an HSV image: hue in [low0, high0] (or ≥ `hue_wrap`),
    saturation and value within the bounds, and value ≥ `value_min_rel` × the table's value
    around it (`table_background` of the value channel with `kernel_px`, computed around each
    candidate piece of at least `min_area` pixels only; smaller pieces are left out)."""
    lo, hi = tuple(int(x) for x in low), tuple(int(x) for x in high)
    m: np.ndarray = cv2.inRange(hsv, lo, hi)  # uint8 (cv2's stubs: any number type)
    if hue_wrap < 180:
        m = cv2.bitwise_or(m, cv2.inRange(hsv, (int(hue_wrap), lo[1], lo[2]), (180, hi[1], hi[2])))
    if value_min_rel <= 0:
        return m
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    v = hsv[:, :, 2]
    h, w = m.shape
    g = int(np.ceil(kernel_px)) + 2  # the closing at a pixel depends on the pixels within ~kernel_px
    boxes = []
    for cnt in contours:
        x, y, bw, bh = cv2.boundingRect(cnt)
        if bw * bh >= min_area:
            boxes.append((x, y, bw, bh))
    if len(boxes) == 1 and len(contours) == 1:  # (the usual window about one marker) in place: nothing
        x, y, bw, bh = boxes[0]                 # of m lies outside the one piece's box
        x0, y0, x1, y1 = max(0, x - g), max(0, y - g), min(w, x + bw + g), min(h, y + bh + g)
        vb = np.ascontiguousarray(v[y0:y1, x0:x1])
        sub = m[y0:y1, x0:x1]
        cv2.bitwise_and(sub, _beyond(vb, table_background(vb, kernel_px, True, 1), value_min_rel, dark=False), dst=sub)
        return m
    out = np.zeros_like(m)
    for x, y, bw, bh in boxes:
        x0, y0, x1, y1 = max(0, x - g), max(0, y - g), min(w, x + bw + g), min(h, y + bh + g)
        vb = np.ascontiguousarray(v[y0:y1, x0:x1])
        bright = _beyond(vb, table_background(vb, kernel_px, True, 1), value_min_rel, dark=False)
        out[y0:y1, x0:x1] |= cv2.bitwise_and(m[y0:y1, x0:x1], bright)
    return out


def marker_blobs(mask: np.ndarray, min_area: float, min_fill: float,
                 need: int = 2) -> list[tuple[float, tuple[float, float], float]]:
    """[(area, (u, v) centroid, radius)] of the compact blobs of a marker mask, largest first (but
    with `need` 2 the likely pair of markers first, `round_pair_first`): area ≥ `min_area` and
    area ≥ `min_fill` × the area of the blob's enclosing circle. When fewer
    than `need` are compact, a disc inside a blob that a thinner object touches (`_disc_in_blob`:
    a red cable, copper strands reaching the marker) follows them, if its radius is within
    0.6-1.6× the compact one's (`need` 2: the whole image; 1: a window around one previous
    marker, whose radius the caller compares)."""
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    blobs, discs, fills = [], [], []
    for cnt in contours:
        x, y, w, h = cv2.boundingRect(cnt)
        mo = cv2.moments(mask[y:y + h, x:x + w], binaryImage=True)
        a = mo["m00"]
        if a < min_area:
            continue
        _, rad = cv2.minEnclosingCircle(cnt)
        if a < min_fill * np.pi * (rad + 0.5) ** 2:
            discs.append((cnt, x, y, w, h))  # (examined below, only when too few blobs are compact)
            continue
        blobs.append((a, (x + mo["m10"] / a, y + mo["m01"] / a), float(np.sqrt(a / np.pi))))
        fills.append(a / (np.pi * (rad + 0.5) ** 2))
    order = np.argsort([-b[0] for b in blobs], kind="stable")
    blobs, fills = [blobs[i] for i in order], [fills[i] for i in order]
    if need >= 2 and len(blobs) > 2:
        blobs = round_pair_first(blobs, fills)
    if discs and (blobs or need == 1) and len(blobs) < need:
        # a marker that something thinner touches: only beside a compact marker of about its size
        r0 = blobs[0][2] if need >= 2 else None
        found = [d for d in (_disc_in_blob(mask, *c, min_area) for c in discs) if d is not None]
        found = [d for d in found if r0 is None or 0.6 * r0 <= d[2] <= 1.6 * r0]
        blobs += sorted(found, key=lambda b: -b[0])
    return blobs


def round_pair_first(blobs: list, fills: list, disc_fill: float = 0.65) -> list:
    """`blobs` (largest first) with the markers' likely pair first: the two markers are discs of
    one size, so among the blobs that fill at least `disc_fill` of their enclosing circle (`fills`),
    the pair of about the same size (areas within 2x) whose smaller one is largest; the order is
    kept when fewer than two are round (a red print's blobs are seldom round, seldom two alike)."""
    discs = [i for i, f in enumerate(fills) if f >= disc_fill]
    best, best_a = None, -1.0
    for x in range(len(discs)):
        for y in range(x + 1, len(discs)):
            i, j = discs[x], discs[y]
            ai, aj = blobs[i][0], blobs[j][0]
            if max(ai, aj) <= 2.0 * min(ai, aj) and min(ai, aj) > best_a:
                best, best_a = (i, j), min(ai, aj)
    if best is None or best == (0, 1):
        return blobs
    return [blobs[best[0]], blobs[best[1]]] + [b for k, b in enumerate(blobs) if k not in best]


def _disc_in_blob(mask, cnt, x, y, w, h, min_area):
    """(area, centre, radius) of a marker disc inside a blob that is not compact because
    something thinner than the disc touches it (a red or orange cable, bare copper strands
    reaching the marker), or None: the blob's largest inscribed disc (distance transform), kept
    when it fills its circle and what touches it (the blob within 2.5 radii) is at most 0.7 × as thick."""
    one = np.zeros((h + 2, w + 2), np.uint8)
    cv2.drawContours(one, [cnt], 0, 255, -1, offset=(1 - x, 1 - y))
    one = cv2.bitwise_and(one, cv2.copyMakeBorder(mask[y:y + h, x:x + w], 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0))
    dt = cv2.distanceTransform(one, cv2.DIST_L2, 3)
    _, r, _, (cu, cv_) = cv2.minMaxLoc(dt)
    if r < 1.5:
        return None
    yy, xx = np.mgrid[0:h + 2, 0:w + 2]
    inside = ((xx - cu) ** 2 + (yy - cv_) ** 2) <= (r + 1.0) ** 2
    disc = (one > 0) & inside
    a = float(disc.sum())
    if a < min_area or a < 0.7 * np.pi * (r + 0.5) ** 2:
        return None
    d2 = (xx - cu) ** 2 + (yy - cv_) ** 2
    rest = dt[(d2 > (r + 3.0) ** 2) & (d2 <= (2.5 * r + 3.0) ** 2)]  # what touches the disc, near it
    if rest.size and float(rest.max()) > 0.7 * r:
        return None
    ys, xs = np.nonzero(disc)
    return a, (x - 1 + float(xs.mean()), y - 1 + float(ys.mean())), float(np.sqrt(a / np.pi))
