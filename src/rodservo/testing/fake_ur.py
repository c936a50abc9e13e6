"""A loopback fake UR controller that the real ``ur_rtde`` wheel connects to.

Run one per arm, each in its own process, on its own loopback address (the ports are fixed
by the library, and ``ur_rtde`` constructors hold the GIL while they wait, so a controller in
the same process as its client would freeze both)::

    python -m rodservo.testing.fake_ur --host 127.0.0.2 --pose 0.35,0,0.2,3.1416,0,0 \\
        --record left.jsonl --control-port 0
    python -m rodservo.testing.fake_ur --host 127.0.0.3 --planar-pose=0.35,-0.02,0.1   # x, y, yaw

(write ``--pose=-0.1,...`` with ``=`` when the first number is negative.)

What it speaks (see docs/ur_rtde_notes.md):

* RTDE on 30004: framing, protocol version, controller version (3.15: a CB3 at 125 Hz;
  ``--controller-version`` reports another, e.g. one ur_rtde does not support),
  output and input recipes (``NOT_FOUND`` / ``IN_USE`` like the real one), start/pause, and
  output packages streamed at each connection's requested frequency. State is shared between
  every connection to one robot.
* The script port 30003: the uploaded ``def rtde_control(): ... end`` starts the "program"
  (runtime state PLAYING) after ``--script-delay`` seconds, unless ``--no-script``.
* The dashboard on 29999 (banner + one reply line per command).
* The register protocol of ur_rtde's control script: command id in ``input_int_register_0``,
  arguments in ``input_double_register_0..7``, ``output_int_register_0`` 1 ready / 2 done.
  speedL (10) keeps its velocity (the script's speed thread re-issues it) until speedStop (15),
  another command, a stop of the program or the RTDE watchdog (35, action "stop": the
  program stops when ``input_int_register_0`` is not updated at the set frequency).
  With ``--speedl-time-stops`` a speedL instead ends after its ``time`` argument.
  Stop script (255) stops the program. A non-finite speedL argument stops the program with
  a runtime error, as a real controller does.
* Motion: the commanded TCP velocity (base frame) is integrated at ``--rate`` (125 Hz) with
  the speedL acceleration as limit, linear and angular; the rotation about base z turns the
  TCP frame about base z.

Fault injection: a line protocol on ``--control-port`` (0 = pick a free port; the ready line
printed on stdout says which). One command per line, one reply line each::

    drop [S]         close every client connection and refuse new ones for S s (default 2)
    die              exit at once (os._exit), as a controller that crashes
    protective_stop  safety: protective stop; program paused; arm stops
    estop            safety: emergency stop; power off; program stopped; arm stops at once
    stop_program     the program stops (runtime state STOPPED); arm decelerates
    no_script [0|1]  never start (1) / start again (0) uploaded control scripts
    slow S           answer every request S s late and stream state only every S s (0: off)
    freeze / thaw    stop / resume all network traffic (accepts, never answers)
    unlock           release a protective stop (the program stays stopped)
    reset            clear every fault (safety normal, power on, program stopped)
    pose x,y,z,rx,ry,rz   set the TCP pose
    offset dx,dy[,dtheta] report the TCP pose this far from the true one from now on (a bad encoder, a
                          re-homed controller): the arm does not move, its reading jumps [m, rad]
    clock_step S     the RTDE time stamp steps by S s (negative: back) and runs on from there
    clock_rate R     the RTDE time stamp runs R times as fast as real time from now on (1: normal)
    latency S        every RTDE output package leaves S s after it was sampled (0: off)
    drift vx,vy      the arm moves by itself at this velocity from now on, on top of its commands (as
                     another program or a push would move it) [m/s]
    status           one JSON line with the state
    quit             exit cleanly

Every command received (each RTDE data package with a non-zero command id, each script or
dashboard line) and every event (script start, faults, watchdog, ``still``: the integrated
velocity reached zero after motion) is appended to the
``--record`` JSONL file with ``mono`` (CLOCK_MONOTONIC, comparable between processes on one
Linux host) and ``wall`` time stamps, and flushed at once.

Only loopback addresses are accepted. Started by a user (the README's first day) it runs until
it is stopped: Ctrl-C, SIGTERM or SIGHUP, ``quit`` on the control port; it writes one line to
stderr saying why it stopped (and records it). The guards for tests and scripts are opt-in:
``--exit-with-parent`` (or ``--parent-pid N``; `FakeURProcess` passes its own pid) exits when
the parent dies, ``--idle-exit S`` after S seconds without any client, ``--max-lifetime S``
after S seconds whatever it is doing. The parent is the ``--parent-pid`` or the process that
started it, read once when the module starts, before any work: read later, a parent that died
in between (a loaded machine) would leave the fake with init as its parent and nothing to watch.
"""
from __future__ import annotations

import argparse
import asyncio
import ipaddress
import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

_START_PPID = os.getppid()  # the parent at start (module docstring)

RTDE_PORT = 30004
SCRIPT_PORT = 30003
DASHBOARD_PORT = 29999

# RTDE message types
V_REQUEST = 86  # 'V'
V_URCONTROL = 118  # 'v'
T_TEXT = 77  # 'M'
T_DATA = 85  # 'U'
T_SETUP_OUT = 79  # 'O'
T_SETUP_IN = 73  # 'I'
T_START = 83  # 'S'
T_PAUSE = 80  # 'P'

CONTROLLER_VERSION = (3, 15, 7, 106331)  # CB3 UR5: 125 Hz, dashboard used, no remote-control check

# runtime states
STOPPING, STOPPED, PLAYING, PAUSING, PAUSED, RESUMING = range(6)
RUNTIME_NAMES = {0: "STOPPING", 1: "STOPPED", 2: "PLAYING", 3: "PAUSING", 4: "PAUSED", 5: "RESUMING"}
# safety status bits
SAFETY_NORMAL, SAFETY_REDUCED, SAFETY_PROTECTIVE, SAFETY_RECOVERY, SAFETY_SAFEGUARD = 0, 1, 2, 3, 4
SAFETY_SYSTEM_ESTOP, SAFETY_ROBOT_ESTOP, SAFETY_ESTOP, SAFETY_VIOLATION, SAFETY_FAULT = 5, 6, 7, 8, 9
# robot status bits
STATUS_POWER_ON, STATUS_PROGRAM_RUNNING = 0, 1
# robot modes / safety modes
ROBOT_MODE_POWER_OFF, ROBOT_MODE_RUNNING = 3, 7
SAFETY_MODE_NORMAL, SAFETY_MODE_PROTECTIVE_STOP, SAFETY_MODE_ROBOT_EMERGENCY_STOP = 1, 3, 7

# control script command ids (ur_rtde RobotCommand::Type)
CMD_NAMES = {0: "no_cmd", 1: "moveJ", 2: "moveJ_IK", 3: "moveL", 4: "moveL_FK", 6: "forceMode",
             7: "forceModeStop", 9: "speedJ", 10: "speedL", 11: "servoJ", 12: "servoC", 15: "speedStop",
             16: "servoStop", 24: "servoL", 33: "stopL", 34: "stopJ", 35: "setWatchdog", 99: "watchdog",
             255: "stopScript"}
RT_COMMANDS = {24, 11, 9, 10, 6, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71}  # processed and signal ready
CMD_SPEEDJ, CMD_SPEEDL, CMD_SPEED_STOP, CMD_SERVO_STOP, CMD_STOPL, CMD_STOPJ = 9, 10, 15, 16, 33, 34
CMD_SET_WATCHDOG, CMD_STOP_SCRIPT = 35, 255
READY, DONE = 1, 2

_V6 = ("target_q target_qd target_qdd target_current target_moment actual_q actual_qd actual_qdd "
       "actual_current actual_current_as_torque actual_moment joint_control_output actual_TCP_pose "
       "actual_TCP_speed actual_TCP_force target_TCP_pose target_TCP_speed joint_temperatures "
       "actual_joint_voltage ft_raw_wrench payload_inertia actual_tool_flange_pose").split()
_V3 = "actual_tool_accelerometer payload_cog elbow_position elbow_velocity".split()
_DOUBLE = ("timestamp actual_execution_time speed_scaling target_speed_fraction actual_momentum "
           "actual_main_voltage actual_robot_voltage actual_robot_current standard_analog_input0 "
           "standard_analog_input1 standard_analog_output0 standard_analog_output1 payload "
           "tool_analog_input0 tool_analog_input1 tool_output_voltage tool_output_current "
           "tool_temperature").split()
_INT32 = "robot_mode safety_mode tool_mode tool_output_mode".split()
_UINT32 = ("runtime_state robot_status_bits safety_status_bits output_bit_registers0_to_31 "
           "output_bit_registers32_to_63 analog_io_types tool_analog_input_types").split()
_UINT64 = "actual_digital_input_bits actual_digital_output_bits".split()
OUTPUT_TYPES = {**{n: "VECTOR6D" for n in _V6}, **{n: "VECTOR3D" for n in _V3}, **{n: "DOUBLE" for n in _DOUBLE},
                **{n: "INT32" for n in _INT32}, **{n: "UINT32" for n in _UINT32}, **{n: "UINT64" for n in _UINT64},
                "joint_mode": "VECTOR6INT32"}
for _i in range(48):
    OUTPUT_TYPES[f"output_int_register_{_i}"] = "INT32"
    OUTPUT_TYPES[f"output_double_register_{_i}"] = "DOUBLE"
INPUT_TYPES = {"external_force_torque": "VECTOR6D", "speed_slider_mask": "UINT32", "speed_slider_fraction": "DOUBLE",
               "input_bit_registers0_to_31": "UINT32", "input_bit_registers32_to_63": "UINT32",
               "standard_analog_output_0": "DOUBLE", "standard_analog_output_1": "DOUBLE"}
for _n in ("standard_digital_output_mask standard_digital_output configurable_digital_output_mask "
           "configurable_digital_output tool_digital_output_mask tool_digital_output "
           "standard_analog_output_mask standard_analog_output_type").split():
    INPUT_TYPES[_n] = "UINT8"
for _i in range(48):
    INPUT_TYPES[f"input_int_register_{_i}"] = "INT32"
    INPUT_TYPES[f"input_double_register_{_i}"] = "DOUBLE"
TYPE_FMT = {"VECTOR6D": "6d", "VECTOR3D": "3d", "DOUBLE": "d", "INT32": "i", "UINT32": "I", "UINT64": "Q",
            "VECTOR6INT32": "6i", "UINT8": "B", "BOOL": "?"}
TYPE_LEN = {"VECTOR6D": 6, "VECTOR3D": 3, "VECTOR6INT32": 6}

MAX_LINE = 4096
MAX_SCRIPT = 4 * 1024 * 1024
MAX_WRITE_BUFFER = 4 * 1024 * 1024


# ---------------------------------------------------------------------------------------------
# rotations (3x3 as nested lists; no numpy so the fake starts fast)

def _matmul(a, b):
    return [[sum(a[i][k] * b[k][j] for k in range(3)) for j in range(3)] for i in range(3)]


def rotvec_to_matrix(rv):
    rx, ry, rz = rv
    th = math.sqrt(rx * rx + ry * ry + rz * rz)
    if th < 1e-12:
        return [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    kx, ky, kz = rx / th, ry / th, rz / th
    c, s, v = math.cos(th), math.sin(th), 1.0 - math.cos(th)
    return [[kx * kx * v + c, kx * ky * v - kz * s, kx * kz * v + ky * s],
            [ky * kx * v + kz * s, ky * ky * v + c, ky * kz * v - kx * s],
            [kz * kx * v - ky * s, kz * ky * v + kx * s, kz * kz * v + c]]


def matrix_to_rotvec(m):
    """Robust at every angle (also at pi, where a tool pointing down lives): via a quaternion."""
    tr = m[0][0] + m[1][1] + m[2][2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * s, (m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s
    elif m[0][0] > m[1][1] and m[0][0] > m[2][2]:
        s = math.sqrt(1.0 + m[0][0] - m[1][1] - m[2][2]) * 2
        w, x, y, z = (m[2][1] - m[1][2]) / s, 0.25 * s, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s
    elif m[1][1] > m[2][2]:
        s = math.sqrt(1.0 + m[1][1] - m[0][0] - m[2][2]) * 2
        w, x, y, z = (m[0][2] - m[2][0]) / s, (m[0][1] + m[1][0]) / s, 0.25 * s, (m[1][2] + m[2][1]) / s
    else:
        s = math.sqrt(1.0 + m[2][2] - m[0][0] - m[1][1]) * 2
        w, x, y, z = (m[1][0] - m[0][1]) / s, (m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, 0.25 * s
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(x * x + y * y + z * z)
    if n < 1e-12:
        return [0.0, 0.0, 0.0]
    ang = 2.0 * math.atan2(n, w)
    return [ang * x / n, ang * y / n, ang * z / n]


def _axis_angle_matrix(w, dt):
    """Rotation by the angular velocity w (base frame) during dt."""
    return rotvec_to_matrix([w[0] * dt, w[1] * dt, w[2] * dt])


def tool_down_pose(x: float, y: float, theta: float, z: float = 0.2) -> list[float]:
    """A TCP pose [x, y, z, rx, ry, rz]: tool pointing down (-z) with yaw `theta` about base z.

    R = Rz(theta) Rx(pi) is a half turn about (cos(theta/2), sin(theta/2), 0), so that
    atan2(R[1,0], R[0,0]) = theta.
    """
    return [float(x), float(y), float(z), math.pi * math.cos(theta / 2), math.pi * math.sin(theta / 2), 0.0]


def yaw_of_rotvec(rv) -> float:
    m = rotvec_to_matrix(rv)
    return math.atan2(m[1][0], m[0][0])


# ---------------------------------------------------------------------------------------------

class Recorder:
    def __init__(self, path: str | None, host: str):
        self.host = host
        self._f = open(path, "a", encoding="utf-8", buffering=1) if path else None

    def write(self, kind: str, **data) -> None:
        if self._f is None:
            return
        row = {"mono": time.monotonic(), "wall": time.time(), "host": self.host, "kind": kind, **data}
        try:
            self._f.write(json.dumps(row, allow_nan=True) + "\n")
        except (OSError, ValueError):
            pass

    def close(self) -> None:
        if self._f is not None:
            try:
                self._f.close()
            except OSError:
                pass
            self._f = None


@dataclass
class Options:
    host: str = "127.0.0.2"
    pose: list = field(default_factory=lambda: tool_down_pose(0.35, 0.0, 0.0))
    rate: float = 125.0
    script_delay: float = 0.05
    no_script: bool = False
    speedl_time_stops: bool = False
    program_stop_decel: float = 1.0
    protective_stop_decel: float = 3.0
    rtde_port: int = RTDE_PORT
    script_port: int = SCRIPT_PORT
    dashboard_port: int = DASHBOARD_PORT
    control_port: int = 0
    idle_exit: float = 0.0  # seconds without a client before it exits (0: never)
    max_lifetime: float = 0.0  # seconds before it exits whatever it does (0: never)
    parent_pid: int = 0
    exit_with_parent: bool = False  # exit when the parent (parent_pid, else the starter) dies
    record: str | None = None
    program_running: bool = False
    controller_version: tuple = CONTROLLER_VERSION
    latency: float = 0.0


class Robot:
    """The shared state of one controller, stepped at `rate` by `tick`."""

    def __init__(self, opts: Options, loop: asyncio.AbstractEventLoop):
        self.o = opts
        self.loop = loop
        self.rec = Recorder(opts.record, opts.host)
        self.t0 = time.monotonic()
        self.timestamp = 0.0
        self.ts_base, self.t_base, self.ts_rate = 0.0, self.t0, 1.0  # the RTDE time stamp's clock (clock_*)
        self.pose_offset = [0.0, 0.0, 0.0]  # reported minus true pose: x, y [m], yaw [rad] (offset)
        self.latency = opts.latency  # output packages leave this long after they were sampled [s] (latency)
        self.moving = False  # the integrated velocity is non-zero (for the `still` event)
        self.drift = [0.0, 0.0]  # a velocity of its own, on top of the commands (drift) [m/s]
        self.pos = list(map(float, opts.pose[:3]))
        self.rot = rotvec_to_matrix(opts.pose[3:6])
        self.vel = [0.0] * 6  # actual TCP velocity (base frame)
        self.target = [0.0] * 6  # commanded TCP velocity
        self.accel = 1.0
        self.speed_until = math.inf
        self.runtime = STOPPED
        self.executing = False
        self.in_int = [0] * 48
        self.in_double = [0.0] * 48
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.safety_bits = 1 << SAFETY_NORMAL
        self.power_on = True
        self.robot_mode = ROBOT_MODE_RUNNING
        self.safety_mode = SAFETY_MODE_NORMAL
        self.watchdog_hz = 0.0
        self.last_input = time.monotonic()
        self.no_script = opts.no_script
        self.slow = 0.0
        self.frozen = False
        self.refuse_until = 0.0
        self.rtde_conns: set = set()
        self.other_conns: set = set()  # script, dashboard, control
        self.register_owner: dict[str, object] = {}
        self.last_client = time.monotonic()
        self.servers: dict[str, asyncio.base_events.Server] = {}
        self.frozen_backlog: list = []
        self.n_ticks = 0
        self.speedl_packages = 0  # speedL data packages received
        self.speedl_seen = 0  # ... of which the script has taken the time of
        self.stop_fake: Callable[[str], None] | None = None  # set by `serve`: ends the fake, saying why
        if opts.program_running:
            self._start_program()

    # --- state helpers -------------------------------------------------------------------
    @property
    def tcp_pose(self) -> list[float]:
        """The TCP pose as reported (the true one plus `pose_offset`)."""
        dx, dy, dth = self.pose_offset
        rot = _matmul(_axis_angle_matrix([0.0, 0.0, dth], 1.0), self.rot) if dth else self.rot
        return [self.pos[0] + dx, self.pos[1] + dy, self.pos[2]] + matrix_to_rotvec(rot)

    @property
    def true_tcp_pose(self) -> list[float]:
        return self.pos + matrix_to_rotvec(self.rot)

    @property
    def robot_status_bits(self) -> int:
        bits = 0
        if self.power_on:
            bits |= 1 << STATUS_POWER_ON
        if self.runtime == PLAYING:
            bits |= 1 << STATUS_PROGRAM_RUNNING
        return bits

    def status(self) -> dict:
        return {"host": self.o.host, "timestamp": self.timestamp, "pose": self.tcp_pose,
                "true_pose": self.true_tcp_pose, "velocity": self.vel,
                "target": self.target, "runtime_state": RUNTIME_NAMES[self.runtime],
                "safety_status_bits": self.safety_bits, "robot_status_bits": self.robot_status_bits,
                "watchdog_hz": self.watchdog_hz, "script_state": self.out_int[0], "slow": self.slow,
                "frozen": self.frozen, "no_script": self.no_script, "rtde_connections": len(self.rtde_conns)}

    def output_value(self, name: str):
        if name == "timestamp":
            return self.timestamp
        if name in ("actual_TCP_pose", "target_TCP_pose"):
            return self.tcp_pose
        if name in ("actual_TCP_speed", "target_TCP_speed"):
            return list(self.vel)
        if name == "runtime_state":
            return self.runtime
        if name == "robot_status_bits":
            return self.robot_status_bits
        if name == "safety_status_bits":
            return self.safety_bits
        if name == "robot_mode":
            return self.robot_mode
        if name == "safety_mode":
            return self.safety_mode
        if name.startswith("output_int_register_"):
            return self.out_int[int(name.rsplit("_", 1)[1])]
        if name.startswith("output_double_register_"):
            return self.out_double[int(name.rsplit("_", 1)[1])]
        if name in ("speed_scaling", "target_speed_fraction"):
            return 1.0
        if name == "actual_main_voltage":
            return 48.0 if self.power_on else 0.0
        if name == "joint_mode":
            return [253] * 6 if self.power_on else [236] * 6
        t = OUTPUT_TYPES[name]
        n = TYPE_LEN.get(t)
        if n:
            return [0.0 if t.endswith("D") else 0] * n
        return 0.0 if t == "DOUBLE" else 0

    # --- inputs / script -----------------------------------------------------------------
    def apply_inputs(self, names: list[str], values: list, conn) -> None:
        cmd = None
        for name, val in zip(names, values, strict=False):
            if name.startswith("input_int_register_"):
                i = int(name.rsplit("_", 1)[1])
                self.in_int[i] = int(val)
                if i == 0:
                    cmd = int(val)
            elif name.startswith("input_double_register_"):
                self.in_double[int(name.rsplit("_", 1)[1])] = float(val)
        if cmd is not None:
            self.last_input = time.monotonic()
            if cmd == CMD_SPEEDL:
                self.speedl_packages += 1
            if cmd != 0:  # (running: the control script was there to act on it)
                row = {"id": cmd, "name": CMD_NAMES.get(cmd, f"cmd{cmd}"), "running": self.runtime == PLAYING}
                if cmd == CMD_SPEEDL or cmd == CMD_SPEEDJ:
                    row.update(xd=self.in_double[0:6], acceleration=self.in_double[6], time=self.in_double[7])
                elif cmd in (CMD_SPEED_STOP, CMD_SERVO_STOP, CMD_STOPL, CMD_STOPJ):
                    row.update(deceleration=self.in_double[0])
                elif cmd == CMD_SET_WATCHDOG:
                    row.update(min_frequency=self.in_double[0])
                self.rec.write("command", **row)

    def _start_program(self) -> None:
        self.runtime = PLAYING
        self.executing = False
        self.out_int[0] = READY
        self.watchdog_hz = 0.0
        self.rec.write("event", event="script_started")

    def script_received(self, text: str) -> None:
        self.rec.write("event", event="script_received", bytes=len(text))
        if self.no_script:
            self.rec.write("event", event="script_not_started", why="no_script")
            return
        if not self.power_on or self.safety_bits & ((1 << SAFETY_PROTECTIVE) | (1 << SAFETY_ESTOP)):
            self.rec.write("event", event="script_not_started", why="robot not ready (safety stop or power off)")
            return
        self.loop.call_later(self.o.script_delay, self._start_program)

    def stop_program(self, why: str, decel: float | None = None, at_once: bool = False,
                     state: int = STOPPED) -> None:
        was = self.runtime
        self.runtime = state
        self.executing = False
        self.watchdog_hz = 0.0
        self.target = [0.0] * 6
        self.speed_until = math.inf
        self.accel = decel if decel else self.o.program_stop_decel
        if at_once:
            self.vel = [0.0] * 6
        if was == PLAYING or why:
            self.rec.write("event", event="program_stopped", why=why, runtime_state=RUNTIME_NAMES[state])

    def _process(self, cmd: int) -> bool:
        d = self.in_double
        now = time.monotonic()
        if cmd in (CMD_SPEEDL, CMD_SPEEDJ):
            vals = d[0:8]
            if not all(math.isfinite(v) for v in vals):
                self.stop_program("runtime error: non-finite speedL argument", at_once=False)
                return False
            if cmd == CMD_SPEEDL and self.speedl_packages != self.speedl_seen:
                # a new speedL call (the script re-reads the same registers every cycle)
                self.speedl_seen = self.speedl_packages
                self.target = list(d[0:6])
                self.accel = max(1e-6, d[6])
                self.speed_until = now + d[7] if (self.o.speedl_time_stops and d[7] > 0) else math.inf
        elif cmd in (CMD_SPEED_STOP, CMD_SERVO_STOP, CMD_STOPL, CMD_STOPJ):
            self.target = [0.0] * 6
            self.accel = d[0] if d[0] > 0 else 10.0
            self.speed_until = math.inf
        elif cmd == CMD_SET_WATCHDOG:
            self.watchdog_hz = max(0.0, d[0])
            self.last_input = now
        elif cmd == CMD_STOP_SCRIPT:
            self.stop_program("stop script command")
            return False
        self.out_int[0] = DONE
        return True

    def _script_step(self) -> None:
        if self.runtime != PLAYING:
            return
        cmd = self.in_int[0]
        if cmd in RT_COMMANDS:
            if self._process(cmd) and self.runtime == PLAYING:
                self.out_int[0] = READY
        elif cmd == 0:
            self.executing = False
            self.out_int[0] = READY
        elif not self.executing:
            self.executing = True
            self._process(cmd)

    # --- motion ----------------------------------------------------------------------------
    def _integrate(self, dt: float, now: float) -> None:
        if now >= self.speed_until:
            self.target = [0.0] * 6
            self.speed_until = math.inf
            self.rec.write("event", event="speedl_time_elapsed")
        for sl in (slice(0, 3), slice(3, 6)):
            dv = [t - v for t, v in zip(self.target[sl], self.vel[sl], strict=False)]
            n = math.sqrt(sum(x * x for x in dv))
            lim = self.accel * dt
            if n > lim > 0:
                dv = [x * lim / n for x in dv]
            self.vel[sl] = [v + x for v, x in zip(self.vel[sl], dv, strict=False)]
        self.pos = [p + v * dt for p, v in zip(self.pos, self.vel[0:3], strict=False)]
        if any(self.drift):
            self.pos = [self.pos[0] + self.drift[0] * dt, self.pos[1] + self.drift[1] * dt, self.pos[2]]
        w = self.vel[3:6]
        if any(w):
            self.rot = _matmul(_axis_angle_matrix(w, dt), self.rot)

    def tick(self) -> None:
        now = time.monotonic()
        dt = 1.0 / self.o.rate
        self.timestamp = self.ts_base + (now - self.t_base) * self.ts_rate
        self.n_ticks += 1
        self._script_step()
        if self.runtime == PLAYING and self.watchdog_hz > 0 and now - self.last_input > 1.0 / self.watchdog_hz:
            self.rec.write("event", event="watchdog", min_frequency=self.watchdog_hz,
                           silent_s=round(now - self.last_input, 4))
            self.stop_program("RTDE watchdog: input_int_register_0 not updated")
        self._integrate(dt, now)
        moving = any(self.vel) or any(self.drift)
        if self.moving != moving:
            self.rec.write("event", event="moving" if moving else "still")
        self.moving = moving
        if not self.frozen:
            for c in list(self.rtde_conns):
                c.maybe_stream(now)

    # --- faults ------------------------------------------------------------------------------
    def fault(self, line: str) -> str:
        parts = line.split()
        if not parts:
            return "error empty command"
        cmd, args = parts[0].lower(), parts[1:]
        if cmd not in ("status",):
            self.rec.write("fault", command=line.strip())
        if cmd == "status":
            return json.dumps(self.status())
        if cmd == "drop":
            refuse = float(args[0]) if args else 2.0
            self.drop(refuse)
            return f"ok dropped; refusing connections for {refuse:g} s"
        if cmd == "die":
            self.rec.write("event", event="died")
            self.rec.close()
            os._exit(3)
        if cmd == "protective_stop":
            self.safety_bits = (1 << SAFETY_PROTECTIVE)
            self.safety_mode = SAFETY_MODE_PROTECTIVE_STOP
            self.stop_program("protective stop", decel=self.o.protective_stop_decel, state=PAUSED)
            return "ok protective stop"
        if cmd == "estop":
            self.safety_bits = (1 << SAFETY_ESTOP) | (1 << SAFETY_ROBOT_ESTOP)
            self.safety_mode = SAFETY_MODE_ROBOT_EMERGENCY_STOP
            self.power_on = False
            self.robot_mode = ROBOT_MODE_POWER_OFF
            self.stop_program("emergency stop", at_once=True)
            return "ok emergency stop"
        if cmd == "stop_program":
            self.stop_program("stopped from the control channel")
            return "ok program stopped"
        if cmd == "no_script":
            self.no_script = (args[0] != "0") if args else True
            return f"ok no_script {int(self.no_script)}"
        if cmd == "slow":
            self.slow = max(0.0, float(args[0])) if args else 0.5
            return f"ok slow {self.slow:g}"
        if cmd == "freeze":
            self.frozen = True
            return "ok frozen"
        if cmd == "thaw":
            self.thaw()
            return "ok thawed"
        if cmd == "unlock":
            if self.safety_bits & (1 << SAFETY_PROTECTIVE):
                self.safety_bits = 1 << SAFETY_NORMAL
                self.safety_mode = SAFETY_MODE_NORMAL
                self.runtime = STOPPED
            return "ok unlocked"
        if cmd == "reset":
            self.safety_bits = 1 << SAFETY_NORMAL
            self.safety_mode = SAFETY_MODE_NORMAL
            self.power_on = True
            self.robot_mode = ROBOT_MODE_RUNNING
            self.slow = 0.0
            self.no_script = False
            self.thaw()
            if self.runtime != PLAYING:
                self.runtime = STOPPED
            return "ok reset"
        if cmd == "pose":
            vals = [float(v) for v in " ".join(args).replace(" ", ",").split(",") if v]
            if len(vals) != 6:
                return "error pose needs x,y,z,rx,ry,rz"
            self.pos = vals[:3]
            self.rot = rotvec_to_matrix(vals[3:])
            return "ok pose"
        if cmd == "offset":
            vals = [float(v) for v in " ".join(args).replace(" ", ",").split(",") if v]
            if len(vals) not in (2, 3) or not all(math.isfinite(v) for v in vals):
                return "error offset needs dx,dy[,dtheta]"
            self.pose_offset = (vals + [0.0])[:3]
            return "ok offset"
        if cmd in ("clock_step", "clock_rate"):
            val = float(args[0]) if args else math.nan
            if not math.isfinite(val) or (cmd == "clock_rate" and val <= 0):
                return f"error {cmd} needs a finite number" + (" > 0" if cmd == "clock_rate" else "")
            now = time.monotonic()
            self.ts_base, self.t_base = self.ts_base + (now - self.t_base) * self.ts_rate, now
            if cmd == "clock_step":
                self.ts_base += val
            else:
                self.ts_rate = val
            return f"ok {cmd} {val:g}"
        if cmd == "drift":
            vals = [float(v) for v in " ".join(args).replace(" ", ",").split(",") if v]
            if len(vals) != 2 or not all(math.isfinite(v) and abs(v) <= 1.0 for v in vals):
                return "error drift needs vx,vy within 1 m/s"
            self.drift = vals
            return "ok drift"
        if cmd == "latency":
            val = float(args[0]) if args else 0.0
            if not math.isfinite(val) or not 0.0 <= val <= 10.0:
                return "error latency needs 0 <= S <= 10"
            self.latency = val
            return f"ok latency {val:g}"
        if cmd == "quit":
            stop = self.stop_fake
            self.loop.call_soon(stop or self.loop.stop, *(("'quit' on the control port",) if stop else ()))
            return "ok bye"
        return f"error unknown command {cmd!r}"

    def thaw(self) -> None:
        self.frozen = False
        backlog, self.frozen_backlog = self.frozen_backlog, []
        for fn in backlog:
            fn()

    def drop(self, refuse_s: float) -> None:
        for c in list(self.rtde_conns) + [c for c in self.other_conns if not isinstance(c, ControlConn)]:
            c.abort()
        self.refuse_until = time.monotonic() + refuse_s
        if refuse_s > 0:
            for name in ("rtde", "script", "dashboard"):
                srv = self.servers.pop(name, None)
                if srv is not None:
                    srv.close()
            self.loop.call_later(refuse_s, lambda: asyncio.ensure_future(self.open_servers()))

    async def open_servers(self) -> None:
        factories = {"rtde": (lambda: RTDEConn(self), self.o.rtde_port),
                     "script": (lambda: ScriptConn(self), self.o.script_port),
                     "dashboard": (lambda: DashboardConn(self), self.o.dashboard_port)}
        for name, (factory, port) in factories.items():
            if name not in self.servers:
                self.servers[name] = await self.loop.create_server(factory, self.o.host, port, reuse_address=True)

    def release_registers(self, conn) -> None:
        for k in [k for k, v in self.register_owner.items() if v is conn]:
            del self.register_owner[k]


class _Conn(asyncio.Protocol):
    def __init__(self, robot: Robot):
        self.r = robot
        self.t: asyncio.Transport | None = None
        self.buf = b""

    def connection_made(self, transport):
        self.t = transport
        self.r.last_client = time.monotonic()
        try:
            transport.get_extra_info("socket").setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except (OSError, AttributeError):
            pass
        self.register()

    def register(self):
        self.r.other_conns.add(self)

    def connection_lost(self, exc):
        self.r.other_conns.discard(self)
        self.r.rtde_conns.discard(self)
        self.r.release_registers(self)
        self.r.last_client = time.monotonic()
        self.t = None

    def abort(self):
        if self.t is not None:
            self.t.abort()

    def write(self, data: bytes) -> None:
        if self.t is None or self.t.is_closing():
            return
        if self.t.get_write_buffer_size() > MAX_WRITE_BUFFER:
            self.abort()  # the client stopped reading
            return
        self.t.write(data)

    def reply(self, data: bytes) -> None:
        if self.r.frozen:
            self.r.frozen_backlog.append(lambda: self.reply(data))
        elif self.r.slow > 0:
            self.r.loop.call_later(self.r.slow, self.write, data)
        else:
            self.write(data)

    def data_received(self, data):
        self.r.last_client = time.monotonic()
        if self.r.frozen:
            self.r.frozen_backlog.append(lambda: self.data_received(data))
            return
        self.buf += data
        if len(self.buf) > MAX_SCRIPT:
            self.abort()
            return
        self.consume()

    def consume(self):  # pragma: no cover - overridden
        pass


def _msg(mtype: int, payload: bytes = b"") -> bytes:
    return struct.pack(">HB", 3 + len(payload), mtype) + payload


class RTDEConn(_Conn):
    def __init__(self, robot: Robot) -> None:
        super().__init__(robot)
        self.started = False
        self.out_names: list[str] = []
        self.out_fmt = ">B"
        self.period = 1.0 / 125
        self.next_send = 0.0
        self.inputs: dict[int, tuple[list[str], struct.Struct]] = {}

    def register(self):
        self.r.rtde_conns.add(self)

    def consume(self):
        while len(self.buf) >= 3:
            size, mtype = struct.unpack_from(">HB", self.buf)
            if size < 3:
                self.abort()
                return
            if len(self.buf) < size:
                return
            payload, self.buf = self.buf[3:size], self.buf[size:]
            self.handle(mtype, payload)

    def handle(self, mtype: int, p: bytes) -> None:
        r = self.r
        if mtype == V_REQUEST:
            self.reply(_msg(V_REQUEST, b"\x01"))
        elif mtype == V_URCONTROL:
            self.reply(_msg(V_URCONTROL, struct.pack(">IIII", *r.o.controller_version)))
        elif mtype == T_SETUP_OUT:
            freq = struct.unpack_from(">d", p)[0] if len(p) >= 8 else 125.0
            names = [n for n in p[8:].decode("ascii", "replace").split(",") if n]
            types = [OUTPUT_TYPES.get(n, "NOT_FOUND") for n in names]
            self.out_names = names if "NOT_FOUND" not in types else []
            self.out_fmt = ">B" + "".join(TYPE_FMT[t] for t in types if t in TYPE_FMT)
            self.period = 1.0 / (freq if freq > 0 else 125.0)
            self.reply(_msg(T_SETUP_OUT, b"\x01" + ",".join(types).encode()))
        elif mtype == T_SETUP_IN:
            names = [n for n in p.decode("ascii", "replace").split(",") if n]
            types = []
            for n in names:
                t = INPUT_TYPES.get(n, "NOT_FOUND")
                owner = r.register_owner.get(n)
                if t != "NOT_FOUND" and owner is not None and owner is not self:
                    t = "IN_USE"
                types.append(t)
            rid = len(self.inputs) + 1
            if "IN_USE" not in types and "NOT_FOUND" not in types:
                for n in names:
                    r.register_owner[n] = self
                self.inputs[rid] = (names, struct.Struct(">" + "".join(TYPE_FMT[t] for t in types)))
            else:
                self.inputs[rid] = ([], struct.Struct(">"))
            self.reply(_msg(T_SETUP_IN, bytes([rid & 0xFF]) + ",".join(types).encode()))
        elif mtype == T_START:
            ok = bool(self.out_names)
            self.started = ok
            self.next_send = time.monotonic()
            self.reply(_msg(T_START, b"\x01" if ok else b"\x00"))
        elif mtype == T_PAUSE:
            self.started = False
            self.reply(_msg(T_PAUSE, b"\x01"))
        elif mtype == T_DATA:
            if not p:
                return
            names, st = self.inputs.get(p[0], ([], None))
            if st is None or not names or len(p) - 1 != st.size:
                r.rec.write("protocol_error", what=f"data package for unknown/bad recipe {p[0]}")
                return
            flat = list(st.unpack_from(p, 1))
            values, i = [], 0
            for n in names:
                k = TYPE_LEN.get(INPUT_TYPES[n], 1)
                values.append(flat[i] if k == 1 else flat[i:i + k])
                i += k
            r.apply_inputs(names, values, self)
        elif mtype == T_TEXT:
            pass
        else:
            r.rec.write("protocol_error", what=f"unknown RTDE message type {mtype}")

    def maybe_stream(self, now: float) -> None:
        if not self.started or self.t is None:
            return
        period = max(self.period, self.r.slow)
        if now + 1e-4 < self.next_send:
            return
        self.next_send += period
        if self.next_send < now:
            self.next_send = now + period
        flat = [1]
        for n in self.out_names:
            v = self.r.output_value(n)
            if isinstance(v, list):
                flat.extend(v)
            else:
                flat.append(v)
        try:
            data = _msg(T_DATA, struct.pack(self.out_fmt, *flat))
            if self.r.latency > 0:
                self.r.loop.call_later(self.r.latency, self.write, data)
            else:
                self.write(data)
        except struct.error as exc:
            self.r.rec.write("protocol_error", what=f"packing outputs: {exc}")


class ScriptConn(_Conn):
    def consume(self):
        text = self.buf.decode("utf-8", "replace")
        stripped = text.strip()
        if stripped.startswith("def "):
            if stripped.endswith("\nend"):
                self.buf = b""
                first = stripped.splitlines()[0]
                self.r.rec.write("script", first_line=first, bytes=len(text))
                self.r.script_received(text)
            return
        while b"\n" in self.buf:
            line, self.buf = self.buf.split(b"\n", 1)
            s = line.decode("utf-8", "replace").strip()
            if s:
                self.r.rec.write("script_line", line=s[:MAX_LINE])
                if s.startswith("stop") or s == "halt":
                    self.r.stop_program(f"script line {s!r}")
        if len(self.buf) > MAX_LINE and not self.buf.lstrip().startswith(b"def"):
            self.buf = b""


class DashboardConn(_Conn):
    def connection_made(self, transport):
        super().connection_made(transport)
        self.reply(b"Connected: Universal Robots Dashboard Server\n")

    def consume(self):
        while b"\n" in self.buf:
            line, self.buf = self.buf.split(b"\n", 1)
            cmd = line.decode("utf-8", "replace").strip()
            if not cmd:
                continue
            self.r.rec.write("dashboard", line=cmd[:200])
            ans, close = self.answer(cmd)
            self.reply((ans + "\n").encode())
            if close and self.t is not None:
                self.r.loop.call_later(0.01, self.abort)
        if len(self.buf) > MAX_LINE:
            self.buf = b""

    def answer(self, cmd: str) -> tuple[str, bool]:
        r = self.r
        c = cmd.lower()
        if c == "polyscopeversion":
            return "URSoftware 3.15.7.106331 (Nov 30 2022)", False
        if c == "get serial number":
            return "20185500000" + r.o.host.rsplit(".", 1)[-1], False
        if c == "get robot model":
            return "UR5", False
        if c == "is in remote control":
            return "true", False
        if c == "stop":
            if r.runtime == PLAYING:
                r.stop_program("dashboard stop")
            return "Stopped", False
        if c == "pause":
            if r.runtime == PLAYING:
                r.stop_program("dashboard pause", state=PAUSED)
            return "Pausing program", False
        if c == "play":
            return "Failed to execute: play", False
        if c == "unlock protective stop":
            r.fault("unlock")
            return "Protective stop releasing", False
        if c == "close safety popup":
            return "closing safety popup", False
        if c == "close popup":
            return "closing popup", False
        if c == "power on":
            if not r.safety_bits & (1 << SAFETY_ESTOP):
                r.power_on, r.robot_mode = True, ROBOT_MODE_RUNNING
            return "Powering on", False
        if c == "power off":
            r.power_on, r.robot_mode = False, ROBOT_MODE_POWER_OFF
            r.stop_program("dashboard power off", at_once=True)
            return "Powering off", False
        if c == "brake release":
            return "Brake releasing", False
        if c == "robotmode":
            return "Robotmode: " + ("RUNNING" if r.power_on else "POWER_OFF"), False
        if c in ("safetymode", "safetystatus"):
            name = ("PROTECTIVE_STOP" if r.safety_bits & (1 << SAFETY_PROTECTIVE)
                    else "ROBOT_EMERGENCY_STOP" if r.safety_bits & (1 << SAFETY_ESTOP) else "NORMAL")
            return ("Safetymode: " if c == "safetymode" else "Safetystatus: ") + name, False
        if c == "programstate":
            return f"{RUNTIME_NAMES[r.runtime]} rtde_control", False
        if c == "running":
            return f"Program running: {'true' if r.runtime == PLAYING else 'false'}", False
        if c == "get loaded program":
            return "No program loaded", False
        if c == "quit":
            return "Disconnected", True
        return f"could not understand: '{cmd}'", False


class ControlConn(_Conn):
    """The fault-injection channel: never frozen, never slow."""

    def reply(self, data: bytes) -> None:
        self.write(data)

    def data_received(self, data):
        self.r.last_client = time.monotonic()
        self.buf += data
        while b"\n" in self.buf:
            line, self.buf = self.buf.split(b"\n", 1)
            s = line.decode("utf-8", "replace").strip()
            if s:
                try:
                    ans = self.r.fault(s)
                except (ValueError, IndexError) as exc:
                    ans = f"error {exc}"
                self.write((ans + "\n").encode())
        if len(self.buf) > MAX_LINE:
            self.buf = b""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


async def serve(opts: Options) -> int:
    loop = asyncio.get_running_loop()
    robot = Robot(opts, loop)
    await robot.open_servers()
    ctrl = await loop.create_server(lambda: ControlConn(robot), opts.host, opts.control_port, reuse_address=True)
    control_port = ctrl.sockets[0].getsockname()[1]
    robot.rec.write("event", event="started", pose=robot.tcp_pose, control_port=control_port, pid=os.getpid())
    why_stopped: list[str] = []

    def stop(why: str) -> None:
        """End the fake with one line on stderr (and in the record) saying why."""
        if not why_stopped:
            why_stopped.append(why)
            robot.rec.write("event", event="exit", why=why)
            print(f"fake_ur {opts.host}: stopped: {why}", file=sys.stderr, flush=True)
        loop.stop()

    robot.stop_fake = stop
    for sig, why in ((signal.SIGTERM, "SIGTERM"), (signal.SIGINT, "SIGINT (Ctrl-C)"),
                     (signal.SIGHUP, "SIGHUP (the terminal that started it closed? 'nohup' or 'setsid' keeps it)")):
        try:
            loop.add_signal_handler(sig, stop, why)
        except (NotImplementedError, RuntimeError):
            pass
    # ready only once the stop signals are handled (a signal right after it says why, no traceback)
    print(f"fake_ur ready host={opts.host} rtde={opts.rtde_port} script={opts.script_port} "
          f"dashboard={opts.dashboard_port} control={control_port} pid={os.getpid()}", flush=True)
    ppid = _START_PPID
    parent = opts.parent_pid or ppid
    start = time.monotonic()
    period = 1.0 / opts.rate
    next_t = time.monotonic()
    last_check = 0.0

    async def ticker():
        nonlocal next_t, last_check
        while True:
            robot.tick()
            now = time.monotonic()
            if now - last_check > 0.5:
                last_check = now
                if opts.exit_with_parent and (os.getppid() != ppid or not _pid_alive(parent)):
                    stop(f"its parent (pid {parent}) died (--exit-with-parent)")
                    return
                clients = len(robot.rtde_conns) + len(robot.other_conns)
                if opts.idle_exit > 0 and clients == 0 and now - robot.last_client > opts.idle_exit:
                    stop(f"idle for {opts.idle_exit:g} s (--idle-exit)")
                    return
                if opts.max_lifetime > 0 and now - start > opts.max_lifetime:
                    stop(f"ran for {opts.max_lifetime:g} s (--max-lifetime)")
                    return
            next_t += period
            if next_t < now - 0.1:
                next_t = now
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))

    task = loop.create_task(ticker())
    try:
        await asyncio.Event().wait()  # until loop.stop()
    finally:
        task.cancel()
    return 0


def _floats(text: str, n: int, what: str) -> list[float]:
    vals = [float(v) for v in text.split(",") if v.strip()]
    if len(vals) != n:
        raise SystemExit(f"fake_ur: {what} needs {n} comma-separated numbers, got {text!r}")
    return vals


def parse_args(argv=None) -> Options:
    p = argparse.ArgumentParser(prog="python -m rodservo.testing.fake_ur", description=__doc__.split("\n\n")[0])
    p.add_argument("--host", default="127.0.0.2", help="loopback address to listen on (127.0.0.0/8 only)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--pose", help="initial TCP pose x,y,z,rx,ry,rz [m, rad]")
    g.add_argument("--planar-pose", help="initial pose x,y,theta[,z]: tool pointing down with yaw theta, z=0.2")
    p.add_argument("--record", help="append every command and event to this JSONL file")
    p.add_argument("--control-port", type=int, default=0, help="fault-injection port (0: a free one)")
    p.add_argument("--rate", type=float, default=125.0, help="controller rate [Hz]")
    p.add_argument("--script-delay", type=float, default=0.05, help="delay from upload to program running [s]")
    p.add_argument("--no-script", action="store_true", help="never start an uploaded control script")
    p.add_argument("--program-running", action="store_true", help="start with a control program running")
    p.add_argument("--speedl-time-stops", action="store_true",
                   help="a speedL stops after its `time` (URScript single call) instead of being held")
    p.add_argument("--controller-version", default=".".join(map(str, CONTROLLER_VERSION)),
                   help="the controller version the RTDE server reports: MAJOR.MINOR.BUGFIX.BUILD (e.g. 1.8.0.0 for "
                        "a controller ur_rtde does not support)")
    p.add_argument("--latency", type=float, default=0.0,
                   help="every RTDE output package leaves this long after it was sampled, from the start [s]")
    p.add_argument("--rtde-port", type=int, default=RTDE_PORT)
    p.add_argument("--script-port", type=int, default=SCRIPT_PORT)
    p.add_argument("--dashboard-port", type=int, default=DASHBOARD_PORT)
    p.add_argument("--idle-exit", type=float, default=0.0,
                   help="exit after this long without clients [s] (default 0: never; for tests)")
    p.add_argument("--max-lifetime", type=float, default=0.0,
                   help="exit after this long whatever it does [s] (default 0: never; for tests)")
    p.add_argument("--exit-with-parent", action="store_true",
                   help="exit when the process that started it dies (for tests; default: run until stopped)")
    p.add_argument("--parent-pid", type=int, default=0,
                   help="exit when this process dies (implies --exit-with-parent)")
    a = p.parse_args(argv)
    try:
        if not ipaddress.ip_address(a.host).is_loopback:
            raise ValueError
    except ValueError:
        raise SystemExit(f"fake_ur: --host {a.host!r} is not a loopback address (127.0.0.0/8)") from None
    try:
        version = tuple(int(v) for v in a.controller_version.split("."))
        if len(version) != 4 or min(version) < 0 or max(version) >= 2 ** 32:
            raise ValueError
    except ValueError:
        raise SystemExit(f"fake_ur: --controller-version {a.controller_version!r}: "
                         "expected MAJOR.MINOR.BUGFIX.BUILD") from None
    if not (math.isfinite(a.latency) and 0.0 <= a.latency <= 10.0):
        raise SystemExit(f"fake_ur: --latency {a.latency!r}: expected 0 to 10 s")
    if a.pose:
        pose = _floats(a.pose, 6, "--pose")
    elif a.planar_pose:
        v = [float(x) for x in a.planar_pose.split(",") if x.strip()]
        if len(v) not in (3, 4):
            raise SystemExit("fake_ur: --planar-pose needs x,y,theta[,z]")
        pose = tool_down_pose(*v)
    else:
        pose = tool_down_pose(0.35, 0.0, 0.0)
    return Options(host=a.host, pose=pose, rate=a.rate, script_delay=a.script_delay, no_script=a.no_script,
                   speedl_time_stops=a.speedl_time_stops, rtde_port=a.rtde_port, script_port=a.script_port,
                   dashboard_port=a.dashboard_port, control_port=a.control_port, idle_exit=a.idle_exit,
                   max_lifetime=a.max_lifetime, parent_pid=a.parent_pid,
                   exit_with_parent=bool(a.exit_with_parent or a.parent_pid), record=a.record,
                   program_running=a.program_running, controller_version=version, latency=a.latency)


def main(argv=None) -> int:
    opts = parse_args(argv)
    try:
        return asyncio.run(serve(opts))
    except OSError as exc:
        print(f"fake_ur: cannot listen on {opts.host}: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:  # loop stopped before the awaited future completed
        if "Event loop stopped" in str(exc):
            return 0
        raise


# ---------------------------------------------------------------------------------------------
# A handle for tests and scripts: start a fake in its own process and talk to it.

class FakeURProcess:
    """One fake controller in a child process (``python -m rodservo.testing.fake_ur``)."""

    def __init__(self, host: str, pose=None, *, planar_pose=None, record: str | os.PathLike | None = None,
                 extra_args: list[str] | None = None, start_timeout: float = 10.0, max_lifetime: float = 1800.0):
        self.host = host
        self.record = str(record) if record else None
        args = [sys.executable, "-m", "rodservo.testing.fake_ur", "--host", host, "--control-port", "0",
                "--idle-exit", "120", "--max-lifetime", str(float(max_lifetime)), "--exit-with-parent",
                "--parent-pid", str(os.getpid())]  # the tests' guards: the fake never outlives the test
        if pose is not None:
            args += ["--pose=" + ",".join(repr(float(v)) for v in pose)]
        elif planar_pose is not None:
            args += ["--planar-pose=" + ",".join(repr(float(v)) for v in planar_pose)]
        if self.record:
            args += ["--record", self.record]
        args += list(extra_args or [])
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self._errlog: IO[str] | int = open(self.record + ".stderr", "a") if self.record else subprocess.DEVNULL
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=self._errlog, env=env, text=True,
                                     stdin=subprocess.DEVNULL)
        assert self.proc.stdout is not None  # a pipe (PIPE above)
        self._stdout: IO[str] = self.proc.stdout
        self.control_port = self._wait_ready(start_timeout)

    def _wait_ready(self, timeout: float) -> int:
        import selectors

        sel = selectors.DefaultSelector()
        sel.register(self._stdout, selectors.EVENT_READ)
        deadline = time.monotonic() + timeout
        try:
            while time.monotonic() < deadline:
                if not sel.select(timeout=max(0.0, deadline - time.monotonic())):
                    continue
                line = self._stdout.readline()
                if not line:
                    raise RuntimeError(f"fake_ur on {self.host} exited before ready (rc {self.proc.poll()}; "
                                       f"see {self.record}.stderr)")
                if line.startswith("fake_ur ready"):
                    fields = dict(kv.split("=", 1) for kv in line.split()[2:])
                    return int(fields["control"])
        finally:
            sel.close()
        self.kill()
        raise RuntimeError(f"fake_ur on {self.host} not ready within {timeout:g} s")

    def command(self, line: str, timeout: float = 2.0) -> str:
        """Send one control-channel line; return the reply line."""
        with socket.create_connection((self.host, self.control_port), timeout=timeout) as s:
            s.sendall((line.strip() + "\n").encode())
            data = b""
            while not data.endswith(b"\n"):
                chunk = s.recv(65536)
                if not chunk:
                    break
                data += chunk
        return data.decode().strip()

    def status(self) -> dict:
        return json.loads(self.command("status"))

    def records(self, kind: str | None = None) -> list[dict]:
        if not self.record or not os.path.exists(self.record):
            return []
        rows = []
        with open(self.record, encoding="utf-8") as f:
            for line in f:
                try:
                    row = json.loads(line)
                except ValueError:
                    continue  # a line being written
                if row.get("host") == self.host and (kind is None or row.get("kind") == kind):
                    rows.append(row)
        return rows

    def alive(self) -> bool:
        return self.proc.poll() is None

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            pass
        for s in (self._stdout, self._errlog):
            try:
                if not isinstance(s, int):  # (subprocess.DEVNULL)
                    s.close()
            except Exception:
                pass

    def stop(self) -> None:
        if self.proc.poll() is None:
            try:
                self.command("quit", timeout=1.0)
                self.proc.wait(timeout=3)
            except (OSError, subprocess.TimeoutExpired):
                pass
        self.kill()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


if __name__ == "__main__":
    sys.exit(main())
