"""Typed errors. Library callers catch these; the CLI turns each into one line and an exit code."""


class RodservoError(Exception):
    """Base class of every error rodservo raises on purpose."""

    exit_code = 1


class ConfigError(RodservoError, ValueError):
    """Bad configuration or other bad input (file, key, value, what is allowed). Exit code 2."""

    exit_code = 2


class InputError(ConfigError):
    """A bad input file (model, dataset, target) or command-line value. Exit code 2."""


class RodUnreachable(RodservoError, ValueError):
    """The grippers' poses cannot hold an inextensible rod (too far apart for its length)."""


class Fault(RodservoError):
    """A fault that ends a run: the robots are stopped and the run exits 1 with this reason."""

    def __init__(self, reason: str, source: str = ""):
        super().__init__(reason)
        self.reason = reason
        self.source = source


class DriverError(Fault):
    """A robot or camera driver failed (lost connection, protective stop, timeout...)."""


class WriteError(RodservoError):
    """A file could not be written (the disk is full, a quota, an I/O error): one line, exit 1. Whatever
    the file held before is kept (every such file is written beside it, then renamed into place)."""


def write_problem(exc: OSError) -> str:
    """'the disk is full: no space left on device' and the like, for a failed write."""
    import errno

    why = (exc.strerror or exc.__class__.__name__).lower()
    if exc.errno in (errno.ENOSPC, getattr(errno, "EDQUOT", -1)):
        return f"the disk is full: {why}"
    if exc.errno == errno.EFBIG:
        return f"the file is larger than this process may write: {why} (see 'ulimit -f')"
    return why


def atomic_write(path, write, *, what: str = "") -> None:
    """Write `path` through `write(fh)` into a temporary file beside it (``.NAME.tmp-PID``), fsync it, then
    rename it into place (and fsync the folder): a failure at any point — a full disk above all — leaves
    whatever `path` held before byte for byte, removes the temporary file and raises `WriteError` (one line:
    `what` or the path, and why)."""
    import os
    from pathlib import Path

    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise WriteError(f"{what or path}: cannot write {path} ({write_problem(exc)})") from None
    except BaseException:  # an interruption or an error of `write` itself: no temporary file left
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise
    try:
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass  # the rename is done; a folder that cannot be synced (some file systems) changes nothing
