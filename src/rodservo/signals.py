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

A signal raises `Interrupted` at most once per command: the second Ctrl-C during the clean-up
the first one started is recorded, never raised in the middle of that clean-up.

The last moments: `early_signals.finish` (rodservo.cli.main, once the command returned) makes
the handlers record only, then gives a command that ended 0 or 3 exit 1 with the one line when
a stop signal came at any moment of it (also one that a command taking the signals over
recorded, `record`, after its loop had ended). In the process itself (``rodservo ...``, not a
library call of `main`), the handlers stay installed to the very end: a signal during the
interpreter's shutdown (threads joined, libraries' exit handlers) is recorded too, and the
exit handler registered first thing (so run last) turns it into exit 1 with its line, then ends
the process at once (`os._exit`), leaving no moment where a signal could still kill it (-2,
-15) or be lost (0).
"""
from __future__ import annotations

import os
import signal
import sys

from rodservo.errors import RodservoError

NAMES = ("SIGINT", "SIGTERM", "SIGHUP", "SIGQUIT", "SIGUSR1", "SIGUSR2")


class Interrupted(RodservoError):
    """A stop signal (Ctrl-C, SIGTERM, SIGHUP, SIGQUIT, SIGUSR1/2) outside the loop: start-up, connect."""

    exit_code = 1


_pending: list[str] = []
_started = [False]
_deferred = [False]
_raised = [False]  # a handler raised Interrupted once already in this command
_final: dict = {}  # the process's exit code as `finish` decided it, and how many signals it had seen


def reset() -> None:
    """Forget every stop signal and the command's state: as a new command starts (`early_signals`)."""
    _pending.clear()
    _final.clear()
    _started[0] = _deferred[0] = _raised[0] = False


def pending() -> str:
    """The stop signal received before the command took over ('' when none)."""
    return _pending[0] if _pending else ""


def record(reason: str) -> None:
    """A stop signal a command's own handler took (rodservo.loop.install_signal_handlers): the
    command acts on it; `finish` sees it too, should the command end 0 all the same."""
    _pending.append(reason)


def _handler(signum, frame):
    reason = f"interrupted by {signal.Signals(signum).name}"
    _pending.append(reason)
    if _started[0] and not _deferred[0] and not _raised[0]:
        _raised[0] = True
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
    """Context manager: the early handlers, restored on exit (see module docstring); `process`:
    this is the process's own command (`rodservo ...`), whose handlers stay to its very end."""

    def __init__(self, process: bool = False):
        self.process = process

    def __enter__(self):
        reset()
        if self.process:
            import atexit

            atexit.register(_at_exit)  # registered first, so it runs last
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

    def finish(self, code: int | None) -> int:
        """The command's exit code once it returned (None: a signal interrupted its ending): the
        handlers record only from here; a stop signal received at any moment of the command turns
        0 (done) and 3 (time limit) into 1, with its one line."""
        _started[0] = False  # (a signal before this statement raised at most once: see rodservo.cli.main)
        if _pending and (code is None or code in (0, 3)):
            _say(_pending[-1])
            code = 1
        code = 1 if code is None else code
        _final.update(code=code, seen=len(_pending))
        return code

    def exit_code(self, code: int) -> int:
        """The process's exit code as it finally is (after the streams' own check): the one `_at_exit` ends with."""
        if "code" in _final:
            _final["code"] = code
        return code

    def __exit__(self, *exc):
        _started[0] = False
        if self.process:  # to the very end: a signal during the shutdown is recorded, `_at_exit` acts on it
            return False
        for sig, old in self._old.items():
            signal.signal(sig, old)
        return False


def _say(reason: str) -> None:
    try:
        print(f"rodservo: {reason}", file=sys.stderr, flush=True)
    except Exception:  # noqa: BLE001 - a closed or full stderr changes nothing here
        pass


def _at_exit() -> None:
    """The process's last exit handler: a stop signal after `finish` (threads joined, other exit
    handlers) turns 0 and 3 into 1 with its line; then the process ends at once with its code."""
    if "code" not in _final:
        return  # main did not finish (a bug escaped it): the interpreter's own way out
    _started[0] = False
    try:
        from rodservo.children import end_all

        end_all()
    except Exception:  # noqa: BLE001
        pass
    code = _final["code"]
    if len(_pending) > _final["seen"] and code in (0, 3):  # the last look, right before the end
        _say(_pending[_final["seen"]])
        code = 1
    for stream in (sys.stdout, sys.stderr, sys.__stdout__, sys.__stderr__):
        try:
            if stream is not None:
                stream.flush()
        except Exception:  # noqa: BLE001
            pass
    os._exit(code)


def worker_defaults() -> None:
    """In a pool worker process: the parent handles Ctrl-C and ends its workers (SIGTERM, the
    default action); nothing of the parent's handlers is inherited."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for name in NAMES[1:]:
        sig = getattr(signal, name, None)
        if sig is not None:
            signal.signal(sig, signal.SIG_DFL)
