"""Never confidently wrong on a table nobody tuned for (issue #31), on frames these tests draw.

The cases that made the first-day path say "valid" on a wrong centerline, drawn in the format of
`rodservo bench photos` (red markers 30 px beyond the rod's ends along its end tangents):

- a white cable on grey paper with its own shadow beside it: tuning must take the cable (the
  lighter path), never the shadow; and a pipeline that does segment the shadow (a rod tuned
  darker than the table) is refused by the rod's colour (`perception.rod_colour_ratio`);
- an end of the chain that leaves the rod for another path near a marker: tuning measures where
  the rod's ends sit against the markers (`perception.expected_end_distance_px`) and a chain end
  off that by more than `validity.max_end_shift_px` is refused, however close to 60 px it is;
- two different paths joining the markers at tuning: refused, with the place;
- a tan rod on a blue table, a dark green one on dark paper: no single brightness channel tells
  them from the table, their colour does (the chroma channels, `segmentation.CHROMA`).

- a mid-grey cable beside a shadow as dark as itself, of the same neutral colour (`bench photos`'
  one wrong case on the development sets, ewd_plain/c1_36_cut0): neither brightness nor chroma
  tells them apart and the mask takes both, so its width is theirs together; the chain running
  between two things side by side is refused (`image_pipeline.side_by_side`), whether the two are
  of different darkness or have the table between them under the chain; and the rods that must
  not be refused by it: a rod with its soft shadow half in the mask, a glossy rod with a highlight
  along its middle, a rod shaded darker on one side.

Each asserts right (the bench's mean symmetric error <= 3 px and the right end within 12 px of the
rod's) or refused; none may be valid and wrong.
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from rodservo.bench import photos
from rodservo.controller.perception.image_pipeline import ImagePipeline, colour_ratio
from rodservo.controller.perception.segmentation import channel_image, chroma_gate
from rodservo.controller.perception.tuning import TuneError, tune
from rodservo.geometry import polyline_length

W, H = 640, 480


def bezier(p0, c, p1, n: int = 160) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)[:, None]
    p0, c, p1 = (np.asarray(x, float) for x in (p0, c, p1))
    return (1 - t) ** 2 * p0 + 2 * (1 - t) * t * c + t ** 2 * p1


ROD = bezier((170, 300), (320, 150), (470, 300))


def draw(img: np.ndarray, pts: np.ndarray, colour, width: int = 8) -> None:
    p = np.round(np.asarray(pts) * 16).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(img, [p], False, tuple(float(c) for c in colour), width, cv2.LINE_AA, 4)


def finish(img: np.ndarray, rod: np.ndarray, seed: int, noise: float = 2.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = np.clip(img + rng.normal(0, noise, img.shape).astype(np.float32) + 0.5, 0, 255).astype(np.uint8)
    out = photos.paint_markers(out, photos.marker_positions(rod))
    ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, 85])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)


def right_end(rod: np.ndarray) -> np.ndarray:
    return rod[0] if rod[0, 0] > rod[-1, 0] else rod[-1]


def never_wrong(res, rod, what: str) -> bool:
    """True when right; False when refused; fails the test when valid and wrong."""
    if not res.valid:
        assert res.reason, what
        return False
    e = photos.symmetric_error(res.points, rod)
    end = float(np.hypot(*(res.points[0] - right_end(rod))))
    assert e <= 3.0 and end < 12.0, f"{what}: valid but {e:.1f} px off on average, right end {end:.0f} px off"
    return True


def white_with_shadow(seed: int = 0, shadow: float = 0.55, offset=(3.0, 7.0)):
    """A white cable (8 px) on grey paper, its shadow beside it (offset, blurred, `shadow`x the light)."""
    img = np.ones((H, W, 3), np.float32) * np.array([150, 152, 150], np.float32)
    layer = np.zeros((H, W), np.float32)
    draw(layer, ROD + np.asarray(offset), (1.0,), 9)
    layer = cv2.GaussianBlur(layer, (0, 0), 2.0)
    img *= (1.0 - (1.0 - shadow) * layer)[..., None]
    draw(img, ROD, (232, 234, 235), 8)
    return finish(img, ROD, seed), finish(img, ROD, seed + 1)


def test_a_white_cable_beside_its_own_shadow_is_the_cable_never_the_shadow():
    f1, f2 = white_with_shadow()
    try:
        tr = tune(f1)
    except TuneError as exc:  # refused: safe, and it says why
        assert "rod" in str(exc)
        return
    assert tr.settings["rod_contrast"] > 1.0, tr.settings  # the lighter path: the cable
    pipe = ImagePipeline(tr.config, W, H)
    for what, res in (("tune", tr.result), ("cold", pipe.extract(f1)), ("warm", pipe.extract(f2))):
        assert never_wrong(res, ROD, what), f"{what}: {res.reason}"


@pytest.mark.parametrize("seed", range(3))
def test_a_centerline_on_the_shadow_beside_the_rod_is_refused_by_the_rods_colour(seed):
    """A pipeline that segments the shadow (the rod taken darker than the table, as tuning once
    chose here): the chain lies on the shadow, 7 px beside the cable; with the cable's colour
    against the table (measured at tuning) it is refused; without it, it was valid and wrong."""
    f1, _ = white_with_shadow(seed)
    hw = 4.0
    ratio = colour_ratio(f1, ROD[::3], hw)
    assert ratio is not None and float(ratio.min()) > 1.2  # the cable: lighter than the paper beside it
    shadow_cfg = dataclasses.replace(tune(f1).config, rod_contrast=0.6, rod_threshold_ratio=None, rod_chroma_box=None,
                                     expected_width_px=None, expected_end_distance_px=None)
    without = ImagePipeline(dataclasses.replace(shadow_cfg, rod_colour_ratio=None), W, H).extract(f1)
    with_colour = ImagePipeline(dataclasses.replace(shadow_cfg, rod_colour_ratio=[float(x) for x in ratio]),
                                W, H).extract(f1)
    assert not with_colour.valid or never_wrong(with_colour, ROD, "shadow config")
    if without.valid and photos.symmetric_error(without.points, ROD) > 3.0:  # (the case the check exists for)
        assert not with_colour.valid and "colour" in with_colour.reason, with_colour.reason


def grey_with_shadow(seed: int = 0, shadow: float = 0.3, offset=(0.0, 9.0)):
    """A mid-grey cable (10 px, 85 grey levels) on light grey paper (160), its shadow 10 px wide
    beside it, `offset` px off, at `shadow`x the light: the shadow is about as dark as the cable
    and has its (neutral) colour, so neither brightness nor chroma tells them apart. The case of
    `ewd_plain/c1_36_cut0` (`rodservo bench photos`, issue #31): the mask is the cable and its
    shadow together, and the chain runs along their middle, 4-6 px off the cable's."""
    img = np.ones((H, W, 3), np.float32) * np.array([160, 162, 166], np.float32)
    layer = np.zeros((H, W), np.float32)
    draw(layer, ROD + np.asarray(offset), (1.0,), 10)
    layer = cv2.GaussianBlur(layer, (0, 0), 1.5)
    img *= (1.0 - (1.0 - shadow) * layer)[..., None]
    draw(img, ROD, (85, 84, 86), 10)
    return finish(img, ROD, seed), finish(img, ROD, seed + 1)


def test_a_grey_cable_merged_with_its_equally_dark_shadow_is_refused_or_right():
    f1, f2 = grey_with_shadow()
    try:
        tr = tune(f1)
    except TuneError as exc:
        assert "side by side" in str(exc) or "rod" in str(exc), str(exc)
        return
    pipe = ImagePipeline(tr.config, W, H)
    for what, res in (("tune", tr.result), ("cold", pipe.extract(f1)), ("warm", pipe.extract(f2))):
        never_wrong(res, ROD, what)


def test_the_grey_cable_and_its_shadow_are_refused_as_two_things_side_by_side(monkeypatch):
    """Without the check (as before it existed) tuning proposes the cable and its shadow together
    and the pipeline says valid, 4 px off: the case the check exists for; with the check the same
    proposal is refused on the same frame, and says why."""
    f1, _ = grey_with_shadow()
    with monkeypatch.context() as m:
        m.setattr(ImagePipeline, "_check_bands", lambda self, mask, roi, fit, conf, warm=False: (True, "", conf))
        cfg = tune(f1).config
        res = ImagePipeline(cfg, W, H).extract(f1)
    assert res.valid and photos.symmetric_error(res.points, ROD) > 3.0, res.reason
    res = ImagePipeline(cfg, W, H).extract(f1)
    assert not res.valid and "side by side" in res.reason, res.reason


def grey_apart_from_shadow(seed: int = 0, gap: float = 4.0):
    """The cable of `grey_with_shadow` with its shadow `gap` px below it, the table between them:
    the mask's closing joins the two over most of the rod and the chain runs on the table between
    them (the other half of ewd_plain/c1_36_cut0)."""
    img = np.ones((H, W, 3), np.float32) * np.array([160, 162, 166], np.float32)
    layer = np.zeros((H, W), np.float32)
    draw(layer, ROD + np.array([0.0, 10.0 + gap]), (1.0,), 10)
    layer = cv2.GaussianBlur(layer, (0, 0), 1.0)
    img *= (1.0 - 0.75 * layer)[..., None]
    draw(img, ROD, (85, 84, 86), 10)
    return finish(img, ROD, seed), finish(img, ROD, seed + 1)


@pytest.mark.parametrize("gap", [2.5, 4.0])
def test_a_cable_and_its_shadow_with_the_table_between_them_are_refused_or_right(gap):
    f1, f2 = grey_apart_from_shadow(gap=gap)
    try:
        tr = tune(f1)
    except TuneError as exc:
        assert "rod" in str(exc), str(exc)
        return
    pipe = ImagePipeline(tr.config, W, H)
    for what, res in (("tune", tr.result), ("cold", pipe.extract(f1)), ("warm", pipe.extract(f2))):
        never_wrong(res, ROD, what)


def dark_rod(seed: int = 0, kind: str = "plain"):
    """A dark rod (10 px) on grey paper, right as it is: 'plain'; 'soft_shadow': its soft, lighter
    shadow beside it (0.7x the light), partly in the mask; 'highlight': a glossy rod with a light stripe along its
    middle; 'shaded': lit from one side, its far half darker (a rod's own shading, one band)."""
    img = np.ones((H, W, 3), np.float32) * np.array([168, 170, 172], np.float32)
    if kind == "soft_shadow":
        layer = np.zeros((H, W), np.float32)
        draw(layer, ROD + np.array([0.0, 7.0]), (1.0,), 12)
        layer = cv2.GaussianBlur(layer, (0, 0), 3.0)
        img *= (1.0 - 0.3 * layer)[..., None]
    draw(img, ROD, (45, 45, 48), 10)
    if kind == "highlight":
        draw(img, ROD, (150, 150, 152), 2)
    if kind == "shaded":
        draw(img, ROD + np.array([0.0, 2.5]), (22, 22, 24), 5)
    return finish(img, ROD, seed), finish(img, ROD, seed + 1)


@pytest.mark.parametrize("kind", ["plain", "soft_shadow", "highlight", "shaded"])
def test_a_rod_that_is_one_thing_is_not_refused_as_two_side_by_side(kind):
    f1, f2 = dark_rod(kind=kind)
    tr = tune(f1)
    pipe = ImagePipeline(tr.config, W, H)
    for what, res in (("tune", tr.result), ("cold", pipe.extract(f1)), ("warm", pipe.extract(f2))):
        assert never_wrong(res, ROD, what), f"{kind} {what}: {res.reason}"


def test_side_by_side_tells_two_bands_from_one_rod_on_profiles():
    """`side_by_side` on drawn cross-sections (log ratio to the table, 0.5 px apart): one rod of
    constant darkness, a rod with a highlight, a rod shaded smoothly across: 0; a rod beside a band
    of another darkness, each 8 px: the side of the darker one; two bands with the table between them
    under the chain: 2."""
    from rodservo.controller.perception.image_pipeline import side_by_side

    t = np.arange(-20.0, 20.01, 0.5)

    def rows(*profiles):
        p = np.array(profiles, float)
        return p, (p < -0.2).astype(float)

    flat = np.where(np.abs(t) <= 5, -1.2, 0.0)
    highlight = np.where(np.abs(t) <= 1, -0.1, flat)
    ramp = np.where(np.abs(t) <= 5, -0.6 - 0.08 * t, 0.0)
    step = np.where((t >= -8) & (t < 0), -0.6, np.where((t >= 0) & (t <= 8), -1.2, 0.0))
    apart = np.where((np.abs(t) >= 2) & (np.abs(t) <= 8), -1.3, np.where(np.abs(t) < 2, -0.05, 0.0))
    p, m = rows(flat, highlight, ramp, step, apart)
    m[4, np.abs(t) < 2] = 1.0  # (the mask closed over the gap)
    assert side_by_side(t, p, m).tolist() == [0, 0, 0, 1, 2]


def leaving_end(cover_px: float = 60.0, angle_deg: float = 25.0, seed: int = 0):
    """(clean frame, frame with the rod's last `cover_px` near the right marker covered by a paper
    scrap and a dark cable leaving the rod there at `angle_deg`, ending inside the old 60 px reach
    of the marker but 15+ px off the rod's own end distance, rod, the other cable's end)."""
    rod = ROD
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(rod, axis=0), axis=1))])
    right_first = rod[0, 0] > rod[-1, 0]
    arc = s if right_first else s[-1] - s  # arc length from the right end
    k = int(np.argmin(np.abs(arc - cover_px)))
    c = rod[k]
    t = rod[k - 1] - rod[k + 1] if right_first else rod[k + 1] - rod[k - 1]
    t = t / np.hypot(*t)  # the rod's direction towards its right end at the cover
    a = np.radians(angle_deg)
    d = np.array([t[0] * np.cos(a) + t[1] * np.sin(a), -t[0] * np.sin(a) + t[1] * np.cos(a)])
    other = np.array([c + d * x for x in np.linspace(0.0, 0.75 * cover_px, 30)])
    base = np.ones((H, W, 3), np.float32) * np.array([228, 230, 232], np.float32)
    clean = base.copy()
    draw(clean, rod, (40, 40, 40), 8)
    img = base.copy()
    draw(img, rod, (40, 40, 40), 8)
    cover = rod[arc <= cover_px - 4.0]
    draw(img, cover, (228, 230, 232), 14)  # the scrap: the table's colour over the rod's end
    draw(img, other, (42, 42, 42), 8)
    return finish(clean, rod, seed), finish(img, rod, seed + 1), rod, other[-1]


def test_a_chain_end_that_leaves_the_rod_for_another_path_is_refused():
    clean, leaving, rod, e = leaving_end()
    marker = photos.marker_positions(rod)[0 if rod[0, 0] > rod[-1, 0] else 1]
    d_other = float(np.hypot(*(e - marker)))
    assert d_other < 60.0 and d_other > photos.MARKER_OFFSET + 15.0  # inside the old reach, off the rod's own
    tr = tune(clean)
    d0 = tr.settings["expected_end_distance_px"]
    assert abs(d0[0] - photos.MARKER_OFFSET) < 8.0 and abs(d0[1] - photos.MARKER_OFFSET) < 8.0, d0
    for what, pipe in (("cold", ImagePipeline(tr.config, W, H)), ("warm", None)):
        if pipe is None:  # warm: the pipeline that saw the clean frame first
            pipe = ImagePipeline(tr.config, W, H)
            assert pipe.extract(clean).valid
        res = pipe.extract(leaving)
        never_wrong(res, rod, what)
    # without the tuned end distances the same frame was the case of the issue: a cold start
    # with the rod's length and width only (as before) ends the chain on the other cable
    old = dataclasses.replace(tr.config, expected_end_distance_px=None, rod_colour_ratio=None)
    res = ImagePipeline(old, W, H).extract(leaving)
    if res.valid:
        end = float(np.hypot(*(res.points[0] - right_end(rod))))
        assert end > 12.0  # (the chain left the rod: what the tuned end distances refuse)


def test_tuning_refuses_a_chain_whose_ends_sit_unlike_each_other():
    """Tuned on the frame with the leaving cable itself: the chain's right end on the other cable
    sits 15+ px farther from its marker than the left end from its own: refused, or right."""
    _, leaving, rod, _ = leaving_end()
    try:
        tr = tune(leaving)
    except TuneError as exc:
        assert "marker" in str(exc) or "rod" in str(exc)
        return
    never_wrong(tr.result, rod, "tune")


def test_two_paths_joining_the_markers_are_refused_at_tuning_with_the_place():
    """Two dark cables side by side from marker to marker, 14 px apart (neither touching the
    other): which is the rod? Refused (or right, never the other one)."""
    img = np.ones((H, W, 3), np.float32) * np.array([228, 230, 232], np.float32)
    draw(img, ROD, (40, 40, 40), 7)
    twin = ROD.copy()
    twin[20:-20, 1] -= 14.0 * np.sin(np.linspace(0, np.pi, len(ROD) - 40))
    draw(img, twin, (45, 45, 45), 7)
    frame = finish(img, ROD, 5)
    try:
        tr = tune(frame)
    except TuneError as exc:
        assert "at (" in str(exc) or "rod" in str(exc), str(exc)
        return
    never_wrong(tr.result, ROD, "tune")
    never_wrong(ImagePipeline(tr.config, W, H).extract(frame), ROD, "cold")


@pytest.mark.parametrize("rod_bgr, table_bgr", [((110, 160, 195), (185, 150, 120)),  # tan on light blue
                                                 ((40, 75, 35), (45, 48, 52))])       # dark green on dark paper
def test_a_rod_told_apart_by_its_colour_only(rod_bgr, table_bgr):
    rng = np.random.default_rng(3)
    img = np.ones((H, W, 3), np.float32) * np.asarray(table_bgr, np.float32)
    tex = cv2.GaussianBlur(rng.standard_normal((H, W)).astype(np.float32), (0, 0), 3.0)
    img *= (1.0 + 0.06 * tex / max(float(tex.std()), 1e-6))[..., None]  # a textured table
    draw(img, ROD, rod_bgr, 8)
    f1, f2 = finish(img, ROD, 1), finish(img, ROD, 2)
    tr = tune(f1)
    pipe = ImagePipeline(tr.config, W, H)
    for what, res in (("cold", pipe.extract(f1)), ("warm", pipe.extract(f2))):
        assert never_wrong(res, ROD, what), f"{what}: {res.reason}"
    assert abs(tr.settings["expected_length_px"] / polyline_length(ROD) - 1.0) < 0.1


def test_chroma_channels_do_not_see_a_shadow_and_the_gate_keeps_the_rods_colour():
    img = np.ones((60, 80, 3), np.uint8) * np.array([120, 150, 200], np.uint8)  # a warm table
    img[:, 40:] = (img[:, 40:] * 0.4).astype(np.uint8)  # its right half in a shadow
    br = channel_image(img, "blue/red")
    assert abs(int(br[:, :40].mean()) - int(br[:, 41:].mean())) <= 3  # the same chroma in the shadow
    img[20:30, 10:70] = (200, 120, 40)  # a blue rod across both halves
    gate = chroma_gate(img, [3.0, 6.0, 2.0, 4.0])  # blue over red 3-6, green over red 2-4: the rod's
    assert gate[20:30, 10:70].all() and not gate[:15].any() and not gate[35:].any()


def test_proposed_settings_never_do_worse_than_the_ones_they_replace():
    """Issue #30: on the simulated webcam's frames the proposal of the tuning frame is checked on
    the others against the current settings; it does as well as them there (no confidence it
    loses), frame by frame in turn as the loop sees them."""
    from rodservo.config import load_config
    from rodservo.controller.perception.tuning import _sequence_score
    from rodservo.session import sim_rig

    cfg = load_config(None)
    cfg.perception.source = "image"
    cfg.camera.sim.preset = "webcam"
    clock, rig, _ = sim_rig(cfg)
    rig.robot.connect()
    rig.camera.connect()
    frames = []
    try:
        for k in range(90):
            clock.advance(1 / 30)
            rig.robot.read()
            rig.robot.send(np.array([0.01, -0.01, 0.05, -0.008, 0.01, -0.06]) * np.sin(k / 12))
            f = rig.camera.read_latest()
            if f is not None and k % 9 == 0:
                frames.append(f.image)
    finally:
        rig.camera.disconnect()
        rig.robot.disconnect()
    base = cfg.perception
    tr = tune(frames[0], base, frames=frames[1:4])
    old = _sequence_score(base, frames, W, H)
    new = _sequence_score(tr.config, frames, W, H)
    assert new[0] >= old[0] and new[1] >= old[1] - 0.01 and new[2] >= old[2] - 0.02, (old, new, tr.settings)


def test_the_warm_frames_gate_is_the_gate_at_the_masks_pixels():
    """`gate_by_chroma` (the pipeline's: the mask's pixels only) gives the pixels of
    mask & `chroma_gate` (the whole image's, what tuning learns with), on random pixels."""
    from rodservo.controller.perception.segmentation import gate_by_chroma

    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    mask = (rng.random((120, 160)) < 0.3).astype(np.uint8) * 255
    for box in ([0.5, 1.5, 0.6, 1.4], [2.0, 6.0, 0.1, 0.9], [0.02, 0.3, 1.5, 9.0]):
        want = cv2.bitwise_and(mask, chroma_gate(img, box))
        assert np.array_equal(gate_by_chroma(mask.copy(), img, box), want), box
