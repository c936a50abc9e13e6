"""The first day on a real table, on frames these tests make themselves (no photographs in the
repository): wood grain, paper and its edges, a table edge with the floor beyond it, other
cables crossing or touching the rod, end sleeves, a rod lighter than the table, unrelated dark
pieces. Each frame is made in the format of `rodservo bench photos` (the rod's centerline as a
polyline, two red marker discs of radius 9 px 30 px beyond its ends along the end tangents) and
goes the first-day path: `tune`, a cold extraction with the proposed settings, a warm one on the
next frame. Each test asserts the centerline against the truth (mean symmetric distance ≤ 3 px,
as the bench scores it), or a refusal where the frame is ambiguous; none may be confidently
wrong."""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from rodservo.bench import photos
from rodservo.config.perception_schema import PerceptionConfig
from rodservo.controller.perception.image_pipeline import ImagePipeline
from rodservo.controller.perception.tuning import TuneError, tune
from rodservo.geometry import resample_polyline

W, H = 640, 480


# --------------------------------------------------------------------------------------------
# scenes


def bezier(p0, c, p1, n: int = 120) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)[:, None]
    p0, c, p1 = (np.asarray(x, float) for x in (p0, c, p1))
    return (1 - t) ** 2 * p0 + 2 * (1 - t) * t * c + t ** 2 * p1


def wood(rng, base=(95, 150, 200)) -> np.ndarray:
    """Light wood: grain lines that wander, bands of tone, a few dark knots."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    warp = 7 * np.sin(xx / 61 + rng.uniform(0, 6)) + 3 * np.sin(xx / 17 + rng.uniform(0, 6))
    grain = 0.5 + 0.5 * np.sin((yy + warp) / rng.uniform(2.5, 3.5))
    bands = 0.5 + 0.5 * np.sin((yy + 2 * warp) / 37.0)
    shade = 1.0 - 0.10 * grain ** 3 - 0.08 * bands
    img = np.asarray(base, np.float32)[None, None, :] * shade[..., None]
    for _ in range(3):  # knots
        c = (int(rng.uniform(40, W - 40)), int(rng.uniform(40, H - 40)))
        knot = np.zeros((H, W), np.float32)
        cv2.ellipse(knot, c, (int(rng.uniform(5, 10)), int(rng.uniform(3, 6))), rng.uniform(0, 180), 0, 360, 1.0, -1)
        knot = cv2.GaussianBlur(knot, (0, 0), 2.0)
        img *= (1.0 - 0.45 * knot)[..., None]
    return img


def flat(colour) -> np.ndarray:
    return np.ones((H, W, 3), np.float32) * np.asarray(colour, np.float32)


def draw_cable(img: np.ndarray, pts: np.ndarray, colour, width: int = 8) -> None:
    p = np.round(np.asarray(pts) * 16).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(img, [p], False, tuple(float(c) for c in colour), width, cv2.LINE_AA, 4)


def finish(img: np.ndarray, rod: np.ndarray, rng, noise: float = 2.0) -> np.ndarray:
    """The red markers beside the rod's ends, camera noise and a webcam's JPEG."""
    out = np.clip(img + rng.normal(0, noise, img.shape).astype(np.float32) + 0.5, 0, 255).astype(np.uint8)
    out = photos.paint_markers(out, photos.marker_positions(rod))
    ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, 85])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)


ROD = bezier((170, 300), (320, 150), (470, 300))  # ~ 360 px, ends 300 px apart


def scene(kind: str, seed: int = 0):
    """(background float image with everything but the markers, rod polyline, rod colour)."""
    rng = np.random.default_rng(seed)
    rod, colour = ROD.copy(), (40, 40, 40)
    if kind == "wood_grain":
        img = wood(rng)
    elif kind == "dark_pieces":  # paper with unrelated dark things in the ROI, none touching the rod
        img = flat((235, 238, 240))
        cv2.rectangle(img, (250, 250), (300, 262), (50, 50, 50), -1)  # a tool
        cv2.circle(img, (330, 300), 14, (45, 45, 45), -1)  # a nut
        cv2.ellipse(img, (420, 150), (30, 6), 30, 0, 360, (60, 60, 60), -1)  # tape
        draw_cable(img, bezier((200, 380), (300, 420), (420, 400)), (35, 35, 35), 7)  # a loose cable
        cv2.circle(img, (560, 120), 12, (40, 40, 40), -1)
    elif kind == "crossing":  # a second cable of the same colour across the rod
        img = flat((230, 232, 235))
        draw_cable(img, bezier((250, 120), (300, 250), (380, 330)), (50, 50, 50), 8)
    elif kind == "touching":  # a second cable alongside the rod, touching it, then leaving it (a shallow Y)
        img = flat((230, 232, 235))
        other = ROD[40:] + np.array([0.0, 8.0])
        other = np.concatenate([other[:30], other[30:] + np.linspace(0, 1, len(other) - 30)[:, None] * [0.0, 70.0]])
        draw_cable(img, other, (45, 45, 45), 8)
    elif kind == "table_edge":  # the table ends below the rod: the floor, darker than the rod's table
        img = wood(rng)
        img[int(ROD[:, 1].max()) + 4:, :] = (45, 50, 55)
    elif kind == "sleeves":  # a metal end sleeve and bare copper strands beyond each end
        img = wood(rng)
        for end in (0, -1):
            t = photos.end_tangent(rod, end)
            e = rod[end]
            draw_cable(img, np.array([e, e + 14 * t]), (175, 178, 180), 10)  # sleeve
            draw_cable(img, np.array([e + 14 * t, e + 24 * t]), (60, 120, 200), 3)  # copper
    elif kind == "light_rod":  # a white rod on a dark mat
        img = flat((55, 58, 60))
        colour = (225, 228, 230)
    elif kind == "paper_edge":  # the rod lies across the edge of a sheet of paper on wood
        img = wood(rng)
        cv2.fillConvexPoly(img, np.array([[0, 0], [330, 0], [300, 480], [0, 480]], np.int32), (238, 240, 242))
        cv2.line(img, (200, 0), (180, 480), (205, 208, 210), 1)  # a fold in the paper
    else:
        raise ValueError(kind)
    draw_cable(img, rod, colour, 8)
    return img, rod, colour


def frames(kind: str, seed: int = 0):
    img, rod, colour = scene(kind, seed)
    rng = np.random.default_rng(seed + 100)
    return finish(img, rod, rng), finish(img, rod, rng), rod


def first_day(kind: str, seed: int = 0):
    """tune on the first frame, cold extraction on it, warm on the next: (tune result, cold, warm, rod)."""
    f1, f2, rod = frames(kind, seed)
    tr = tune(f1)
    pipe = ImagePipeline(tr.config, W, H)
    cold = pipe.extract(f1)
    warm = pipe.extract(f2)
    return tr, cold, warm, rod


def assert_right(res, rod, what=""):
    assert res.valid, f"{what}: {res.reason}"
    e = photos.symmetric_error(res.points, rod)
    assert e <= 3.0, f"{what}: mean symmetric error {e:.2f} px"
    # first point at the right marker's end (the rod's first point is the right end here)
    right = rod[np.argmax(rod[[0, -1], 0]) * (len(rod) - 1)]
    assert np.hypot(*(res.points[0] - right)) < 12.0, f"{what}: chain reversed or cut short"


# --------------------------------------------------------------------------------------------
# the cases


@pytest.mark.parametrize("kind", ["wood_grain", "dark_pieces", "crossing", "table_edge", "sleeves", "light_rod",
                                  "paper_edge"])
def test_first_day_gives_the_true_centerline(kind):
    tr, cold, warm, rod = first_day(kind)
    assert_right(tr.result, rod, f"{kind} tune")
    assert_right(cold, rod, f"{kind} cold")
    assert_right(warm, rod, f"{kind} warm")
    # the proposed sizes are the rod's (the config keeps them for later cold starts)
    true_len = photos.polyline_length(rod)
    assert abs(tr.settings["expected_length_px"] / true_len - 1.0) < 0.1
    assert 5.0 <= tr.settings["expected_width_px"] <= 11.0
    assert tr.config.expected_length_px == tr.settings["expected_length_px"]


def test_unrelated_dark_pieces_are_counted_and_shown_not_refused():
    tr, cold, warm, rod = first_day("dark_pieces")
    assert cold.valid and warm.valid
    assert cold.clutter_pieces >= 3 and cold.clutter is not None
    assert tr.seen["clutter_pieces"] >= 3
    # the clutter is drawn (orange) in the annotated image, off the rod
    drawn = ImagePipeline.draw(frames("dark_pieces")[0], cold)
    u0, v0, _, _ = cold.roi
    ys, xs = np.nonzero(cold.clutter)
    px = drawn[ys[0] + v0, xs[0] + u0].astype(int)
    assert px[2] > px[0] + 40  # red channel well above blue: the orange tint


def test_a_second_cable_crossing_the_rod_is_followed_through():
    tr, cold, warm, rod = first_day("crossing")
    assert_right(cold, rod, "cold")
    assert any(np.hypot(u - 300, v - 190) < 40 for u, v, _, _ in cold.junctions), cold.junctions


def test_a_cable_touching_the_rod_alongside_is_refused_with_the_place():
    f1, f2, rod = frames("touching")
    try:
        tr = tune(f1)
    except TuneError as exc:  # refused at the first frame: safe, and it says where
        assert "at (" in str(exc) or "no candidate" in str(exc), str(exc)
        return
    for res in (tr.result, ImagePipeline(tr.config, W, H).extract(f1)):
        if res.valid:  # never confidently wrong
            assert photos.symmetric_error(res.points, rod) <= 3.0
        else:
            assert "at (" in res.reason, res.reason


def test_a_rod_lighter_than_the_table_is_proposed_as_lighter():
    tr, cold, warm, rod = first_day("light_rod")
    assert tr.settings["rod_contrast"] > 1.5
    assert tr.seen["rod_colour"] == "white" and tr.seen["table_colour"] in ("black", "grey")


def test_tuning_reports_the_rod_and_table_colours_and_contrast():
    tr, cold, warm, rod = first_day("wood_grain")
    s = tr.seen
    assert s["rod_colour"] in ("black", "grey") and s["rod_contrast"] < 0.6
    assert s["table_colour"] in ("orange", "yellow", "brown")
    assert s["separation"] > 8.0


def test_clutter_is_not_ignored_before_the_rod_length_is_known():
    """A mask in pieces with no known rod length (a config without expected_length_px, no
    frame learned from): refused as before, since the path could lead to a red object that is not
    a marker; once tune has proposed the length, the same frame gives the rod."""
    f1, _, rod = frames("dark_pieces")
    tr = tune(f1)
    cfg = dataclasses.replace(tr.config, expected_length_px=None, expected_width_px=None)
    res = ImagePipeline(cfg, W, H).extract(f1)
    assert not res.valid and "pieces" in res.reason, res.reason
    assert_right(ImagePipeline(tr.config, W, H).extract(f1), rod, "with the length")


def test_a_red_decoy_bigger_than_the_markers_is_never_taken_for_one_confidently():
    """A large red disc elsewhere: the two largest compact red blobs include it, the path from
    it is not the rod; with the rod's length known the result is refused or right, never wrong."""
    f1, f2, rod = frames("dark_pieces")
    tr = tune(f1)
    img, _, _ = scene("dark_pieces")
    cv2.circle(img, (330, 230), 13, (30, 30, 215), -1)
    decoy = finish(img, rod, np.random.default_rng(7))
    for res in (ImagePipeline(tr.config, W, H).extract(decoy),):
        if res.valid:
            assert photos.symmetric_error(res.points, rod) <= 3.0
        else:
            assert res.reason


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("kind", ["wood_grain", "dark_pieces", "crossing", "touching", "table_edge"])
def test_never_confidently_wrong_on_random_clutter(kind, seed):
    """The same scenes with random extra cables and dark pieces thrown on the table: every
    valid centerline is the rod's."""
    img, rod, colour = scene(kind, seed)
    rng = np.random.default_rng(seed + 1000)
    for _ in range(3):
        a = rng.uniform([0, 0], [W, H])
        b = a + rng.uniform(-250, 250, 2)
        draw_cable(img, bezier(a, 0.5 * (a + b) + rng.uniform(-80, 80, 2), b), tuple(rng.uniform(20, 120, 3)),
                   int(rng.integers(5, 10)))
    for _ in range(3):
        cv2.circle(img, tuple(int(x) for x in rng.uniform([0, 0], [W, H])), int(rng.integers(4, 15)),
                   tuple(float(x) for x in rng.uniform(20, 90, 3)), -1)
    draw_cable(img, rod, colour, 8)  # the rod on top
    f1 = finish(img, rod, rng)
    try:
        tr = tune(f1)
    except TuneError:
        return  # refused at the first frame: safe
    pipe = ImagePipeline(tr.config, W, H)
    for res in (tr.result, pipe.extract(f1), pipe.extract(f1)):
        if res.valid:
            e = photos.symmetric_error(res.points, rod)
            assert e <= 3.0, f"valid but {e:.1f} px off: {kind} seed {seed}"


def test_the_bench_scores_a_labelled_folder(tmp_path):
    """`rodservo bench photos` on a folder in the dataset's format (NAME.jpg, NAME.txt,
    NAME_mask_K.png) that this test writes: right for the clean scene, the figures printed."""
    import subprocess
    import sys

    img, rod, colour = scene("wood_grain")
    raw = np.clip(img + 0.5, 0, 255).astype(np.uint8)  # no markers: the bench paints them
    cv2.imwrite(str(tmp_path / "00000.jpg"), raw, [cv2.IMWRITE_JPEG_QUALITY, 92])
    r = np.round(rod).astype(int)
    (tmp_path / "00000.txt").write_text(f"{len(r)} " + " ".join(f"{x} {y}" for x, y in r) + "\n")
    m = np.zeros((H, W), np.uint8)
    draw_cable(m, rod, (255, 255, 255), 8)
    cv2.imwrite(str(tmp_path / "00000_mask_0.png"), m)
    out = subprocess.run([sys.executable, "-m", "rodservo.cli", "bench", "photos", str(tmp_path)],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "clean    :   1 cables  right   1" in out.stdout, out.stdout
    assert "wrong   0" in out.stdout


def test_the_bench_refuses_a_bad_label_line_in_one_line(tmp_path):
    import subprocess
    import sys

    cv2.imwrite(str(tmp_path / "a.jpg"), np.zeros((48, 64, 3), np.uint8))
    (tmp_path / "a.txt").write_text("3 1 2 3\n")
    out = subprocess.run([sys.executable, "-m", "rodservo.cli", "bench", "photos", str(tmp_path)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert out.stderr.count("\n") == 1 and "a.txt:1" in out.stderr and "Traceback" not in out.stderr
    out = subprocess.run([sys.executable, "-m", "rodservo.cli", "bench", "photos", str(tmp_path / "nope")],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "not a folder" in out.stderr
    out = subprocess.run([sys.executable, "-m", "rodservo.cli", "bench", "photos", str(tmp_path), "--limit", "-1"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "--limit" in out.stderr and "Traceback" not in out.stderr


def test_symmetric_error_of_the_bench():
    p = resample_polyline(np.array([[0.0, 0.0], [100.0, 0.0]]), 50)
    assert photos.symmetric_error(p, p) < 1e-6
    assert photos.symmetric_error(p + [0.0, 2.0], p) == pytest.approx(2.0, abs=0.05)
    # a chain cut to half the rod: the label's far half counts (mean (0 + ~13) / 2): wrong
    assert 6.0 < photos.symmetric_error(p[:25], p) < 7.5


def test_the_default_config_still_has_no_rod_length():
    assert PerceptionConfig().expected_length_px is None


def test_a_marker_touched_by_a_red_cable_or_copper_strands_is_still_found():
    """A red cable or bare copper reaching a marker makes its red blob non-compact; the marker is
    the disc inside it (the thinner thing touching it is not), found at its centre, also in the
    window around the previous marker on the next frame."""
    img = flat((235, 238, 240))
    draw_cable(img, ROD, (40, 40, 40), 8)
    mk = photos.marker_positions(ROD)
    draw_cable(img, np.array([mk[0] + [4, 0], mk[0] + [120, -60]]), (40, 40, 200), 7)  # a red cable
    draw_cable(img, np.array([mk[1], mk[1] + [8, 22]]), (60, 120, 200), 3)  # copper strands
    frame = finish(img, ROD, np.random.default_rng(3))
    tr = tune(frame)
    pipe = ImagePipeline(tr.config, W, H)
    for _ in range(2):  # the whole image, then the windows around the previous markers
        found = pipe.find_markers(frame)
        assert len(found) == 2
        d = np.linalg.norm(found[:, None, :] - mk[None, :, :], axis=2).min(axis=1)
        assert d.max() < 1.5, found
        pipe._prev_markers = found
    assert_right(pipe.extract(frame), ROD, "with the touched markers")
