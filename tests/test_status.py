"""The live status display (rodservo/status.py): problems in colour, units, '-' for what is not
known, the stages within 100 columns, and the start-up steps before the first cycle."""
from __future__ import annotations

import io
import math

from rich.console import Console

from rodservo.status import PlainStatus, StatusBoard, render_table

STAGES = {"robot": 0.00012, "camera": 0.04468, "centerline": 0.01612, "features": 0.00024,
          "reconstruction": 0.00021, "control": 0.00005, "send": 0.00059}


def _snap(**kw) -> dict:
    s = {"t": 12.3, "phase": "servo", "note": "", "stages": dict(STAGES), "e_norm": 0.5, "t3": 2.5, "cond": 9.0,
         "rec_px": 0.6, "command": [0.01, 0.002, 0.0, -0.01, 0.0, 0.05], "saturation": [0.01, 0.01, 0.1] * 2,
         "axis_names": ["left.vx", "left.vy", "left.wz", "right.vx", "right.vy", "right.wz"], "cycles": 369,
         "rate_hz": 30.0, "target_hz": 30.0, "p50": 0.02, "p99": 0.03, "max": 0.04, "overruns": 0, "updates": 3,
         "driver": "SimRobotDriver: left ok, right ok", "flags": []}
    s.update(kw)
    return s


def _render(snap: dict, width: int = 100) -> tuple[str, list]:
    """(the text as a terminal of `width` columns shows it, its styled segments)."""
    console = Console(width=width, record=True, file=io.StringIO(), color_system="truecolor")
    console.print(render_table(snap))
    segments = list(console.render(render_table(snap)))
    return console.export_text(), segments


def _style_of(segments, text: str) -> str:
    for seg in segments:  # the first cell segment with `text` (not the table's title, "rodservo")
        if text in seg.text and "rodservo" not in seg.text and seg.style is not None:
            return str(seg.style)
    return ""


def test_the_table_fits_100_columns_with_units_and_no_wrapped_stages():
    text, _ = _render(_snap(), width=100)
    lines = text.splitlines()
    assert max(len(x) for x in lines) <= 100
    stage_lines = [x for x in lines if " ms · " in x or "send" in x]
    assert stage_lines and all(" ms" in x for x in stage_lines)  # every stage time with its unit
    for name in STAGES:  # each stage whole on one line: name and time together
        assert any(f"{name} {1000 * STAGES[name]:.2f} ms" in x for x in lines), name


def test_unknown_figures_show_a_dash_never_nan():
    snap = _snap(e_norm=math.nan, t3=None, cond=math.nan, rec_px=math.nan, rate_hz=math.nan, p99=math.nan)
    text, _ = _render(snap)
    assert "nan" not in text.lower()
    assert "- (mean per point)" in text
    line = PlainStatus(StatusBoard())._line(snap)
    assert "nan" not in line.lower() and "T3 - px" in " ".join(line.split())


def test_problems_are_in_colour():
    ok_text, ok_segments = _render(_snap())
    assert "BELOW TARGET" not in ok_text and "SATURATED" in ok_text  # left.vx at its saturation
    assert "yellow" in _style_of(ok_segments, "SATURATED")
    snap = _snap(phase="fault", note="arm 'left': protective stop", overruns=4, rate_hz=20.0, ended=True,
                 flags=["HOLD: camera frame too old", "REFUSED by the driver: x", "CAP RAISED: caps.linear_speed"])
    text, segs = _render(snap)
    assert "red" in _style_of(segs, "fault  arm 'left': protective stop")
    assert "BELOW TARGET" in text and "red" in _style_of(segs, "BELOW TARGET")
    assert "yellow" in _style_of(segs, "overruns 4")
    assert "yellow" in _style_of(segs, "HOLD: camera frame too old")
    assert "red" in _style_of(segs, "REFUSED by the driver")
    assert "magenta" in _style_of(segs, "CAP RAISED")
    _, segs = _render(_snap(phase="converged", note="T3 0.14 px", ended=True))
    assert "green" in _style_of(segs, "converged")
    _, segs = _render(_snap(flags=["HOLD: centerline not valid"]))
    assert "yellow" in _style_of(segs, "servo")  # a hold colours the phase


def test_the_start_up_steps_show_before_the_first_cycle():
    clock = iter([0.0, 2.5, 3.0, 3.2]).__next__
    board = StatusBoard(clock=clock)
    board.starting("loading the feature model and the image pipeline (dae p = 6)")
    board.starting("connecting the arms (ur5: left, right)")
    text, _ = _render(board.snapshot())
    assert "starting" in text
    assert "✓ loading the feature model and the image pipeline (dae p = 6)  2.5 s" in text
    assert "… connecting the arms (ur5: left, right)  0.5 s" in text
    board.publish(_snap())  # the first cycle: the figures replace the steps
    text, _ = _render(board.snapshot())
    assert "connecting the arms" not in text and "servo" in text


def test_plain_status_prints_the_finished_start_up_steps():
    out = io.StringIO()
    board = StatusBoard()
    status = PlainStatus(board, period=0.05, stream=out).start()
    board.starting("loading the feature model and the image pipeline (pca p = 6)")
    board.starting("connecting the arms (fake: left, right)")
    import time

    deadline = time.monotonic() + 10
    while "[start] loading" not in out.getvalue() and time.monotonic() < deadline:
        time.sleep(0.02)
    status.stop()
    assert "[start] loading the feature model and the image pipeline (pca p = 6): " in out.getvalue()
    assert "[start] connecting" not in out.getvalue()  # not finished: not printed as done
