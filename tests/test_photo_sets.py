"""The labelled sets of `rodservo bench photos` made from other datasets' layouts
(`rodservo.bench.photo_sets`), and the held-apart evaluation of the bench, on masks and frames
these tests draw (no photographs in the repository)."""
from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np

from rodservo.bench import photo_sets as ps
from rodservo.bench import photos
from rodservo.geometry import polyline_length


def bezier(p0, c, p1, n: int = 200) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)[:, None]
    p0, c, p1 = (np.asarray(x, float) for x in (p0, c, p1))
    return (1 - t) ** 2 * p0 + 2 * (1 - t) * t * c + t ** 2 * p1


def stroke(shape, pts, width) -> np.ndarray:
    m = np.zeros(shape, np.uint8)
    cv2.polylines(m, [np.round(np.asarray(pts) * 16).astype(np.int32).reshape(-1, 1, 2)], False, 255, width,
                  cv2.LINE_AA, 4)
    return m > 127


def test_a_rod_through_its_own_loop_is_traced_from_end_to_end():
    from rodservo.controller.perception.centerline import chain_self_intersects

    th = np.linspace(0.1 * np.pi, 2.9 * np.pi, 800)  # a prolate cycloid: the rod crosses itself once
    loop = np.stack([70 * th - 120 * np.sin(th), 240 - 0.8 * (70 - 120 * np.cos(th))], axis=1)
    loop[:, 0] = (loop[:, 0] - loop[:, 0].min()) * 0.85 + 50
    assert chain_self_intersects(loop[::5])
    m = stroke((480, 640), loop, 10)
    p = ps.trace_centerline(m, 10.0)
    assert p is not None
    assert abs(polyline_length(p) / polyline_length(loop) - 1.0) < 0.05
    assert photos.symmetric_error(p, loop) < 1.5


def test_a_rod_under_another_is_bridged_across_the_crossing():
    """Instance labels give a crossing's pixels to the rod on top: the rod under it is in two
    pieces, the gap continuing its direction; the trace goes straight across."""
    under = bezier((60, 300), (320, 120), (580, 300))
    top = bezier((330, 40), (300, 250), (340, 460))
    m_under = stroke((480, 640), under, 9) & ~stroke((480, 640), top, 14)
    p = ps.trace_centerline(m_under, 9.0)
    assert p is not None and photos.symmetric_error(p, under) < 1.5
    assert abs(polyline_length(p) / polyline_length(under) - 1.0) < 0.05


def test_a_cut_case_keeps_the_stretch_and_paints_out_the_rest():
    img = np.full((480, 640, 3), (200, 205, 210), np.uint8)
    rod = bezier((-80, 400), (320, -60), (720, 400))  # ends outside the frame
    m = stroke((480, 640), rod, 9)
    img[m] = (40, 40, 40)
    inside = rod[(rod[:, 0] >= 0) & (rod[:, 0] < 640) & (rod[:, 1] >= 0) & (rod[:, 1] < 480)]
    ij = ps.cut_stretch(inside, (640, 480))
    assert ij is not None
    painted, stretch, smask = ps.cut_case(img, inside, m, ij, 9.0)
    assert photos.usable(stretch, (640, 480))[0]
    gone = m & ~(cv2.dilate(smask.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0)
    assert gone.any() and float(painted[gone].mean()) > 150  # the rest of the cable: table now
    assert float(painted[smask].mean()) < 80  # the stretch: the cable's own pixels


def test_instances_of_the_layouts_are_read():
    lab = np.zeros((40, 60), np.uint8)
    lab[5:35, 10:12] = 1
    lab[5:35, 40:43] = 2
    assert len(ps.mbest_instances(lab)) == 0  # (too small: under 200 px)
    lab = np.zeros((80, 80), np.uint8)
    lab[5:75, 10:14] = 1
    lab[5:75, 40:44] = 2
    assert [int(m.sum()) for m in ps.mbest_instances(lab)] == [280, 280]
    col = np.zeros((80, 80, 4), np.uint8)
    col[..., 3] = 255
    col[5:75, 10:14, :3] = (28, 26, 228)
    col[5:75, 40:44, :3] = (184, 126, 55)
    assert sorted(int(m.sum()) for m in ps.ewd_instances(col)) == [280, 280]


def _folder(path, seed: int, own_markers: bool = False):
    """One drawn photograph of a dark rod on a light table (the bench paints the markers), with its
    label and mask; `own_markers`: markers drawn in the frame and ``# markers: in frame``."""
    rng = np.random.default_rng(seed)
    path.mkdir(parents=True)
    img = np.full((480, 640, 3), (225, 228, 230), np.float32) + rng.normal(0, 2, (480, 640, 3))
    rod = bezier((170, 300 + 10 * seed), (320, 150), (470, 300))
    mask = stroke((480, 640), rod, 8)
    cv2.polylines(img, [np.round(rod * 16).astype(np.int32).reshape(-1, 1, 2)], False, (40, 40, 40), 8,
                  cv2.LINE_AA, 4)
    img = np.clip(img, 0, 255).astype(np.uint8)
    header = ""
    if own_markers:
        img = photos.paint_markers(img, photos.marker_positions(rod))
        header = "# markers: in frame\n"
    cv2.imwrite(str(path / "a.png"), img)
    (path / "a.txt").write_text(header + f"{len(rod)} " + " ".join(f"{x:.1f} {y:.1f}" for x, y in rod) + "\n")
    cv2.imwrite(str(path / "a_mask_0.png"), mask.astype(np.uint8) * 255)


def test_the_bench_scores_several_sets_and_holds_each_fold_apart(tmp_path):
    _folder(tmp_path / "paper", 0)
    _folder(tmp_path / "paper.more", 1)  # a part of fold "paper"
    _folder(tmp_path / "rig", 2, own_markers=True)
    out = subprocess.run([sys.executable, "-m", "rodservo.cli", "bench", "photos", str(tmp_path / "paper"),
                          str(tmp_path / "paper.more"), str(tmp_path / "rig"), "--folds", "--variants", "default",
                          "--repeat", "1", "--json", str(tmp_path / "f.json")],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert "per set" in text and "held apart" in text
    for name in ("paper ", "paper.more", "rig "):
        assert name in text
    import json

    summary = json.loads((tmp_path / "f.json").read_text())["summary"]
    assert set(summary["folds"]) == {"paper", "rig"}
    assert summary["folds"]["paper"]["parts"] == ["paper", "paper.more"]
    assert summary["all"]["wrong"] == 0 and summary["all"]["right"] == 3  # (the rig's markers: not painted again)
    bad = subprocess.run([sys.executable, "-m", "rodservo.cli", "bench", "photos", str(tmp_path / "paper"),
                          "--folds"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--folds" in bad.stderr and bad.stderr.count("\n") == 1
