"""Helpers for tests that run the commands as a user does, one after another, each taken from the previous
command's `next:` line (tests/test_first_day.py, tests/test_collect_stops.py)."""
from __future__ import annotations

import os
import shlex
import subprocess
import sys

# The machine is shared: the loop's overrun and stall limits and the arms' staleness bound at their most patient
# (a stop there is safe, and the way on is tested: `follow_home_then_resume`); the RTDE watchdog at 5 Hz, half its
# default: at its slowest allowed rate (2 Hz) a controller keeps a starved PC's last command for 0.5 s, and an arm
# at its box's edge ran 0.05 rad past it (seen in this test on a loaded machine); at 10 Hz a starved driver worker
# trips it (the program stops: a fault, safe, but again and again on a loaded machine).
BUSY = ["--set", "loop.max_consecutive_overruns=100", "--set", "loop.max_stall_s=1.0", "--set",
        "robot.ur5.stale_timeout_s=1.0", "--set", "robot.ur5.watchdog_hz=5",
        "--set", "robot.max_state_age_s=0.3"]


def cli(*args, cwd, timeout=300):
    """`python -m rodservo.cli ARGS` in `cwd`, as a user's shell runs it (no COLUMNS from the test runner)."""
    env = {k: v for k, v in os.environ.items() if k != "COLUMNS"}
    return subprocess.run([sys.executable, "-m", "rodservo.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd, env=env)


def run_line(line: str, cwd, *extra: str, timeout=300):
    """A `rodservo ...` command line as pasted (shell words), plus `extra` words."""
    argv = shlex.split(line)
    assert argv[0] == "rodservo", line
    return cli(*argv[1:], *extra, cwd=cwd, timeout=timeout)


def next_line(stderr: str) -> str:
    """The last `next: ...` line a command printed (there must be one)."""
    lines = [x for x in stderr.splitlines() if x.startswith("next: ")]
    assert lines, f"no 'next:' line in:\n{stderr[-3000:]}"
    return lines[-1]


def next_command(stderr: str, after: str = "") -> str:
    """The command of the `next:` line: the words up to its three-space comment; `after`: the text that comes
    before it on the line (e.g. 'then ')."""
    text = next_line(stderr).removeprefix("next: ")
    if after:
        assert after in text, text
        text = text.split(after, 1)[1]
    return text.split("   (")[0].strip()


def controllers_first(pids) -> None:
    """The fake controllers stand for controllers on machines of their own: on this shared PC they get the CPU
    first (nice -10, where this process may set it: root), so a busy machine starves the commands under test,
    not the 125 Hz state streams those must see advancing."""
    for pid in pids:
        try:
            os.setpriority(os.PRIO_PROCESS, int(pid), -10)
        except OSError:
            pass


def home_until_done(line: str, cwd, tries: int = 4):
    """`rodservo home ...` until the arms are back (a busy PC may stop it: a stop is one line, exit 1, and the
    same command again goes on from where the arms stopped). Returns the completed run."""
    for _ in range(tries):
        p = run_line(line, cwd, timeout=180)
        if p.returncode == 0:
            assert next_line(p.stderr).startswith("next: rodservo run ")
            return p
        assert p.returncode == 1 and "Traceback" not in p.stderr, p.stderr[-3000:]
        assert "home: " in p.stderr.strip().splitlines()[-1]
    raise AssertionError(f"home did not complete in {tries} tries:\n{p.stderr[-3000:]}")


HOME_THEN = "   (the arms back to start_pose), then "


def follow_home_then_resume(nxt: str, cwd, tries: int = 6):
    """Run the `next: <home>   (...), then <collect --resume>   (...)` line of a stopped collection, as a user
    pastes it, until the collection completes (a busy PC may stop it again: each stop's own line is followed).
    Returns the completed collection and how many stops it took."""
    for k in range(tries):
        home, sep, resume = nxt.removeprefix("next: ").partition(HOME_THEN)
        assert sep, nxt
        home_until_done(home, cwd)
        p = run_line(resume.split("   (")[0], cwd, timeout=3600)  # the rest of a collection at a busy PC's rate
        if p.returncode == 0:
            return p, k + 1
        assert p.returncode == 1 and "Traceback" not in p.stderr, p.stderr[-3000:]
        nxt = next_line(p.stderr)
    raise AssertionError(f"the collection did not complete in {tries} resumes:\n{p.stderr[-3000:]}")
