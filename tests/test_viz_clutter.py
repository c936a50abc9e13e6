"""The viewer shows the clutter that the image pipeline ignored (issue 23): the pieces of the mask
off the rod's path reach the .rrd that the viewer process writes, as orange boxes at the image
cadence, with their count every cycle; what the loop's process sends for them stays small."""
from __future__ import annotations

import pickle

import cv2
import numpy as np
from test_real_frames import H, W, frames
from test_viz import AXES, _file_sink, entity_paths, needs_rerun, read_rrd, rerun_home, rows  # noqa: F401

from rodservo.controller.perception.image_pipeline import ImagePipeline
from rodservo.controller.perception.tuning import tune
from rodservo.runlog import CycleRecord
from rodservo.sinks import CycleView


def _clutter_views(n: int = 12):
    """CycleViews at 30 Hz of the image pipeline on a table with unrelated dark pieces in the ROI
    (tests/test_real_frames.py's "dark_pieces" frames), and one cycle (k = 7) on a bare table."""
    f1, f2, rod = frames("dark_pieces")
    tr = tune(f1)
    pipe = ImagePipeline(tr.config, W, H)
    bare = np.full_like(f1, 235)  # no rod, no markers: an invalid result, no clutter
    views = []
    for k in range(n):
        image = bare if k == 7 else (f1 if k % 2 == 0 else f2)
        res = pipe.extract(image)
        if k != 7:
            assert res.valid and res.clutter_pieces >= (3 if k == 0 else 1), res.reason  # (a warm ROI is tighter)
        rec = CycleRecord(t=k / 30.0, phase="servo", r=np.zeros(6), s=None, c=res.points, cmd=np.zeros(6),
                          sent=np.zeros(6), e=1.0, t3=1.0, cond=1.0, upd=False, hold="", compute=0.004,
                          stages={"centerline": 0.003}, sat_scale=1.0, frame_age=0.01)
        frame = type("Frame", (), {"image": image})()
        views.append(CycleView(record=rec, frame=frame, centerline=res, target_c=None, target_s=None,
                               saturation=np.ones(6), axis_names=AXES))
    return views


def _pieces(res) -> list[tuple[int, int, int, int, int]]:
    """(u0, v0, w, h, area) in image px of each 8-connected piece of a result's clutter mask."""
    n, _, st, _ = cv2.connectedComponentsWithStats(res.clutter, connectivity=8)
    return [(int(s[0]) + res.roi[0], int(s[1]) + res.roi[1], int(s[2]), int(s[3]), int(s[4])) for s in st[1:]]


@needs_rerun
def test_the_clutter_reaches_the_viewers_log_as_boxes_and_a_count(tmp_path):
    views = _clutter_views()
    out = tmp_path / "clutter.rrd"
    sink = _file_sink(out)  # image_hz 10: cycles 0, 3, 6, 9 carry the image and its layers
    for v in views:
        sink.on_cycle(v)
    st = sink.close()
    assert st["logged"] == len(views) and st["errors"] == 0, st
    data = read_rrd(out)
    assert {"camera/clutter", "perception/clutter_pieces"} <= entity_paths(data)
    # the count, every cycle, as the pipeline counted it
    counts = rows(data["/perception/clutter_pieces"], "Scalars:scalars")
    assert [round(t * 30) for t, _ in counts] == list(range(len(views)))
    assert [c[0] for _, c in counts] == [float(v.centerline.clutter_pieces) for v in views]
    # the boxes, at the image cadence: each the bounding box of one piece of that cycle's clutter,
    # the largest first, the count in the label
    centres = rows(data["/camera/clutter"], "Boxes2D:centers")
    half = dict(rows(data["/camera/clutter"], "Boxes2D:half_sizes"))
    labels = dict(rows(data["/camera/clutter"], "Boxes2D:labels"))
    mins = [(t, np.asarray(c, float) - np.asarray(half[t], float)) for t, c in centres]
    sizes = {t: 2.0 * np.asarray(h, float) for t, h in half.items()}
    assert [round(t * 30) for t, _ in mins] == [0, 3, 6, 9]
    for t, m in mins:
        res = views[round(t * 30)].centerline
        pieces = sorted(_pieces(res), key=lambda p: -p[4])
        big = [p for p in pieces if p[4] >= 12]
        got = np.concatenate([np.asarray(m, float), np.asarray(sizes[t], float)], axis=1)
        assert len(got) == min(len(big), 32) >= 1
        np.testing.assert_allclose(got, np.array([p[:4] for p in big[:len(got)]], float), atol=1e-3)
        assert labels[t][0] == f"clutter ignored ({res.clutter_pieces} pieces)"
    # the tool (a dark bar at u 250-300, v 250-262, off the rod) is one of the boxes
    t0, m0 = mins[0]
    boxes = np.concatenate([np.asarray(m0, float), np.asarray(sizes[t0], float)], axis=1)
    assert any(abs(b[0] - 250) <= 3 and abs(b[1] - 250) <= 3 and abs(b[2] - 51) <= 4 and abs(b[3] - 13) <= 4
               for b in boxes), boxes


@needs_rerun
def test_a_frame_without_clutter_clears_the_boxes(tmp_path):
    views = _clutter_views(10)
    out = tmp_path / "clear.rrd"
    sink = _file_sink(out, image_hz=30.0)  # every cycle carries its layers
    for v in views:
        sink.on_cycle(v)
    assert sink.close()["errors"] == 0
    data = read_rrd(out)
    shown = [round(t * 30) for t, _ in rows(data["/camera/clutter"], "Boxes2D:centers")]
    cleared = [round(t * 30) for t, _ in rows(data["/camera/clutter"], "Clear:is_recursive")]
    assert shown == [0, 1, 2, 3, 4, 5, 6, 8, 9] and cleared == [7]


def test_what_the_loop_sends_for_the_clutter_is_small():
    """The sender keeps of the clutter mask (a ROI-sized image) only the boxes of its largest pieces."""
    from rodservo.viz.entities import MAX_CLUTTER_BOXES, clutter_boxes

    res = _clutter_views(1)[0].centerline
    b = clutter_boxes(res.clutter, res.roi)
    assert b.shape[1] == 5 and 3 <= len(b) <= MAX_CLUTTER_BOXES
    assert len(pickle.dumps(b, protocol=5)) < 1000 < res.clutter.nbytes
    # a mask of many specks and pieces: still at most MAX_CLUTTER_BOXES boxes, the largest first
    m = np.zeros((300, 400), np.uint8)
    for i in range(100):
        cv2.circle(m, (20 + (i % 10) * 38, 15 + (i // 10) * 29), 2 + i % 7, 255, -1)
    b = clutter_boxes(m, (10, 20, 410, 320))
    assert len(b) == MAX_CLUTTER_BOXES and np.all(np.diff(b[:, 4]) <= 0)
    assert b[0, 0] >= 10 and b[0, 1] >= 20  # image pixels (the ROI's offset added)
    assert clutter_boxes(None, (0, 0, 1, 1)) is None
    assert len(clutter_boxes(np.zeros((5, 5), np.uint8), (0, 0, 5, 5))) == 0
