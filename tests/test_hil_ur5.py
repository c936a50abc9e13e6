"""Hardware-in-the-loop: `rodservo run --driver ur5` against two fake UR controllers.

The real ur_rtde wheel (in the driver's worker processes) talks RTDE to two fake controllers
(own processes, on two loopback addresses free at that moment, never the README's 127.0.0.2 and
127.0.0.3, where a user's own fakes may run; started at config/dual_ur5.yaml's start poses); the
simulated camera renders the rod between the grippers' *measured* poses. The fake controllers
record every command they receive, so the test checks what reached the "robots".
"""
from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from ur_fixtures import free_loopback_hosts, needs_ur_rtde, wait_until

from rodservo.config import load_config
from rodservo.testing.fake_ur import FakeURProcess, tool_down_pose

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config" / "dual_ur5.yaml"
FAULT_BOUND_S = 0.5
HOSTS: dict[str, str] = {}  # set by the `fakes` fixture: two loopback addresses free at that moment


pytestmark = [needs_ur_rtde]


@pytest.fixture
def fakes(tmp_path):
    global HOSTS
    cfg = load_config(CONFIG)
    HOSTS = dict(zip(("left", "right"), free_loopback_hosts(2), strict=True))
    record = tmp_path / "controllers.jsonl"
    started = {}
    try:
        for arm in cfg.robot.arms:
            x, y, th = arm.start_pose
            started[arm.name] = FakeURProcess(HOSTS[arm.name], tool_down_pose(x, y, th, z=0.2), record=record)
        yield cfg, started
    finally:
        for f in started.values():
            f.stop()


def _run_cmd(tmp_path, max_seconds: float, extra=()):
    cmd = [sys.executable, "-m", "rodservo.cli", "run", "--config", str(CONFIG), "--driver", "ur5",
           "--camera", "sim", "--no-status", "--max-seconds", str(max_seconds),
           "--summary-json", str(tmp_path / "summary.json"), "--log-dir", str(tmp_path / "runs"),
           # the ideal camera's frames: these tests are about the ur5 driver and the loop's exits; the
           # webcam preset's rendering (~16 ms a frame on a 2-vCPU VM, beside two fake controllers and
           # two workers) is the dry run's, tested in test_cli_run.py
           "--set", "camera.sim.preset=ideal", *extra]
    for name, host in HOSTS.items():
        cmd += ["--arm-host", f"{name}={host}"]
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return cmd, env


def _check_commands(cfg, fakes):
    """Every speedL finite, planar and within saturation; a stop after the last motion."""
    for arm in cfg.robot.arms:
        rows = fakes[arm.name].records("command")
        speedl = [r for r in rows if r["name"] == "speedL"]
        assert speedl, f"arm '{arm.name}' received no speedL"
        sat = arm.saturation
        for r in speedl:
            xd = r["xd"]
            assert all(math.isfinite(v) for v in xd), r
            assert xd[2] == 0.0 and xd[3] == 0.0 and xd[4] == 0.0, r  # planar: vz, wx, wy zero
            assert abs(xd[0]) <= sat[0] * (1 + 1e-6) and abs(xd[1]) <= sat[1] * (1 + 1e-6), r
            assert abs(xd[5]) <= sat[2] * (1 + 1e-6), r
            assert r["time"] == cfg.robot.ur5.speedl_time, r
            # motion at the configured acceleration; the zero speedL of a stop at the stop deceleration
            assert r["acceleration"] == (cfg.robot.ur5.acceleration if any(xd) else r["acceleration"]), r
        assert any(any(r["xd"]) for r in speedl), f"arm '{arm.name}' was never moved"
        i_last_motion = max(i for i, r in enumerate(rows) if r["name"] == "speedL" and any(r["xd"]))
        after = [r["name"] for r in rows[i_last_motion + 1:]]
        assert "speedStop" in after, f"arm '{arm.name}': no speedStop after the last motion ({after[-5:]})"
        yield arm.name, len(speedl), rows


def test_hil_run_converges_and_every_command_is_within_limits(fakes, tmp_path):
    cfg, started = fakes
    # This CI VM stalls processes for up to ~130 ms now and then; the default 100 ms watchdog and
    # worker bound then stop the arms (safely) mid-run. The convergence run widens them to 250 ms;
    # the fault tests below and tests/test_ur5_driver.py keep the defaults.
    cmd, env = _run_cmd(tmp_path, 90, ["--set", "robot.ur5.watchdog_hz=4", "--set", "robot.ur5.call_timeout_s=0.25",
                                       "--set", "robot.ur5.stale_timeout_s=0.3",
                                       "--set", "robot.max_state_age_s=0.3"])
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=150, env=env, cwd=tmp_path)
    tail = "\n".join(line for line in p.stderr.splitlines() if not line.startswith("RTDE"))[-3000:]
    assert p.returncode == 0, f"rodservo run exited {p.returncode}:\n{tail}"
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["outcome"] == "converged", summary
    assert summary["stop_confirmed"] is True
    cc = summary.get("cycle_compute_s", {})
    print(f"converged: duration {summary['duration_s']:.1f} s, cycles {summary['cycles']}, "
          f"final T3 {summary.get('final_t3_px')}, overruns {summary['overruns']}, cycle p99 {cc.get('p99')}")
    for name, n, rows in _check_commands(cfg, started):
        print(f"{name}: {n} speedL, all within saturation; last: {[r['name'] for r in rows[-3:]]}")
    for f in started.values():  # the arms were left stopped, the control scripts ended
        st = f.status()
        assert st["velocity"] == [0.0] * 6 and st["runtime_state"] == "STOPPED"


@pytest.mark.parametrize("fault,words", [("protective_stop", "protective stop"), ("estop", "emergency stop"),
                                         ("drop 5", "connection"), ("die", "connection"),
                                         ("freeze", "stale")])
def test_hil_fault_mid_run_stops_both_arms_and_exits_1(fault, words, fakes, tmp_path):
    cfg, started = fakes
    p = _start_and_wait_for_motion(fakes, tmp_path)
    try:
        t_fault = time.monotonic()
        try:
            answer = started["left"].command(fault, timeout=1.0)
        except OSError:
            answer = ""
        assert answer.startswith("ok") or fault == "die", answer
        out, err = p.communicate(timeout=30)
        t_exit = time.monotonic()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    reason = [line for line in err.splitlines() if line.startswith("rodservo: stopped:")]
    assert p.returncode == 1, err[-2000:]
    assert reason and "arm 'left'" in reason[-1] and words in reason[-1], err[-2000:]
    # the other arm was commanded to stop within the bound
    right = started["right"].records("command")
    stops = [r for r in right if r["name"] == "speedStop" and r["mono"] >= t_fault]
    assert stops, "the right arm was not stopped"
    latency = stops[0]["mono"] - t_fault
    moving_after = [r for r in right if r["name"] == "speedL" and any(r["xd"]) and r["mono"] > stops[0]["mono"]]
    assert not moving_after, "the right arm was moved after the stop"
    left_after = [r for r in started["left"].records("command") if r["name"] == "speedL" and any(r["xd"])
                  and r["mono"] > t_fault + FAULT_BOUND_S]
    assert not left_after, "the faulted arm was still commanded to move"
    print(f"{fault}: right arm speedStop {latency * 1000:.0f} ms after the fault; "
          f"process exit after {t_exit - t_fault:.2f} s; {reason[-1]}")
    assert latency < FAULT_BOUND_S


def _children(pid: int) -> list[int]:
    """The ur5 worker processes of `pid`, oldest first."""
    from rodservo.bench.loop import worker_pids

    return worker_pids(pid)


def _start_and_wait_for_motion(fakes, tmp_path, extra=()):
    cfg, started = fakes
    cmd, env = _run_cmd(tmp_path, 60, extra)
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path)

    def moving():
        if p.poll() is not None:
            return True
        rows = started["left"].records("command")
        return sum(1 for r in rows if r["name"] == "speedL" and any(r["xd"])) >= 30

    ok, _ = wait_until(moving, 60, step=0.1)
    assert ok and p.poll() is None, "the run did not get to moving the arms"
    return p


def _stop_after(fake, t_kill: float) -> tuple[float, str] | None:
    """(seconds after t_kill, how) of the first stop this controller received after the kill:
    a speedStop / zero speedL from the driver, or a dashboard 'stop'."""
    when = []
    for r in fake.records("command"):
        if r["mono"] > t_kill and (r["name"] == "speedStop" or (r["name"] == "speedL" and not any(r["xd"]))):
            when.append((r["mono"] - t_kill, r["name"]))
    when += [(r["mono"] - t_kill, "dashboard stop") for r in fake.records("dashboard")
             if r["mono"] > t_kill and r["line"] == "stop"]
    return min(when) if when else None


def test_hil_kill_9_of_one_worker_stops_both_arms_within_the_bound(fakes, tmp_path):
    """The dead worker's arm is stopped by rodservo itself (its dashboard, from the main process),
    the other through its worker; a slow watchdog (2.5 Hz, the lowest that robot.stop_timeout_s 0.5 s allows)
    shows it was not the watchdog."""
    cfg, started = fakes
    p = _start_and_wait_for_motion(fakes, tmp_path, ["--set", "robot.ur5.watchdog_hz=2.5"])
    try:
        workers = _children(p.pid)
        assert len(workers) >= 2, workers
        t_kill = time.monotonic()
        os.kill(workers[0], signal.SIGKILL)  # the left arm's worker (started first)
        out, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 1 and "Traceback" not in err, err[-2000:]
    assert "arm 'left'" in err and "worker" in err, err[-2000:]
    for name in ("left", "right"):
        stop = _stop_after(started[name], t_kill)
        assert stop is not None, f"arm '{name}' received no stop"
        assert stop[0] < FAULT_BOUND_S, f"arm '{name}': {stop}"
        print(f"kill -9 of the left worker: arm '{name}' stopped {stop[0] * 1000:.0f} ms later ({stop[1]})")
    first = _stop_after(started["left"], t_kill)
    assert first[1] == "dashboard stop"  # rodservo's own stop, not the watchdog's
    assert not [e for e in started["left"].records("event") if e.get("event") == "watchdog"
                and e["mono"] - t_kill < first[0]]


def test_hil_kill_9_of_the_main_process_stops_both_arms_within_the_bound(fakes, tmp_path):
    """The workers see their parent gone and stop their arms."""
    cfg, started = fakes
    p = _start_and_wait_for_motion(fakes, tmp_path, ["--set", "robot.ur5.watchdog_hz=2.5"])
    t_kill = time.monotonic()
    p.kill()
    p.communicate(timeout=30)
    for name in ("left", "right"):
        ok, _ = wait_until(lambda name=name: _stop_after(started[name], t_kill) is not None, 2.0)
        stop = _stop_after(started[name], t_kill)
        assert stop is not None, f"arm '{name}' received no stop"
        assert stop[0] < FAULT_BOUND_S, f"arm '{name}': {stop}"
        print(f"kill -9 of the main process: arm '{name}' stopped {stop[0] * 1000:.0f} ms later ({stop[1]})")


def test_hil_disk_full_mid_run_stops_both_arms_with_one_line(fakes, tmp_path):
    """The run log's file hits its size limit mid-run (an injected write error, RLIMIT_FSIZE):
    the arms are stopped, exit 1 with one line, every line written before is whole."""
    import resource

    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (400_000, 400_000))

    cfg, started = fakes
    cmd, env = _run_cmd(tmp_path, 60)
    cmd = [c for c in cmd if c != str(tmp_path / "summary.json") and c != "--summary-json"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=150, env=env, cwd=tmp_path, preexec_fn=limit)
    err = [x for x in p.stderr.splitlines() if x.startswith("rodservo:")]
    assert p.returncode == 1 and "Traceback" not in p.stderr, p.stderr[-2000:]
    assert err and "run log" in err[-1] and "too large" in err[-1], err
    log = next((tmp_path / "runs").glob("*/run.jsonl"))
    text = log.read_text()
    rows = [json.loads(x) for x in text.splitlines()]
    assert text.endswith("\n") and sum(r["type"] == "cycle" for r in rows) > 30
    for _name, _, _rows in _check_commands(cfg, started):  # a speedStop after each arm's last motion
        pass


# --- states that cannot be true (rodservo.controller.control.state_check), through the real wheel -----------

def _first_stop(fake, t: float, stop_decel: float) -> tuple[float, str] | None:
    """(mono time, how) of the first stop a controller received after `t`: a speedStop or stopScript, the
    driver's zero speedL at the stop deceleration, a dashboard `stop`, or its own watchdog."""
    found = []
    for r in fake.records():
        if r["mono"] <= t:
            continue
        if r["kind"] == "command" and r["name"] in ("speedStop", "stopScript"):
            found.append((r["mono"], r["name"]))
        elif r["kind"] == "command" and r["name"] == "speedL" and not any(r["xd"]) and r["acceleration"] == stop_decel:
            found.append((r["mono"], "zero speedL"))
        elif r["kind"] == "dashboard" and r["line"] == "stop":
            found.append((r["mono"], "dashboard stop"))
        elif r["kind"] == "event" and r["event"] == "watchdog":
            found.append((r["mono"], "watchdog"))
    return min(found) if found else None


def _assert_stopped_and_nothing_but_zero_after(cfg, started, t_fault):
    """Each arm received a stop after the fault within the bound, and no non-zero speedL after it."""
    out = {}
    for name, fake in started.items():
        stop = _first_stop(fake, t_fault, cfg.robot.ur5.stop_deceleration)
        assert stop is not None, f"arm '{name}' received no stop after the fault"
        moves = [r for r in fake.records("command") if r["name"] == "speedL" and any(r["xd"]) and r["mono"] > stop[0]]
        assert not moves, f"arm '{name}' was sent a motion {moves[0]['mono'] - stop[0]:.3f} s after its stop"
        out[name] = (stop[0] - t_fault, stop[1])
    return out


IMPLAUSIBLE = [("offset 0.1,0", "measured pose jumped"),  # the reported TCP 10 cm further in x, for good
               ("clock_step -5", "controller clock stepped back"),  # 5 s, then from there
               ("clock_step -0.05", "controller clock stepped back"),  # 50 ms: seen by the worker at 125 Hz
               ("latency 0.2", "stale"),  # every state 0.2 s late from now on
               ("drift 0.02,0", "outside its workspace box"),  # the arm moves out of its box by itself (3 s)
               ("drop 0", "connection")]  # a drop that comes back at once (ur_rtde would reconnect)


@pytest.mark.parametrize("fault,words", IMPLAUSIBLE, ids=[f for f, _ in IMPLAUSIBLE])
def test_hil_a_state_that_cannot_be_true_stops_both_arms_and_nothing_but_zero_follows(fault, words, fakes, tmp_path):
    cfg, started = fakes
    p = _start_and_wait_for_motion(fakes, tmp_path)
    try:
        t_fault = time.monotonic()
        assert started["left"].command(fault).startswith("ok")
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    time.sleep(0.6)  # what the controllers received after the exit, too
    reason = [line for line in err.splitlines() if line.startswith("rodservo: stopped:")]
    assert p.returncode == 1 and "Traceback" not in err, err[-2000:]
    assert reason and "arm 'left'" in reason[-1] and words in reason[-1], err[-2000:]
    stops = _assert_stopped_and_nothing_but_zero_after(cfg, started, t_fault)
    print(f"{fault}: {reason[-1]}; first stops {stops}")
    if fault.startswith("offset"):  # the arm, the jump and the bound named
        assert re.search(r"jumped \d+\.\d mm in \d+ ms.*at most \d+\.\d mm", reason[-1]), reason[-1]


@pytest.mark.parametrize("command", ["home", "collect"])
def test_hil_a_pose_jump_stops_home_and_collect_too(command, fakes, tmp_path):
    """The same check in every command that moves the arms: `home` must not report success."""
    cfg, started = fakes
    if command == "home":  # away from start_pose, so that home moves
        started["left"].command("pose " + ",".join(map(str, tool_down_pose(0.33, 0.02, 0.0, z=0.2))))
    cmd, env = _run_cmd(tmp_path, 60)
    cmd = [c for c in cmd if c not in ("--no-status", "--max-seconds", "60", "--summary-json",
                                       str(tmp_path / "summary.json"), "--log-dir", str(tmp_path / "runs"))]
    cmd[cmd.index("run")] = command
    if command == "collect":
        cmd += ["--samples", "3000", "--out", str(tmp_path / "data"), "--no-progress"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path)
    try:
        ok, _ = wait_until(lambda: p.poll() is not None or sum(
            1 for r in started["left"].records("command") if r["name"] == "speedL" and any(r["xd"])) >= 10, 90, 0.1)
        assert ok and p.poll() is None, "the command did not get to moving the arms"
        t_fault = time.monotonic()
        assert started["left"].command("offset 0.1,0").startswith("ok")
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    time.sleep(0.6)
    assert p.returncode == 1 and "Traceback" not in err, err[-2000:]
    assert "arm 'left'" in err and "measured pose jumped" in err, err[-2000:]
    _assert_stopped_and_nothing_but_zero_after(cfg, started, t_fault)
