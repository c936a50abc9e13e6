"""The `ur5` driver with the REAL ur_rtde wheel (in its worker processes) against fake controllers.

No mocks: two fake controllers in their own processes on loopback addresses; the driver's
workers construct the real RTDEControlInterface / RTDEReceiveInterface against them.
"""
from __future__ import annotations

import math
import time

import numpy as np
import pytest
from ur_fixtures import needs_ur_rtde, robot_config, wait_until

from rodservo.drivers.ur5 import UR5Driver, rotvec_yaw
from rodservo.errors import DriverError
from rodservo.testing.fake_ur import tool_down_pose

pytestmark = needs_ur_rtde

FAULT_BOUND_S = 0.5


def test_rotvec_yaw_matches_tool_down_pose():
    for th in np.linspace(-3.1, 3.1, 13):
        assert rotvec_yaw(tool_down_pose(0, 0, th)[3:]) == pytest.approx(th, abs=1e-12)


def test_connect_read_send_stop_disconnect(fake_pair, driver_on):
    d = driver_on()
    assert d.arm_names == ("left", "right")
    s = d.read()
    assert s.healthy, s.fault_reason
    assert s.pose_vector == pytest.approx([0.35, 0.0, 0.0, 0.35, 0.0, 0.0], abs=1e-9)
    assert not fake_pair.commands("left", "speedL")  # connect leaves the arms idle
    assert [c["min_frequency"] for c in fake_pair.commands("left", "setWatchdog")] == [d.ucfg.watchdog_hz]
    cmd = np.array([0.01, -0.005, 0.05, 0.004, 0.003, -0.02])
    t0 = time.monotonic()
    for _ in range(30):
        sent = d.send(cmd)
        assert isinstance(sent, np.ndarray) and np.array_equal(sent, cmd)
        time.sleep(1 / 30)
    dt = time.monotonic() - t0
    s = d.read()
    assert s.healthy, s.fault_reason
    expect = np.array([0.35, 0, 0, 0.35, 0, 0]) + cmd * dt
    lag = np.abs(cmd) ** 2 / (2 * d.ucfg.acceleration)  # ramp-up at the speedL acceleration
    assert np.all(np.abs(s.pose_vector - (expect - np.sign(cmd) * lag)) < 2.5e-3), (s.pose_vector, expect)
    left = fake_pair.commands("left", "speedL")
    right = fake_pair.commands("right", "speedL")
    assert len(left) >= 30 and len(right) >= 30
    assert left[0]["xd"] == [0.01, -0.005, 0.0, 0.0, 0.0, 0.05]
    assert right[0]["xd"] == [0.004, 0.003, 0.0, 0.0, 0.0, -0.02]
    assert left[0]["acceleration"] == d.ucfg.acceleration and left[0]["time"] == d.ucfg.speedl_time
    t0 = time.monotonic()
    assert d.stop(0.5)
    assert time.monotonic() - t0 < 0.5
    for arm in ("left", "right"):
        last = fake_pair.commands(arm)[-1]
        assert last["name"] == "speedStop"
    time.sleep(0.3)
    for arm in ("left", "right"):
        assert fake_pair[arm].status()["velocity"] == [0.0] * 6
    assert d.read().healthy  # idle after stop: the worker keeps the watchdog fed
    d.connect()  # idempotent
    d.disconnect()
    d.disconnect()  # idempotent
    for arm in ("left", "right"):
        assert fake_pair[arm].status()["runtime_state"] == "STOPPED"  # scripts stopped
        assert fake_pair.commands(arm)[-1]["name"] == "stopScript"
    with pytest.raises(DriverError):
        d.send(np.zeros(6))


def test_theta_is_unwrapped_continuously(make_pair, driver_on):
    pair = make_pair(poses={"left": (0.35, 0.0, 3.1), "right": (0.35, 0.0, -3.1)})
    cfg_poses = driver_on(pair)
    s = cfg_poses.read()
    th0 = s.pose_vector[[2, 5]]
    assert th0 == pytest.approx([3.1, -3.1], abs=1e-9)
    pair["left"].command("pose " + ",".join(map(str, tool_down_pose(0.35, 0, -3.1))))  # +0.083 rad across pi
    pair["right"].command("pose " + ",".join(map(str, tool_down_pose(0.35, 0, 3.1))))
    time.sleep(0.05)
    th = cfg_poses.read().pose_vector[[2, 5]]
    assert th == pytest.approx([2 * math.pi - 3.1, -(2 * math.pi - 3.1)], abs=1e-9)


def test_worker_replaces_a_command_that_is_not_renewed_by_zero(fake_pair, driver_on):
    """The worker checks the command's age at each keepalive tick: the zero reaches the controller
    no earlier than `command_hold_s` after the command was posted and no later than one keepalive
    period (and two polls) after that, measured at the fake controller's receive time."""
    d = driver_on()
    t_before = time.monotonic()
    d.send(np.array([0.01, 0, 0, 0.01, 0, 0]))
    t_after = time.monotonic()  # the command was posted between t_before and t_after
    time.sleep(0.4)  # the loop "hangs": no new command
    left = fake_pair.commands("left", "speedL")
    zeros = [c for c in left if c["xd"] == [0.0] * 6]
    assert zeros, "worker did not zero a stale command"
    assert zeros[0]["mono"] - t_before >= d.hold_s - 0.002, "zeroed before the hold ran out"
    assert zeros[0]["mono"] - t_after <= d.hold_s + d.ucfg.keepalive_s + 2 * d.ucfg.poll_s + 0.01
    assert fake_pair["left"].status()["velocity"] == [0.0] * 6
    st0 = d.read()
    assert st0.healthy, st0.fault_reason


def test_a_command_computed_from_a_stale_state_is_never_sent_as_new(fake_pair, driver_on):
    """The loop reads, computes, sends. A process stopped between its read and its send (SIGSTOP
    after the loop's stall check) posts a command computed from an old state: the worker ages
    it from that read, not from the post, and sends zero instead. A fresh read, then a send, goes out."""
    d = driver_on()
    d.read()
    time.sleep(d.hold_s + 0.05)  # "stopped" between the read and the send
    t0 = time.monotonic()
    d.send(np.array([0.01, 0, 0, 0.01, 0, 0]))
    time.sleep(0.3)
    moved = [c for c in fake_pair.commands("left", "speedL") if c["mono"] >= t0 and any(c["xd"])]
    assert not moved, moved
    assert fake_pair["left"].status()["velocity"] == [0.0] * 6
    d.read()
    t1 = time.monotonic()
    d.send(np.array([0.01, 0, 0, 0.01, 0, 0]))
    ok, _ = wait_until(lambda: [c for c in fake_pair.commands("left", "speedL") if c["mono"] >= t1 and any(c["xd"])],
                       1.0)
    assert ok, "a command computed from a fresh state was not sent"


def test_controller_watchdog_stops_the_arm_when_the_worker_dies(fake_pair, driver_on):
    """Without any stop() from the driver, the controller's watchdog ends the dead worker's motion."""
    d = driver_on(command_hold_s=1.0)
    for _ in range(5):
        d.send(np.array([0.01, 0, 0, 0.01, 0, 0]))
        time.sleep(0.03)
    d.kill_worker("left")
    t_kill = time.monotonic()
    s, waited = wait_until(lambda: (lambda st: st if not st.healthy else None)(d.read()), 1.0)
    assert s and "arm 'left'" in s.fault_reason and "worker" in s.fault_reason
    assert waited < FAULT_BOUND_S
    ev, waited = wait_until(lambda: fake_pair.events("left", "watchdog"), 1.0)
    assert ev, "the controller watchdog did not fire"
    assert ev[0]["mono"] - t_kill < 1.0 / d.ucfg.watchdog_hz + 0.05
    ok, _ = wait_until(lambda: fake_pair["left"].status()["velocity"] == [0.0] * 6, 0.5)
    assert ok


def test_the_driver_stops_a_dead_workers_arm_through_the_dashboard(fake_pair, driver_on):
    """The fake controller re-issues the last speedL target until a stop arrives; with a slow
    watchdog (1 Hz) it is the driver's dashboard `stop`, sent from the loop's process, that ends
    the motion, well within the bound; the other arm is stopped through its worker."""
    d = driver_on(command_hold_s=1.0, watchdog_hz=2.0)
    for _ in range(5):
        d.send(np.array([0.01, 0, 0, 0.01, 0, 0]))
        time.sleep(0.03)
    assert fake_pair["left"].status()["velocity"][0] == pytest.approx(0.01)
    d.kill_worker("left")
    t_kill = time.monotonic()
    s, _ = wait_until(lambda: (lambda st: st if not st.healthy else None)(d.read()), 1.0)
    assert s is not None
    assert d.stop(0.5)  # both confirmed: the left one by its dashboard's reply
    took = time.monotonic() - t_kill
    assert d.dashboard_stops == {"left": "Stopped"} and d.last_stop == {"left": True, "right": True}
    dash = [r for r in fake_pair["left"].records("dashboard") if r["line"] == "stop" and r["mono"] > t_kill]
    assert dash and dash[0]["mono"] - t_kill < FAULT_BOUND_S, "no dashboard stop within the bound"
    assert not [e for e in fake_pair.events("left", "watchdog") if e["mono"] < dash[0]["mono"]]  # rodservo was first
    ok, _ = wait_until(lambda: fake_pair["left"].status()["velocity"] == [0.0] * 6, 0.1)
    assert ok
    assert fake_pair.commands("right")[-1]["name"] == "speedStop"
    print(f"dead worker: unhealthy and stopped through the dashboard {took * 1000:.0f} ms after the kill")


# --- refusals -------------------------------------------------------------------------------

def test_refuses_bad_commands_and_sends_zero(fake_pair, driver_on):
    d = driver_on()
    cases = [
        (np.array([np.nan, 0, 0, 0, 0, 0]), "non-finite"),
        (np.array([0, 0, np.inf, 0, 0, 0]), "non-finite"),
        (np.array([0.0101, 0, 0, 0, 0, 0]), "saturation"),
        (np.array([0, 0, 0, 0, 0, -0.2]), "saturation"),
        (np.zeros(5), "shape"),
    ]
    for cmd, why in cases:
        sent = d.send(cmd)
        assert np.array_equal(sent, np.zeros(6)), why
        assert why in d.last_refusal
        assert "arm '" in d.last_refusal or why in ("non-finite", "shape")
    assert d.refusals == len(cases)
    # within saturation (and its tiny tolerance): sent as is
    ok = np.array([0.01, -0.01, 0.1, -0.01, 0.01, -0.1])
    assert np.array_equal(d.send(ok), ok)
    time.sleep(0.05)
    for arm in ("left", "right"):
        for c in fake_pair.commands(arm, "speedL"):
            assert all(math.isfinite(v) for v in c["xd"])
            assert abs(c["xd"][0]) <= 0.01 and abs(c["xd"][1]) <= 0.01 and abs(c["xd"][5]) <= 0.1
    d.stop(0.5)


def test_workspace_box_refuses_leaving_but_not_returning(make_pair, driver_on):
    # left at x = 0.4095: 1 mm short of workspace_max.x = 0.41 (+1 mm tolerance)
    pair = make_pair(poses={"left": (0.4095, 0.0, 0.0), "right": (0.35, 0.0, 0.0)})
    d = driver_on(pair)
    out = d.send(np.array([0.01, 0, 0, 0, 0, 0]))  # 0.4095 + 0.01 * 0.1 = 0.4105 < 0.411: allowed
    assert out[0] == 0.01
    pair["left"].command("pose " + ",".join(map(str, tool_down_pose(0.4125, 0, 0))))  # outside
    time.sleep(0.03)
    out = d.send(np.array([0.001, 0, 0, 0, 0, 0]))
    assert np.array_equal(out, np.zeros(6)) and "workspace" in d.last_refusal and "arm 'left'" in d.last_refusal
    out = d.send(np.array([-0.01, 0, 0, 0, 0, 0]))  # back inside: allowed
    assert out[0] == -0.01
    out = d.send(np.array([-0.01, 0.005, 0, 0, 0, 0]))  # inside on y, back inside on x
    assert out[1] == 0.005
    d.stop(0.5)


def test_gripper_distance_limits(make_pair, driver_on):
    # bases at x = -0.55 and 0.55 (right turned by pi): grippers at x = -0.55 + 0.35 and 0.55 - 0.41
    pair = make_pair(poses={"left": (0.35, 0.0, 0.0), "right": (0.41, 0.0, 0.0)})
    d = driver_on(pair)
    # distance = 1.1 - 0.35 - 0.41 = 0.34; config gripper_distance [0.25, 0.47]
    pair["left"].command("pose " + ",".join(map(str, tool_down_pose(0.2, 0, 0))))  # outside the box...
    d2 = d.cfg.gripper_distance
    assert d2 == [0.25, 0.47]
    time.sleep(0.03)
    # left at 0.2 -> distance 1.1 - 0.2 - 0.41 = 0.49 > 0.47: moving apart refused, together allowed
    out = d.send(np.array([0, 0, 0, -0.01, 0, 0]))  # right moves back towards its base: apart
    assert np.array_equal(out, np.zeros(6)) and "gripper distance" in d.last_refusal
    out = d.send(np.array([0.01, 0, 0, 0, 0, 0]))  # left towards the right: closer, and back into its box
    assert out[0] == 0.01
    d.stop(0.5)


# --- faults ----------------------------------------------------------------------------------

FAULTS = {
    "drop": ("drop 5", ("connection",)),
    "die": ("die", ("connection", "worker")),
    "protective_stop": ("protective_stop", ("protective stop",)),
    "estop": ("estop", ("emergency stop",)),
    "stop_program": ("stop_program", ("program not running",)),
    "slow": ("slow 0.5", ("stale",)),
    "freeze": ("freeze", ("stale", "worker")),
}


@pytest.mark.parametrize("fault", list(FAULTS))
def test_fault_makes_the_arm_unhealthy_within_bound_and_stop_still_returns(fault, fake_pair, driver_on):
    line, words = FAULTS[fault]
    d = driver_on()
    for _ in range(10):
        d.send(np.array([0.005, 0, 0, 0.005, 0, 0]))
        time.sleep(1 / 30)
    st0 = d.read()
    assert st0.healthy, st0.fault_reason
    if fault == "die":
        try:
            fake_pair["left"].command(line, timeout=0.5)
        except OSError:
            pass
    else:
        assert fake_pair["left"].command(line).startswith("ok")
    s, waited = wait_until(lambda: (lambda st: st if not st.healthy else None)(d.read()), 2.0, step=0.002)
    assert s is not None, f"{fault}: never reported unhealthy"
    assert waited < FAULT_BOUND_S, f"{fault}: reported after {waited:.3f} s"
    reason = s.fault_reason
    assert reason.startswith("arm 'left': "), reason
    assert any(w in reason for w in words), reason
    assert s.arms[1].healthy, s.arms[1].reason  # the other arm is fine
    right_before = len(fake_pair.commands("right", "speedStop"))
    t0 = time.monotonic()
    d.stop(0.5)
    took = time.monotonic() - t0
    assert took < 0.5 + 0.02, f"stop took {took:.3f} s"
    ok, _ = wait_until(lambda: len(fake_pair.commands("right", "speedStop")) > right_before, 0.5)
    assert ok, "the other arm was not commanded to stop"
    assert d.last_stop["right"] is True
    # commands after the fault: refused (zeros), never non-zero to the faulted arm
    assert np.array_equal(d.send(np.array([0.005, 0, 0, 0.005, 0, 0])), np.zeros(6))
    assert "arm 'left' is not healthy" in d.last_refusal
    print(f"{fault}: unhealthy after {waited * 1000:.0f} ms: {reason}; stop() {took * 1000:.1f} ms")
    t0 = time.monotonic()
    d.disconnect()
    assert time.monotonic() - t0 < d.ucfg.disconnect_timeout_s + 2.5


def test_script_never_started_fails_connect_naming_the_arm(make_pair):
    pair = make_pair(extra={"right": ["--no-script"]})
    d = UR5Driver(robot_config(pair.hosts))
    t0 = time.monotonic()
    with pytest.raises(DriverError, match=r"arm 'right' \(127\.[0-9.]+\): cannot connect: .*control script"):
        d.connect()
    assert time.monotonic() - t0 < d.ucfg.connect_timeout_s + 1
    d.disconnect()
    assert not pair.commands("left", "speedL")


def test_frozen_controller_bounded_by_connect_timeout(make_pair):
    pair = make_pair()
    pair["left"].command("freeze")
    d = UR5Driver(robot_config(pair.hosts, connect_timeout_s=2.0))
    t0 = time.monotonic()
    with pytest.raises(DriverError, match=r"arm 'left'.*no answer from the controller within 2 s"):
        d.connect()
    took = time.monotonic() - t0
    assert 2.0 <= took < 3.5
    d.disconnect()


def test_no_controller_at_all(make_pair):
    from ur_fixtures import free_loopback_hosts

    h = free_loopback_hosts(2)
    d = UR5Driver(robot_config({"left": h[0], "right": h[1]}, connect_timeout_s=5.0))
    with pytest.raises(DriverError, match=r"cannot connect"):
        d.connect()
    d.disconnect()


def test_no_driver_call_blocks_with_a_slow_controller(fake_pair, driver_on):
    """Measure every driver call against a controller that answers 0.3 s late."""
    d = driver_on()
    for f in ("left", "right"):
        fake_pair[f].command("slow 0.3")
    bound = d.ucfg.call_timeout_s
    durations = {"read": [], "send": [], "stop": []}
    t_end = time.monotonic() + 2.0
    while time.monotonic() < t_end:
        t0 = time.perf_counter()
        d.read()
        durations["read"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        d.send(np.array([0.001, 0, 0, 0.001, 0, 0]))
        durations["send"].append(time.perf_counter() - t0)
        time.sleep(1 / 30)
    for _ in range(5):
        t0 = time.perf_counter()
        d.stop(0.2)
        durations["stop"].append(time.perf_counter() - t0)
    print({k: f"max {max(v) * 1000:.2f} ms over {len(v)}" for k, v in durations.items()})
    assert max(durations["read"]) < bound
    assert max(durations["send"]) < bound
    assert max(durations["stop"]) < 0.2 + 0.02
    s = d.read()
    assert not s.healthy and "stale" in s.fault_reason  # 0.3 s between states > stale_timeout_s


def test_reconnect_builds_new_workers(fake_pair, driver_on):
    d = driver_on()
    pid0 = d._arms[0].proc.pid
    fake_pair["left"].command("stop_program")
    s, _ = wait_until(lambda: (lambda st: st if not st.healthy else None)(d.read()), 1.0)
    assert s and "program not running" in s.fault_reason
    d.reconnect()
    assert d._arms[0].proc.pid != pid0
    st0 = d.read()
    assert st0.healthy, st0.fault_reason
    assert len(fake_pair.events("left", "script_started")) == 2


def test_drop_with_immediate_reconnect_is_still_a_fault(fake_pair, driver_on):
    """The library would reconnect (and re-upload its script) behind our back: the driver latches instead."""
    d = driver_on()
    fake_pair["left"].command("drop 0")
    s, waited = wait_until(lambda: (lambda st: st if not st.healthy else None)(d.read()), 1.0, step=0.002)
    assert s and waited < FAULT_BOUND_S and "connection" in s.fault_reason
    time.sleep(0.3)
    assert not d.read().healthy  # latched
    assert len(fake_pair.events("left", "script_started")) == 1  # no second script behind our back


def test_worker_stops_the_arm_when_the_driver_process_dies(fake_pair, tmp_path):
    import os
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent(f"""
        import os, signal, time, numpy as np
        from tests.ur_fixtures import robot_config
        from rodservo.drivers.ur5 import UR5Driver
        if __name__ == "__main__":
            d = UR5Driver(robot_config({fake_pair.hosts!r}, command_hold_s=1.0))
            d.connect()
            for _ in range(10):
                d.send(np.array([0.01, 0, 0, 0.01, 0, 0]))
                time.sleep(0.03)
            print("KILL", time.monotonic(), flush=True)
            os.kill(os.getpid(), signal.SIGKILL)
    """)
    script = tmp_path / "victim.py"
    script.write_text(code)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    p = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60, cwd=root,
                       env=dict(os.environ, PYTHONPATH=os.path.join(root, "src") + os.pathsep + root))
    t_kill = float([ln for ln in p.stdout.splitlines() if ln.startswith("KILL")][0].split()[1])
    for arm in ("left", "right"):
        stops, _ = wait_until(lambda arm=arm: [c for c in fake_pair.commands(arm, "speedStop") if c["mono"] > t_kill],
                              2.0)
        assert stops, f"arm '{arm}' not stopped after its driver died"
        assert stops[0]["mono"] - t_kill < 0.1
        ok, _ = wait_until(lambda arm=arm: fake_pair[arm].status()["velocity"] == [0.0] * 6, 1.0)
        assert ok


def _check_cmd(pair, *extra):
    import os
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    cmd = [sys.executable, "-m", "rodservo.cli", "check", "--config", os.path.join(root, "config", "dual_ur5.yaml"),
           "--arm-host", f"left={pair.hosts['left']}", "--arm-host", f"right={pair.hosts['right']}", *extra]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=root,
                          env=dict(os.environ, PYTHONPATH=os.path.join(root, "src")))


def test_check_command_reports_and_moves_nothing(fake_pair):
    p = _check_cmd(fake_pair, "--camera", "sim")
    assert p.returncode == 0, p.stderr[-2000:]
    assert "all OK" in p.stderr and "OK   arm 'left' state" in p.stderr and "camera (sim)" in p.stderr
    for arm in ("left", "right"):
        names = {c["name"] for c in fake_pair.commands(arm)}
        assert "speedL" not in names, names  # nothing was moved
        assert fake_pair[arm].status()["runtime_state"] == "STOPPED"  # script stopped on the way out


def test_check_command_fails_on_a_protective_stop_naming_the_arm(fake_pair):
    fake_pair["right"].command("protective_stop")
    p = _check_cmd(fake_pair, "--no-camera", "--json")
    assert p.returncode == 1
    import json

    res = json.loads(p.stdout)
    assert not res["ok"]
    fails = [r for r in res["checks"] if r["status"] == "FAIL"]
    assert any("arm 'right'" in r["check"] or "arm 'right'" in r["detail"] for r in fails), fails
