"""The `ur5` driver: two (or one) UR arms over RTDE (ur_rtde), planar velocity control.

Command space per arm: ``[vx, vy, wz]`` in the arm's base frame, sent as
``speedL([vx, vy, 0, 0, 0, wz], acceleration, speedl_time)``. Pose read back per arm:
``x, y`` of ``getActualTCPPose()`` and ``theta``, the yaw of the TCP frame about base z
(``atan2(R[1,0], R[0,0])`` of the rotation vector), unwrapped continuously.

Why worker processes. ur_rtde's constructors hold the GIL while they wait, ``speedStop`` can
block for minutes, getters return stale values after a disconnect and ``speedL`` returns True
on a dead connection. So each arm's ``RTDEControlInterface`` + ``RTDEReceiveInterface`` live in
a worker process of their own (multiprocessing, spawn). The loop and the worker share two small
blocks of memory (seqlocked arrays of doubles, no locks, no pipes):

* the command block (driver → worker): the newest command, its post time, a mode (run / stop
  / shutdown) and a stop counter. ``send()`` and ``stop()`` write it and return at once.
* the state block (worker → driver): the newest pose, controller time stamp, connection,
  runtime and safety status, a heartbeat, the last stop confirmed. ``read()`` copies it.

Layers that stop the arm when something goes wrong:

1. the driver refuses a bad command (the one limit verdict, `command_verdict`: non-finite, above
   saturation, leaving the workspace box or the gripper distance within the look-ahead — the
   same `Limits` the central limiter applies, looking ahead `command_hold_s`; or an arm
   unhealthy) and sends zero instead (`refusals`, `last_refusal`);
2. the worker replaces a command the loop has not renewed within ``command_hold_s`` (default
   ``speedl_time``) by zero velocity, and stops the arm if the driver's process dies; a
   command's age counts from the read of the state it was computed from (the loop's `read()`
   before the `send()`), so one posted by a process stopped (SIGSTOP, a paused VM) between
   that read and its post is never sent as new: zero instead;
3. the controller's RTDE watchdog (``setWatchdog(watchdog_hz)``) stops the program when the
   worker stops sending (the worker kicks it while idle);
4. an arm whose worker has died or stops answering is stopped by the driver itself, from the
   loop's process: `stop()` sends ``stop`` to that controller's dashboard server (port 29999,
   a fresh connection, bounded by the stop's timeout) — the program ends and the arm
   decelerates — beside the controller's own watchdog (a second line of defence, since the
   control script re-issues the last speedL target until told otherwise);
5. an arm whose worker stops answering (heartbeat older than ``call_timeout_s``), whose
   connection drops, whose time stamp stops advancing (``stale_timeout_s``), whose program is
   not running, or that is protective- or emergency-stopped is reported unhealthy by
   ``read()`` with a one-line reason; the loop then stops both arms and exits 1.

Before a worker starts, `connect()` takes each arm's ownership lock (`rodservo.drivers.ownership`:
one process per controller, refused with the holder's pid and command line) and each worker asks
the controller's software version over RTDE before ur_rtde touches it (`controller_version`;
an unsupported one is one line, not a crashed worker). A connect that fails for one arm stops
the arms that did connect (speedStop, stopScript through their workers). The worker also
reads ``actual_TCP_speed``: `arm_speeds()` is what the loop verifies each stop with. A pose the
controller reports non-finite makes the arm unhealthy ("controller fault").

Health verdicts latch (`rodservo.drivers.health.HealthLatch`): once an arm was unhealthy it stays
so until ``connect()`` again (``reconnect()`` builds new workers and new interfaces; the library's
own reconnect is not used).
"""
from __future__ import annotations

import math
import multiprocessing as mp
import os
import signal
import socket
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar, NoReturn

import numpy as np

from rodservo.clock import Clock, RealClock
from rodservo.config.fields import setting
from rodservo.controller.control.limits import Tolerance
from rodservo.drivers.base import AXES_PER_ARM, ArmState, RobotDriver, RobotState
from rodservo.drivers.health import HealthLatch
from rodservo.errors import ConfigError, DriverError
from rodservo.geometry import wrap_angle

if TYPE_CHECKING:  # pragma: no cover
    import ctypes

    from rodservo.config.schema import ArmConfig, Config


@dataclass
class UR5Config:
    """Settings of the `ur5` driver (ur-rtde)."""

    connects_to_hosts: ClassVar[bool] = True  # robot.arms[].host are resolved and checked (config/addresses.py)

    rtde_frequency: float = setting(125.0, gt=0.0, max=500.0, doc="RTDE frequency [Hz] (125 CB3, 500 e-Series)")
    speedl_time: float = setting(0.1, gt=0.0, max=1.0, doc="speedL `time` argument [s]: the arm stops by itself after "
                                                           "it")
    acceleration: float = setting(0.25, gt=0.0, max=2.0, doc="speedL acceleration [m/s^2]")
    call_timeout_s: float = setting(0.1, gt=0.0, max=5.0, doc="bound on every call into ur_rtde inside the loop [s]")
    connect_timeout_s: float = setting(10.0, gt=0.0, max=120.0, doc="bound on connecting each arm [s]")
    watchdog_hz: float = setting(10.0, min=2.0, max=125.0,
                                 doc="controller RTDE watchdog: the program stops when commands arrive slower "
                                     "than this [Hz]; >= 2 (an arm whose commands stop is stopped within 0.5 s), "
                                     "<= rtde_frequency, period >= 2 x keepalive_s; it cannot be switched off")
    keepalive_s: float = setting(0.04, gt=0.0, max=0.5,
                                 doc="the arm's worker re-sends (or kicks the watchdog) at least this often [s]")
    command_hold_s: float | None = setting(None, gt=0.0, max=1.0,
                                           doc="a command not renewed by the loop within this is replaced by zero "
                                               "velocity [s] (null = speedl_time)")
    stale_timeout_s: float = setting(0.2, gt=0.0, max=5.0,
                                     doc="a controller time stamp that has not advanced for this long makes the "
                                         "arm unhealthy [s]")
    stop_deceleration: float = setting(0.5, gt=0.0, max=5.0, doc="speedStop deceleration [m/s^2]")
    poll_s: float = setting(0.002, gt=0.0, max=0.05, doc="worker poll period for new commands and state [s]")
    saturation_tolerance: float = setting(1e-6, min=0.0, max=0.1,
                                          doc="relative tolerance on abs(axis) <= saturation before a command is "
                                              "refused")
    workspace_tolerance: list[float] = setting([0.001, 0.001, 0.01], length=3, min=0.0, max=0.02,
                                               doc="tolerance of the workspace box check: x, y [m], theta [rad]")
    distance_tolerance: float = setting(0.002, min=0.0, max=0.02, doc="tolerance of the gripper-distance check [m]")
    disconnect_timeout_s: float = setting(3.0, gt=0.0, max=30.0,
                                          doc="bound on disconnect (stop script, close, end workers) [s]")
    receive_variables: list[str] = setting(
        ["timestamp", "actual_TCP_pose", "robot_status_bits", "safety_status_bits", "runtime_state",
         "robot_mode", "safety_mode"],
        doc="RTDE output variables the receive interface subscribes to")
    resolve_timeout_s: float = setting(2.0, gt=0.0, max=10.0,
                                       doc="bound on resolving an arm's host name before anything connects [s]")

    def validate(self) -> None:
        if self.watchdog_hz > self.rtde_frequency:
            raise ConfigError(f"watchdog_hz: {self.watchdog_hz:g} Hz is above rtde_frequency "
                              f"({self.rtde_frequency:g} Hz); the controller cannot be kicked that often")
        if 1.0 / self.watchdog_hz < 2.0 * self.keepalive_s:
            raise ConfigError(f"watchdog_hz: {self.watchdog_hz:g} Hz (period {1000 / self.watchdog_hz:.0f} ms) with "
                              f"keepalive_s {self.keepalive_s:g} s: the worker kicks the watchdog every keepalive_s, "
                              f"so the period must be >= 2 x keepalive_s (or a healthy arm is stopped)")

# --- shared memory layout --------------------------------------------------------------------
# command block
# C_T_BASIS: when the state the command was computed from was read (the loop's read() before
# this send): the worker judges a command's age from it, so a process stopped (SIGSTOP, a paused
# VM) between its read and its post cannot have a stale command sent as if it were new
C_SEQ, C_CMD_SEQ, C_T_POST, C_VX, C_VY, C_WZ, C_MODE, C_STOP_SEQ, C_T_BASIS = range(9)
C_LEN = 9
MODE_IDLE, MODE_RUN, MODE_STOP, MODE_SHUTDOWN = 0, 1, 2, 3
# state block
# S_TS_BACK: the largest step back of the controller's time stamp between two of its states (the worker sees
# every state, 125-500 Hz: the loop, at 30 Hz, would miss a step back shorter than its own period)
(S_SEQ, S_PHASE, S_HEARTBEAT, S_X, S_Y, S_Z, S_RX, S_RY, S_RZ, S_TS, S_CONNECTED, S_RUNTIME, S_SAFETY,
 S_STATUS, S_SENT_SEQ, S_SENT_T, S_SENT_OK, S_STOP_SEQ, S_STOP_OK, S_TS_ADVANCED, S_N_SENDS, S_ROBOT_MODE,
 S_SAFETY_MODE, S_MAX_CALL, S_HAVE_STATE, S_V_LINEAR, S_V_ANGULAR, S_TS_BACK, S_TS_BACK_FROM) = range(29)
S_LEN = 29
PHASE_STARTING, PHASE_CONNECTING, PHASE_READY, PHASE_FAILED, PHASE_LOST, PHASE_EXITED = range(6)
ERR_LEN = 600
EXIT_LINK_LOST = 17  # a worker's exit code: ur_rtde said the link was lost (`_watch_library`); the text is in `err`
# What ur_rtde 1.6 prints (std::cerr) when its control interface's link breaks, each line *before* it reconnects by
# itself, re-uploads its control script and re-sends the command it was sending (`sendCommand`: reconnect(), then
# `return sendCommand(cmd)`): a stale speedL reaching an arm rodservo has stopped. The worker ends on the first one.
LINK_LOST_LINES = ("closed the connection", "Lost connection to robot", "reconnecting", "Could not receive data",
                   "Could not recover from losing connection")

PLAYING = 2
DASHBOARD_PORT = 29999
RTDE_PORT = 30004
SPEED_VARIABLE = "actual_TCP_speed"  # always subscribed: the stop is verified on the arm's measured speed
# Controller software ur_rtde 1.6 drives through rodservo: a CB3 from PolyScope 3.5 (ur_rtde's control
# script uses the lower range of the registers, "only available on PolyScope versions > 3.4"), an e-Series from
# 5.5 (ur_rtde's tested range begins there). Others are refused before the library touches them (an
# unsupported 5.0 crashed its worker with a segfault and dozens of "reconnecting" lines).
SUPPORTED_VERSIONS = {3: 5, 5: 5}  # major: lowest minor
IN_USE_TEXT = "already in use"
RUNTIME_NAMES = {0: "STOPPING", 1: "STOPPED", 2: "PLAYING", 3: "PAUSING", 4: "PAUSED", 5: "RESUMING"}
(BIT_PROTECTIVE, BIT_SAFEGUARD, BIT_SYSTEM_ESTOP, BIT_ROBOT_ESTOP, BIT_ESTOP, BIT_VIOLATION,
 BIT_FAULT) = 2, 4, 5, 6, 7, 8, 9


def _write_block(arr, values: dict) -> None:
    """Seqlock write (single writer): odd sequence while writing, even when done."""
    arr[0] = arr[0] + 1.0
    for k, v in values.items():
        arr[k] = v
    arr[0] = arr[0] + 1.0


def _read_block(arr, tries: int = 40) -> list[float] | None:
    """Seqlock read; None when no consistent copy was had (bounded: a few tries, a few yields)."""
    for i in range(tries):
        s1 = arr[0]
        if not int(s1) % 2:
            data = arr[:]
            if arr[0] == s1:
                return data
        if i >= tries // 2:
            time.sleep(0)  # let a preempted writer finish
    return None


def _write_text(buf, text: str) -> None:
    raw = text.encode("utf-8", "replace")[: ERR_LEN - 1]
    buf[: len(raw) + 1] = raw + b"\0"


def _read_text(buf) -> str:
    raw = bytes(buf[:])
    return raw.split(b"\0", 1)[0].decode("utf-8", "replace")


def rotvec_yaw(rv) -> float:
    """Yaw of a rotation vector's frame about base z: atan2(R[1,0], R[0,0])."""
    rx, ry, rz = (float(v) for v in rv)
    th = math.sqrt(rx * rx + ry * ry + rz * rz)
    if th < 1e-12:
        return 0.0
    kx, ky, kz = rx / th, ry / th, rz / th
    c, s, v = math.cos(th), math.sin(th), 1.0 - math.cos(th)
    r00 = kx * kx * v + c
    r10 = ky * kx * v + kz * s
    return math.atan2(r10, r00)


def controller_version(host: str, timeout: float, port: int = RTDE_PORT) -> tuple[int, int, int, int]:
    """(major, minor, bugfix, build) of the controller's software, asked over RTDE on a connection of
    its own (protocol version request 'V', then controller version 'v'), each step bounded by
    `timeout`. Raises OSError (no RTDE server, no answer) or ValueError (not an RTDE reply)."""
    import struct

    def reply(sock, want: int) -> bytes:
        head = b""
        while len(head) < 3:
            chunk = sock.recv(3 - len(head))
            if not chunk:
                raise OSError("the controller closed the RTDE connection")
            head += chunk
        size, mtype = struct.unpack(">HB", head)
        body = b""
        while len(body) < size - 3:
            chunk = sock.recv(size - 3 - len(body))
            if not chunk:
                raise OSError("the controller closed the RTDE connection")
            body += chunk
        if mtype != want:
            raise ValueError(f"unexpected RTDE reply type {mtype} (asked for {want})")
        return body

    with socket.create_connection((host, port), timeout=max(0.01, timeout)) as sock:
        sock.settimeout(max(0.01, timeout))
        sock.sendall(struct.pack(">HBH", 5, 86, 2))  # 'V': protocol version 2
        reply(sock, 86)
        sock.sendall(struct.pack(">HB", 3, 118))  # 'v': controller version
        body = reply(sock, 118)
        if len(body) < 16:
            raise ValueError("short controller version reply")
        major, minor, bugfix, build = struct.unpack_from(">IIII", body)
        return int(major), int(minor), int(bugfix), int(build)


def version_problem(version) -> str:
    """Why rodservo does not drive a controller of this software version ('' when it does)."""
    major, minor = int(version[0]), int(version[1])
    if major in SUPPORTED_VERSIONS and minor >= SUPPORTED_VERSIONS[major]:
        return ""
    shown = ".".join(str(int(v)) for v in version)
    return (f"controller software {shown} is not supported (rodservo drives a CB3 from PolyScope 3.5, an e-Series "
            f"from 5.5, through ur_rtde's control script; PolyScope X is not); update the controller's software")


def _library_failure(text: str) -> str:
    """ur_rtde's failure text, or what it means for rodservo where the library's own words mislead."""
    if IN_USE_TEXT in text:
        return ("another RTDE client is connected to this arm and holds its input registers (another rodservo, "
                "or another program on the network?); end it, then try again")
    return text


# --- the worker process ----------------------------------------------------------------------

def _mute_stderr() -> int | None:  # pragma: no cover - child
    """Point this process's fd 2 at /dev/null; the saved fd (None when that failed)."""
    try:
        saved = os.dup(2)
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, 2)
        os.close(null)
        return saved
    except OSError:
        return None


def _restore_stderr(saved: int | None) -> None:  # pragma: no cover - child
    if saved is not None:
        try:
            os.dup2(saved, 2)
            os.close(saved)
        except OSError:
            pass


def _watch_library(err) -> bool:  # pragma: no cover - child
    """Point this process's fd 2 (where ur_rtde's std::cerr goes) at a pipe that a thread reads: the
    library's lines go on to the real stderr, and the first one that says the control link broke
    (`LINK_LOST_LINES`) ends the process at once (exit `EXIT_LINK_LOST`, the line in `err`), before the
    library's own reconnect can re-send a command. False when the pipe could not be set up."""
    try:
        read_fd, write_fd = os.pipe()
        real = os.dup(2)
        os.dup2(write_fd, 2)
        os.close(write_fd)
    except OSError:
        return False

    def watch():
        buf = b""
        while True:
            try:
                chunk = os.read(read_fd, 4096)
            except OSError:
                return
            if not chunk:
                return
            try:
                os.write(real, chunk)
            except OSError:
                pass
            buf = (buf + chunk)[-4096:]
            text = buf.decode("utf-8", "replace")
            hit = next((line for line in text.splitlines() if any(k in line for k in LINK_LOST_LINES)), None)
            if hit is not None:
                _write_text(err, f"RTDE connection to the controller lost (ur_rtde: {hit.strip()[:200]}); its "
                                 f"reconnect refused, the worker ended")
                os._exit(EXIT_LINK_LOST)

    threading.Thread(target=watch, name="ur_rtde-stderr", daemon=True).start()
    return True


def _worker_main(name: str, host: str, ucfg: dict, cmd, st, err, parent_pid: int) -> None:  # pragma: no cover - child
    """One arm: own the ur_rtde interfaces, forward commands, publish state. Runs in a child process."""
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C goes to the loop, which stops us
    except (ValueError, OSError):
        pass
    term = []
    try:
        signal.signal(signal.SIGTERM, lambda *_: term.append(1))  # stop the arm, then leave
    except (ValueError, OSError):
        pass
    now = time.monotonic
    _write_block(st, {S_PHASE: PHASE_CONNECTING, S_HEARTBEAT: now()})

    def fail(text: str) -> NoReturn:
        _write_text(err, text)
        _write_block(st, {S_PHASE: PHASE_FAILED, S_HEARTBEAT: now()})
        os._exit(0)

    try:  # the controller's software first, before the library touches it
        problem = version_problem(controller_version(host, float(ucfg["connect_timeout_s"]) + 1.0))
    except OSError as exc:
        problem = (f"no RTDE server answering at {host}:{RTDE_PORT} "
                   f"({(exc.strerror or str(exc) or type(exc).__name__).lower()}); verify the IP address and that "
                   f"the controller is on")
    except ValueError as exc:
        problem = f"not an RTDE server at {host}:{RTDE_PORT} ({exc})"
    if problem:
        fail(problem)
    ctrl = None
    quiet = _mute_stderr()  # ur_rtde prints "connect: Connection refused" itself; the failure is our one line
    try:
        import rtde_control
        import rtde_receive

        freq = float(ucfg["rtde_frequency"])
        variables = list(ucfg["receive_variables"])
        if SPEED_VARIABLE not in variables:
            variables.append(SPEED_VARIABLE)
        recv = rtde_receive.RTDEReceiveInterface(host, freq, variables)
        if not recv.isConnected():
            raise RuntimeError("receive interface not connected")
        ctrl = rtde_control.RTDEControlInterface(host, freq)
        if not ctrl.isProgramRunning():
            raise RuntimeError("control script is not running after connect")
        if ucfg["watchdog_hz"] > 0 and not ctrl.setWatchdog(float(ucfg["watchdog_hz"])):
            raise RuntimeError("setWatchdog refused by the controller")
    except Exception as exc:  # noqa: BLE001 - every library failure ends the worker with its text
        if ctrl is not None:  # the control script may be running: end it, do not leave it to the watchdog
            try:
                ctrl.speedStop(float(ucfg["stop_deceleration"]))
                ctrl.stopScript()
            except Exception:  # noqa: BLE001
                pass
        fail(_library_failure(f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__))
    _restore_stderr(quiet)
    _watch_library(err)  # from here on, the library's own reconnect ends the worker

    accel = float(ucfg["acceleration"])
    t_speedl = float(ucfg["speedl_time"])
    hold = float(ucfg["command_hold_s"] or ucfg["speedl_time"])
    keepalive = float(ucfg["keepalive_s"])
    decel = float(ucfg["stop_deceleration"])
    poll = float(ucfg["poll_s"])
    zero6 = [0.0] * 6

    last_cmd_seq = 0.0
    last_stop_seq = 0.0
    last_send = 0.0
    active = False  # a non-zero velocity may be in force
    last_ts = -1.0
    ts_advanced = now()
    ts_back, ts_back_from = 0.0, 0.0  # the largest step back of the time stamp, and the stamp it stepped from
    n_sends = 0
    max_call = 0.0
    playing = True
    sent_seq, sent_t, sent_ok = 0.0, 0.0, 1.0
    stop_seq_done, stop_ok = 0.0, 0.0

    def timed(fn, *args):
        nonlocal max_call
        t0 = now()
        try:
            ok = bool(fn(*args))
        except Exception:  # noqa: BLE001
            ok = False
        max_call = max(max_call, now() - t0)
        return ok

    def halt():
        if playing:
            if active:
                timed(ctrl.speedL, zero6, decel, t_speedl)
            timed(ctrl.speedStop, decel)

    while True:
        t = now()
        if term or os.getppid() != parent_pid:  # terminated, or the driver's process died: stop, leave
            halt()
            os._exit(0)
        c = _read_block(cmd)
        mode = int(c[C_MODE]) if c else MODE_IDLE
        if mode == MODE_SHUTDOWN:
            halt()
            if playing:
                timed(ctrl.stopScript)
            _write_block(st, {S_PHASE: PHASE_EXITED, S_HEARTBEAT: now()})
            try:
                ctrl.disconnect()
                recv.disconnect()
            except Exception:  # noqa: BLE001
                pass
            os._exit(0)
        if c and mode == MODE_STOP and c[C_STOP_SEQ] != last_stop_seq:
            last_stop_seq = c[C_STOP_SEQ]
            ok1 = timed(ctrl.speedL, zero6, decel, t_speedl) if playing else False
            ok2 = timed(ctrl.speedStop, decel) if playing else False
            n_sends += 2
            active = False
            last_send = now()
            stop_seq_done, stop_ok = last_stop_seq, float(ok1 and ok2)
        elif c and mode == MODE_RUN and playing:
            basis = c[C_T_BASIS] if 0.0 < c[C_T_BASIS] <= c[C_T_POST] else c[C_T_POST]
            fresh = t - basis < hold  # the command's age from the state it was computed from
            v6 = [c[C_VX], c[C_VY], 0.0, 0.0, 0.0, c[C_WZ]]
            if c[C_CMD_SEQ] != last_cmd_seq and fresh:
                last_cmd_seq = c[C_CMD_SEQ]
                ok = timed(ctrl.speedL, v6, accel, t_speedl)
                n_sends += 1
                last_send = now()
                active = any(v6)
                sent_seq, sent_t, sent_ok = last_cmd_seq, last_send, float(ok)
            elif t - last_send >= keepalive:
                if fresh and active:
                    timed(ctrl.speedL, v6, accel, t_speedl)
                elif active:  # the loop stopped renewing its command: zero velocity
                    timed(ctrl.speedL, zero6, accel, t_speedl)
                    active = False
                else:
                    timed(ctrl.kickWatchdog)
                n_sends += 1
                last_send = now()
        elif playing and t - last_send >= keepalive:
            if active:
                timed(ctrl.speedL, zero6, accel, t_speedl)
                active = False
            else:
                timed(ctrl.kickWatchdog)
            last_send = now()
        # --- state
        try:
            connected = bool(recv.isConnected() and ctrl.isConnected())
            pose = list(recv.getActualTCPPose())
            ts = float(recv.getTimestamp())
            runtime = int(recv.getRuntimeState())
            safety = int(recv.getSafetyStatusBits())
            status = int(recv.getRobotStatus())
            rmode = int(recv.getRobotMode())
            smode = int(recv.getSafetyMode())
            speed = list(recv.getActualTCPSpeed())
        except Exception as exc:  # noqa: BLE001
            _write_text(err, f"reading state failed: {type(exc).__name__}: {exc}")
            _write_block(st, {S_PHASE: PHASE_LOST, S_CONNECTED: 0.0, S_HEARTBEAT: now()})
            os._exit(0)
        playing = runtime == PLAYING
        if ts != last_ts:
            if 0.0 <= last_ts and ts < last_ts and last_ts - ts > ts_back:
                ts_back, ts_back_from = last_ts - ts, last_ts
            last_ts, ts_advanced = ts, now()
        if len(pose) != 6:
            pose = [math.nan] * 6
        if len(speed) == 6:
            v_lin = math.sqrt(speed[0] ** 2 + speed[1] ** 2 + speed[2] ** 2)
            v_ang = math.sqrt(speed[3] ** 2 + speed[4] ** 2 + speed[5] ** 2)
        else:
            v_lin = v_ang = math.nan
        vals = {S_HEARTBEAT: now(), S_X: pose[0], S_Y: pose[1], S_Z: pose[2], S_RX: pose[3], S_RY: pose[4],
                S_RZ: pose[5], S_TS: ts, S_CONNECTED: float(connected), S_RUNTIME: runtime, S_SAFETY: safety,
                S_STATUS: status, S_SENT_SEQ: sent_seq, S_SENT_T: sent_t, S_SENT_OK: sent_ok,
                S_STOP_SEQ: stop_seq_done, S_STOP_OK: stop_ok, S_TS_ADVANCED: ts_advanced, S_N_SENDS: n_sends,
                S_ROBOT_MODE: rmode, S_SAFETY_MODE: smode, S_MAX_CALL: max_call, S_HAVE_STATE: 1.0,
                S_PHASE: PHASE_READY, S_V_LINEAR: v_lin, S_V_ANGULAR: v_ang, S_TS_BACK: ts_back,
                S_TS_BACK_FROM: ts_back_from}
        if not connected:
            # Never let the library reconnect behind our back: latch, report and leave.
            _write_text(err, "RTDE connection to the controller lost")
            vals[S_PHASE] = PHASE_LOST
            _write_block(st, vals)
            os._exit(0)
        _write_block(st, vals)
        dt = poll - (now() - t)
        if dt > 0:
            time.sleep(dt)


# --- the driver --------------------------------------------------------------------------------

def dashboard_stop_until(host: str, deadline: float, port: int = DASHBOARD_PORT, retry_s: float = 0.02) -> str:
    """`dashboard_stop`, tried again every `retry_s` while the controller cannot be reached (a dropped
    link coming back), until time.monotonic() reaches `deadline`; the last reply."""
    while True:
        left = deadline - time.monotonic()
        reply = dashboard_stop(host, max(0.01, left), port)
        if reply.startswith("Stopped") or not reply.startswith("dashboard not reachable"):
            return reply
        if deadline - time.monotonic() <= retry_s:
            return reply
        time.sleep(retry_s)


def dashboard_stop(host: str, timeout: float, port: int = DASHBOARD_PORT) -> str:
    """Send ``stop`` to a UR controller's dashboard server on a fresh connection: the running
    program stops and the arm decelerates. Returns the controller's reply ('Stopped'), or why it
    failed. Bounded by `timeout` (connect and each reply)."""
    try:
        with socket.create_connection((host, port), timeout=max(0.01, timeout)) as sock:
            sock.settimeout(max(0.01, timeout))
            f = sock.makefile("rb")
            f.readline()  # banner: "Connected: Universal Robots Dashboard Server"
            sock.sendall(b"stop\n")
            return f.readline().decode("utf-8", "replace").strip() or "no reply"
    except OSError as exc:
        return f"dashboard not reachable ({exc.strerror or exc.__class__.__name__})"


class _Arm:
    def __init__(self, cfg: ArmConfig) -> None:
        self.cfg = cfg
        self.name = cfg.name
        self.host = cfg.host
        self.proc: mp.process.BaseProcess | None = None
        # the blocks shared with the worker (RawArray 'd' and 'c', made at connect): command, state, error text
        self.cmd: ctypes.Array[ctypes.c_double] | None = None
        self.st: ctypes.Array[ctypes.c_double] | None = None
        self.err: ctypes.Array[ctypes.c_char] | None = None
        self.cmd_seq = 0
        self.stop_seq = 0
        self.theta: float | None = None
        self.last_state: list | None = None
        self.connected = False


class UR5Driver(RobotDriver):
    """UR arms over RTDE, one worker process per arm (see module docstring)."""

    name = "ur5"
    config_cls = UR5Config
    real_time_only = True
    checks_start_envelope = True

    @classmethod
    def from_config(cls, cfg: Config, clock: Clock) -> UR5Driver:
        return cls(cfg, clock)

    @classmethod
    def command_horizon_s(cls, cfg: Config) -> float:
        """A command stays in force until the worker replaces it by zero: `command_hold_s`."""
        u = cfg.robot.ur5
        return float(u.command_hold_s or u.speedl_time)

    def __init__(self, cfg: Config, clock: Clock | None = None):
        robot_cfg = cfg.robot
        self.cfg = robot_cfg
        self.ucfg = robot_cfg.ur5
        self.limits = self.limits_from_config(cfg)
        u = self.ucfg
        self.tolerance = Tolerance(saturation=u.saturation_tolerance, workspace=tuple(u.workspace_tolerance),
                                   distance=u.distance_tolerance)
        self._health = HealthLatch()
        self.dashboard_stops: dict[str, str] = {}  # arm → the dashboard's reply, for arms stopped that way
        self.clock = clock or RealClock()
        self.arm_names = tuple(a.name for a in robot_cfg.arms)
        self._arms = [_Arm(a) for a in robot_cfg.arms]
        self._connected = False
        self.hold_s = float(self.ucfg.command_hold_s or self.ucfg.speedl_time)
        self._ctx = mp.get_context("spawn")
        self._read_t: float | None = None  # monotonic time of the last read()
        self._sent_t = 0.0  # ... and of the last send()
        self._write_lock = threading.Lock()  # one writer per command block, even if stop() comes from a thread
        self._locks: list = []  # the arms' ownership locks (rodservo.drivers.ownership), held while connected

    def _take_locks(self) -> None:
        """One owner per arm: lock every arm's controller address before anything connects
        (rodservo.drivers.ownership; ArmInUse names the process that holds one)."""
        from rodservo.config.addresses import resolve
        from rodservo.drivers import ownership

        if self._locks:
            return
        arms = {}
        for arm in self._arms:
            try:
                addresses = resolve(arm.host, self.ucfg.resolve_timeout_s)
            except (OSError, UnicodeError):  # bounded (TimeoutError included); the config check said so first
                raise DriverError(f"arm '{arm.name}' ({arm.host}): cannot connect: the address does not resolve "
                                  f"within {self.ucfg.resolve_timeout_s:g} s", source="ur5") from None
            arms[arm.name] = (arm.host, addresses)
        self._locks = ownership.acquire(arms)

    def _release_locks(self) -> None:
        from rodservo.drivers import ownership

        ownership.release(self._locks)
        self._locks = []

    # --- lifecycle -----------------------------------------------------------------------------
    def connect(self) -> None:
        if self._connected:
            return
        u = self.ucfg
        self._take_locks()  # before any connection: a second process is refused here, the first undisturbed
        ucfg = {k: getattr(u, k) for k in ("rtde_frequency", "speedl_time", "acceleration", "watchdog_hz",
                                            "keepalive_s", "command_hold_s", "stop_deceleration", "poll_s",
                                            "receive_variables", "connect_timeout_s")}
        ucfg["receive_variables"] = list(ucfg["receive_variables"])
        workers: dict[int, mp.process.BaseProcess] = {}  # id(arm): its worker
        for arm in self._arms:
            arm.cmd = self._ctx.RawArray("d", C_LEN)
            arm.st = self._ctx.RawArray("d", S_LEN)
            arm.err = self._ctx.RawArray("c", ERR_LEN)
            arm.cmd_seq = arm.stop_seq = 0
            arm.theta = None
            arm.last_state = None
            proc = arm.proc = self._ctx.Process(target=_worker_main, name=f"rodservo-ur5-{arm.name}", daemon=True,
                                                args=(arm.name, arm.host, ucfg, arm.cmd, arm.st, arm.err,
                                                      os.getpid()))
            proc.start()
            workers[id(arm)] = proc
        deadline = time.monotonic() + u.connect_timeout_s
        failures: list[tuple] = []
        grace_until = None  # after a first failure, a moment for the other arms' own verdicts (all named)
        pending = list(self._arms)
        while pending and (grace_until is None or time.monotonic() < grace_until):
            for arm in list(pending):
                s = _read_block(arm.st)
                phase = int(s[S_PHASE]) if s else PHASE_STARTING
                if s and phase == PHASE_READY and s[S_HAVE_STATE]:
                    pending.remove(arm)
                elif phase in (PHASE_FAILED, PHASE_LOST, PHASE_EXITED):
                    failures.append((arm, _read_text(arm.err) or "worker failed"))
                    pending.remove(arm)
                elif not workers[id(arm)].is_alive():
                    failures.append((arm, f"driver worker died during connect (exit code "
                                          f"{workers[id(arm)].exitcode})"))
                    pending.remove(arm)
            if failures and grace_until is None:
                grace_until = min(deadline, time.monotonic() + 1.0)
            if pending and not failures and self.abort is not None and self.abort():
                failures.append((pending[0], "connect interrupted"))
                break
            if pending and time.monotonic() > deadline:
                failures += [(arm, f"no answer from the controller within {u.connect_timeout_s:g} s")
                             for arm in pending]
                break
            if pending:
                time.sleep(0.005)
        if failures:
            failures += [(arm, "no answer yet when the other arm failed") for arm in pending
                         if all(arm is not f[0] for f in failures)]
            # the arms that did connect are stopped explicitly (speedStop, stopScript through their
            # workers), not left to the controller's watchdog; then every worker ends
            self._shutdown_workers()
            self._release_locks()
            order = {id(a): i for i, a in enumerate(self._arms)}
            failures.sort(key=lambda f: order[id(f[0])])
            raise DriverError("; ".join(f"arm '{arm.name}' ({arm.host}): cannot connect: {msg}"
                                        for arm, msg in failures), source="ur5")
        for arm in self._arms:
            arm.connected = True
        self._health.reset()
        self._connected = True
        self.halted = False
        self.start_envelope_pending = True

    def reconnect(self) -> None:
        """New workers, new ur_rtde interfaces (the library's own reconnect is not used); the arms'
        locks stay held in between."""
        self._shutdown_workers()
        self.connect()

    def disconnect(self) -> None:
        self._shutdown_workers()
        self._release_locks()

    def _shutdown_workers(self) -> None:
        """Every live worker stops its arm (if its program runs) and its control script, then leaves;
        a worker that does not within the bound is killed."""
        if not any(a.proc is not None for a in self._arms):
            self._connected = False
            return
        t_post = time.monotonic()
        for arm in self._arms:
            if arm.proc is not None and arm.proc.is_alive():
                self._post(arm, mode=MODE_SHUTDOWN)
        deadline = t_post + self.ucfg.disconnect_timeout_s
        grace = max(0.5, self.ucfg.call_timeout_s)
        while time.monotonic() < deadline:
            alive = [(a, p) for a in self._arms if (p := a.proc) is not None and p.is_alive()]
            if not alive:
                break
            for arm, proc in alive:
                s = _read_block(arm.st)
                # a worker stuck in a ur_rtde call (frozen controller) never gets to shut down: kill it now
                if (s is not None and int(s[S_PHASE]) != PHASE_EXITED and s[S_HEARTBEAT] < t_post
                        and time.monotonic() - t_post > grace):
                    proc.kill()
            time.sleep(0.005)
        self._kill_all()

    def _kill_all(self) -> None:
        for arm in self._arms:
            p = arm.proc
            if p is not None:
                if p.is_alive():
                    p.kill()
                p.join(2.0)
                try:
                    p.close()
                except ValueError:
                    pass
            arm.proc = None
            arm.cmd = None  # released: nothing of this arm is left to stop
            arm.connected = False
        self._connected = False

    def kill_worker(self, name: str) -> None:
        """Kill one arm's worker, as a crash would (`stop()` then stops its arm through the
        dashboard; the controller's watchdog also does, after 1/watchdog_hz)."""
        for arm in self._arms:
            if arm.name == name and arm.proc is not None and arm.proc.is_alive():
                arm.proc.kill()

    def __del__(self):  # best effort: never leave workers behind
        try:
            self._kill_all()
            self._release_locks()
        except Exception:  # noqa: BLE001
            pass

    # --- state ------------------------------------------------------------------------------
    def _post(self, arm: _Arm, *, mode: int, v=(0.0, 0.0, 0.0), basis_t: float | None = None) -> None:
        with self._write_lock:
            t_post = time.monotonic()
            vals = {C_MODE: float(mode), C_T_POST: t_post, C_T_BASIS: float(basis_t or t_post)}
            if mode == MODE_RUN:
                arm.cmd_seq += 1
                vals.update({C_CMD_SEQ: float(arm.cmd_seq), C_VX: float(v[0]), C_VY: float(v[1]),
                             C_WZ: float(v[2])})
            elif mode == MODE_STOP:
                arm.stop_seq += 1
                vals.update({C_STOP_SEQ: float(arm.stop_seq), C_VX: 0.0, C_VY: 0.0, C_WZ: 0.0})
            _write_block(arm.cmd, vals)

    def _arm_state(self, arm: _Arm, t: float) -> ArmState:
        u = self.ucfg
        where = f"(controller {arm.host})"
        if arm.proc is None or arm.st is None:
            return ArmState(arm.name, np.full(3, np.nan), math.nan, connected=False, healthy=False,
                            reason=f"not connected {where}")
        s = _read_block(arm.st)
        if s is None:  # the worker was preempted in the middle of a write: use the last snapshot
            s = arm.last_state
        else:
            arm.last_state = s
        reason, connected = "", True
        if s is None:
            reason = f"driver worker state unreadable {where}"
        elif not s[S_HAVE_STATE]:
            reason, connected = f"no state received yet {where}", False
        if s is not None and not reason:
            phase = int(s[S_PHASE])
            alive = arm.proc.is_alive()
            bits = int(s[S_SAFETY])
            if phase == PHASE_LOST:
                reason, connected = f"{_read_text(arm.err) or 'connection lost'} {where}", False
            elif not alive and arm.proc.exitcode == EXIT_LINK_LOST:
                reason, connected = f"{_read_text(arm.err) or 'RTDE connection lost'} {where}", False
            elif not alive or phase == PHASE_EXITED:
                reason, connected = f"driver worker died (exit code {arm.proc.exitcode}) {where}", False
            elif t - s[S_HEARTBEAT] > u.call_timeout_s:
                reason, connected = (f"driver worker not answering for {t - s[S_HEARTBEAT]:.2f} s "
                                     f"(stuck in a ur_rtde call?) {where}"), False
            elif not s[S_CONNECTED]:
                reason, connected = f"RTDE connection lost {where}", False
            elif bits & ((1 << BIT_ESTOP) | (1 << BIT_ROBOT_ESTOP) | (1 << BIT_SYSTEM_ESTOP)):
                reason = f"emergency stop {where}"
            elif bits & (1 << BIT_PROTECTIVE):
                reason = f"protective stop {where}"
            elif bits & (1 << BIT_SAFEGUARD):
                reason = f"safeguard stop {where}"
            elif bits & ((1 << BIT_VIOLATION) | (1 << BIT_FAULT)):
                reason = f"safety fault (safety status bits {bits:#x}) {where}"
            elif int(s[S_RUNTIME]) != PLAYING:
                rs = RUNTIME_NAMES.get(int(s[S_RUNTIME]), str(int(s[S_RUNTIME])))
                reason = f"control program not running (runtime state {rs}) {where}"
            elif s[S_TS_BACK] > 0.0:
                reason = (f"controller clock stepped back {s[S_TS_BACK] * 1000:.1f} ms (time stamp "
                          f"{s[S_TS_BACK_FROM]:.3f} s, then {s[S_TS_BACK_FROM] - s[S_TS_BACK]:.3f} s): a controller's "
                          f"time stamp never goes back: was the controller restarted, or does another controller "
                          f"answer at this address? {where}")
            elif t - s[S_TS_ADVANCED] > u.stale_timeout_s:
                reason = f"controller state stale: time stamp not advancing for {t - s[S_TS_ADVANCED]:.2f} s {where}"
            elif not all(math.isfinite(v) for v in s[S_X:S_RZ + 1]):
                shown = ", ".join(f"{v:g}" for v in s[S_X:S_RZ + 1])
                reason = f"controller fault: non-finite TCP pose [{shown}] {where}"
        connected, healthy, reason = self._health.judge(arm.name, reason, connected)
        if s is not None and s[S_HAVE_STATE]:
            yaw = rotvec_yaw(s[S_RX:S_RZ + 1])
            if arm.theta is None or not math.isfinite(arm.theta):
                arm.theta = yaw
            else:
                arm.theta = arm.theta + float(wrap_angle(yaw - arm.theta))  # unwrapped: no jump at ±pi
            pose = np.array([s[S_X], s[S_Y], arm.theta], dtype=float)
            ts = float(s[S_TS])
        else:
            pose, ts = np.full(3, np.nan), math.nan
        return ArmState(arm.name, pose, ts, connected=connected, healthy=healthy, reason=reason)

    def read(self) -> RobotState:
        t = time.monotonic()
        self._read_t = t  # the basis of the next send's command (see `send`)
        arms = tuple(self._arm_state(a, t) for a in self._arms)
        return RobotState(arms=arms, t_read=self.clock.now())

    # --- commands ------------------------------------------------------------------------------
    def unhealthy_refusal(self, cmd: np.ndarray, state: RobotState) -> str:
        """Why a motion command may not go to an unhealthy arm ('' when none)."""
        for i, a in enumerate(state.arms):
            if np.any(cmd[AXES_PER_ARM * i: AXES_PER_ARM * (i + 1)]) and not (a.connected and a.healthy):
                return f"arm '{a.name}' is not healthy ({a.reason})"
        return ""

    def send(self, command: np.ndarray) -> np.ndarray:
        if not self._connected:
            raise DriverError("ur5 driver: send() before connect()", source="ur5")
        # the command was computed from the state the caller read last (the loop reads, then sends);
        # without a read since the last send, from the state this send reads
        basis = self._read_t if self._read_t is not None and self._read_t > self._sent_t else None
        state = self.read()
        if basis is None:
            basis = self._read_t
        self._sent_t = time.monotonic()
        try:
            cmd = np.asarray(command, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            cmd = np.full(self.n_axes + 1, np.nan)
        unhealthy = self.unhealthy_refusal(cmd, state) if cmd.shape == (self.n_axes,) else ""
        out = self.gate(cmd, state.pose_vector, refusal=unhealthy)
        if self.halted:  # stopped: the workers keep their stop (zero), nothing is posted until the next run
            return out
        for i, arm in enumerate(self._arms):
            if arm.proc is not None:
                self._post(arm, mode=MODE_RUN, v=out[AXES_PER_ARM * i: AXES_PER_ARM * (i + 1)], basis_t=basis)
        return out

    def _worker_gone(self, arm: _Arm, now: float) -> bool:
        """The arm's worker cannot stop its arm: dead, or not answering (stuck in a ur_rtde call)."""
        if arm.proc is None or not arm.proc.is_alive():
            return arm.st is not None  # it was connected once
        s = _read_block(arm.st) or arm.last_state
        return s is not None and now - s[S_HEARTBEAT] > self.ucfg.call_timeout_s

    def _link_lost(self, arm: _Arm) -> bool:
        """The arm's worker reported its RTDE link lost (or ended on it): stops through it cannot be trusted."""
        s = _read_block(arm.st) if arm.st is not None else None
        if s is not None and (int(s[S_PHASE]) == PHASE_LOST or (s[S_HAVE_STATE] and not s[S_CONNECTED])):
            return True
        return arm.proc is not None and arm.proc.exitcode == EXIT_LINK_LOST

    def stop(self, timeout: float = 0.5) -> bool:
        """Zero velocity to every arm within `timeout`; True when every arm confirmed.

        Each arm is stopped through its worker (speedL to zero, then speedStop). An arm whose worker
        cannot do it — dead, stuck in a ur_rtde call (no heartbeat within ``call_timeout_s``: it is
        killed first, so that a call blocked in the library's own reconnect can never complete and
        re-send a motion), or whose RTDE link was lost — is stopped from this process through its
        controller's dashboard (``stop``, retried while the controller cannot be reached, until the
        deadline). An arm whose worker has not confirmed by half the timeout gets the dashboard
        stop as well. After a stop, `send` sends only zero until the next `connect` or run
        (`RobotDriver.halted`)."""
        start = time.monotonic()
        deadline = start + max(0.0, float(timeout))
        escalate_at = start + max(0.0, float(timeout)) / 2.0
        self.halted = True
        rescue: dict[str, tuple] = {}

        def rescue_arm(arm: _Arm) -> None:
            if arm.name in rescue:
                return
            if arm.proc is not None and arm.proc.is_alive() and self._worker_gone(arm, time.monotonic()):
                arm.proc.kill()  # stuck in the library: never let that call finish
            box: dict = {}
            th = threading.Thread(target=lambda a=arm, b=box: b.update(reply=dashboard_stop_until(a.host, deadline)),
                                  name=f"dashboard-stop-{arm.name}", daemon=True)
            th.start()
            rescue[arm.name] = (th, box)

        waiting = []
        now = time.monotonic()
        for arm in self._arms:
            if arm.cmd is None:
                continue
            if self._worker_gone(arm, now) or self._link_lost(arm):
                rescue_arm(arm)
            if arm.proc is not None and arm.proc.is_alive():
                self._post(arm, mode=MODE_STOP)
                waiting.append(arm)
        confirmed = {a.name: False for a in self._arms}
        while waiting:
            now = time.monotonic()
            for arm in list(waiting):
                s = _read_block(arm.st)
                if s is not None and s[S_STOP_SEQ] >= arm.stop_seq:
                    confirmed[arm.name] = bool(s[S_STOP_OK])
                    waiting.remove(arm)
                elif self._worker_gone(arm, now) or self._link_lost(arm):  # gone or stuck while we wait
                    rescue_arm(arm)
                    waiting.remove(arm)
                elif now >= escalate_at:
                    rescue_arm(arm)  # slow to confirm: the dashboard as well, the worker may still confirm
            if not waiting:
                break
            left = deadline - time.monotonic()
            if left <= 0:
                break
            time.sleep(min(0.001, left))
        self.dashboard_stops = {}
        for name, (th, box) in rescue.items():
            th.join(max(0.0, deadline - time.monotonic()))
            reply = box.get("reply", "no reply within the stop timeout")
            self.dashboard_stops[name] = reply
            confirmed[name] = confirmed[name] or reply.startswith("Stopped")
        self.last_stop = confirmed
        return all(confirmed.values())

    def arm_speeds(self) -> dict[str, tuple[float, float]]:
        """Each arm's measured TCP speed (``actual_TCP_speed``: linear, angular) from its worker's
        newest state; NaN for an arm whose worker is gone or not answering, or whose controller
        time stamp stopped advancing (no fresh state: the speed is unknown)."""
        out = {}
        now = time.monotonic()
        for arm in self._arms:
            s = _read_block(arm.st) if arm.st is not None else None
            alive = arm.proc is not None and arm.proc.is_alive()
            stale = (now - s[S_HEARTBEAT] > self.ucfg.call_timeout_s
                     or now - s[S_TS_ADVANCED] > self.ucfg.stale_timeout_s) if s is not None else True
            if s is None or not s[S_HAVE_STATE] or not alive or stale or int(s[S_PHASE]) != PHASE_READY:
                out[arm.name] = (math.nan, math.nan)
            else:
                out[arm.name] = (float(s[S_V_LINEAR]), float(s[S_V_ANGULAR]))
        return out

    def describe(self) -> dict:
        u = self.ucfg
        d = super().describe()
        d.update(hosts={a.name: a.host for a in self._arms}, connected=self._connected,
                 speedl_time=u.speedl_time, acceleration=u.acceleration, watchdog_hz=u.watchdog_hz,
                 command_hold_s=self.hold_s, rtde_frequency=u.rtde_frequency)
        return d

    def worker_stats(self) -> dict:
        """Per arm: commands sent, the longest ur_rtde call seen in the worker [s], stop status."""
        out = {}
        for arm in self._arms:
            s = _read_block(arm.st) if arm.st is not None else None
            if s:
                out[arm.name] = {"sends": int(s[S_N_SENDS]), "max_call_s": s[S_MAX_CALL],
                                 "runtime_state": RUNTIME_NAMES.get(int(s[S_RUNTIME]), "?"),
                                 "safety_status_bits": int(s[S_SAFETY]), "timestamp": s[S_TS]}
        return out
