"""One owner per arm: an advisory lock per controller address, held while a driver is connected.

Two processes commanding one arm fight over it (the second's control script replaces the
first's, and both keep sending). So a driver that connects to controllers (`ur5`) takes, before
it opens any connection, an exclusive lock per controller address (`acquire`) and keeps it
until it disconnects. The lock is a BSD ``flock`` on a file named after the address in the lock
folder (`lock_dir`: ``$RODSERVO_LOCK_DIR``, else ``/tmp/rodservo-locks``, one folder for every user
of the PC): the kernel drops it when its process dies, however it dies (kill -9 included), so a
lock is never left behind. A second process — or a second driver in the same process — is
refused (`ArmInUse`, exit 2, one line naming the process that holds the arm: its pid and command
line, from ``/proc/locks``), and the first one carries on undisturbed: nothing of the second
ever reached the controller.

The addresses are the canonical ones of `rodservo.config.addresses` (an IPv4-mapped IPv6
address is its IPv4 address, a name what it resolves to), so one controller spelled two ways
is one lock.

Safety of the files: the lock files are opened read-only (``flock`` needs no write access),
never written, never truncated, with ``O_NOFOLLOW`` and checked to be regular files; so a
symlink or a hard link planted in the folder cannot make a run (as root, say) write anywhere.
The folder is made sticky and world-writable like ``/tmp`` (each user's files are their own);
a folder that is a symlink, or world-writable without the sticky bit, is refused.
"""
from __future__ import annotations

import errno
import os
import re
import stat
from dataclasses import dataclass
from pathlib import Path

from rodservo.errors import ConfigError

LOCK_DIR_ENV = "RODSERVO_LOCK_DIR"
DEFAULT_LOCK_DIR = "/tmp/rodservo-locks"


class ArmInUse(ConfigError):
    """Another process (or another driver of this one) holds the arm's controller. Exit code 2:
    nothing was connected, nothing moved."""


class LockDirError(ConfigError):
    """The lock folder cannot be used; no arm is connected without its lock. Exit code 2."""


def lock_dir() -> Path:
    """The lock folder, made if missing (mode 1777); LockDirError when it cannot be used safely."""
    path = Path(os.environ.get(LOCK_DIR_ENV) or DEFAULT_LOCK_DIR)
    try:
        os.mkdir(path, 0o700)
        try:
            os.chmod(path, 0o1777)  # every user's runs lock here; the sticky bit keeps their files their own
        except OSError:
            pass
    except FileExistsError:
        pass
    except OSError as exc:
        raise LockDirError(f"arm locks: cannot make the lock folder {path} ({_why(exc)}); set {LOCK_DIR_ENV} "
                           f"to a folder of your own") from None
    try:
        st = os.lstat(path)
    except OSError as exc:
        raise LockDirError(f"arm locks: lock folder {path}: {_why(exc)}") from None
    if stat.S_ISLNK(st.st_mode) or not stat.S_ISDIR(st.st_mode):
        raise LockDirError(f"arm locks: {path} is not a folder (a symlink or a file); remove it, or set "
                           f"{LOCK_DIR_ENV} to a folder of your own")
    if st.st_mode & stat.S_IWOTH and not st.st_mode & stat.S_ISVTX:
        raise LockDirError(f"arm locks: {path} is writable by everyone without the sticky bit (anyone could "
                           f"remove a lock); chmod 1777 it, or set {LOCK_DIR_ENV} to a folder of your own")
    return path


def _why(exc: OSError) -> str:
    return (exc.strerror or exc.__class__.__name__).lower()


def lock_file_name(address: str) -> str:
    """``ur-<address>.lock``, the address kept to file-name characters."""
    return "ur-" + re.sub(r"[^A-Za-z0-9._-]", "_", address) + ".lock"


def _holders(st: os.stat_result) -> list[int]:
    """The pids holding a FLOCK on the file of `st`, from /proc/locks ([] when unknown)."""
    ident = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    pids = []
    try:
        with open("/proc/locks", encoding="ascii", errors="replace") as f:
            for line in f:
                parts = line.split()
                if len(parts) >= 6 and parts[1] == "FLOCK" and parts[5] == ident:
                    try:
                        pids.append(int(parts[4]))
                    except ValueError:
                        pass
    except OSError:
        pass
    return pids


def describe_process(pid: int) -> str:
    """``process 1234 (rodservo run --config lab.yaml)``: the command line cut to 160 characters."""
    if pid == os.getpid():
        return f"this process ({pid}), through another of its drivers"
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
        cmd = " ".join(part.decode("utf-8", "replace") for part in raw.split(b"\0") if part)
    except OSError:
        cmd = ""
    cmd = re.sub(r"^\S*python[0-9.]*\s+-m\s+rodservo\.cli\b", "rodservo", cmd)
    cmd = re.sub(r"[^\x20-\x7e]", "?", cmd)
    if len(cmd) > 160:
        cmd = cmd[:157] + "..."
    return f"process {pid} ({cmd})" if cmd else f"process {pid}"


@dataclass
class ArmLock:
    """One held lock (its file stays open until `release`)."""

    address: str
    path: Path
    fd: int

    def release(self) -> None:
        if self.fd >= 0:
            try:
                os.close(self.fd)  # closing the only descriptor drops the flock
            except OSError:
                pass
            self.fd = -1


def owner_of(address: str) -> str | None:
    """Who holds the lock of `address` now (``describe_process``), or None when nobody does."""
    import fcntl

    path = lock_dir() / lock_file_name(address)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
            return None
        except BlockingIOError:
            pids = _holders(os.fstat(fd))
            return describe_process(pids[0]) if pids else "another process"
    finally:
        os.close(fd)


def _take(address: str, where: str) -> ArmLock:
    import fcntl

    path = lock_dir() / lock_file_name(address)
    flags = os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC
    created = False
    try:
        try:
            fd = os.open(path, flags | os.O_CREAT | os.O_EXCL, 0o444)
            created = True
        except FileExistsError:
            fd = os.open(path, flags)
    except OSError as exc:
        hint = " (a symlink planted there?)" if exc.errno == errno.ELOOP else ""
        raise LockDirError(f"{where}: cannot open its lock file {path} ({_why(exc)}){hint}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:
            raise LockDirError(f"{where}: its lock file {path} is not a plain file of its own (a link planted "
                               f"there?); remove it")
        if created:
            try:
                os.fchmod(fd, 0o444)  # whatever the umask: other users' runs must open it, to be refused by it
            except OSError:
                pass
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pids = _holders(st)
            who = describe_process(pids[0]) if pids else "another process"
            raise ArmInUse(f"{where}: in use by {who}; one program at a time may command an "
                           f"arm: end that one first (nothing was connected, nothing moved)") from None
        except OSError as exc:
            raise LockDirError(f"{where}: cannot lock {path} ({_why(exc)})") from None
    except BaseException:
        os.close(fd)
        raise
    return ArmLock(address, path, fd)


def acquire(arms: dict[str, tuple[str, set[str]]]) -> list[ArmLock]:
    """Lock every address of every arm ({arm name: (host, canonical addresses)}), all or none:
    ArmInUse (naming the arm, the controller and the process holding it) or LockDirError."""
    held: list[ArmLock] = []
    try:
        for name, (host, addresses) in arms.items():
            for address in sorted(addresses):
                held.append(_take(address, f"arm '{name}' (controller {host})"))
    except BaseException:
        release(held)
        raise
    return held


def release(locks: list[ArmLock]) -> None:
    for lock in locks:
        lock.release()
