"""Hardware-in-the-loop with the `fake` driver: threaded arm controllers in real time.

The loop converges through the fake arms, and every injected robot fault stops all arms and
ends the run with exit code 1, a reason naming the arm, within 0.5 s of the fault.
"""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import near_target_config

from rodservo.clock import RealClock
from rodservo.drivers.fake import FAULTS
from rodservo.loop import EXIT_CONVERGED, EXIT_FAULT
from rodservo.runlog import load_run
from rodservo.session import build_session


def fake_loop(cfg):
    cfg.robot.driver = "fake"
    clock = RealClock()
    s = build_session(cfg, clock)
    s.robot.connect()
    s.camera.connect()
    return s.loop(), s


def test_loop_converges_through_the_fake_arms():
    cfg = near_target_config()
    loop, s = fake_loop(cfg)
    try:
        res = loop.run(max_seconds=40)
    finally:
        s.robot.disconnect()
    assert res.exit_code == EXIT_CONVERGED, res.reason
    assert res.summary["final_t3_px"] <= 2.0
    for arm, sat in zip(cfg.robot.arms, np.split(loop.limiter.saturation, 2), strict=False):
        rec = np.array([c for _, c in s.robot.received(arm.name)])
        assert len(rec) > 100
        assert np.all(np.abs(rec) <= sat * (1 + 1e-9))
        assert np.all(rec[-1] == 0)  # the last command each arm received is a stop


@pytest.mark.parametrize("fault", FAULTS)
def test_each_robot_fault_stops_both_arms_within_half_a_second(fault):
    cfg = near_target_config()
    loop, s = fake_loop(cfg)
    injected = []

    def inject(loop_, view):  # 1.5 s into the run (not after the connect: a loaded PC may start the loop late)
        if not injected and view.record.t >= 1.5:
            injected.append(s.robot.clock.now() - s.robot._t0)
            s.robot.inject("right", fault)

    loop.on_cycle = inject
    try:
        t0 = time.monotonic()
        res = loop.run(max_seconds=20)
    finally:
        s.robot.disconnect()
    assert res.exit_code == EXIT_FAULT
    assert res.reason.startswith("arm 'right'"), res.reason
    # time from the fault to the stop command (both arms commanded at once)
    t_fault = injected[0]
    t_stop = s.robot.stop_calls[0] - s.robot._t0
    assert t_stop - t_fault <= 0.5, f"stop {t_stop - t_fault:.3f} s after the fault"
    left = s.robot.received("left")
    assert np.all(left[-1][1] == 0), "the healthy arm must be commanded to stop"
    assert time.monotonic() - t0 < 5


def _cli(*args, **kw):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "rodservo.cli", "run", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, **kw)


NEAR = ["--set", "target.mode=pose", "--set", "target.pose=[0.36,0.012,0.08,0.34,-0.01,-0.06]"]


def test_cli_fault_exits_1_with_one_line_reason_and_keeps_the_log(tmp_path):
    p = _cli("--driver", "fake", "--no-status", "--log-dir", str(tmp_path), "--summary-json",
             str(tmp_path / "s.json"), "--inject-fault", "left:protective_stop@2", *NEAR)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 1, err
    assert "Traceback" not in err
    assert "rodservo: stopped: arm 'left': protective stop" in err
    logs = list(tmp_path.glob("*/run.jsonl"))
    run = load_run(logs[0])
    assert len(run.cycles) >= 10 and run.skipped_lines == 0  # 2 s at 30 Hz; a loaded CI machine overruns
    assert json.loads(logs[0].read_text().splitlines()[-1])["type"] == "summary"
    assert run.summary["outcome"] == "fault"


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signals_stop_the_robots_and_end_with_exit_1(tmp_path, sig):
    p = _cli("--driver", "fake", "--no-status", "--log-dir", str(tmp_path), *NEAR)
    # mid-run: once the loop has logged cycles (a fixed delay after spawning is start-up on a busy machine)
    deadline = time.monotonic() + 60
    while not any(f.read_text().count('"cycle"') >= 10 for f in tmp_path.glob("*/run.jsonl")):
        assert time.monotonic() < deadline and p.poll() is None, "the run never reached its loop"
        time.sleep(0.05)
    p.send_signal(sig)
    out, err = p.communicate(timeout=30)
    assert p.returncode == 1, err
    assert f"interrupted by {sig.name}" in err and "Traceback" not in err
    run = load_run(next(tmp_path.glob("*/run.jsonl")))
    stop = [e for e in run.events if e.get("name") == "stop"][-1]
    assert stop["confirmed"] is True
