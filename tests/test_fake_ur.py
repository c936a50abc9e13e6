"""The loopback fake UR controller, driven by the REAL ur_rtde wheel (no mocks)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
from ur_fixtures import free_loopback_hosts, needs_ur_rtde, wait_until

from rodservo.testing.fake_ur import FakeURProcess, matrix_to_rotvec, rotvec_to_matrix, tool_down_pose, yaw_of_rotvec


@pytest.mark.parametrize("theta", [-3.0, -1.0, -0.3, 0.0, 0.2, 1.5, 3.1])
def test_tool_down_pose_has_the_yaw_and_points_down(theta):
    pose = tool_down_pose(0.3, -0.1, theta)
    assert yaw_of_rotvec(pose[3:]) == pytest.approx(theta, abs=1e-12)
    r = rotvec_to_matrix(pose[3:])
    assert r[2][2] == pytest.approx(-1.0)  # tool z axis along -z (down)
    back = rotvec_to_matrix(matrix_to_rotvec(r))
    assert all(back[i][j] == pytest.approx(r[i][j], abs=1e-9) for i in range(3) for j in range(3))


def test_refuses_non_loopback_host():
    p = subprocess.run([sys.executable, "-m", "rodservo.testing.fake_ur", "--host", "10.1.2.3"],
                       capture_output=True, text=True, timeout=30)
    assert p.returncode != 0 and "loopback" in p.stderr


@pytest.fixture
def fake(tmp_path):
    host = free_loopback_hosts(1)[0]
    f = FakeURProcess(host, tool_down_pose(0.35, 0.02, 0.1), record=tmp_path / "rec.jsonl")
    yield f
    f.stop()


@needs_ur_rtde
def test_real_wheel_connects_reads_and_commands(fake):
    import rtde_control
    import rtde_receive

    r = rtde_receive.RTDEReceiveInterface(fake.host)
    try:
        assert r.isConnected()
        pose = r.getActualTCPPose()
        assert pose[:3] == pytest.approx([0.35, 0.02, 0.2])
        assert yaw_of_rotvec(pose[3:]) == pytest.approx(0.1, abs=1e-9)
        t1 = r.getTimestamp()
        time.sleep(0.1)
        assert r.getTimestamp() > t1  # streamed at 125 Hz
        c = rtde_control.RTDEControlInterface(fake.host)
        try:
            assert c.isProgramRunning()
            assert fake.records("event")[-1]["event"] == "script_started"
            t0 = time.monotonic()
            for _ in range(30):  # 1 s at 30 Hz
                assert c.speedL([0.01, -0.005, 0.0, 0.0, 0.0, 0.05], 0.25, 0.1)
                time.sleep(1 / 30)
            moved = r.getActualTCPPose()
            # accel 0.25 m/s^2 reaches 0.01 m/s in 0.04 s: ~ v * 1 s
            assert moved[0] - 0.35 == pytest.approx(0.01 * (time.monotonic() - t0), abs=2e-3)
            assert moved[1] - 0.02 == pytest.approx(-0.005 * (time.monotonic() - t0), abs=2e-3)
            assert yaw_of_rotvec(moved[3:]) - 0.1 == pytest.approx(0.05 * (time.monotonic() - t0), abs=0.02)
            assert c.speedStop(0.5)
            cmds = fake.records("command")
            speedl = [x for x in cmds if x["name"] == "speedL"]
            assert len(speedl) == 30
            assert speedl[0]["xd"] == [0.01, -0.005, 0.0, 0.0, 0.0, 0.05]
            assert speedl[0]["acceleration"] == 0.25 and speedl[0]["time"] == 0.1
            assert cmds[-1]["name"] == "speedStop"
            time.sleep(0.2)
            st = fake.status()
            assert st["velocity"] == [0.0] * 6
            c.stopScript()
            assert fake.status()["runtime_state"] == "STOPPED"
        finally:
            c.disconnect()
    finally:
        r.disconnect()


@needs_ur_rtde
def test_state_is_shared_and_registers_are_in_use_for_a_second_controller(fake):
    import rtde_control
    import rtde_receive

    c = rtde_control.RTDEControlInterface(fake.host)
    r1 = rtde_receive.RTDEReceiveInterface(fake.host)
    r2 = rtde_receive.RTDEReceiveInterface(fake.host)
    try:
        c.speedL([0.02, 0, 0, 0, 0, 0], 1.0, 0.1)
        time.sleep(0.2)
        assert r1.getActualTCPPose()[0] == pytest.approx(r2.getActualTCPPose()[0], abs=1e-3)
        assert r1.getActualTCPPose()[0] > 0.352
        assert fake.status()["rtde_connections"] == 3
        with pytest.raises(RuntimeError, match="already in use"):
            rtde_control.RTDEControlInterface(fake.host)
        c.speedStop(1.0)
    finally:
        c.disconnect()
        r1.disconnect()
        r2.disconnect()


@needs_ur_rtde
def test_watchdog_stops_the_program_when_commands_stop(fake):
    import rtde_control
    import rtde_receive

    c = rtde_control.RTDEControlInterface(fake.host)
    r = rtde_receive.RTDEReceiveInterface(fake.host)
    try:
        assert c.setWatchdog(10.0)
        for _ in range(10):
            c.speedL([0.01, 0, 0, 0, 0, 0], 0.25, 0.1)
            time.sleep(0.03)
        stopped, waited = wait_until(lambda: r.getRuntimeState() != 2, 1.0)
        assert stopped, "the watchdog did not stop the program"
        ev = [e for e in fake.records("event") if e["event"] == "watchdog"]
        t_last = fake.records("command")[-1]["mono"]  # the last speedL received
        assert len(ev) == 1 and 0.09 <= ev[0]["mono"] - t_last <= 0.13
        moving, _ = wait_until(lambda: fake.status()["velocity"] == [0.0] * 6, 0.5)
        assert moving
        assert not c.speedL([0.01, 0, 0, 0, 0, 0], 0.25, 0.1)  # program stopped: refused by the library
    finally:
        c.disconnect()
        r.disconnect()


@needs_ur_rtde
def test_speedl_is_held_by_the_script_unless_told_to_honour_time(tmp_path):
    import rtde_control

    h1, h2 = free_loopback_hosts(2)
    held = FakeURProcess(h1, tool_down_pose(0.35, 0, 0))
    timed = FakeURProcess(h2, tool_down_pose(0.35, 0, 0), extra_args=["--speedl-time-stops"])
    try:
        for f in (held, timed):
            c = rtde_control.RTDEControlInterface(f.host)
            c.speedL([0.01, 0, 0, 0, 0, 0], 1.0, 0.1)
            time.sleep(0.4)
            f.v = f.status()["velocity"][0]
            c.speedStop(1.0)
            c.disconnect()
        assert held.v == pytest.approx(0.01)  # ur_rtde's speed thread re-issues speedl
        assert timed.v == 0.0  # a single speedl call ends after its time
    finally:
        held.stop()
        timed.stop()


@needs_ur_rtde
def test_never_started_script_fails_the_library_constructor(tmp_path):
    import rtde_control

    host = free_loopback_hosts(1)[0]
    with FakeURProcess(host, tool_down_pose(0.35, 0, 0), extra_args=["--no-script"]) as f:
        t0 = time.monotonic()
        with pytest.raises(RuntimeError, match="Failed to start control script"):
            rtde_control.RTDEControlInterface(f.host)
        assert time.monotonic() - t0 < 7


@needs_ur_rtde
def test_fault_injection_channel(fake):
    import rtde_receive

    r = rtde_receive.RTDEReceiveInterface(fake.host)
    try:
        assert fake.command("protective_stop").startswith("ok")
        ok, _ = wait_until(lambda: r.isProtectiveStopped(), 0.2)
        assert ok
        assert fake.command("reset").startswith("ok")
        assert fake.command("estop").startswith("ok")
        ok, _ = wait_until(lambda: r.isEmergencyStopped(), 0.2)
        assert ok
        assert fake.command("reset").startswith("ok")
        assert fake.command("slow 0.3").startswith("ok")
        t1 = r.getTimestamp()
        time.sleep(0.1)
        assert r.getTimestamp() - t1 < 0.35
        assert fake.command("freeze").startswith("ok")
        time.sleep(0.05)
        t1 = r.getTimestamp()
        time.sleep(0.4)
        assert r.getTimestamp() == t1  # nothing streamed while frozen
        assert fake.command("thaw").startswith("ok")
        assert fake.command("bogus").startswith("error")
        faults = [x["command"] for x in fake.records("fault")]
        assert faults[:3] == ["protective_stop", "reset", "estop"]
    finally:
        r.disconnect()


def test_exits_by_itself_when_its_parent_dies(tmp_path):
    host = free_loopback_hosts(1)[0]
    pidfile = tmp_path / "pid"
    code = textwrap.dedent(f"""
        import time
        from rodservo.testing.fake_ur import FakeURProcess
        f = FakeURProcess({host!r}, record={str(tmp_path / 'r.jsonl')!r})
        open({str(pidfile)!r}, 'w').write(str(f.proc.pid))
        time.sleep(60)
    """)
    parent = subprocess.Popen([sys.executable, "-c", code])
    try:
        ok, _ = wait_until(lambda: pidfile.exists() and pidfile.read_text(), 15)
        assert ok
        pid = int(pidfile.read_text())
        # it watches its starter's pid, given on its command line: read by the fake itself only
        # after "ready", a parent killed in between (a loaded machine) left it watching init
        argv = open(f"/proc/{pid}/cmdline").read().split("\0")
        assert argv[argv.index("--parent-pid") + 1] == str(parent.pid)
        parent.kill()
        parent.wait()

        def gone():
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                return True
            # a zombie re-parented to init is reaped quickly; check its state
            try:
                return open(f"/proc/{pid}/stat").read().split()[2] == "Z"
            except OSError:
                return True

        ok, waited = wait_until(gone, 5)
        assert ok, "fake controller outlived its parent"
    finally:
        if parent.poll() is None:
            parent.kill()


def test_exits_by_itself_when_its_parent_dies_before_it_is_ready(tmp_path):
    """The window a loaded machine opens: the parent dies while the fake is still starting (here:
    at once, before the fake has even imported its modules). The fake watches the pid it was
    given (`FakeURProcess` gives its own), so it still exits by itself."""
    host = free_loopback_hosts(1)[0]
    code = textwrap.dedent(f"""
        import os, subprocess, sys
        p = subprocess.Popen([sys.executable, "-m", "rodservo.testing.fake_ur", "--host", {host!r},
                              "--control-port", "0", "--parent-pid", str(os.getpid())],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL)
        print(p.pid, flush=True)
        os._exit(0)
    """)
    parent = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    pid = int(parent.stdout.split()[0])

    def gone():
        try:
            return open(f"/proc/{pid}/stat").read().split()[2] == "Z"
        except OSError:
            return True

    ok, _ = wait_until(gone, 15)  # its imports and servers first (seconds on a loaded machine), then 0.5 s
    if not ok:
        os.kill(pid, signal.SIGKILL)
    assert ok, "fake controller outlived a parent that died while it started"


def test_exits_by_itself_when_idle_and_parses_negative_planar_poses(tmp_path):
    host = free_loopback_hosts(1)[0]
    rec = tmp_path / "idle.jsonl"
    p = subprocess.Popen([sys.executable, "-m", "rodservo.testing.fake_ur", "--host", host,
                          "--planar-pose=-0.3,-0.05,-1.2", "--idle-exit", "1", "--record", str(rec)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        p.wait(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, p.stderr.read()
    import json

    rows = [json.loads(line) for line in rec.read_text().splitlines()]
    assert rows[0]["event"] == "started"
    assert rows[0]["pose"][:3] == pytest.approx([-0.3, -0.05, 0.2])
    assert yaw_of_rotvec(rows[0]["pose"][3:]) == pytest.approx(-1.2)
    assert rows[-1]["event"] == "exit" and "idle" in rows[-1]["why"]


def _wait_ready_line(path, timeout=30.0) -> dict:
    """The fields of the 'fake_ur ready ...' line a fake wrote to `path` (its stdout)."""
    ok, _ = wait_until(lambda: path.exists() and "fake_ur ready" in path.read_text(), timeout)
    assert ok, f"no ready line in {path}"
    line = next(x for x in path.read_text().splitlines() if x.startswith("fake_ur ready"))
    return dict(kv.split("=", 1) for kv in line.split()[2:])


def test_a_users_fake_outlives_the_shell_that_started_it_and_says_why_it_stops(tmp_path):
    """Issue 30, item 4: started with `&` from a shell as the README shows, the fake must not die with
    that shell (the parent-death guard is the tests' own, opt-in), nor after a fixed lifetime; stopped,
    it says why in one line on stderr (and in its record)."""
    host = free_loopback_hosts(1)[0]
    out, err, rec = tmp_path / "out.txt", tmp_path / "err.txt", tmp_path / "rec.jsonl"
    shell = subprocess.run(["bash", "-c", f"{sys.executable} -m rodservo.testing.fake_ur --host {host} "
                                          f"--planar-pose=0.35,0,0 --record {rec} >{out} 2>{err} </dev/null &"],
                           timeout=30)
    assert shell.returncode == 0  # the shell has exited
    pid = int(_wait_ready_line(out)["pid"])
    try:
        argv = open(f"/proc/{pid}/cmdline").read().split("\0")
        assert "--exit-with-parent" not in argv and "--parent-pid" not in argv
        time.sleep(2.0)  # four of its 0.5 s guard checks: a guard would have ended it by now
        assert open(f"/proc/{pid}/stat").read().split()[2] != "Z"
        os.kill(pid, signal.SIGTERM)
        ok, _ = wait_until(lambda: "stopped" in err.read_text(), 15)
        assert ok, err.read_text()
    finally:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert err.read_text().strip().splitlines()[-1] == f"fake_ur {host}: stopped: SIGTERM"
    import json

    rows = [json.loads(x) for x in rec.read_text().splitlines()]
    assert rows[-1]["event"] == "exit" and rows[-1]["why"] == "SIGTERM"


@pytest.mark.parametrize("how, why", [("SIGINT", "SIGINT (Ctrl-C)"), ("quit", "'quit' on the control port"),
                                      ("lifetime", "ran for 1 s (--max-lifetime)")])
def test_a_fake_says_why_it_stopped(tmp_path, how, why):
    host = free_loopback_hosts(1)[0]
    args = [sys.executable, "-m", "rodservo.testing.fake_ur", "--host", host, "--exit-with-parent"]
    if how == "lifetime":
        args += ["--max-lifetime", "1"]
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)
    try:
        fields = dict(kv.split("=", 1) for kv in p.stdout.readline().split()[2:])
        if how == "SIGINT":
            p.send_signal(signal.SIGINT)
        elif how == "quit":
            import socket

            with socket.create_connection((host, int(fields["control"])), timeout=5) as s:
                s.sendall(b"quit\n")
                assert s.recv(100).startswith(b"ok bye")
        _, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0
    assert err.strip().splitlines()[-1] == f"fake_ur {host}: stopped: {why}"
