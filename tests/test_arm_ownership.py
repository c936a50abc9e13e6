"""The arms, second round (issue 19, items 1-7): one owner per arm, addresses compared as IPs, a
verified stop, no start outside the envelope, a stall stops the run, a failed connect stops
what connected, controller faults in one line.

Hardware in the loop: `rodservo run` / the ur5 driver with the REAL ur_rtde wheel against the
project's fake UR controllers (own processes, random loopback addresses), which record every
command they receive with its time (CLOCK_MONOTONIC, comparable with this process's)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from ur_fixtures import needs_ur_rtde, robot_config, wait_until

from rodservo.drivers import ownership

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config" / "dual_ur5.yaml"
BOUND_S = 0.5  # robot.stop_timeout_s
# This CI VM stalls processes for up to ~130 ms now and then (as in test_hil_ur5.py's convergence run)
WIDE = ["--set", "robot.ur5.watchdog_hz=4", "--set", "robot.ur5.call_timeout_s=0.25",
        "--set", "robot.ur5.stale_timeout_s=0.3", "--set", "robot.max_state_age_s=0.3"]


def _env():
    return dict(os.environ, PYTHONPATH=str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", ""))


def _run_argv(pair, tmp: Path, name: str, *extra, hosts=None, seconds=90) -> list[str]:
    hosts = hosts or pair.hosts
    return [sys.executable, "-m", "rodservo.cli", "run", "--config", str(CONFIG), "--camera", "sim", "--no-status",
            "--max-seconds", str(seconds), "--summary-json", str(tmp / f"{name}.json"), "--log-dir", str(tmp / name),
            "--set", "camera.sim.preset=ideal", "--arm-host", f"left={hosts['left']}",
            "--arm-host", f"right={hosts['right']}", *WIDE, *extra]


def _last_line(stderr: str) -> str:
    lines = [x for x in stderr.splitlines() if x.strip() and not x.startswith(("RTDE", "Reconnect", "boost"))]
    return lines[-1] if lines else ""


def _assert_one_line(p, code: int, *words: str) -> str:
    assert "Traceback" not in p.stderr and "internal error" not in p.stderr, p.stderr[-3000:]
    assert p.returncode == code, f"exit {p.returncode} (expected {code}):\n{p.stderr[-3000:]}"
    last = _last_line(p.stderr)
    for w in words:
        assert w in last, f"{w!r} not in {last!r}"
    return last


def _moving(pair, p, n=10):
    def ok():
        if p.poll() is not None:
            return True
        return sum(1 for r in pair.commands("left", "speedL") if any(r["xd"])) >= n
    done, _ = wait_until(ok, 90, step=0.1)
    assert done and p.poll() is None, "the run did not get to moving the arms"


def _motion(pair, arm, since=0.0):
    return [r for r in pair.commands(arm, "speedL") if any(r["xd"]) and r["mono"] >= since]


# --- 1, 2: one owner per arm; addresses compared as IPs -------------------------------------------

@needs_ur_rtde
def test_a_second_run_on_the_same_arms_is_refused_and_the_first_converges(make_pair, tmp_path):
    """The second run names the same controllers as IPv4-mapped IPv6 addresses; it is refused
    before it connects (exit 2, one line naming the first run's process) and the first run
    converges undisturbed. The first run's summary records the measured stop."""
    pair = make_pair()
    # the first run holds its converged shape 20 s, so it still owns the arms however late a loaded PC starts the
    # second (once it had ended, the second one would connect and be refused for the arms' distance instead)
    p1 = subprocess.Popen(_run_argv(pair, tmp_path, "first", "--set", "convergence.hold_s=20"), stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True, env=_env(), cwd=tmp_path)
    try:
        _moving(pair, p1)
        scripts = {arm: len(pair[arm].records("script")) for arm in ("left", "right")}
        mapped = {arm: f"::ffff:{h}" for arm, h in pair.hosts.items()}
        t0 = time.monotonic()
        p2 = subprocess.run(_run_argv(pair, tmp_path, "second", hosts=mapped), capture_output=True, text=True,
                            timeout=120, env=_env(), cwd=tmp_path)
        line = _assert_one_line(p2, 2, "in use by process", str(p1.pid), "rodservo run")
        print(f"second run refused after {time.monotonic() - t0:.2f} s: {line}")
        # nothing of the second run reached the controllers: no second control script, no RTDE session
        assert {arm: len(pair[arm].records("script")) for arm in ("left", "right")} == scripts
        out, err = p1.communicate(timeout=150)
    finally:
        if p1.poll() is None:
            p1.kill()
            p1.wait()
    assert p1.returncode == 0, f"the first run did not converge:\n{err[-3000:]}"
    summary = json.loads((tmp_path / "first.json").read_text())
    assert summary["outcome"] == "converged" and summary["stop_confirmed"] is True
    stop = summary["stop"]
    assert stop["measured"] and stop["verified"] and stop["bound_s"] == BOUND_S
    for arm in ("left", "right"):
        a = stop["arms"][arm]
        assert a["speed_m_s"] <= 1e-4 and a["angular_rad_s"] <= 1e-3, a
        assert 0 <= a["still_after_s"] <= BOUND_S, a
        assert pair[arm].status()["velocity"] == [0.0] * 6
        print(f"first run's stop, arm '{arm}': still {a['still_after_s'] * 1000:.0f} ms after the stop "
              f"(last measured {a['speed_m_s']:.2g} m/s, {a['angular_rad_s']:.2g} rad/s)")
    assert "robots stopped True (left still" in err


@pytest.mark.parametrize("left", ["::ffff:127.0.0.2", "::ffff:7f00:2", "::FFFF:127.0.0.2"])
def test_one_controller_spelled_as_an_ipv4_mapped_address_is_refused(left, tmp_path):
    p = subprocess.run([sys.executable, "-m", "rodservo.cli", "run", "--config", str(CONFIG), "--no-status",
                        "--log-dir", str(tmp_path), "--arm-host", f"left={left}", "--arm-host", "right=127.0.0.2"],
                       capture_output=True, text=True, timeout=60, env=_env(), cwd=tmp_path)
    _assert_one_line(p, 2, "arms 'left' and 'right' both name the controller", "127.0.0.2")
    assert not list(tmp_path.iterdir()), "refused before any run folder"


def test_addresses_are_canonical_ips():
    from rodservo.config.addresses import parse_ip, resolve

    assert str(parse_ip("::ffff:7f00:2")) == str(parse_ip("::ffff:127.0.0.2")) == "127.0.0.2"
    assert resolve("::ffff:10.0.0.7", 1.0) == {"10.0.0.7"}
    assert str(parse_ip("::1")) == "::1" and parse_ip("ur5-left.lab") is None


def test_lock_refuses_a_second_owner_and_dies_with_its_process(tmp_path, monkeypatch):
    """A second driver in this process is refused, naming this process; a child that holds the
    lock and is killed with -9 leaves no lock behind."""
    monkeypatch.setenv(ownership.LOCK_DIR_ENV, str(tmp_path / "locks"))
    arms = {"left": ("10.1.2.3", {"10.1.2.3"})}
    held = ownership.acquire(arms)
    with pytest.raises(ownership.ArmInUse, match=r"arm 'left' \(controller 10\.1\.2\.3\): in use by this process"):
        ownership.acquire(arms)
    assert "this process" in ownership.owner_of("10.1.2.3")
    ownership.release(held)
    assert ownership.owner_of("10.1.2.3") is None
    child = subprocess.Popen([sys.executable, "-c", "import sys, time\nfrom rodservo.drivers import ownership\n"
                              "ownership.acquire({'left': ('h', {'10.1.2.3'})})\nprint('held', flush=True)\n"
                              "time.sleep(60)"], stdout=subprocess.PIPE, text=True, env=_env())
    try:
        assert child.stdout.readline().strip() == "held"
        with pytest.raises(ownership.ArmInUse, match=rf"in use by process {child.pid} \(.*python"):
            ownership.acquire(arms)
    finally:
        child.kill()
        child.wait()
    ownership.release(ownership.acquire(arms))  # the kernel dropped the dead process's lock


def test_lock_files_are_never_written_and_planted_links_are_refused(tmp_path, monkeypatch):
    locks = tmp_path / "locks"
    monkeypatch.setenv(ownership.LOCK_DIR_ENV, str(locks))
    victim = tmp_path / "victim"
    victim.write_text("precious")
    locks.mkdir(mode=0o700)
    (locks / ownership.lock_file_name("10.9.9.9")).symlink_to(victim)
    with pytest.raises(ownership.LockDirError, match="symlink planted"):
        ownership.acquire({"left": ("10.9.9.9", {"10.9.9.9"})})
    victim.chmod(0o600)
    os.link(victim, locks / ownership.lock_file_name("10.9.9.8"))  # a hard link: refused, the file untouched
    with pytest.raises(ownership.LockDirError, match="link planted"):
        ownership.acquire({"left": ("10.9.9.8", {"10.9.9.8"})})
    assert victim.read_text() == "precious" and (victim.stat().st_mode & 0o777) == 0o600
    link = tmp_path / "dirlink"
    link.symlink_to(locks)
    monkeypatch.setenv(ownership.LOCK_DIR_ENV, str(link))
    with pytest.raises(ownership.LockDirError, match="not a folder"):
        ownership.acquire({"left": ("10.9.9.7", {"10.9.9.7"})})
    open_dir = tmp_path / "open"
    open_dir.mkdir()
    open_dir.chmod(0o777)
    monkeypatch.setenv(ownership.LOCK_DIR_ENV, str(open_dir))
    with pytest.raises(ownership.LockDirError, match="sticky"):
        ownership.acquire({"left": ("10.9.9.6", {"10.9.9.6"})})


@needs_ur_rtde
def test_a_second_driver_is_refused_before_it_connects_and_the_first_keeps_commanding(make_pair):
    from rodservo.drivers.ur5 import UR5Driver

    pair = make_pair()
    first = UR5Driver(robot_config(pair.hosts))
    first.connect()
    try:
        scripts = len(pair["left"].records("script"))
        second = UR5Driver(robot_config({"left": f"::ffff:{pair.hosts['left']}", "right": pair.hosts["right"]}))
        t0 = time.monotonic()
        with pytest.raises(ownership.ArmInUse, match=rf"arm 'left' \(controller ::ffff:{pair.hosts['left']}\): in use "
                                                     rf"by "
                                                     rf"this process"):
            second.connect()
        assert time.monotonic() - t0 < 1.0  # refused at once, before any worker started
        second.disconnect()
        assert len(pair["left"].records("script")) == scripts
        cmd = np.array([0.005, 0.0, 0.0, 0.0, 0.005, 0.0])
        for _ in range(10):
            assert np.array_equal(first.send(cmd), cmd)
            time.sleep(1 / 30)
        state = first.read()
        assert state.healthy, state.fault_reason
        assert first.stop(0.5)
    finally:
        first.disconnect()
    assert ownership.owner_of(pair.hosts["left"]) is None and ownership.owner_of(pair.hosts["right"]) is None


def test_controller_versions():
    from rodservo.drivers.ur5 import version_problem

    assert version_problem((3, 15, 7, 106331)) == "" and version_problem((5, 17, 3, 0)) == ""
    for v in ((3, 4, 0, 0), (5, 0, 0, 0), (10, 7, 0, 0), (1, 8, 0, 0)):
        assert "is not supported" in version_problem(v), v


@needs_ur_rtde
def test_check_reports_the_owner_and_touches_nothing(make_pair, tmp_path):
    """`rodservo check` on arms another process holds: a FAIL naming it; the check opened no
    connection to the controllers (their records are empty)."""
    pair = make_pair()
    held = ownership.acquire({"right": (pair.hosts["right"], {pair.hosts["right"]})})
    try:
        p = subprocess.run([sys.executable, "-m", "rodservo.cli", "check", "--config", str(CONFIG), "--no-camera",
                            "--arm-host", f"left={pair.hosts['left']}", "--arm-host", f"right={pair.hosts['right']}"],
                           capture_output=True, text=True, timeout=120, env=_env(), cwd=tmp_path)
    finally:
        ownership.release(held)
    assert p.returncode == 1 and "Traceback" not in p.stderr, p.stderr[-2000:]
    assert f"arm 'right' (controller {pair.hosts['right']}): in use by process {os.getpid()}" in p.stderr
    for arm in ("left", "right"):
        assert not pair[arm].records("script") and not pair.commands(arm), arm


@needs_ur_rtde
def test_collect_on_arms_another_process_holds_is_refused(make_pair, tmp_path):
    """Every command that connects to the arms takes their locks in the driver's connect():
    `collect` on held arms is exit 2, one line naming the holder, nothing sent."""
    pair = make_pair()
    held = ownership.acquire({"left": (pair.hosts["left"], {pair.hosts["left"]})})
    try:
        p = subprocess.run([sys.executable, "-m", "rodservo.cli", "collect", "--config", str(CONFIG), "--camera", "sim",
                            "--samples", "20", "--chunk-size", "10", "--no-progress", "--out", str(tmp_path / "data"),
                            "--arm-host", f"left={pair.hosts['left']}", "--arm-host", f"right={pair.hosts['right']}"],
                           capture_output=True, text=True, timeout=120, env=_env(), cwd=tmp_path)
    finally:
        ownership.release(held)
    _assert_one_line(p, 2, f"arm 'left' (controller {pair.hosts['left']}): in use by process {os.getpid()}")
    for arm in ("left", "right"):
        assert not pair[arm].records("script") and not pair.commands(arm), arm


# --- 3: a verified stop ---------------------------------------------------------------------------

@pytest.mark.parametrize("key,value", [("robot.ur5.stop_deceleration", "1.0e-6"), ("robot.ur5.acceleration", "0.01"),
                                       ("robot.stop_timeout_s", "0.08")])
def test_values_that_lengthen_a_stop_have_floors(key, value, tmp_path):
    p = subprocess.run([sys.executable, "-m", "rodservo.cli", "run", "--config", str(CONFIG), "--no-status",
                        "--log-dir", str(tmp_path), "--set", f"{key}={value}"],
                       capture_output=True, text=True, timeout=60, env=_env(), cwd=tmp_path)
    _assert_one_line(p, 2, key, "robot.stop_timeout_s")


def test_a_stop_that_cannot_be_measured_is_not_confirmed():
    """The fake arms (in-process): a frozen controller's speed is unknown after the stop: the
    summary says so, stop_confirmed is false; a healthy run's stop is measured and confirmed."""
    from rodservo.clock import RealClock
    from rodservo.config.schema import Config
    from rodservo.controller.control.policy import Policy, StepInfo
    from rodservo.drivers.registry import build_rig
    from rodservo.loop import Loop, stop_text

    class Push(Policy):
        name = "push"
        needs_features = False

        def __init__(self, n):
            self.n, self.k = n, 0

        @property
        def phase(self):
            return "push"

        @property
        def done(self):
            return self.k >= self.n

        def outcome(self):
            return "completed", "pushed"

        def step(self, obs):
            self.k += 1
            return np.array([0.01, 0.0, 0.05, 0.0, 0.01, 0.0]), StepInfo("push")

    for freeze, confirmed in ((False, True), (True, False)):
        cfg = Config()
        cfg.robot.driver = "fake"
        cfg.perception.source = "truth"
        # the fake arms at 25 Hz: their state is stale after 0.2 s, not 0.05 s (this shared machine starves
        # their thread for 50 ms now and then, which ended the healthy run before its first cycle)
        cfg.robot.fake.rate_hz = 25.0
        rig = build_rig(cfg, RealClock())
        rig.robot.connect()
        rig.camera.connect()
        try:
            loop = Loop(cfg, rig.robot, rig.camera, Push(15), RealClock())
            if freeze:
                # from the first cycle on (whatever then ends the run on this busy machine, the left
                # arm's state is frozen when the stop is verified)
                loop.on_cycle = lambda lp, view, rig=rig: rig.robot.inject("left", "frozen") if lp.cycles == 1 else None
            res = loop.run()
        finally:
            rig.robot.disconnect()
            rig.camera.disconnect()
        stop = res.summary["stop"]
        assert res.summary["cycles"] >= 1
        assert res.summary["stop_confirmed"] is confirmed, (res.summary["reason"], stop)
        if freeze:
            assert stop["arms"]["left"]["still_after_s"] is None and stop["arms"]["left"]["speed_m_s"] is None
            assert "left speed unknown (no fresh state): NOT verified" in stop_text(res.summary)
        else:
            assert all(0 < a["still_after_s"] <= BOUND_S for a in stop["arms"].values()), stop
        print(f"freeze={freeze}: {stop_text(res.summary)}")


# --- 4: refuse to start outside the envelope --------------------------------------------------------

@needs_ur_rtde
@pytest.mark.parametrize("left,words", [((0.80, 0.0, 0.0), "arm 'left' pose inside its workspace"),
                                        ((0.38, 0.03, 0.0), "arm 'left' distance from start_pose")])
def test_a_start_outside_the_envelope_is_refused_before_any_motion(left, words, make_pair, tmp_path):
    pair = make_pair(poses={"left": left, "right": (0.35, 0.0, 0.0)})
    p = subprocess.run(_run_argv(pair, tmp_path, "run"), capture_output=True, text=True, timeout=150, env=_env(),
                       cwd=tmp_path)
    line = _assert_one_line(p, 2, "refusing to start", words, "nothing moved")
    print(line)
    for arm in ("left", "right"):
        assert not _motion(pair, arm), f"arm '{arm}' received a motion command"
        names = [c["name"] for c in pair.commands(arm)]
        assert "stopScript" in names, names  # the control scripts were ended on the way out
    assert pair["left"].status()["pose"][0] == pytest.approx(left[0], abs=1e-9)
    # `rodservo check` lists the same check, by the same function, as a FAIL
    c = subprocess.run([sys.executable, "-m", "rodservo.cli", "check", "--config", str(CONFIG), "--no-camera", "--json",
                        "--arm-host", f"left={pair.hosts['left']}", "--arm-host", f"right={pair.hosts['right']}"],
                       capture_output=True, text=True, timeout=120, env=_env(), cwd=tmp_path)
    assert c.returncode == 1, c.stderr[-2000:]
    fails = [r["check"] for r in json.loads(c.stdout)["checks"] if r["status"] == "FAIL"]
    assert words in fails, fails


# --- 5: a stall stops the run -----------------------------------------------------------------------

@needs_ur_rtde
def test_sigstop_for_2_s_stops_the_run(make_pair, tmp_path):
    """SIGSTOP of the run's main process for 2 s (its workers keep running and zero the
    unrenewed command); at SIGCONT the loop sees the stall and stops both arms, sending no motion
    computed from the stale state."""
    pair = make_pair()
    p = subprocess.Popen(_run_argv(pair, tmp_path, "run"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=_env(), cwd=tmp_path)
    try:
        _moving(pair, p, n=30)
        t_stop = time.monotonic()
        os.kill(p.pid, signal.SIGSTOP)
        time.sleep(2.0)
        t_cont = time.monotonic()
        os.kill(p.pid, signal.SIGCONT)
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            os.kill(p.pid, signal.SIGCONT)
            p.kill()
            p.wait()
    res = subprocess.CompletedProcess(p.args, p.returncode, out, err)
    line = _assert_one_line(res, 1, "loop stalled", "loop.max_stall_s")
    for arm in ("left", "right"):
        zero = [r for r in pair.commands(arm, "speedL", since=t_stop) if not any(r["xd"]) and r["mono"] < t_cont]
        assert zero, f"arm '{arm}': the worker did not zero the unrenewed command during the stall"
        stops = pair.commands(arm, "speedStop", since=t_cont)
        assert stops, f"arm '{arm}' got no speedStop after the stall"
        latency = stops[0]["mono"] - t_cont
        assert latency < BOUND_S, latency
        assert not _motion(pair, arm, since=t_cont), f"arm '{arm}' was moved after the stall"
        print(f"SIGSTOP 2 s, arm '{arm}': worker zeroed the command {(zero[0]['mono'] - t_stop) * 1000:.0f} ms into "
              f"the stall; speedStop {latency * 1000:.0f} ms after SIGCONT")
    summary = json.loads((tmp_path / "run.json").read_text())
    assert summary["outcome"] == "fault" and summary["stop_confirmed"] is True, summary.get("stop")
    print(line)


def test_a_stall_stops_the_loop_on_the_fake_arms():
    """The same check in-process (the fake driver): a cycle started 0.7 s late is a stall fault."""
    from rodservo.config.schema import Config
    from rodservo.session import build_session

    cfg = Config()
    cfg.robot.driver = "fake"
    s = build_session(cfg)
    s.robot.connect()
    s.camera.connect()
    try:
        loop = s.loop(on_cycle=lambda lp, view: time.sleep(0.7) if lp.cycles == 5 else None)
        res = loop.run(max_seconds=20)
    finally:
        s.robot.disconnect()
        s.camera.disconnect()
    assert res.outcome == "fault" and res.reason.startswith("loop stalled: 0.") and res.summary["cycles"] == 5, \
        res.reason


# --- 6, 7: a failed connect stops what connected; controller faults in one line ----------------

@needs_ur_rtde
def test_a_failed_connect_stops_the_arm_that_connected(make_pair):
    from rodservo.drivers.ur5 import UR5Driver
    from rodservo.errors import DriverError

    pair = make_pair(extra={"right": ["--no-script"]})
    d = UR5Driver(robot_config(pair.hosts))
    with pytest.raises(DriverError, match=r"arm 'right'.*cannot connect"):
        d.connect()
    t_fail = time.monotonic()
    # the fake controller records what it receives when it reads its socket (on a busy machine a
    # little after the worker sent it): the stop must reach it within the stop bound
    ok, _ = wait_until(lambda: [c["name"] for c in pair.commands("left")][-2:] == ["speedStop", "stopScript"],
                       BOUND_S)
    names = [c["name"] for c in pair.commands("left")]
    assert ok and "setWatchdog" in names and names[-2:] == ["speedStop", "stopScript"], names
    stop_script = pair.commands("left", "stopScript")[-1]
    assert pair["left"].status()["runtime_state"] == "STOPPED"
    print(f"left arm stopScript {(t_fail - stop_script['mono']) * 1000:.0f} ms before connect() raised")
    d.disconnect()
    assert ownership.owner_of(pair.hosts["left"]) is None  # the locks went with the failed connect


@needs_ur_rtde
def test_a_non_finite_pose_is_a_controller_fault_in_one_line(make_pair, tmp_path):
    pair = make_pair()
    p = subprocess.Popen(_run_argv(pair, tmp_path, "run"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=_env(), cwd=tmp_path)
    try:
        _moving(pair, p)
        t_fault = time.monotonic()
        assert pair["left"].command("pose nan,0,0.2,3.14159,0,0").startswith("ok")
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    res = subprocess.CompletedProcess(p.args, p.returncode, out, err)
    line = _assert_one_line(res, 1, "arm 'left'", "controller fault: non-finite TCP pose")
    stops = pair.commands("right", "speedStop", since=t_fault)
    assert stops and stops[0]["mono"] - t_fault < BOUND_S
    assert not _motion(pair, "right", since=stops[0]["mono"])
    print(f"non-finite pose: right arm speedStop {(stops[0]['mono'] - t_fault) * 1000:.0f} ms after the fault; {line}")


@needs_ur_rtde
def test_an_unsupported_controller_version_is_one_line_and_stops_the_other_arm(make_pair, tmp_path):
    pair = make_pair(extra={"left": ["--controller-version", "5.0.0.0"]})
    p = subprocess.run(_run_argv(pair, tmp_path, "run"), capture_output=True, text=True, timeout=150, env=_env(),
                       cwd=tmp_path)
    line = _assert_one_line(p, 1, "arm 'left'", "controller software 5.0.0.0 is not supported")
    print(line)
    assert "reconnecting" not in p.stderr.lower() and "segmentation" not in p.stderr.lower(), p.stderr[-2000:]
    assert not pair.commands("left"), "the library never reached the unsupported controller"
    right = [c["name"] for c in pair.commands("right")]
    if "setWatchdog" in right:  # the right arm had connected: it was stopped, not left to its watchdog
        assert "stopScript" in right, right


@needs_ur_rtde
def test_another_rtde_client_on_the_arm_is_named_as_such(make_pair):
    """ur_rtde's 'input registers are already in use ... EtherNet/IP' becomes one line saying
    another RTDE client (another rodservo?) holds the arm."""
    from rodservo.drivers.ur5 import UR5Driver
    from rodservo.errors import DriverError

    pair = make_pair()
    h = pair.hosts["left"]
    other = subprocess.Popen([sys.executable, "-c", f"import rtde_control, time\nc = rtde_control.RTDEControlInterface("
                              f"'{h}', 125.0)\nprint('connected', flush=True)\ntime.sleep(60)"],
                             stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert other.stdout.readline().strip() == "connected"
        d = UR5Driver(robot_config(pair.hosts))
        with pytest.raises(DriverError) as info:
            d.connect()
        d.disconnect()
    finally:
        other.kill()
        other.wait()
    msg = str(info.value)
    assert "arm 'left'" in msg and "another RTDE client is connected to this arm" in msg and "another rodservo" in msg
    assert "EtherNet/IP" not in msg, msg
