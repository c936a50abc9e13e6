"""Stop signals before a command takes them over.

`rodservo.cli.main` installs these handlers first thing, so SIGINT, SIGTERM, SIGHUP, SIGQUIT,
SIGUSR1 and SIGUSR2 never kill the process or print a traceback (each is a stop, like SIGTERM).
SIGXFSZ is ignored: past a file-size limit (``ulimit -f``) a write fails with EFBIG, and the
writer reports it in one line, instead of the process dying without a word. While the command line is still starting
(imports, parsing) a signal is only recorded: raising from a handler in the middle of an
import would leave a module half imported. When the command starts (`start()`), a recorded
signal — and any later one — raises `Interrupted` (one line, exit 1), except in a command that
handles signals itself: `rodservo run` takes the recorded one over (`pending()`) and installs
its own stop request, acted on at safe points (rodservo.loop.install_signal_handlers).
"""
from __future__ import annotations

import signal

from rodservo.errors import RodservoError

NAMES = ("SIGINT", "SIGTERM", "SIGHUP", "SIGQUIT", "SIGUSR1", "SIGUSR2")


class Interrupted(RodservoError):
    """A stop signal (Ctrl-C, SIGTERM, SIGHUP, SIGQUIT, SIGUSR1/2) outside the loop: start-up, connect."""

    exit_code = 1


_pending: list[str] = []
_started = [False]
_deferred = [False]


def pending() -> str:
    """The stop signal received before the command took over ('' when none)."""
    return _pending[0] if _pending else ""


def _handler(signum, frame):
    reason = f"interrupted by {signal.Signals(signum).name}"
    _pending.append(reason)
    if _started[0] and not _deferred[0]:
        raise Interrupted(reason)


def check_stop() -> None:
    """Raise `Interrupted` if a stop signal came since the command started: for a command that
    runs one loop after another (bench control, bench soak), whose loop ends on the signal and
    reports it as its outcome — the command ends there too, on the first signal."""
    if _started[0] and _pending:
        raise Interrupted(_pending[0])


class deferred:
    """Context manager: inside it a stop signal is only recorded, and `check_stop` raises it; for
    calls into a library that catches and logs every exception (Rerun's logging calls would
    print a warning and carry on)."""

    def __enter__(self):
        self._was = _deferred[0]
        _deferred[0] = True
        return self

    def __exit__(self, *exc):
        _deferred[0] = self._was
        return False


class early_signals:
    """Context manager: the early handlers, restored on exit (see module docstring)."""

    def __enter__(self):
        _pending.clear()
        _started[0] = _deferred[0] = False
        self._old = {}
        for name in NAMES + ("SIGXFSZ",):
            sig = getattr(signal, name, None)
            if sig is not None:
                try:
                    self._old[sig] = signal.signal(sig, signal.SIG_IGN if name == "SIGXFSZ" else _handler)
                except (ValueError, OSError):  # not the main thread
                    pass
        return self

    def start(self) -> None:
        """The command runs: a recorded signal raises now, a later one when it comes."""
        _started[0] = True
        if _pending:
            raise Interrupted(_pending[0])

    def __exit__(self, *exc):
        _started[0] = False
        for sig, old in self._old.items():
            signal.signal(sig, old)
        return False


def worker_defaults() -> None:
    """In a pool worker process: the parent handles Ctrl-C and ends its workers (SIGTERM, the
    default action); nothing of the parent's handlers is inherited."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for name in NAMES[1:]:
        sig = getattr(signal, name, None)
        if sig is not None:
            signal.signal(sig, signal.SIG_DFL)
