"""`rodservo plot`: figures of a simulated run log, partial logs, and bad input."""
from __future__ import annotations

import json
import struct

import pytest

from rodservo.cli import main

FIGURES = ("t3_commands.png", "centerline_progress.png", "error_condition.png")


@pytest.fixture(scope="module")
def runlog(tmp_path_factory):
    """A short, complete simulated run (record target, explore, servo, converged; 12 s simulated)."""
    d = tmp_path_factory.mktemp("runs")
    code = main(["run", "--driver", "sim", "--sim-time", "--quiet", "--max-seconds", "30", "--log-dir", str(d),
                 "--set", "target.mode=pose", "--set", "target.pose=[0.36, 0.012, 0.08, 0.34, -0.01, -0.06]"])
    assert code in (0, 3)
    logs = list(d.glob("*/run.jsonl"))
    assert len(logs) == 1
    return logs[0]


def png_size(path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    assert data[12:16] == b"IHDR"
    w, h = struct.unpack(">II", data[16:24])
    assert data.rstrip(b"\x00")[-8:-4] == b"IEND"
    return w, h


def check_figures(out, names=FIGURES):
    for name in names:
        p = out / name
        assert p.is_file(), f"{name} not written"
        w, h = png_size(p)
        assert 500 <= w <= 3000 and 300 <= h <= 3000
        assert p.stat().st_size > 15_000  # a figure with content, not an empty canvas


def test_plot_writes_three_valid_pngs_next_to_the_run(runlog, capsys):
    """The run's folder as RUNLOG; the figures go to its plots/ folder by default."""
    assert main(["plot", str(runlog.parent)]) == 0
    out = runlog.parent / "plots"
    check_figures(out)
    stdout = capsys.readouterr().out
    assert "converged" in stdout
    for name in FIGURES:
        assert f"wrote {out / name}" in stdout


def test_truncated_log_still_plots(runlog, tmp_path, capsys):
    lines = runlog.read_text().splitlines(keepends=True)
    servo = [i for i, ln in enumerate(lines) if '"phase":"servo"' in ln and '"type":"cycle"' in ln]
    cut = servo[len(servo) // 2]
    p = tmp_path / "crashed.jsonl"
    p.write_text("".join(lines[:cut]) + lines[cut][: len(lines[cut]) // 2])  # crash mid-write, no summary
    assert main(["plot", str(p), "--out", str(tmp_path / "fig")]) == 0
    check_figures(tmp_path / "fig")
    stdout = capsys.readouterr().out
    assert "1 unreadable line(s) skipped" in stdout and "without a summary" in stdout


def test_hold_cycles_and_a_fault_plot(runlog, tmp_path, capsys):
    recs = [json.loads(ln) for ln in runlog.read_text().splitlines()]
    cycles = [r for r in recs if r["type"] == "cycle"]
    for r in cycles[len(cycles) // 2: len(cycles) // 2 + 40]:  # a hold: no centerline, zero command
        r.update(c=None, s=None, hold="centerline not valid: test", sent=[0.0] * 6, e=None, t3=None, cond=None)
    end = len(recs) - 60
    kept = [r for r in recs[:end] if r["type"] != "summary"]
    kept.append({"type": "event", "name": "stop", "t": kept[-1].get("t", 0), "outcome": "fault",
                 "reason": "hold for more than 2 s: centerline not valid"})
    p = tmp_path / "fault.jsonl"
    p.write_text("".join(json.dumps(r) + "\n" for r in kept))
    assert main(["plot", str(p), "--out", str(tmp_path / "fig")]) == 0
    check_figures(tmp_path / "fig")
    assert "hold cycles" in capsys.readouterr().out


def test_run_that_never_reached_the_target_plots(runlog, tmp_path):
    """A log cut in the record-target phase: no target event, no T3, no e, no cond."""
    lines = runlog.read_text().splitlines(keepends=True)
    p = tmp_path / "early.jsonl"
    p.write_text("".join(lines[:60]))
    assert main(["plot", str(p), "--out", str(tmp_path / "fig")]) == 0
    check_figures(tmp_path / "fig")


def _one_line(code, err):
    assert code == 2
    assert err.startswith("rodservo: ") and err.count("\n") == 1, err
    assert "Traceback" not in err


@pytest.mark.parametrize("content", [
    None,  # missing file
    "",  # empty
    "[tool.pytest]\naddopts = '-q'\n",  # some text file
    '{"centerline": [[1, 2], [3, 4]]}\n',  # JSON, but not a run log
    b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe" * 50,  # binary
])
def test_not_a_run_log_is_exit_2_and_one_line(tmp_path, capsys, content):
    p = tmp_path / "input.jsonl"
    if isinstance(content, bytes):
        p.write_bytes(content)
    elif content is not None:
        p.write_text(content)
    code = main(["plot", str(p), "--out", str(tmp_path / "fig")])
    _one_line(code, capsys.readouterr().err)
    assert not (tmp_path / "fig").exists()


def test_header_only_log_is_exit_2(runlog, tmp_path, capsys):
    p = tmp_path / "header.jsonl"
    p.write_text(runlog.read_text().splitlines(keepends=True)[0])
    code = main(["plot", str(p)])
    err = capsys.readouterr().err
    _one_line(code, err)
    assert "no cycle records" in err or "without cycle records" in err


def test_folder_without_run_log_is_exit_2(tmp_path, capsys):
    _one_line(main(["plot", str(tmp_path)]), capsys.readouterr().err)
