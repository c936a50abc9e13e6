"""Issue 29, items 7-13, each at the command line in the process a user runs (``python -m
rodservo.cli ...`` in a subprocess, with the environment the case needs: the C locale, a FIFO,
a read-only HOME, ``ulimit -v`` through `preexec_fn`). The path cases over every command are
tests/test_path_matrix.py; here each item's own case, with what it must leave behind.

No test leaves a process behind: every process a test starts carries a tag in its environment
(`TAG`), and the Rerun cases assert that no process with the tag is alive after rodservo ended,
``kill -9`` included (`leftovers`).
"""
from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from ur_fixtures import needs_ur_rtde

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config" / "dual_ur5.yaml"
PCA6 = ROOT / "src" / "rodservo" / "models" / "pca_p6.pt"
C_LOCALE = {"LC_ALL": "C", "LANG": "C", "PYTHONUTF8": "0", "PYTHONCOERCECLOCALE": "0", "PYTHONIOENCODING": ""}
SIM_RUN = ["run", "--driver", "sim", "--sim-time", "--no-status"]
TAG = "RODSERVO_TEST_TAG"

try:
    import rerun  # noqa: F401

    HAVE_RERUN = True
except ImportError:  # pragma: no cover
    HAVE_RERUN = False
needs_rerun = pytest.mark.skipif(not HAVE_RERUN, reason="the viz extra is not installed")


def _env(extra=None, tag: str | None = None) -> dict:
    paths = [str(ROOT / "src")] + [x for x in os.environ.get("PYTHONPATH", "").split(os.pathsep) if x]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(paths))  # (no empty entry: "" is the current folder)
    for k in ("DISPLAY", "WAYLAND_DISPLAY"):
        env.pop(k, None)
    env.update(extra or {})
    if tag:
        env[TAG] = tag
    return env


def cli(args, *, env=None, cwd=None, preexec=None, timeout=300) -> subprocess.CompletedProcess:
    """`python -m rodservo.cli ARGS` (str or bytes arguments); stdout and stderr as text."""
    argv = [os.fsencode(sys.executable), b"-m", b"rodservo.cli", *[os.fsencode(a) for a in args]]
    p = subprocess.run(argv, capture_output=True, env=env or _env(), cwd=cwd or ROOT, preexec_fn=preexec,
                       timeout=timeout)
    return subprocess.CompletedProcess(p.args, p.returncode, p.stdout.decode("utf-8", "replace"),
                                       p.stderr.decode("utf-8", "replace"))


def clean(p, code: int | tuple) -> list[str]:
    """The process ended with `code` (or one of them), by itself (no signal), with no traceback and no
    internal error; its non-empty stderr lines."""
    codes = code if isinstance(code, tuple) else (code,)
    assert p.returncode in codes, f"exit {p.returncode} (expected {codes}):\n{p.stderr[-3000:]}"
    assert "Traceback" not in p.stderr and "internal error" not in p.stderr, p.stderr[-3000:]
    return [x for x in p.stderr.splitlines() if x.strip()]


def one_line(p, code: int, *words: str) -> str:
    lines = clean(p, code)
    assert len(lines) == 1, f"{len(lines)} stderr lines:\n{p.stderr[-3000:]}"
    for w in words:
        assert w in lines[0], f"{w!r} not in {lines[0]!r}"
    return lines[0]


def leftovers(tag: str) -> list[str]:
    """'pid command' of every live process whose environment carries the tag (zombies excluded)."""
    out = []
    needle = f"{TAG}={tag}".encode()
    for d in os.listdir("/proc"):
        if not d.isdigit() or int(d) == os.getpid():
            continue
        try:
            with open(f"/proc/{d}/environ", "rb") as fh:
                if needle not in fh.read():
                    continue
            with open(f"/proc/{d}/stat", "rb") as fh:
                if fh.read().rsplit(b")", 1)[1].split()[0] == b"Z":
                    continue
            with open(f"/proc/{d}/cmdline", "rb") as fh:
                cmd = fh.read().replace(b"\0", b" ").decode(errors="replace")
            out.append(f"{d} {cmd[:160]}")
        except OSError:
            continue
    return out


def no_leftovers(tag: str, within_s: float = 10.0) -> None:
    """Within `within_s`, no process with the tag is alive; any found then are killed (so that no test
    leaves one behind) and the test fails, naming them."""
    deadline = time.monotonic() + within_s
    while leftovers(tag) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = leftovers(tag)
    for row in left:
        try:
            os.kill(int(row.split()[0]), signal.SIGKILL)
        except OSError:
            pass
    assert not left, f"processes left behind: {left}"


def labelled_photo(folder: Path, stem: str = "00000") -> None:
    from test_real_frames import scene

    from rodservo.cvio import write_image

    img, rod, _ = scene("dark_pieces")
    assert write_image(folder / f"{stem}.jpg", np.clip(img + 0.5, 0, 255).astype(np.uint8))
    r = np.round(rod).astype(int)
    (folder / f"{stem}.txt").write_text(f"{len(r)} " + " ".join(f"{x} {y}" for x, y in r) + "\n")


@pytest.fixture(scope="module")
def run_log(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("runlog")
    p = cli([*SIM_RUN, "--max-seconds", "3", "--quiet", "--log-dir", str(d)])
    assert p.returncode in (0, 3), p.stderr
    return next(d.glob("*/run.jsonl"))


# --- 7: OpenCV never sees a path it cannot take ------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("kind", ["latin1", "c_locale"])
def test_7_snapshot_and_record_write_under_names_opencv_cannot_take(kind, tmp_path):
    from rodservo.cvio import open_video_capture, read_image

    mark, env = (b"\xe9", _env()) if kind == "latin1" else ("é".encode(), _env(C_LOCALE))
    out, raw = (tmp_path / os.fsdecode(b"snap-" + mark + b".png")), tmp_path / os.fsdecode(b"raw-" + mark + b".png")
    p = cli(["snapshot", "--out", out, "--raw", raw], env=env)
    clean(p, 0)
    for f in (out, raw):
        assert read_image(f).shape == (480, 640, 3)
    video = tmp_path / os.fsdecode(b"rec-" + mark + b".avi")
    p = cli([*SIM_RUN, "--max-seconds", "2", "--quiet", "--log-dir", tmp_path / "runs", "--record", video], env=env)
    clean(p, (0, 3))
    cap = open_video_capture(video)
    frames = 0
    while cap.read()[0]:
        frames += 1
    cap.release()
    assert frames >= 30  # one per cycle
    assert not list(tmp_path.glob(".rodservo-video-*"))  # the temporary name was renamed


@pytest.mark.slow
def test_7_bench_photos_reads_and_writes_through_any_name(tmp_path):
    photos = tmp_path / os.fsdecode(b"photos-\xe9")
    photos.mkdir()
    labelled_photo(photos, os.fsdecode(b"caf\xe9"))
    frames = tmp_path / os.fsdecode(b"frames-\xe9")
    p = cli(["bench", "photos", photos, "--repeat", "1", "--frames-out", frames])
    clean(p, 0)
    assert "clean    :   1 cables  right   1" in p.stdout, p.stdout
    assert (frames / os.fsdecode(b"caf\xe9_c0") / "frame.png").stat().st_size > 0


def test_7_cvio_at_its_own_level(tmp_path):
    """The pieces: a writer whose own name OpenCV cannot take renames at release; a capture reads a
    video by a descriptor; a FIFO is refused at once; an image's size is read from its header."""
    import threading

    import cv2

    from rodservo.cvio import PathError, open_video_capture, open_video_writer, opencv_can_take, read_image, write_image

    bad = tmp_path / os.fsdecode(b"v\xe9.avi")
    assert not opencv_can_take(bad) and opencv_can_take(tmp_path / "plain.avi")
    w = open_video_writer(bad, cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    assert w.isOpened()
    for k in range(5):
        w.write(np.full((48, 64, 3), 40 * k, np.uint8))
    assert [p.name for p in tmp_path.iterdir()] == [f".rodservo-video-{os.getpid()}.avi"]
    w.release()
    assert [p.name for p in tmp_path.iterdir()] == [bad.name]
    cap = open_video_capture(bad)
    assert cap.isOpened() and int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 5
    cap.release()
    img = tmp_path / os.fsdecode(b"i\xe9.png")
    assert write_image(img, np.full((48, 64, 3), 7, np.uint8))
    assert read_image(img).shape == (48, 64, 3)
    with pytest.raises(PathError, match="Mpx"):
        read_image(img, max_pixels=1000)
    os.mkfifo(tmp_path / "a.jpg")
    done = []
    t = threading.Thread(target=lambda: done.append(pytest.raises(PathError, read_image, tmp_path / "a.jpg")))
    t.start()
    t.join(10)
    assert done, "read_image blocked on a FIFO"


def test_7_no_module_but_cvio_gives_opencv_a_path():
    """cv2.imread / imwrite / VideoWriter / VideoCapture are called on paths only in rodservo.cvio
    (camera_opencv opens a device; the sim and webcam code encode in memory)."""
    import re

    pkg = ROOT / "src" / "rodservo"
    calls = re.compile(r"cv2\.(imread|imwrite|VideoWriter|VideoCapture)\(")
    found = []
    for f in pkg.rglob("*.py"):
        rel = f.relative_to(pkg).as_posix()
        if rel in ("cvio.py", "drivers/camera_opencv.py"):
            continue
        for i, line in enumerate(f.read_text(encoding="utf-8").splitlines(), 1):
            if calls.search(line) and not line.lstrip().startswith("#"):
                found.append(f"{rel}:{i}: {line.strip()}")
    assert not found, found


# --- 8: the internal errors ---------------------------------------------------------------------------------

@pytest.mark.slow
def test_8_a_label_file_that_is_not_text_is_one_line(tmp_path):
    labelled_photo(tmp_path)
    (tmp_path / "00000.txt").write_bytes(b"3 1 2 \xff\xfe 4 5 6\n")
    one_line(cli(["bench", "photos", tmp_path, "--repeat", "1"]), 2, "00000.txt", "not a text file")


@pytest.mark.slow
def test_8_a_replay_path_that_is_not_utf8(tmp_path):
    """In --set (YAML text) such bytes are refused in one line; a folder named in UTF-8 in the C
    locale, holding frames whose own names are not UTF-8, is played."""
    folder = tmp_path / os.fsdecode(b"replay-\xe9")
    folder.mkdir()
    p = cli([*SIM_RUN, "--camera", "replay", "--set", b"camera.replay.path=" + os.fsencode(folder),
             "--set", f"features.model={PCA6}", "--log-dir", tmp_path / "runs"])
    one_line(p, 2, "--set", "not UTF-8 text", "\\xe9")
    folder = tmp_path / "replay-é"
    folder.mkdir()
    from rodservo.cvio import write_image

    for k in range(2):
        assert write_image(folder / os.fsdecode(b"%04d-\xe9.png" % k), np.full((480, 640, 3), 200, np.uint8))
    p = cli([*SIM_RUN, "--camera", "replay", "--set", "camera.replay.path=replay-é", "--set",
             f"features.model={PCA6}", "--log-dir", tmp_path / "runs", "--max-seconds", "5"], env=_env(C_LOCALE),
            cwd=tmp_path)
    lines = clean(p, 1)
    assert "replay ended: 2 frames of replay-\\xc3\\xa9 played" in lines[-1], lines[-1]


@pytest.mark.slow
def test_8_non_ascii_values_and_names_in_the_c_locale():
    one_line(cli([*SIM_RUN, "--set", "estimator.kind=é"], env=_env(C_LOCALE)), 2, "estimator.kind", "'\\xe9'")
    p = cli(["check", "--driver", "sim", "--no-camera", "--set", "robot.arms[0].name=linké"], env=_env(C_LOCALE))
    lines = clean(p, 0)
    assert "arm 'link\\xe9'" in p.stderr + p.stdout and lines[-1].startswith("next: ")


@pytest.mark.slow
def test_8_a_yaml_number_of_5000_digits(tmp_path):
    (tmp_path / "big.yaml").write_text("loop:\n  rate_hz: " + "1" * 5000 + "\n")
    one_line(cli(["config", "--config", tmp_path / "big.yaml"]), 2, "big.yaml", "5000 digits", "line 2")
    one_line(cli(["config", "--set", "loop.rate_hz=" + "1" * 5000]), 2, "--set", "5000 digits")


def _edited_log(src: Path, dst: Path, edit) -> Path:
    rows = [json.loads(x) for x in src.read_text().splitlines()]
    cycles = [r for r in rows if r["type"] == "cycle"]
    for i, r in enumerate(cycles):
        edit(i, r)
    dst.write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    return dst


@pytest.mark.slow
@needs_rerun
def test_8_view_of_a_log_with_1e308_times(run_log, tmp_path):
    def far(i, r):
        if i % 2:
            r["t"] = 1e308
    log = _edited_log(run_log, tmp_path / "far.jsonl", far)
    with open(log, "a") as fh:
        fh.write(json.dumps({"type": "event", "name": "phase", "t": 1e308, "wall": 1e308}) + "\n")
    p = cli(["view", log, "--save", tmp_path / "far.rrd"])
    clean(p, 0)
    assert "without a time within" in p.stdout and (tmp_path / "far.rrd").stat().st_size > 0


@pytest.mark.slow
def test_8_plot_of_a_log_with_nan_and_1e308_values(run_log, tmp_path):
    def nan(i, r):
        r.update(t3=float("nan"), e=float("nan"), cond=float("nan"), segment=float("nan"), compute=float("nan"))
        if r.get("sent"):
            r["sent"] = [float("nan")] * len(r["sent"])

    def huge(i, r):
        r.update(e=1e308, cond=1e308, t3=-1e308, segment=1e308, frame_age=1e308)
        if r.get("c"):
            r["c"] = [[1e308, -1e308]] * len(r["c"])
        if r.get("sent"):
            r["sent"] = [1e308] * len(r["sent"])

    for name, edit in (("nan", nan), ("huge", huge)):
        log = _edited_log(run_log, tmp_path / f"{name}.jsonl", edit)
        p = cli(["plot", log, "--out", tmp_path / name])
        clean(p, 0)
        assert (tmp_path / name / "t3_commands.png").stat().st_size > 0


@pytest.mark.slow
def test_8_run_from_a_deleted_folder(tmp_path):
    gone = tmp_path / "gone"
    gone.mkdir()

    def enter_and_delete():
        os.chdir(gone)
        os.rmdir(gone)

    p = cli([*SIM_RUN, "--max-seconds", "1"], preexec=enter_and_delete)
    one_line(p, 2, "current folder no longer exists")


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="RLIMIT_AS as Linux counts it")
def test_8_ulimit_v_names_the_limit(tmp_path):
    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (1_000_000 * 1024, 1_000_000 * 1024))

    runs = tmp_path / "runs"
    p = cli([*SIM_RUN, "--max-seconds", "2", "--log-dir", runs], preexec=limit)
    one_line(p, 2, "cannot load torch", "ulimit -v 976 MB", "raise the limit")
    assert not list(runs.glob("*/run.jsonl"))  # refused before the run: nothing recorded, nothing connected


# --- 9: a FIFO among the photographs ------------------------------------------------------------------------

@pytest.mark.slow
def test_9_a_fifo_named_a_jpg_is_skipped_in_one_line(tmp_path):
    labelled_photo(tmp_path, "b")
    os.mkfifo(tmp_path / "a.jpg")
    (tmp_path / "a.txt").write_text("2 1 1 5 5\n")
    t0 = time.monotonic()
    p = cli(["bench", "photos", tmp_path, "--repeat", "1"], timeout=240)
    assert time.monotonic() - t0 < 200
    lines = clean(p, 0)
    assert len(lines) == 1 and "skipped" in lines[0] and "a.jpg: a pipe (FIFO), not a file" in lines[0], lines
    assert "right   1" in p.stdout


# --- 10: a signal in a command's last moments ----------------------------------------------------------------

F_SETPIPE_SZ, F_GETPIPE_SZ = 1031, 1032  # fcntl(2), Linux


def _blocked_in_write(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/wchan") as fh:
            return "pipe" in fh.read()
    except OSError:
        return False


def _output(args, tmp_path) -> bytes:
    """The command's stdout and stderr in one pipe, in order (unbuffered), for a run without a signal."""
    p = subprocess.run([sys.executable, "-m", "rodservo.cli", *args], stdout=subprocess.PIPE,
                       stderr=subprocess.STDOUT, env=_env({"PYTHONUNBUFFERED": "1"}), cwd=tmp_path, timeout=300)
    assert p.returncode == 0, p.stdout.decode(errors="replace")[-2000:]
    return p.stdout


SIGNAL_CASES = {
    "train": (["train", "--data", "{data}", "--out", "{tmp}/m.pt", "--features", "pca", "--no-progress", "--seed", "3"],
              "model usable by 'rodservo run'", signal.SIGINT),
    "collect": (["collect", "--out", "{tmp}/c", "--samples", "40", "--chunk-size", "40", "--no-progress"],
                "collected 40 samples", signal.SIGTERM),
    "home": (["home", "--driver", "sim"], "home: completed", signal.SIGINT),
}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from test_command_matrix import _dataset

    return _dataset(tmp_path_factory.mktemp("data") / "d")


def _argv(name, dataset, tmp_path):
    args, marker, sig = SIGNAL_CASES[name]
    return [a.format(data=dataset, tmp=tmp_path) for a in args], marker, sig


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc/PID/wchan, F_SETPIPE_SZ")
@pytest.mark.parametrize("name", list(SIGNAL_CASES))
def test_10_a_signal_after_the_last_figures_while_the_command_ends(name, dataset, tmp_path):
    """The signal arrives while the command writes its `next:` line, after its figures: the
    command's stdout and stderr go into one pipe that the test fills beforehand so that everything
    up to the figures' line fits and the next line does not (measured on a first run of the same
    command); the write blocks (the kernel says so in /proc/PID/wchan), then the signal comes."""
    import fcntl

    args, marker, sig = _argv(name, dataset, tmp_path / "a")
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    out = _output(args, tmp_path / "a")
    end = out.index(marker.encode())
    end = out.index(b"\n", end) + 1  # the figures' line, whole
    following = out[end:].split(b"\n", 1)[0]
    assert following.startswith(b"next: "), out[-2000:]
    args, _, _ = _argv(name, dataset, tmp_path / "b")  # (the same length of names: the same bytes before)
    r, w = os.pipe()
    fcntl.fcntl(w, F_SETPIPE_SZ, 65536)
    room = end + len(following) // 2  # the figures fit (a few digits may differ), the next line does not
    os.write(w, b"\0" * (fcntl.fcntl(w, F_GETPIPE_SZ) - room))
    proc = subprocess.Popen([sys.executable, "-m", "rodservo.cli", *args], stdout=w, stderr=w,
                            env=_env({"PYTHONUNBUFFERED": "1"}), cwd=tmp_path / "b")
    os.close(w)
    try:
        t0 = time.monotonic()
        while proc.poll() is None and time.monotonic() - t0 < 240:
            if _blocked_in_write(proc.pid):
                time.sleep(0.3)  # still blocked: on its next line, the figures written
                if _blocked_in_write(proc.pid):
                    break
            time.sleep(0.05)
        assert proc.poll() is None, "the command ended without blocking on its next line"
        proc.send_signal(sig)
        time.sleep(0.3)
    finally:
        data = b""
        while True:
            chunk = os.read(r, 65536)
            if not chunk:
                break
            data += chunk
        os.close(r)
        proc.wait(timeout=120)
    text = data.replace(b"\0", b"").decode(errors="replace")
    lines = [x for x in text.splitlines() if x.strip()]
    assert marker in text, text[-2000:]
    assert proc.returncode == 1, f"exit {proc.returncode}:\n{text[-2000:]}"
    assert "Traceback" not in text and lines[-1] == f"rodservo: interrupted by {sig.name}", lines[-3:]


LINGER = r"""
import runpy, sys, threading, time
def linger():  # a library's thread that the interpreter joins at its shutdown, 3 s after the command returned
    while threading.main_thread().is_alive():
        time.sleep(0.02)
    time.sleep(3.0)
threading.Thread(target=linger).start()
sys.argv = ["rodservo"] + sys.argv[1:]
runpy.run_module("rodservo.cli", run_name="__main__", alter_sys=True)
"""


@pytest.mark.slow
@pytest.mark.parametrize("name", list(SIGNAL_CASES))
def test_10_a_signal_during_the_interpreters_shutdown(name, dataset, tmp_path):
    """The signal arrives after the command returned, while the interpreter shuts down (here a
    thread of 3 s keeps it there, as library threads and exit handlers do: the window where
    `train` gave -2 and `collect` -15): exit 1 with its line, as in the middle of the run."""
    args, _marker, sig = _argv(name, dataset, tmp_path)
    proc = subprocess.Popen([sys.executable, "-c", LINGER, *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            env=_env({"PYTHONUNBUFFERED": "1"}), cwd=tmp_path)
    lines = []
    for raw in proc.stderr:
        lines.append(raw.decode(errors="replace").rstrip("\n"))
        if lines[-1].startswith("next: "):
            time.sleep(0.5)  # the command has returned: the interpreter waits for the thread
            proc.send_signal(sig)
    proc.wait(timeout=120)
    text = "\n".join(lines)
    assert proc.returncode == 1, f"exit {proc.returncode}:\n{text[-2000:]}"
    assert "Traceback" not in text and lines[-1] == f"rodservo: interrupted by {sig.name}", lines[-3:]


# --- 11: Rerun's web server ends with rodservo ---------------------------------------------------------------

def _free_port_pair() -> int:
    import socket

    for _ in range(50):
        port = int(np.random.default_rng().integers(20000, 60000))
        ok = True
        for p in (port, port + 1):
            with socket.socket() as s:
                try:
                    s.bind(("127.0.0.1", p))
                except OSError:
                    ok = False
        if ok:
            return port
    pytest.skip("no free port pair")


def _viewer_env(tmp_path, tag):
    return _env({"XDG_CONFIG_HOME": str(tmp_path / "xdg-config"), "XDG_DATA_HOME": str(tmp_path / "xdg-data"),
                 "PYTHONUNBUFFERED": "1"}, tag=tag)


def _start_with_viewer(args, tmp_path, tag):
    proc = subprocess.Popen([sys.executable, "-m", "rodservo.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, env=_viewer_env(tmp_path, tag), cwd=tmp_path, text=True)
    seen = []
    for line in proc.stdout:
        seen.append(line)
        if "web viewer at" in line:
            break
    assert any("web viewer at" in x for x in seen), "".join(seen)[-2000:]
    assert any("rerun" in row for row in leftovers(tag)), leftovers(tag)  # the server runs, as rodservo's child
    return proc, seen


@pytest.mark.slow
@needs_rerun
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc")
@pytest.mark.parametrize("how", ["end", "sigterm", "kill -9"])
def test_11_the_web_viewer_ends_with_the_run(how, tmp_path):
    tag = uuid.uuid4().hex
    port = _free_port_pair()
    seconds = "4" if how == "end" else "120"
    args = ["run", "--driver", "sim", "--no-status", "--quiet", "--max-seconds", seconds, "--log-dir",
            str(tmp_path / "runs"), "--view", "web", "--view-port", str(port)]
    proc, seen = _start_with_viewer(args, tmp_path, tag)
    try:
        if how == "sigterm":
            time.sleep(1.0)
            proc.send_signal(signal.SIGTERM)
        elif how == "kill -9":
            time.sleep(1.0)
            proc.kill()
        rest = proc.stdout.read()
        proc.wait(timeout=120)
        if how == "end":
            assert proc.returncode in (0, 3), "".join(seen) + rest
        elif how == "sigterm":
            assert proc.returncode == 1 and "interrupted by SIGTERM" in rest, rest
        else:
            assert proc.returncode == -signal.SIGKILL
        no_leftovers(tag, within_s=10.0)  # the server, the viewer's worker, the camera process: all gone
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for row in leftovers(tag):
            os.kill(int(row.split()[0]), signal.SIGKILL)


@pytest.mark.slow
@needs_rerun
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc")
def test_11_view_keeps_its_web_viewer_until_ctrl_c_then_ends_it(run_log, tmp_path):
    tag = uuid.uuid4().hex
    port = _free_port_pair()
    proc = subprocess.Popen([sys.executable, "-m", "rodservo.cli", "view", str(run_log), "--open", "web", "--port",
                             str(port)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            env=_viewer_env(tmp_path, tag), cwd=tmp_path, text=True)
    try:
        lines = []
        for line in proc.stdout:
            lines.append(line)
            if "Ctrl-C when done" in line:
                break
        time.sleep(1.0)
        assert proc.poll() is None and any("rerun" in row for row in leftovers(tag)), "".join(lines)
        proc.send_signal(signal.SIGINT)
        rest = proc.stdout.read()
        proc.wait(timeout=60)
        assert proc.returncode == 1 and rest.strip().splitlines()[-1] == "rodservo: interrupted by SIGINT", rest
        no_leftovers(tag)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for row in leftovers(tag):
            os.kill(int(row.split()[0]), signal.SIGKILL)


@pytest.mark.slow
def test_11_a_child_started_by_rodservo_dies_with_it_on_kill_9(tmp_path):
    """`rodservo.children.spawn` at its own level: the parent-death signal set by the trampoline
    (survives the exec), the child in its own process group."""
    if not sys.platform.startswith("linux"):
        pytest.skip("prctl(PR_SET_PDEATHSIG) is Linux")
    tag = uuid.uuid4().hex
    parent = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; from rodservo import children\n"
        "p = children.spawn(['/bin/sleep', '300'])\n"
        "print(p.pid, flush=True); time.sleep(300)")], stdout=subprocess.PIPE, env=_env(tag=tag), text=True)
    try:
        child = int(parent.stdout.readline())
        t0 = time.monotonic()
        while time.monotonic() - t0 < 10:  # the trampoline has exec'd the program
            with open(f"/proc/{child}/cmdline", "rb") as fh:
                if fh.read().startswith(b"/bin/sleep"):
                    break
            time.sleep(0.02)
        assert os.getpgid(child) == child  # its own group: Ctrl-C at the terminal goes to rodservo only
        parent.kill()
        parent.wait()
        no_leftovers(tag, within_s=5.0)
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()


# --- 12: the packaged config's example addresses ------------------------------------------------------------

@pytest.mark.slow
def test_12_the_example_addresses_are_never_dialled(tmp_path):
    for args in (["run", "--driver", "ur5", "--camera", "sim", "--no-status"],
                 ["run", "--config", CONFIG, "--camera", "sim", "--no-status"], ["check", "--config", CONFIG]):
        p = cli([*args, "--log-dir", tmp_path / "runs"] if args[0] == "run" else args)
        one_line(p, 2, "robot.arms[0].host (arm 'left')", "192.0.2.101", "example address", "never dialled",
                 "--arm-host left=IP --arm-host right=IP")
    assert not (tmp_path / "runs").exists()
    from rodservo.config import load_config
    from rodservo.config.schema import Config

    for cfg in (Config(), load_config(CONFIG), load_config(ROOT / "config" / "sim.yaml")):
        assert [a.host for a in cfg.robot.arms] == ["192.0.2.101", "192.0.2.102"]  # RFC 5737 TEST-NET-1


@pytest.mark.slow
@needs_ur_rtde
def test_12_one_real_arm_and_one_placeholder_connects_to_neither(make_pair, tmp_path):
    pair = make_pair()
    p = cli(["run", "--config", CONFIG, "--camera", "sim", "--no-status", "--arm-host",
             f"right={pair.hosts['right']}", "--log-dir", tmp_path / "runs"])
    one_line(p, 2, "(arm 'left')", "example address")
    time.sleep(0.5)
    reached = [r for r in pair["right"].records() if r.get("kind") != "event" or r.get("event") != "started"]
    assert reached == [], reached  # nothing reached the real (fake) arm either


# --- 13: the smaller ones --------------------------------------------------------------------------------------

def _huge_png(path: Path, w: int, h: int) -> None:
    """A real 8-bit RGB PNG of w x h black pixels, streamed (a few MB on disk, w*h*3 bytes decoded)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    comp = zlib.compressobj(6)
    rows = (b"\0" + b"\0" * (3 * w)) * 250
    with open(path, "wb") as fh:
        fh.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)))
        data = b"".join(comp.compress(rows) for _ in range(h // 250)) + comp.flush()
        fh.write(chunk(b"IDAT", data) + chunk(b"IEND", b""))


@pytest.mark.slow
def test_13_a_20000_px_png_is_skipped_from_its_header(tmp_path):
    labelled_photo(tmp_path, "a")
    _huge_png(tmp_path / "b.png", 20000, 20000)
    (tmp_path / "b.txt").write_text("2 10 10 500 500\n")
    wrapper = ("import resource, subprocess, sys\n"
               "r = subprocess.run(sys.argv[1:])\n"
               "print('maxrss_kb', resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, file=sys.stderr)\n"
               "sys.exit(r.returncode)")
    p = subprocess.run([sys.executable, "-c", wrapper, sys.executable, "-m", "rodservo.cli", "bench", "photos",
                        str(tmp_path), "--repeat", "1"], capture_output=True, text=True, env=_env(), timeout=300)
    lines = clean(p, 0)
    maxrss_mb = int(lines[-1].split()[1]) / 1024
    assert "b.png: 20000x20000 px, above the 16.7772 Mpx" in lines[0], lines
    assert maxrss_mb < 1000, f"{maxrss_mb:.0f} MB: the photograph was decoded (7.9 GB before)"
    assert "right   1" in p.stdout


def _read_only_home(tmp_path) -> str:
    if os.geteuid() != 0:
        home = tmp_path / "home"
        home.mkdir()
        home.chmod(0o555)
        return str(home)
    for cand in ("/sys/kernel", "/proc/sys"):  # root writes through a mode: a file system that refuses everyone
        try:
            os.mkdir(os.path.join(cand, ".rodservo-probe"))
            os.rmdir(os.path.join(cand, ".rodservo-probe"))
        except OSError:
            return cand
    pytest.skip("no read-only folder to be HOME")


@pytest.mark.slow
@needs_rerun
def test_13_view_save_with_a_read_only_home(run_log, tmp_path):
    env = _env({"HOME": _read_only_home(tmp_path)})
    env.pop("XDG_CONFIG_HOME", None)
    env.pop("XDG_DATA_HOME", None)
    p = cli(["view", run_log, "--save", tmp_path / "r.rrd"], env=env)
    clean(p, 0)
    assert "Rerun runs with private settings, analytics off" in p.stdout, p.stdout
    assert (tmp_path / "r.rrd").stat().st_size > 0
    private = [w for w in p.stdout.split() if "rodservo-rerun-" in w][0]
    assert not os.path.exists(private)  # removed at exit


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["latin1", "c_locale"])
def test_13_next_hints_paste_back_to_the_same_bytes(kind, tmp_path):
    mark, env = (b"\xe9", _env()) if kind == "latin1" else ("é".encode(), _env(C_LOCALE))
    out = tmp_path / os.fsdecode(b"lab " + mark + b".yaml")  # a space and the byte
    p = cli(["init", "--config", "sim.yaml", "--out", out], env=env, cwd=tmp_path)
    hint = clean(p, 0)[-1]
    assert hint.startswith("next: rodservo run --config ") and "\\udc" not in hint, hint
    word = hint.split("--config ", 1)[1].split("   (")[0]
    pasted = subprocess.run(["bash", "-c", f"printf '%s' {word}"], capture_output=True, timeout=30).stdout
    assert pasted == os.fsencode(out.name), (hint, pasted)  # (written here: the hint names it as here)


@pytest.mark.slow
def test_13_home_speed_has_a_floor():
    one_line(cli(["home", "--driver", "sim", "--speed", "1e-9"]), 2, "--speed", "a fraction from 0.05 to 1")
    clean(cli(["home", "--driver", "sim", "--speed", "0.05"]), 0)
