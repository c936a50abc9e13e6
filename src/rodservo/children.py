"""Processes rodservo starts that must not outlive it (the Rerun viewer and its web server).

`spawn` starts a program as this process's child, in a process group of its own (a Ctrl-C at
the terminal reaches rodservo, which stops the arms first and then ends the child), and — on
Linux — with a parent-death signal: the child gets SIGTERM from the kernel the moment the
rodservo thread that started it ends, whatever ends it (``kill -9`` included). The signal is
set by a small trampoline (``python -I -S -c``: ``prctl(PR_SET_PDEATHSIG, SIGTERM)``, a check
that the parent is still the one that started it, then ``execv`` of the program; the setting
survives the exec), not by a ``preexec_fn`` (unsafe once threads run). Start children from the
main thread: the signal follows the thread that forked, not the process.

Every child is registered; `end_all` (rodservo.cli.main's ``finally`` and the process's last
exit handler, rodservo.signals) ends each one that is still running: SIGTERM to its group, up
to `TERM_WAIT_S`, then SIGKILL. Without ``prctl`` (not Linux) a ``kill -9`` of rodservo leaves
the child; every other way out still ends it.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

TERM_WAIT_S = 3.0
PR_SET_PDEATHSIG = 1

_TRAMPOLINE = (
    "import ctypes,os,signal,sys\n"
    "try:\n"
    "    ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0)\n"
    "except (OSError, AttributeError):\n"
    "    pass\n"
    "if os.getppid() != int(sys.argv[1]):\n"
    "    os._exit(0)\n"  # the parent died before the signal was set: nothing to serve
    "os.execv(sys.argv[2], sys.argv[2:])\n"
)

_children: list[subprocess.Popen] = []
_lock = threading.Lock()


def has_parent_death_signal() -> bool:
    return sys.platform.startswith("linux")


def spawn(argv: list[str], **popen_kw) -> subprocess.Popen:
    """Start `argv` (argv[0] an executable path) as a child that ends with this process (see the
    module docstring); `popen_kw` as for `subprocess.Popen` (stdin, stdout, stderr, env, cwd)."""
    cmd = list(argv)
    if has_parent_death_signal():
        cmd = [sys.executable, "-I", "-S", "-c", _TRAMPOLINE, str(os.getpid()), *cmd]
    popen_kw.setdefault("stdin", subprocess.DEVNULL)
    proc = subprocess.Popen(cmd, start_new_session=True, **popen_kw)
    with _lock:
        _children.append(proc)
    return proc


def running() -> list[subprocess.Popen]:
    """The registered children still running."""
    with _lock:
        return [p for p in _children if p.poll() is None]


def end(proc: subprocess.Popen, wait_s: float = TERM_WAIT_S) -> None:
    """End one child and its process group: SIGTERM, up to `wait_s`, then SIGKILL; reaped."""
    if proc.poll() is None:
        _signal_group(proc, signal.SIGTERM)
        deadline = time.monotonic() + wait_s
        while proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
    _signal_group(proc, signal.SIGKILL)  # whatever is left of its group (a helper the child started)
    if proc.poll() is None:
        try:
            proc.wait(timeout=wait_s)
        except subprocess.TimeoutExpired:
            pass
    with _lock:
        if proc in _children and proc.poll() is not None:
            _children.remove(proc)


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)  # its own group (start_new_session): pgid == pid
    except (ProcessLookupError, PermissionError, OSError):
        if proc.poll() is None:
            try:
                proc.send_signal(sig)
            except OSError:
                pass


def end_all(wait_s: float = TERM_WAIT_S) -> None:
    """End every registered child (see `end`); never raises."""
    with _lock:
        procs = list(_children)
    for proc in procs:
        try:
            end(proc, wait_s)
        except Exception:  # noqa: BLE001 - at the way out, one child's trouble never blocks the others
            pass
