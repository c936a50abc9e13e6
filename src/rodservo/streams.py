"""stdout and stderr that can neither crash a command nor change its exit code.

`rodservo.cli.main` wraps both streams in `GuardedStream` for the whole command:

* a character the terminal's encoding cannot show (a non-ASCII arm name under ``LC_ALL=C
  PYTHONUTF8=0``) is written as a backslash escape instead of raising UnicodeEncodeError; a
  byte of a file name that is not text (Python holds it as a lone surrogate) is written as
  ``\\xNN``, the byte it is (`ESCAPE`);
* a stream whose reader went away (``2>&1 | head -2``: EPIPE) or whose device is full
  (``>/dev/full``: ENOSPC) stops taking output; the command carries on and keeps its own exit
  code: a fault stays a fault (exit 1) even when nobody reads its line. The file descriptor is
  pointed at /dev/null so that the interpreter's last flush cannot fail either;
* a stream closed from the start (``>&-``) takes output into /dev/null and counts as lost;
* at the end (`finish`), output lost on stdout — a command's product: `config`'s YAML, `check
  --json` — turns a success into exit 1 with one line on stderr (as coreutils do); lost
  diagnostics on stderr, or a reader that stopped reading (EPIPE), change nothing.
"""
from __future__ import annotations

import codecs
import errno
import os
import sys

ESCAPE = "rodservo-escape"


def _escape(exc: UnicodeError):
    """Codec error handler: a lone surrogate (a byte of a name that is not text) as ``\\xNN``,
    any other character the encoding cannot show as Python's backslash escape."""
    if not isinstance(exc, UnicodeEncodeError):
        raise exc
    out = []
    for ch in exc.object[exc.start:exc.end]:
        o = ord(ch)
        if 0xDC80 <= o <= 0xDCFF:
            out.append(f"\\x{o - 0xDC00:02x}")
        else:
            out.append(ch.encode("ascii", "backslashreplace").decode("ascii"))
    return "".join(out), exc.end


codecs.register_error(ESCAPE, _escape)


class GuardedStream:
    """A text stream wrapper: writes never raise (see module docstring)."""

    def __init__(self, stream, name: str):
        self.name = name
        self.lost: str | None = None  # why output was lost ('' for a closed reader, EPIPE)
        if stream is None:  # started with the descriptor closed (`>&-`): nothing can be written
            _occupy(1 if name == "stdout" else 2)
            stream, self.lost = open(os.devnull, "w", encoding="utf-8"), "closed"
        self._stream = stream
        try:
            stream.reconfigure(errors=ESCAPE)
        except (AttributeError, ValueError, OSError):  # not a TextIOWrapper (a test's capture)
            pass

    @property
    def wrapped(self):
        return self._stream

    def write(self, text: str) -> int:
        if self.lost is not None:
            return len(text)
        try:
            return self._stream.write(text)
        except UnicodeEncodeError:
            enc = getattr(self._stream, "encoding", None) or "ascii"
            try:
                return self._stream.write(text.encode(enc, ESCAPE).decode(enc, "replace"))
            except (OSError, ValueError) as exc:
                self._lose(exc)
        except (OSError, ValueError) as exc:  # ValueError: the stream was closed
            self._lose(exc)
        return len(text)

    def flush(self) -> None:
        if self.lost is not None:
            return
        try:
            self._stream.flush()
        except (OSError, ValueError) as exc:
            self._lose(exc)

    def _lose(self, exc: Exception) -> None:
        if isinstance(exc, OSError) and exc.errno == errno.EPIPE:
            self.lost = ""
        elif isinstance(exc, OSError):
            self.lost = (exc.strerror or exc.__class__.__name__).lower()
        else:
            self.lost = "closed"
        if self._stream not in (sys.__stdout__, sys.__stderr__):
            return  # not the process's own stream (a test's capture): its descriptor is not ours to redirect
        try:  # what is still buffered goes nowhere, and the interpreter's last flush succeeds
            fd = self._stream.fileno()
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, fd)
            os.close(null)
        except (OSError, ValueError, AttributeError):
            pass

    def isatty(self) -> bool:
        try:
            return self.lost is None and self._stream.isatty()
        except (OSError, ValueError):
            return False

    def __getattr__(self, name):
        return getattr(self._stream, name)


def _occupy(fd: int) -> None:
    """Put /dev/null on a closed descriptor 1 or 2, so that no file opened later (a run log)
    gets that number and receives what a C library prints."""
    try:
        os.fstat(fd)
    except OSError:
        null = os.open(os.devnull, os.O_WRONLY)
        if null != fd:
            os.dup2(null, fd)
            os.close(null)


class guarded_streams:
    """Context manager: sys.stdout and sys.stderr guarded, restored on exit; `finish(code)` →
    the exit code, made 1 when stdout's output was lost (one line on stderr)."""

    def __enter__(self):
        self._old = (sys.stdout, sys.stderr)
        self.out = sys.stdout if isinstance(sys.stdout, GuardedStream) else GuardedStream(sys.stdout, "stdout")
        self.err = sys.stderr if isinstance(sys.stderr, GuardedStream) else GuardedStream(sys.stderr, "stderr")
        sys.stdout, sys.stderr = self.out, self.err
        return self

    def finish(self, code: int) -> int:
        self.out.flush()
        self.err.flush()
        if self.out.lost and code == 0:
            print(f"rodservo: cannot write the output to stdout ({self.out.lost}); it is lost", file=self.err)
            self.err.flush()
            return 1
        return code

    def __exit__(self, *exc):
        sys.stdout, sys.stderr = self._old
        return False


def shell_word(word) -> str:
    """A word of a command line printed for pasting back into a shell (the ``next:`` lines): quoted
    as ``shlex.quote`` does where the terminal shows it as it is; otherwise bash's ``$'...'`` with
    each byte outside printable ASCII as ``\\xNN`` — a name with bytes that are not UTF-8, or any
    non-ASCII name in the C locale, pastes back as exactly its bytes (bash, zsh, ksh)."""
    import shlex

    text = os.fspath(word) if isinstance(word, os.PathLike) else str(word)
    try:
        raw = os.fsencode(text)
    except UnicodeError:
        raw = text.encode("utf-8", "surrogateescape")
    enc = getattr(sys.stderr, "encoding", None) or "utf-8"
    try:
        if raw.decode("utf-8") == text:  # all text: shown as itself where the terminal's encoding takes it
            text.encode(enc)
            return shlex.quote(text)
    except UnicodeError:
        pass
    return "$'" + "".join(chr(c) if 0x20 <= c < 0x7F and c not in (0x27, 0x5C) else f"\\x{c:02x}" for c in raw) + "'"
