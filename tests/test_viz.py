"""The Rerun view (`rodservo.viz`, the viz extra): .rrd files made from a real sim run and from
CycleViews with real rendered frames, read back with rerun's own reader; the viewer's loopback
binding, the analytics opt-out, the bounded queue, and the one-line errors (also without rerun).

Tests that need rerun-sdk skip without it (`pip install -e '.[test,viz]'` runs them all)."""
from __future__ import annotations

import collections
import importlib.util
import os
import signal
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from rodservo.cli import main
from rodservo.errors import InputError
from rodservo.runlog import CycleRecord, load_run
from rodservo.sinks import CycleView

HAVE_RERUN = importlib.util.find_spec("rerun") is not None
needs_rerun = pytest.mark.skipif(not HAVE_RERUN, reason="the viz extra is not installed (pip install -e '.[viz]')")
AXES = ["left.vx", "left.vy", "left.wz", "right.vx", "right.vy", "right.wz"]


@pytest.fixture(autouse=True)
def rerun_home(tmp_path, monkeypatch):
    """Rerun's per-user settings (the analytics opt-out) go to the test's folder, not ~/.config."""
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg-config"))
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg-data"))
    return tmp_path


# --------------------------------------------------------------------------------------------
# reading an .rrd back (rerun's chunk reader, pyarrow)


def read_rrd(path) -> dict[str, list]:
    from rerun.chunk import RrdReader

    out = collections.defaultdict(list)
    for ch in RrdReader(str(path)).stream().to_chunks():
        out[ch.entity_path].append(ch.to_record_batch())
    return out


def rows(batches, component: str, timeline: str = "t") -> list[tuple[float, object]]:
    """(time, value) of every non-null `component` row, sorted by time (durations in s)."""
    got = []
    for rb in batches:
        if component not in rb.schema.names or timeline not in rb.schema.names:
            continue
        import pyarrow as pa

        tcol = rb.column(timeline)
        duration = pa.types.is_duration(tcol.type)
        ts = tcol.cast(pa.int64()).to_pylist()
        for t, v in zip(ts, rb.column(component).to_pylist(), strict=False):
            if v is None or t is None:
                continue
            got.append((t / 1e9 if duration else t, v))
    got.sort(key=lambda x: x[0])
    return got


def decode(blob, flags):
    """An `EncodedImage:blob` row (one blob, as a list of bytes) → the decoded image."""
    import cv2

    data = blob[0] if isinstance(blob, list) and blob and isinstance(blob[0], (list, bytes)) else blob
    return cv2.imdecode(np.frombuffer(bytes(data), np.uint8), flags)


def entity_paths(data) -> set[str]:
    return {p.lstrip("/") for p in data}


# --------------------------------------------------------------------------------------------
# without the extra: one line, exit 2


def test_without_rerun_view_and_flags_say_how_to_install(tmp_path, monkeypatch, capsys):
    import argparse

    from rodservo.viz import add_view_arguments, sink_from_args

    monkeypatch.setitem(sys.modules, "rerun", None)  # `import rerun` raises ImportError
    log = tmp_path / "run.jsonl"
    log.write_text('{"type":"header","config":{}}\n{"type":"cycle","t":0.0,"phase":"connect"}\n')
    assert main(["view", str(log), "--save", str(tmp_path / "x.rrd")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install -e '.[viz]'" in err[0] and "Traceback" not in err[0]
    p = argparse.ArgumentParser()
    add_view_arguments(p)  # no rerun needed to declare the flags
    assert sink_from_args(p.parse_args([])) is None  # no flag: no sink, no import
    with pytest.raises(InputError, match=r"--view-save: .*pip install -e '\.\[viz\]'"):
        sink_from_args(p.parse_args(["--view-save", str(tmp_path / "a.rrd")]))
    with pytest.raises(InputError, match=r"--view: .*pip install"):
        sink_from_args(p.parse_args(["--view"]))


@pytest.mark.parametrize("argv, message", [
    (["--view-save", "out.txt"], "--view-save: out.txt: expected a file name ending in .rrd"),
    (["--view", "--view-port", "80"], "--view-port: 80 is not allowed"),
    (["--view", "--view-image-hz", "-1"], "--view-image-hz: -1.0 is not allowed"),
    (["--view-image-hz", "500", "--view-save", "a.rrd"], "--view-image-hz: 500.0 is not allowed"),
])
def test_view_flags_are_checked(argv, message, tmp_path, monkeypatch):
    import argparse

    from rodservo.viz import add_view_arguments, view_target_from_args

    monkeypatch.chdir(tmp_path)
    p = argparse.ArgumentParser()
    add_view_arguments(p)
    with pytest.raises(InputError) as exc:
        view_target_from_args(p.parse_args(argv))
    assert str(exc.value).startswith(message) and "\n" not in str(exc.value)


def test_view_flag_modes():
    import argparse

    from rodservo.viz import add_view_arguments, view_target_from_args

    p = argparse.ArgumentParser()
    add_view_arguments(p)
    assert view_target_from_args(p.parse_args(["--view"])).mode == "auto"
    assert view_target_from_args(p.parse_args(["--view", "web", "--view-port", "9000"])).port == 9000
    with pytest.raises(SystemExit):
        p.parse_args(["--view", "tv"])


def test_native_viewer_without_a_display_is_one_line(monkeypatch):
    from rodservo.viz.stream import start_viewer

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    with pytest.raises(InputError, match=r"--view native: no display .*--view web .*--view-save"):
        start_viewer("native", 9876)


# --------------------------------------------------------------------------------------------
# a real short run → `rodservo view --save` → read back


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    import subprocess

    d = tmp_path_factory.mktemp("simrun")
    # a process of its own: the run log's header records its argv (the --record video is found through it)
    proc = subprocess.run([sys.executable, "-m", "rodservo.cli", "run", "--driver", "sim", "--sim-time",
                           "--max-seconds", "5", "--log-dir", str(d / "runs"), "--no-status", "--quiet",
                           "--record", str(d / "run.mp4"), "--set", "camera.sim.preset=ideal"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 3, proc.stderr  # the time limit: 5 s is not enough to converge
    (log,) = list((d / "runs").glob("*/run.jsonl"))
    return log, d / "run.mp4"


@needs_rerun
def test_replay_of_a_sim_run_log_reads_back(sim_run, tmp_path, capsys):
    import cv2

    log, video = sim_run
    run = load_run(log)
    out = tmp_path / "replay.rrd"
    assert main(["view", str(log), "--save", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"{len(run.cycles)} cycles" in printed and str(video) in printed
    data = read_rrd(out)
    paths = entity_paths(data)
    for p in ["camera/centerline", "camera/image", "metrics/jacobian_updates", "limits/sat_scale", "timing/compute",
              "timing/camera", "status/phase", "events", "run/config", "run/summary"] + [f"commands/{a}" for a in AXES]:
        assert p in paths, p
    with_c = [c for c in run.cycles if c.c is not None]
    logged = rows(data["/camera/centerline"], "LineStrips2D:strips")
    assert len(logged) == len(with_c) > 100  # one centerline per cycle that had one
    for (t, strips), rec in zip(logged, with_c, strict=False):
        assert t == pytest.approx(rec.t, abs=1e-6)
        np.testing.assert_allclose(np.asarray(strips[0]), rec.c, atol=1e-3)  # float32 in the file
    # the camera image: the recorded video's frames at 10 Hz of loop time (every third cycle at 30 Hz)
    images = rows(data["/camera/image"], "EncodedImage:blob")
    assert len(images) == (len(run.cycles) + 2) // 3
    first = decode(images[0][1], cv2.IMREAD_COLOR)
    ok, frame0 = cv2.VideoCapture(str(video)).read()
    assert ok and first.shape == frame0.shape and np.mean(np.abs(first.astype(int) - frame0)) < 3.0
    # every cycle's commands against the saturation band from the run's config
    cmd = rows(data["/commands/left.vx"], "Scalars:scalars")
    assert len(cmd) == len(run.cycles)
    sat = run.saturation(6)[0]
    assert all(v[2] == pytest.approx(sat) and v[3] == pytest.approx(-sat) for _, v in cmd)
    phases = [v for _, v in rows(data["/status/phase"], "StateChange:state")]
    assert phases[0] == [run.cycles[0].phase]
    texts = [v[0] for _, v in rows(data["/events"], "TextLog:text")]
    assert any(t.startswith("stop: time_limit") for t in texts)


@needs_rerun
def test_view_of_a_bad_file_is_one_line(tmp_path, capsys):
    bad = tmp_path / "notes.txt"
    bad.write_text("hello\n")
    assert main(["view", str(bad), "--save", str(tmp_path / "x.rrd")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a run log" in err[0]


# --------------------------------------------------------------------------------------------
# RerunSink with CycleViews made of real rendered frames and the real image pipeline


def _views(n: int = 45):
    """`n` CycleViews at 30 Hz: rendered frames, the image pipeline's results, a target, a hold."""
    from rodservo.clock import SimClock
    from rodservo.config.schema import Config
    from rodservo.session import build_session

    cfg = Config()
    cfg.robot.driver, cfg.camera.driver, cfg.perception.source = "sim", "sim", "image"
    cfg.camera.sim.preset = "ideal"  # a frame every cycle
    clock = SimClock()
    s = build_session(cfg, clock, render=True)
    s.robot.connect()
    s.camera.connect()
    rng = np.random.default_rng(3)
    sat = np.array([a for arm in cfg.robot.arms for a in arm.saturation], dtype=float)
    views = []
    for k in range(n):
        clock.sleep_until(k / 30.0)
        s.robot.send(sat * np.array([1, 0.5, 0.2, -1, 0.3, -0.2]))
        frame = s.camera.read_latest()
        res = s.extractor.extract(frame.image)
        assert res.valid, res.reason
        hold = "centerline not valid: test hold" if 20 <= k < 25 else ""
        c = None if hold else np.asarray(res.points, dtype=float)
        rec = CycleRecord(t=k / 30.0, phase="explore" if k < 30 else "servo", r=s.robot.read().pose_vector,
                          s=None if hold else rng.normal(size=6), c=c, cmd=sat * 1.5, sent=sat, e=1.0 / (k + 1),
                          t3=20.0 - k * 0.3, cond=3.0, upd=k % 7 == 0, hold=hold, compute=0.004,
                          stages={"camera": 0.001, "centerline": 0.002}, sat_scale=0.66, frame_age=0.01)
        target_c = np.asarray(res.points, dtype=float) + [0.0, 12.0] if k >= 10 else None
        no_new_frame = k == 3  # the loop hands no frame (and no pipeline result) on a cycle without a new one
        views.append(CycleView(record=rec, frame=None if no_new_frame else frame,
                               centerline=None if no_new_frame else res, target_c=target_c,
                               target_s=np.zeros(6) if k >= 10 else None, saturation=sat, axis_names=AXES))
    return views


def _file_sink(path, **options):
    from rodservo.viz.sink import RerunSink
    from rodservo.viz.stream import ViewTarget

    return RerunSink(ViewTarget.checked(save=str(path)).save, name="test", **options)


@needs_rerun
def test_sink_streams_frames_overlays_and_series(tmp_path):
    import cv2

    views = _views()
    out = tmp_path / "sink.rrd"
    sink = _file_sink(out, t3_threshold=1.5, config_text="loop:\n  rate_hz: 30\n")
    for i, v in enumerate(views):
        sink.on_cycle(v)
        if i == 20:
            sink.on_event("hold", {"t": v.record.t, "reason": "centerline not valid: test hold"})
        if i == 25:
            sink.on_event("resume", {"t": v.record.t, "held_s": 5 / 30})
    sink.on_event("stop", {"t": views[-1].record.t, "outcome": "fault", "reason": "test", "confirmed": True})
    st = sink.close()
    assert st["logged"] == len(views) and st["dropped"] == 0 and st["errors"] == 0
    data = read_rrd(out)
    assert {"camera/image", "camera/mask", "camera/roi", "camera/markers", "camera/centerline", "camera/target",
            "camera/error", "metrics/t3", "metrics/e_norm", "metrics/cond", "status/hold", "status/limit",
            "events", "run/config"} | {f"features/s{i}" for i in range(6)} <= entity_paths(data)
    # images and the image pipeline's layers at 10 Hz: every third 30 Hz cycle; cycle 3 has no new
    # frame, so the next one (4) shows its image and the cadence goes on from there
    images = rows(data["/camera/image"], "EncodedImage:blob")
    assert [round(t * 30) for t, _ in images] == [0, 4] + list(range(7, len(views), 3))
    assert not rows(data["/camera/markers"], "Clear:is_recursive")  # a cycle without a frame clears nothing
    got = decode(images[0][1], cv2.IMREAD_COLOR)
    assert np.mean(np.abs(got.astype(int) - views[0].frame.image)) < 3.0  # JPEG of the very frame
    masks = rows(data["/camera/mask"], "EncodedImage:blob")
    layer = decode(masks[0][1], cv2.IMREAD_UNCHANGED)
    res0 = views[0].centerline
    u0, v0, u1, v1 = res0.roi
    assert layer.shape == views[0].frame.image.shape[:2] + (4,)
    np.testing.assert_array_equal(layer[v0:v1, u0:u1, 3] > 0, res0.mask > 0)  # the mask, in its ROI
    assert not layer[:, :u0, 3].any() and not layer[:v0, :, 3].any()
    markers = rows(data["/camera/markers"], "Points2D:positions")
    np.testing.assert_allclose(np.asarray(markers[0][1]), res0.markers, atol=1e-3)
    # the centerline of every cycle that had one, cleared during the hold
    logged = rows(data["/camera/centerline"], "LineStrips2D:strips")
    with_c = [v.record for v in views if v.record.c is not None]
    assert len(logged) == len(with_c)
    for (t, strips), rec in zip(logged, with_c, strict=False):
        assert t == pytest.approx(rec.t, abs=1e-6)
        np.testing.assert_allclose(np.asarray(strips[0]), rec.c, atol=1e-3)
    clears = rows(data["/camera/centerline"], "Clear:is_recursive")
    assert [round(t * 30) for t, _ in clears] == [20]
    # the point-wise error: N segments from c_i to c*_i
    t_err, segs = rows(data["/camera/error"], "LineStrips2D:strips")[0]
    v = views[round(t_err * 30)]
    np.testing.assert_allclose(np.asarray(segs)[:, 0], v.record.c, atol=1e-3)
    np.testing.assert_allclose(np.asarray(segs)[:, 1], v.target_c, atol=1e-3)
    # the time series: T3 with its threshold; features against their targets (NaN before the target)
    t3 = rows(data["/metrics/t3"], "Scalars:scalars")
    assert len(t3) == len(views) and t3[5][1] == pytest.approx([views[5].record.t3, 1.5])
    s0 = rows(data["/features/s0"], "Scalars:scalars")
    assert len(s0) == len(with_c) and np.isnan(s0[0][1][1]) and s0[-1][1][1] == 0.0
    holds = rows(data["/status/hold"], "StateChange:state")
    assert [(round(t * 30), s) for t, s in holds] == [(20, ["hold: centerline not valid: test hold"]), (25, [""])]
    events = rows(data["/events"], "TextLog:text")
    levels = rows(data["/events"], "TextLog:level")
    assert [e[0] for _, e in events] == ["hold: centerline not valid: test hold", "resume after 0.17 s",
                                      "stop: fault: test (robots stopped: True)"]
    assert [lv[0] for _, lv in levels] == ["WARN", "INFO", "ERROR"]


@needs_rerun
def test_sink_never_blocks_the_caller_and_drops_when_full(tmp_path):
    """A viewer process that falls behind (stopped: SIGSTOP): its pipe fills, the sender waits on
    it, the queue fills and the loop's views are dropped and counted; on_cycle never blocks.
    Resumed, it gets everything that was queued, and the events."""
    views = _views(8)
    out = tmp_path / "drops.rrd"
    sink = _file_sink(out, max_pending=4)
    os.kill(sink.proc.pid, signal.SIGSTOP)
    try:
        total = 200
        t0 = time.perf_counter()
        for i in range(total):
            sink.on_cycle(views[i % len(views)])
            time.sleep(0.001)
        took = time.perf_counter() - t0
        sink.on_event("stop", {"t": 1.0, "outcome": "converged", "reason": "T3 0.2 px", "confirmed": True})
        assert sink.dropped > total / 2 and sink.enqueued + sink.dropped == total
        assert took < 0.2 + total * 0.005  # 200 calls, each returning at once (no waiting on the viewer)
    finally:
        os.kill(sink.proc.pid, signal.SIGCONT)
    st = sink.close()
    assert st["logged"] == st["enqueued"] and st["errors"] == 0 and not st["worker_alive"]
    texts = [e[0] for _, e in rows(read_rrd(out)["/events"], "TextLog:text")]
    assert any(e.startswith("stop: converged") for e in texts)  # events are never dropped
    assert any(f"{st['dropped']} cycle(s) not shown" in e for e in texts)


@needs_rerun
@pytest.mark.skipif(not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2
                    or not sys.platform.startswith("linux"), reason="CPU affinity needs Linux and two or more CPUs")
def test_the_viewer_process_and_its_sender_run_on_the_background_cpu(tmp_path):
    """Every thread of the viewer process (Rerun's included) and the sender thread here are pinned to
    `rodservo.cpus.background_cpu`, which the loop keeps off; the calling thread keeps its CPUs."""
    from rodservo.cpus import background_cpu

    before = os.sched_getaffinity(0)
    sink = _file_sink(tmp_path / "cpu.rrd")
    try:
        bg = background_cpu()
        assert sink.background_cpu == bg == max(before)
        for v in _views(4):
            sink.on_cycle(v)
        end = time.monotonic() + 10.0
        while sink.sent < 4 and time.monotonic() < end:
            time.sleep(0.02)
        assert sink.sent == 4
        tasks = os.listdir(f"/proc/{sink.proc.pid}/task")
        assert len(tasks) >= 2  # (Rerun's threads)
        assert all(os.sched_getaffinity(int(t)) == {bg} for t in tasks)
        assert os.sched_getaffinity(sink._thread.native_id) == {bg}
        assert os.sched_getaffinity(0) == before
    finally:
        sink.close()


@needs_rerun
def test_a_viewer_process_that_dies_costs_one_line_and_never_stops_the_caller(tmp_path, capfd):
    views = _views(6)
    sink = _file_sink(tmp_path / "dies.rrd")
    assert os.getpriority(os.PRIO_PROCESS, sink.proc.pid) == 19  # off the loop's CPU: the lowest priority
    for v in views:
        sink.on_cycle(v)
    os.kill(sink.proc.pid, signal.SIGKILL)
    sink.proc.wait(10)
    for _ in range(100):
        for v in views:
            sink.on_cycle(v)  # never raises, never blocks
        time.sleep(0.005)
    t0 = time.monotonic()
    st = sink.close()
    assert time.monotonic() - t0 < 3.0 and not st["worker_alive"]
    err = [ln for ln in capfd.readouterr().err.splitlines() if "viewer" in ln]
    assert len(err) == 1 and err[0].startswith("rodservo: viewer: the viewer process ended") and \
        "the run goes on" in err[0], err


@needs_rerun
def test_close_is_bounded_when_the_viewer_process_does_not_answer(tmp_path):
    """A viewer that takes the stream and never lets go (a --view-port peer that is not a Rerun
    viewer; here the process stopped): close() gives up after its timeout and stops it."""
    sink = _file_sink(tmp_path / "stuck.rrd")
    for v in _views(3):
        sink.on_cycle(v)
    time.sleep(0.2)
    os.kill(sink.proc.pid, signal.SIGSTOP)
    t0 = time.monotonic()
    st = sink.close(timeout_s=1.0)
    assert time.monotonic() - t0 < 4.0
    assert "did not close" in st["close_note"] and sink.proc.poll() is not None


def test_the_viewers_log_is_a_new_private_file_never_a_planted_one(tmp_path, monkeypatch):
    """#19 finding 19: the log in a folder of its own (0700), created O_EXCL | O_NOFOLLOW; a
    symlink planted under the old fixed name in the temporary folder is left alone."""
    import stat
    import tempfile

    from rodservo.viz.stream import private_log

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    victim = tmp_path / "victim"
    victim.write_text("keep")
    (tmp_path / "rodservo-rerun-web-9876.log").symlink_to(victim)
    path, fd = private_log("rodservo-rerun-web-9876.log")
    os.write(fd, b"viewer output")
    os.close(fd)
    assert victim.read_text() == "keep"
    assert path.parent.parent == tmp_path and stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    assert not path.is_symlink() and path.read_text() == "viewer output"
    with pytest.raises(FileExistsError):
        os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW)


# --------------------------------------------------------------------------------------------
# the viewer: loopback only, analytics off


def _listening(port: int) -> list[str]:
    """Local addresses listening on `port` (IPv4 and IPv6), from /proc/net/tcp*."""
    found = []
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(name).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, p = local.split(":")
            if state == "0A" and int(p, 16) == port:
                found.append(addr)
    return found


def _free_port_pair() -> int:
    rng = np.random.default_rng()
    for _ in range(100):
        port = int(rng.integers(20000, 60000))
        ok = True
        for p in (port, port + 1):
            with socket.socket() as so:
                try:
                    so.bind(("127.0.0.1", p))
                except OSError:
                    ok = False
        if ok:
            return port
    pytest.skip("no free port pair")


@needs_rerun
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/net/tcp")
def test_web_viewer_on_loopback_only_analytics_off_and_its_loss_harmless(rerun_home, tmp_path, monkeypatch):
    """No display: the web viewer, bound to 127.0.0.1 only, with the analytics off; then the
    viewer goes away mid-run: the sink never raises and the .rrd file has every cycle."""
    import json
    from types import SimpleNamespace

    from rodservo.viz.sink import RerunSink
    from rodservo.viz.stream import ViewTarget, prepare_viewer

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    port = _free_port_pair()
    out = tmp_path / "web.rrd"
    url, page, pid, notes = prepare_viewer(ViewTarget.checked(mode="auto", port=port, save=str(out)))
    stream = SimpleNamespace(viewer_pid=pid, page=page, notes=notes)
    try:
        assert stream.viewer_pid and stream.page.startswith(f"http://127.0.0.1:{port + 1}/")
        assert any("no display" in n for n in stream.notes) and any("analytics turned off" in n for n in stream.notes)
        for p in (port, port + 1):
            assert _listening(p) == ["0100007F"], p  # 127.0.0.1 only, no 0.0.0.0 or ::
        cfg = json.loads((rerun_home / "xdg-config" / "rerun" / "analytics.json").read_text())
        assert cfg["analytics_enabled"] is False
        sink = RerunSink(out, url, name="loopback test")
        c0 = np.stack([np.linspace(100, 500, 50), np.full(50, 240.0)], axis=1)
        for k in range(30):
            if k == 15:  # the user closes the viewer
                os.killpg(stream.viewer_pid, signal.SIGTERM)
            sink.on_cycle(CycleView(record=CycleRecord(t=k / 30.0, phase="servo", c=c0 + k, s=np.zeros(6),
                                                       cmd=np.zeros(6), sent=np.zeros(6)), axis_names=AXES))
        st = sink.close(flush_timeout_s=0.5)  # never raises (Rerun gives up on the viewer ~5 s later)
    finally:
        try:
            os.killpg(stream.viewer_pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
    assert st["logged"] == 30 and st["errors"] == 0
    logged = rows(read_rrd(out)["/camera/centerline"], "LineStrips2D:strips")
    assert len(logged) == 30  # the file has it all
    np.testing.assert_allclose(np.asarray(logged[-1][1][0]), c0 + 29, atol=1e-3)


@needs_rerun
def test_analytics_off_turns_an_enabled_setting_off(rerun_home):
    import json

    from rodservo.viz.stream import analytics_off

    note = analytics_off()  # no setting yet: created, disabled
    path = rerun_home / "xdg-config" / "rerun" / "analytics.json"
    assert note and str(path) in note and json.loads(path.read_text())["analytics_enabled"] is False
    assert analytics_off() is None  # already off: nothing to do
    cfg = json.loads(path.read_text())
    cfg["analytics_enabled"] = True
    path.write_text(json.dumps(cfg))
    assert analytics_off() and json.loads(path.read_text())["analytics_enabled"] is False


# --------------------------------------------------------------------------------------------
# collect and the Jacobian experiment


@needs_rerun
def test_collect_and_jacobian_loggers(tmp_path):
    import argparse

    from rodservo.config.schema import Config
    from rodservo.experiments.jacobian import Track
    from rodservo.viz import add_view_arguments, collect_logger_from_args, jacobian_logger_from_args

    p = argparse.ArgumentParser()
    add_view_arguments(p)
    rng = np.random.default_rng(0)
    out_c, out_j = tmp_path / "collect.rrd", tmp_path / "jacobian.rrd"
    col = collect_logger_from_args(p.parse_args(["--view-save", str(out_c)]), Config(), announce=lambda _: None)
    cs, ps = rng.uniform(0, 600, size=(20, 50, 2)), rng.normal(size=(20, 6))
    col.samples(0, cs, ps)  # a chunk of the fast simulated collection
    image = np.full((48, 64, 3), 128, np.uint8)
    for i in range(20, 25):  # samples one by one (the arms), with the image of every tenth
        col.sample(i, cs[i - 20] + 1.0, ps[i - 20], image=image)
    col.close()
    names = ["r1", "bfgs", "j0", "true"]
    jac = jacobian_logger_from_args(p.parse_args(["--view-save", str(out_j)]), names, announce=lambda _: None)
    tracks = {n: Track(n, np.zeros(6), 1.0) for n in names}
    for k in range(40):
        u, y, s = rng.normal(size=6), rng.normal(size=6), rng.normal(size=6)
        for tr in tracks.values():
            tr.predict(k / 30.0, rng.normal(size=(6, 6)), u, y, s)
        jac.step_from_tracks(tracks)  # as the experiment computes them
    jac.close()
    data = read_rrd(out_c)
    strips = rows(data["/collect/centerline"], "LineStrips2D:strips", timeline="sample")
    assert [i for i, _ in strips] == list(range(25))
    np.testing.assert_allclose(np.asarray(strips[3][1][0]), cs[3], atol=1e-3)
    np.testing.assert_allclose(np.asarray(strips[21][1][0]), cs[1] + 1.0, atol=1e-3)
    poses = rows(data["/collect/pose"], "Scalars:scalars", timeline="sample")
    assert len(poses) == 25 and poses[7][1] == pytest.approx(list(ps[7]))
    assert [i for i, _ in rows(data["/collect/image"], "EncodedImage:blob", timeline="sample")] == [20]
    t2 = rows(read_rrd(out_j)["/jacobian/T2"], "Scalars:scalars")
    assert len(t2) == 40
    assert t2[-1][1] == pytest.approx([tracks[n].t2[-1] for n in names])
    assert t2[-1][0] == pytest.approx(39 / 30.0, abs=1e-6)



@needs_rerun
def test_jacobian_logger_takes_a_whole_result(tmp_path):
    from rodservo.experiments.jacobian import JacobianResult, Track
    from rodservo.viz.entities import JacobianLogger
    from rodservo.viz.stream import ViewTarget, open_stream

    rng = np.random.default_rng(1)
    names = ["r1", "j0", "true"]
    tracks = {n: Track(n, np.zeros(6), 1.0) for n in names}
    for k in range(25):
        u, y, s = rng.normal(size=6), rng.normal(size=6), rng.normal(size=6)
        for n, tr in tracks.items():
            tr.predict(k / 30.0, rng.normal(size=(6, 6)), u, y, s)
            if n != "true" and k % 5 == 0:
                tr.jt.append(k / 30.0)
                tr.jerr.append(0.1 * k)
    c = rng.uniform(0, 600, size=(50, 2))
    res = JacobianResult(tracks, ["r1"], np.eye(6), 25, 25, 0, 0.0, 25 / 30, 12, [], [], rng.normal(size=(25, 6)),
                         np.arange(25) / 30.0, [(0.5, c, c + 1.0)], {})
    out = tmp_path / "jac.rrd"
    stream = open_stream(ViewTarget.checked(save=str(out)), name="jacobian")
    JacobianLogger(stream.rec, names, stream=stream).result(res)
    stream.close()
    data = read_rrd(out)
    t1 = rows(data["/jacobian/T1"], "Scalars:scalars")
    assert len(t1) == 25 and t1[10][1] == pytest.approx([tracks[n].t1[10] for n in names])
    jerr = rows(data["/jacobian/J_error"], "Scalars:scalars")
    assert [round(t * 30) for t, _ in jerr] == [0, 5, 10, 15, 20] and jerr[-1][1] == pytest.approx([2.0, 2.0])
    assert len(rows(data["/jacobian/pose"], "Scalars:scalars")) == 25
    (t, strips), = rows(data["/jacobian/centerline/reconstructed"], "LineStrips2D:strips")
    assert t == pytest.approx(0.5) and np.allclose(np.asarray(strips[0]), c + 1.0, atol=1e-3)


@needs_rerun
def test_run_with_view_save_writes_what_the_run_log_records(rerun_home, tmp_path):
    """The live path a user runs: `rodservo run --driver sim --view-save F.rrd` (headless) writes
    the stream; read back, it has the entity paths, a camera image every third cycle (10 Hz of a
    30 Hz loop) and, cycle by cycle, the centerline the run log recorded."""
    import subprocess

    out = tmp_path / "run.rrd"
    env = dict(os.environ)
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    proc = subprocess.run([sys.executable, "-m", "rodservo.cli", "run", "--driver", "sim", "--sim-time",
                           "--max-seconds", "4", "--log-dir", str(tmp_path / "runs"), "--no-status", "--quiet",
                           "--view-save", str(out)], capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 3, proc.stderr  # the time limit
    assert "Traceback" not in proc.stderr
    (log,) = list((tmp_path / "runs").glob("*/run.jsonl"))
    run = load_run(log)
    data = read_rrd(out)
    paths = entity_paths(data)
    for p in ["camera/image", "camera/mask", "camera/roi", "camera/markers", "camera/centerline", "metrics/t3",
              "timing/compute", "status/phase", "run/summary"] + [f"commands/{a}" for a in AXES]:
        assert p in paths, p
    with_c = [c for c in run.cycles if c.c is not None]
    logged = rows(data["/camera/centerline"], "LineStrips2D:strips")
    assert len(logged) == len(with_c) > 60
    for (t, strips), rec in zip(logged, with_c, strict=False):
        assert t == pytest.approx(rec.t, abs=1e-6)
        np.testing.assert_allclose(np.asarray(strips[0]), rec.c, atol=1e-3)
    images = rows(data["/camera/image"], "EncodedImage:blob")
    assert abs(len(images) - len(run.cycles) / 3) <= 2


@needs_rerun
def test_view_save_on_a_full_disk_is_one_line_and_the_run_goes_on(tmp_path):
    """#19 finding 18: the disk holding the .rrd fills (made "full" for the viewer process by its
    free-space floor): one rodservo line, the run goes on to its own end (the time limit, exit 3)
    with every cycle in its run log; the recording is not a safety function."""
    import subprocess

    env = dict(os.environ, RODSERVO_VIEWER_DISK_FLOOR_BYTES="1e30")
    proc = subprocess.run([sys.executable, "-m", "rodservo.cli", "run", "--driver", "sim", "--max-seconds", "3",
                           "--log-dir", str(tmp_path / "runs"), "--no-status", "--quiet",
                           "--view-save", str(tmp_path / "full.rrd")], capture_output=True, text=True, timeout=300,
                          env=env)
    assert proc.returncode == 3, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if "viewer" in ln]
    assert len(lines) == 1 and "is full" in lines[0] and "the run goes on" in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr and "ERROR" not in proc.stderr
    (log,) = list((tmp_path / "runs").glob("*/run.jsonl"))
    assert len(load_run(log).cycles) > 30


@needs_rerun
def test_a_view_port_peer_that_is_not_a_viewer_does_not_hold_the_exit(tmp_path, rerun_home):
    """#19 finding 8: --view-port names a port where something else listens (it accepts and never
    answers). The run ends on its time limit and its close of the viewer is bounded (the
    viewer process is stopped after its timeout), not 60-100 s."""
    import subprocess

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)
    port = srv.getsockname()[1]
    held = []
    stop = threading.Event()

    def accept():
        srv.settimeout(0.2)
        while not stop.is_set():
            try:
                held.append(srv.accept()[0])  # accepted, never answered
            except OSError:
                pass

    t = threading.Thread(target=accept, daemon=True)
    t.start()
    try:
        env = dict(os.environ)
        env.pop("DISPLAY", None)
        t0 = time.monotonic()
        proc = subprocess.run([sys.executable, "-m", "rodservo.cli", "run", "--driver", "sim", "--max-seconds", "2",
                               "--log-dir", str(tmp_path / "runs"), "--no-status", "--quiet", "--view", "web",
                               "--view-port", str(port)], capture_output=True, text=True, timeout=120, env=env)
        took = time.monotonic() - t0
    finally:
        stop.set()
        t.join()
        for c in held:
            c.close()
        srv.close()
    assert proc.returncode == 3 and "Traceback" not in proc.stderr, proc.stderr
    assert took < 45.0, took  # start-up (seconds on a loaded machine) + 2 s + the close's 8 s bound


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice values are Linux's")
def test_the_viewer_thread_takes_the_lowest_priority_and_the_control_thread_keeps_its_own():
    from rodservo.viz.sink import _lowest_priority

    before = os.getpriority(os.PRIO_PROCESS, 0)
    seen = []

    def worker():
        _lowest_priority()
        seen.append(os.getpriority(os.PRIO_PROCESS, threading.get_native_id()))

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert seen == [19]
    assert os.getpriority(os.PRIO_PROCESS, 0) == before
