"""Where the Rerun stream goes: a viewer on 127.0.0.1 and/or an .rrd file, analytics off.

* **native**: the Rerun viewer (the ``rerun`` binary of the rerun-sdk wheel) is spawned with
  ``--bind 127.0.0.1`` on `ViewTarget.port` unless something already listens there (then we
  connect to it: "open or connect to"; a viewer the user started is never ended by rodservo).
* **web**: ``rerun --serve-web --bind 127.0.0.1`` serves the browser viewer on port + 1 and the
  gRPC proxy on the port; the page's address is printed. This is the choice without a display
  (over ssh: ``ssh -L 9877:127.0.0.1:9877 lab-pc``). Rerun's in-process servers
  (``serve_grpc``/``serve_web_viewer``) bind 0.0.0.0, so they are never used.
* **file**: ``FileSink`` writes the same stream to an .rrd file; no viewer, no display, no port.

A viewer rodservo spawns is its child (`rodservo.children`): it ends when the command ends, on
every way out, ``kill -9`` of rodservo included (Linux: a parent-death signal), so no web server
is left serving with a quarter of the memory after the run. To keep a viewer across runs, start
it yourself (``rerun --bind 127.0.0.1``, or ``python -m rerun_cli ...``): rodservo connects to it
and leaves it alone. ``rodservo view`` keeps a viewer it spawned open until the window is
closed or Ctrl-C (`ViewStream.wait`).

Rerun's usage analytics are governed by ``analytics.json`` in Rerun's config folder
(``$XDG_CONFIG_HOME/rerun`` or ``~/.config/rerun`` on Linux); the documented opt-out is
``rerun analytics disable``. `analytics_off` runs it before the first viewer or file is opened
(once per user: the setting stays, and Rerun's first-run notice is never shown) and checks the
result; if it cannot be turned off, no viewer is started. Writing an .rrd file alone never
starts Rerun's analytics, but the check runs for it too.
"""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING
from urllib.parse import quote

from rodservo.errors import InputError

if TYPE_CHECKING:  # the viz extra; imported where a stream is opened
    import rerun as rr

LOOPBACK = "127.0.0.1"
START_TIMEOUT_S = 15.0  # the viewer binary is ~300 MB; a cold start on a slow disk takes seconds


@dataclass
class ViewTarget:
    """What the command line asked for: a viewer (`mode`), a file (`save`), or both."""

    mode: str | None = None  # None (file only), "auto", "native" or "web"
    save: Path | None = None
    port: int = 9876
    image_hz: float = 10.0

    @classmethod
    def checked(cls, mode=None, save=None, port=9876, image_hz=10.0) -> ViewTarget:
        if mode not in (None, "auto", "native", "web"):
            raise InputError(f"--view: {mode!r} is not allowed; expected native or web (or nothing)")
        if not isinstance(port, int) or not 1024 <= port <= 65534:
            raise InputError(f"--view-port: {port} is not allowed; expected a port in 1024..65534 "
                             f"(the web viewer's page uses PORT+1)")
        try:
            hz = float(image_hz)
        except (TypeError, ValueError):
            hz = float("nan")
        if not 0.0 <= hz <= 120.0:
            raise InputError(f"--view-image-hz: {image_hz} is not allowed; expected 0 (no images) to 120")
        path = None
        if save:
            path = Path(save)
            if path.suffix.lower() != ".rrd":
                raise InputError(f"--view-save: {save}: expected a file name ending in .rrd")
            if path.is_dir():
                raise InputError(f"--view-save: {save} is a folder; expected a file name ending in .rrd")
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise InputError(f"--view-save: cannot create the folder {path.parent} "
                                 f"({exc.strerror or exc.__class__.__name__})") from None
            if not os.access(path.parent, os.W_OK):
                raise InputError(f"--view-save: the folder {path.parent} is not writable")
        return cls(mode=mode, save=path, port=port, image_hz=hz)


@dataclass
class ViewStream:
    """An open recording stream (``rec``: a `rerun.RecordingStream`) and where it goes."""

    rec: rr.RecordingStream
    save: Path | None = None
    url: str | None = None  # the gRPC proxy the stream is sent to
    page: str | None = None  # the web viewer's address (web mode)
    viewer_pid: int | None = None  # the viewer we spawned (None: connected to a running one, or file only)
    notes: list[str] = field(default_factory=list)
    closed: bool = False

    def close(self, timeout_s: float = 3.0) -> str | None:
        """Flush everything to the viewer / file and close the file (its footer written); never
        raises. A viewer we spawned runs until the command ends (`rodservo.children`). Returns a one-line note
        when the viewer could not take the rest (closed by the user: up to ~5 s more here, the
        .rrd file is complete all the same), else None."""
        if self.closed:
            return None
        self.closed = True
        note = None
        try:
            self.rec.flush(timeout_sec=timeout_s)
        except Exception as exc:  # noqa: BLE001 - e.g. "gRPC has been unable to connect": the viewer is gone
            note = f"the viewer did not take the whole stream ({str(exc).splitlines()[0][:160]})"
        finally:
            try:
                self.rec.disconnect()
            except Exception as exc:  # noqa: BLE001
                note = note or f"closing the stream: {exc.__class__.__name__}: {exc}"
        return note

    def wait(self, poll_s: float = 0.2) -> None:
        """Until the viewer this stream spawned exits (its window closed); a stop signal ends the
        wait (rodservo.signals: Interrupted). Returns at once for a viewer rodservo did not start."""
        from rodservo import children

        proc = next((p for p in children.running() if p.pid == self.viewer_pid), None)
        while proc is not None and proc.poll() is None:
            time.sleep(poll_s)


def has_display() -> bool:
    """A native window can open: a display on Linux/BSD (X11 or Wayland); always elsewhere."""
    if sys.platform.startswith(("linux", "freebsd", "openbsd")):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


def _rerun_cli() -> list[str]:
    return [sys.executable, "-m", "rerun_cli"]


def rerun_binary() -> str:
    """The rerun-sdk wheel's ``rerun`` binary (what ``python -m rerun_cli`` runs: $RERUN_CLI_PATH
    when set), started directly, so that the viewer is rodservo's own child (`rodservo.children`)."""
    if os.environ.get("RERUN_CLI_PATH"):
        return os.environ["RERUN_CLI_PATH"]
    import importlib.util

    spec = importlib.util.find_spec("rerun_cli")
    if spec is None or not spec.origin:
        raise InputError("--view: the Rerun viewer binary is not installed (pip install -e '.[viz]')")
    folder = Path(spec.origin).parent
    for cand in (folder / "Rerun.app" / "Contents" / "MacOS" / "Rerun", folder / "rerun", folder / "rerun.exe"):
        if cand.is_file():
            return str(cand)
    raise InputError(f"--view: no rerun binary in {folder} (reinstall the viz extra)")


def analytics_config() -> dict:
    """Rerun's analytics configuration (``rerun analytics config``), {} when it cannot be read."""
    try:
        out = subprocess.run(_rerun_cli() + ["analytics", "config"], capture_output=True, text=True, timeout=30,
                             stdin=subprocess.DEVNULL)
    except (OSError, subprocess.SubprocessError):
        return {}
    text = out.stdout
    start = text.find("{")
    try:
        return json.loads(text[start:]) if start >= 0 else {}
    except json.JSONDecodeError:
        return {}


def _analytics_file() -> Path:
    base = os.environ.get("XDG_CONFIG_HOME") or os.path.join(os.path.expanduser("~"), ".config")
    return Path(base) / "rerun" / "analytics.json"


def _analytics_disabled_in_file() -> tuple[bool, str]:
    """(off?, the file) from Rerun's analytics.json where Rerun keeps it on Linux; (False, '') elsewhere."""
    if not sys.platform.startswith("linux"):
        return False, ""
    path = _analytics_file()
    try:
        return json.loads(path.read_text()).get("analytics_enabled") is False, str(path)
    except (OSError, ValueError, AttributeError):
        return False, str(path)


def analytics_off() -> str | None:
    """Make sure Rerun's usage analytics are disabled for this user (``rerun analytics disable``).
    Returns a note when it changed the setting, None when it was already off; raises
    `InputError` when it cannot be turned off."""
    if _analytics_disabled_in_file()[0]:
        return None
    try:
        res = subprocess.run(_rerun_cli() + ["analytics", "disable"], capture_output=True, text=True, timeout=30,
                             stdin=subprocess.DEVNULL)
    except (OSError, subprocess.SubprocessError) as exc:
        raise InputError(f"--view: cannot turn Rerun's usage analytics off ({exc.__class__.__name__}); "
                         f"not starting Rerun") from None
    off, where = _analytics_disabled_in_file()
    if not off and not sys.platform.startswith("linux"):
        cfg = analytics_config()
        off, where = cfg.get("analytics_enabled") is False, str(cfg.get("config_file_path", "rerun analytics"))
    if res.returncode != 0 or not off:
        last = (res.stderr or res.stdout).strip().splitlines()[-1:] or ["no output"]
        why = f"'rerun analytics disable' exit {res.returncode}: {last[0][:120]}"
        if sys.platform.startswith("linux"):  # a read-only HOME: Rerun's folders elsewhere, analytics off there
            return _private_rerun_folders(why)
        raise InputError(f"--view: cannot turn Rerun's usage analytics off ({why}); not starting Rerun")
    return f"Rerun's usage analytics turned off for this user ({where})"


def _private_rerun_folders(why: str) -> str:
    """Rerun's config and data folders (XDG_CONFIG_HOME, XDG_DATA_HOME) in a private temporary
    folder of this process, with the analytics off there, for this process and every Rerun
    process it starts (the viewer, the worker): where the user's own (~/.config/rerun: a
    read-only HOME) cannot be written. Removed at exit. A note; InputError when even that fails."""
    import atexit
    import shutil

    try:
        folder = tempfile.mkdtemp(prefix="rodservo-rerun-")
    except OSError as exc:
        raise InputError(f"--view: cannot turn Rerun's usage analytics off ({why}) and no temporary folder for "
                         f"its settings ({exc.strerror}); set XDG_CONFIG_HOME and XDG_DATA_HOME to writable "
                         f"folders") from None
    env = dict(os.environ, XDG_CONFIG_HOME=os.path.join(folder, "config"), XDG_DATA_HOME=os.path.join(folder, "data"))
    try:
        res = subprocess.run(_rerun_cli() + ["analytics", "disable"], capture_output=True, text=True, timeout=30,
                             stdin=subprocess.DEVNULL, env=env)
        cfg_file = Path(env["XDG_CONFIG_HOME"]) / "rerun" / "analytics.json"
        off = res.returncode == 0 and json.loads(cfg_file.read_text()).get("analytics_enabled") is False
    except (OSError, ValueError, AttributeError, subprocess.SubprocessError):
        off = False
    if not off:
        shutil.rmtree(folder, ignore_errors=True)
        raise InputError(f"--view: cannot turn Rerun's usage analytics off ({why}), not even in a private "
                         f"folder; set XDG_CONFIG_HOME and XDG_DATA_HOME to writable folders, or run "
                         f"'rerun analytics disable' where HOME is writable; not starting Rerun")
    os.environ["XDG_CONFIG_HOME"], os.environ["XDG_DATA_HOME"] = env["XDG_CONFIG_HOME"], env["XDG_DATA_HOME"]
    atexit.register(shutil.rmtree, folder, True)
    return (f"Rerun's settings folder cannot be written ({why[:80]}): Rerun runs with private settings, analytics "
            f"off, in {folder} (removed at exit); to keep your own: set XDG_CONFIG_HOME / XDG_DATA_HOME to "
            f"writable folders")


def port_listening(port: int, host: str = LOOPBACK, timeout: float = 0.2) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


def private_log(name: str) -> tuple[Path, int]:
    """A new log file `name` in a folder of its own (mode 0700, from `tempfile.mkdtemp`): (its
    path, an fd open for writing). Created with O_EXCL | O_NOFOLLOW: never a file someone else
    planted or a symlink to one (a fixed name in the shared temporary folder would be both)."""
    folder = Path(tempfile.mkdtemp(prefix="rodservo-viewer-"))
    path = folder / name
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
    return path, fd


def _spawn(args: list[str], ports: list[int], log_name: str) -> int:
    """Start the rerun binary as rodservo's child (`rodservo.children`: its own process group,
    ended with rodservo on every way out), wait until every port listens; its pid. Its output
    goes to a log file in a private temporary folder (`private_log`; named in the error when it
    fails)."""
    from rodservo import children

    binary = rerun_binary()
    try:
        log_path, log = private_log(log_name)
    except OSError as exc:
        raise InputError(f"--view: cannot create the viewer's log file ({exc.strerror or exc.__class__.__name__})") \
            from None
    try:
        proc = children.spawn([binary] + args, stdout=log, stderr=subprocess.STDOUT)
    except OSError as exc:
        raise InputError(f"--view: cannot start the Rerun viewer ({exc.strerror or exc.__class__.__name__})") \
            from None
    finally:
        os.close(log)
    deadline = time.monotonic() + START_TIMEOUT_S
    try:
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                tail = [ln for ln in log_path.read_text(errors="replace").splitlines() if ln.strip()][-1:] or [""]
                raise InputError(f"--view: the Rerun viewer exited at start (exit code {proc.returncode}: "
                                 f"{tail[0].strip()[:160]}; log {log_path})")
            if all(port_listening(p) for p in ports):
                return proc.pid
            time.sleep(0.05)
        raise InputError(f"--view: the Rerun viewer did not listen on {LOOPBACK}:{ports[0]} within "
                         f"{START_TIMEOUT_S:g} s (log {log_path})")
    except BaseException:  # refused, or a signal while it started: it ends here
        children.end(proc)
        raise


def grpc_url(port: int) -> str:
    return f"rerun+http://{LOOPBACK}:{port}/proxy"


def web_page(port: int) -> str:
    return f"http://{LOOPBACK}:{port + 1}/?url={quote(grpc_url(port), safe='')}"


def start_viewer(mode: str, port: int) -> tuple[str, str | None, int | None, list[str]]:
    """Open (or connect to) a viewer on 127.0.0.1:port; (gRPC url, web page, spawned pid, notes)."""
    notes = []
    if mode == "auto":
        mode = "native" if has_display() else "web"
        if mode == "web":
            notes.append("no display (DISPLAY/WAYLAND_DISPLAY unset): serving the web viewer instead")
    if mode == "native" and not has_display():
        raise InputError("--view native: no display (DISPLAY/WAYLAND_DISPLAY unset); use --view web (a browser "
                         "viewer on 127.0.0.1) or --view-save FILE.rrd")
    if port_listening(port):
        notes.append(f"connected to the Rerun viewer already listening on {LOOPBACK}:{port}")
        return grpc_url(port), None, None, notes
    if mode == "native":
        pid = _spawn(["--bind", LOOPBACK, "--port", str(port), "--memory-limit", "25%", "--expect-data-soon",
                      "--hide-welcome-screen"], [port], f"rodservo-rerun-viewer-{port}.log")
        notes.append(f"Rerun viewer started (pid {pid}, listening on {LOOPBACK}:{port} only; it ends with this "
                     f"command)")
        return grpc_url(port), None, pid, notes
    if port_listening(port + 1):
        raise InputError(f"--view web: port {port + 1} on {LOOPBACK} is taken; choose another --view-port")
    pid = _spawn(["--serve-web", "--bind", LOOPBACK, "--port", str(port), "--web-viewer-port", str(port + 1),
                  "--server-memory-limit", "25%"], [port, port + 1], f"rodservo-rerun-web-{port}.log")
    page = web_page(port)
    notes.append(f"web viewer at {page} (pid {pid}, {LOOPBACK} only, ends with this command; over ssh: "
                 f"ssh -L {port + 1}:{LOOPBACK}:{port + 1} -L {port}:{LOOPBACK}:{port} HOST)")
    return grpc_url(port), page, pid, notes


def prepare_viewer(target: ViewTarget) -> tuple[str | None, str | None, int | None, list[str]]:
    """Everything before the recording stream opens, in the caller's process: Rerun installed
    (`require_rerun`), its analytics off, the viewer started or found (--view); (gRPC url, web
    page, spawned pid, notes). Raises `InputError` (one line, exit 2) before any work."""
    from rodservo.viz import require_rerun

    require_rerun("--view" if target.mode else "--view-save")
    notes = []
    changed = analytics_off()
    if changed:
        notes.append(changed)
    url = page = pid = None
    if target.mode:
        url, page, pid, more = start_viewer(target.mode, target.port)
        notes += more
    if target.save is not None:
        notes.append(f"saving the stream to {target.save}")
    return url, page, pid, notes


def open_recording(save, url: str | None, name: str = "run", application_id: str = "rodservo") -> ViewStream:
    """A new recording stream (named `name`) to the .rrd file `save` and/or the viewer at `url`."""
    from rodservo.viz import require_rerun

    rr = require_rerun("--view" if url else "--view-save")
    rec = rr.RecordingStream(application_id, recording_id=str(uuid.uuid4()), make_default=False,
                             make_thread_default=False)
    sinks = []
    if save is not None:
        sinks.append(rr.FileSink(str(save)))
    if url is not None:
        sinks.append(rr.GrpcSink(url))
    rec.set_sinks(*sinks)
    rec.send_recording_name(name.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace"))
    return ViewStream(rec, save=None if save is None else Path(save), url=url)


def open_stream(target: ViewTarget, name: str = "run", application_id: str = "rodservo") -> ViewStream:
    """A new recording (named ``name``, e.g. the run's folder) sent to the target's viewer and/or
    file, in this process (`rodservo collect`, `experiment jacobian`, `view`; the loop's
    `RerunSink` opens its stream in a process of its own, `rodservo.viz.worker`)."""
    url, page, pid, notes = prepare_viewer(target)
    stream = open_recording(target.save, url, name, application_id)
    stream.page, stream.viewer_pid, stream.notes = page, pid, notes
    return stream
