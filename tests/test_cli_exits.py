"""Every way out of `rodservo run`, at the command line as a user meets it: one line on stderr,
no traceback, the right exit code, and — where arms were connected — a stop received by the
fake UR controllers (the real ur_rtde wheel over loopback).

Input validation (bad values, addresses, caps) is tests/test_cli_inputs.py; here: wrong
addresses at connect, a camera that does not open after the arms connected, output paths, a
disk that fills during the run, signals at every stage."""
from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from ur_fixtures import free_loopback_hosts, needs_ur_rtde, wait_until

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config" / "dual_ur5.yaml"
PCA6 = ROOT / "src" / "rodservo" / "models" / "pca_p6.pt"
NEAR = ["--set", "target.mode=pose", "--set", "target.pose=[0.36,0.012,0.08,0.34,-0.01,-0.06]"]


def _env():
    return dict(os.environ, PYTHONPATH=str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", ""))


def _run(args, timeout=120, preexec=None, **kw):
    return subprocess.run([sys.executable, "-m", "rodservo.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=_env(), cwd=ROOT, preexec_fn=preexec, **kw)


def _one_line(p, code: int, *words: str) -> str:
    err = [x for x in p.stderr.splitlines() if x.strip() and not x.startswith(("RTDE", "Reconnect", "boost"))]
    assert "Traceback" not in p.stderr, p.stderr[-3000:]
    assert p.returncode == code, f"exit {p.returncode} (expected {code}):\n{p.stderr[-3000:]}"
    last = err[-1] if err else ""
    for w in words:
        assert w in last, f"{w!r} not in {last!r}"
    return last


def _lab(pair, *extra) -> list[str]:
    return ["run", "--config", str(CONFIG), "--no-status", "--arm-host", f"left={pair.hosts['left']}",
            "--arm-host", f"right={pair.hosts['right']}", *extra]


def _stopped(pair) -> None:
    """Each fake controller ended with its control script stopped and the arm still."""
    for arm in ("left", "right"):
        ok, _ = wait_until(lambda arm=arm: pair[arm].status()["runtime_state"] == "STOPPED", 3.0)
        assert ok, f"arm {arm}: control script still running"
        assert pair[arm].status()["velocity"] == [0.0] * 6
        names = [c["name"] for c in pair.commands(arm)]
        assert "stopScript" in names, f"arm {arm}: no stopScript ({names[-5:]})"


# --- connect-time failures ---------------------------------------------------------------------

def test_wrong_robot_addresses_end_in_one_line_and_a_clean_clean_up(tmp_path):
    left, right = free_loopback_hosts(2)  # no controller there at this moment, whatever else runs on the machine
    p = _run(["run", "--config", str(CONFIG), "--camera", "sim", "--arm-host", f"left={left}", "--arm-host",
              f"right={right}", "--no-status", "--max-seconds", "5", "--log-dir", str(tmp_path)], timeout=60)
    line = _one_line(p, 1, "cannot connect", "verify the IP")
    assert line.startswith("rodservo: stopped:")
    log = next(tmp_path.glob("*/run.jsonl"))
    rows = [json.loads(x) for x in log.read_text().splitlines()]
    assert rows[0]["type"] == "header" and rows[-1]["type"] == "summary" and rows[-1]["outcome"] == "fault"


@needs_ur_rtde
@pytest.mark.parametrize("camera", [["--camera", "replay", "--set", "camera.replay.path=/nonexistent/video.mp4"],
                                    ["--camera", "opencv", "--set", "camera.device=/dev/video99"]])
def test_arms_connected_then_the_camera_fails_stops_the_scripts(camera, make_pair, tmp_path):
    pair = make_pair()
    p = _run(_lab(pair, *camera, "--set", f"features.model={PCA6}", "--log-dir", str(tmp_path)), timeout=90)
    _one_line(p, 1, "rodservo: stopped:")
    _stopped(pair)


# --- output paths: checked before anything moves -------------------------------------------------

@pytest.mark.parametrize("flag,value,word", [
    ("--log-dir", "/proc/rodservo-logs", "--log-dir"),
    ("--log-dir", "FILE", "--log-dir"),
    ("--summary-json", "/proc/x/summary.json", "--summary-json"),
    ("--summary-json", "DIR", "is a folder"),
    ("--record", "/proc/x/run.mp4", "--record"),
])
def test_bad_output_paths_are_exit_2_before_anything_moves(flag, value, word, tmp_path):
    (tmp_path / "FILE").write_text("x")
    (tmp_path / "DIR").mkdir()
    value = str(tmp_path / value) if value in ("FILE", "DIR") else value
    args = ["run", "--driver", "sim", "--no-status", "--max-seconds", "2", flag, value]
    if flag != "--log-dir":
        args += ["--log-dir", str(tmp_path / "runs")]
    p = _run(args, timeout=60)
    _one_line(p, 2, word)
    assert not list((tmp_path / "runs").glob("*/run.jsonl")) or flag == "--log-dir" or \
        all("cycle" not in x for f in (tmp_path / "runs").glob("*/run.jsonl") for x in f.read_text().splitlines())


def _limit_file_size(n_bytes: int):
    def pre():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails (EFBIG) instead of killing
        resource.setrlimit(resource.RLIMIT_FSIZE, (n_bytes, n_bytes))
    return pre


def test_a_full_disk_at_start_is_exit_2(tmp_path):
    p = _run(["run", "--driver", "sim", "--no-status", "--max-seconds", "2", "--log-dir", str(tmp_path)],
             timeout=60, preexec=_limit_file_size(200))
    _one_line(p, 2, "--log-dir", "run log", "too large")


def test_a_disk_that_fills_during_the_run_stops_it_with_one_line_and_whole_lines(tmp_path):
    p = _run(["run", "--driver", "sim", "--sim-time", "--no-status", "--max-seconds", "30", "--log-dir",
              str(tmp_path), *NEAR], timeout=120, preexec=_limit_file_size(200_000))
    _one_line(p, 1, "rodservo: stopped: run log", "too large")
    log = next(tmp_path.glob("*/run.jsonl"))
    text = log.read_text()
    assert text.endswith("\n") and len(text) <= 200_000
    rows = [json.loads(x) for x in text.splitlines()]  # every line whole
    assert rows[0]["type"] == "header" and sum(r["type"] == "cycle" for r in rows) > 20


def test_runlog_on_a_full_device_reports_no_space_and_keeps_whole_lines(tmp_path):
    from rodservo.errors import Fault
    from rodservo.runlog import RunLog

    log = RunLog("/dev/full")
    with pytest.raises(Fault, match="run log /dev/full: no space left on device"):
        log.write("header", x=1)
    log.write("cycle", t=0.0)  # after a failure: silent, the run is already stopping
    log.close()


# --- signals at any moment ------------------------------------------------------------------------

def _catches(pid: int, sig: int) -> bool:
    """The kernel's word on whether process `pid` has a handler for `sig` (/proc/PID/status SigCgt)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("SigCgt:"):
                return bool(int(line.split()[1], 16) >> (sig - 1) & 1)
    except OSError:
        pass
    return False


def test_the_stop_handlers_come_before_any_heavy_import():
    """`rodservo.cli.main` installs the stop handlers first thing; what runs before it (importing
    rodservo.cli) is the interpreter's start-up and a few standard modules, no numpy, torch or
    OpenCV — so the window in which a signal would kill the process silently is the
    interpreter's own start-up, tens of milliseconds."""
    code = ("import sys, rodservo.cli; heavy = [m for m in ('numpy', 'torch', 'cv2', 'yaml', 'rich') "
            "if m in sys.modules]; print(','.join(heavy) or 'none')")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=_env(), cwd=ROOT, timeout=60)
    assert p.returncode == 0 and p.stdout.strip() == "none", p.stdout + p.stderr


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT])
@pytest.mark.parametrize("after", [0.0, 2.5])
def test_signals_during_start_up_are_one_line_and_exit_1(sig, after, tmp_path):
    """At the first moment the process handles the signal (the kernel's SigCgt: before the
    imports and the config), or while building the session and connecting the sim rig. The
    moment is the kernel's, not a fixed delay after spawning: on a loaded machine the
    interpreter's own start-up can take longer than any delay a test picks."""
    proc = subprocess.Popen([sys.executable, "-m", "rodservo.cli", "run", "--driver", "sim", "--no-status",
                             "--log-dir", str(tmp_path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=_env(), cwd=ROOT)
    # SIGUSR2 is the last of the stop signals rodservo.signals installs (the interpreter itself
    # catches SIGINT from its start, so SIGINT's own bit says nothing about rodservo's handler)
    ok, _ = wait_until(lambda: _catches(proc.pid, signal.SIGUSR2), 60, step=0.001)
    assert ok, "the process never installed its stop handlers"
    time.sleep(after)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    p = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
    _one_line(p, 1, f"interrupted by {sig.name}")
    for log in tmp_path.glob("*/run.jsonl"):  # a run log, if it was opened, ends with a summary
        assert json.loads(log.read_text().splitlines()[-1])["type"] == "summary"


@needs_ur_rtde
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_a_signal_while_connecting_ends_the_connect_and_stops_what_connected(sig, make_pair, tmp_path):
    """The right controller never starts the control script: connect waits for it; a signal then
    ends the wait at once, the left arm's script is stopped on the way out."""
    pair = make_pair(extra={"right": ["--no-script"]})
    proc = subprocess.Popen([sys.executable, "-m", "rodservo.cli", *_lab(pair, "--camera", "sim", "--log-dir",
                                                                          str(tmp_path))],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(), cwd=ROOT)
    ok, _ = wait_until(lambda: any(c["name"] == "setWatchdog" for c in pair.commands("left")), 40, step=0.05)
    assert ok, "the left arm never connected"
    t0 = time.monotonic()
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    took = time.monotonic() - t0
    p = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
    _one_line(p, 1, f"interrupted by {sig.name}")
    assert took < 5.0, f"the signal took {took:.1f} s to end the run"
    log = next(tmp_path.glob("*/run.jsonl"))
    assert json.loads(log.read_text().splitlines()[-1])["outcome"] == "interrupted"


@pytest.mark.parametrize("sig", [signal.SIGHUP, signal.SIGQUIT])
def test_sighup_and_sigquit_mid_run_stop_the_robots_like_sigterm(sig, tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "rodservo.cli", "run", "--driver", "fake", "--no-status",
                             "--log-dir", str(tmp_path), "--summary-json", str(tmp_path / "s.json"), *NEAR],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(), cwd=ROOT)
    ok, _ = wait_until(lambda: any('"cycle"' in f.read_text() for f in tmp_path.glob("*/run.jsonl")), 60, step=0.1)
    assert ok
    time.sleep(1.0)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    p = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
    _one_line(p, 1, f"interrupted by {sig.name}")
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["outcome"] == "interrupted" and summary["stop_confirmed"] is True
