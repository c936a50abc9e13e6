"""The `fake` robot driver: a hardware stand-in for hardware-in-the-loop tests.

Unlike `sim` (integrated in the caller's thread on the loop's clock), each fake arm runs in a
controller thread at its own rate (125 Hz default), like a real arm controller: commands
reach it after a latency, it integrates them with acceleration limits, it stamps its state
with its own controller time, and it acknowledges each command. The driver side never
blocks: `send` posts the command, `read` returns the newest published state and judges
health from it (connection, protective/emergency stop, program running, controller time
advancing, commands acknowledged within `call_timeout_s`).

It records every command it received, moves the simulated rod (the sim camera renders from
its true arm poses), and can be told to fail, now or at a given run time:
``disconnect``, ``protective_stop``, ``emergency_stop``, ``program_stopped``, ``frozen``
(state stops updating), ``slow`` (acknowledges late), ``die`` (controller thread ends), and
states that cannot be true: ``pose_jump`` (the reported pose 10 cm further in x from then on,
the arm itself unmoved), ``clock_back`` (the controller's time stamp steps back 5 s),
``late`` (every state published 0.2 s after it was sampled).
"""
from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from rodservo.clock import Clock, RealClock
from rodservo.config.fields import setting
from rodservo.drivers.base import ArmState, RobotDriver, RobotState
from rodservo.drivers.health import HealthLatch
from rodservo.drivers.sim import SimArm
from rodservo.errors import DriverError

if TYPE_CHECKING:  # pragma: no cover
    from rodservo.config.schema import Config


@dataclass
class FakeRobotConfig:
    """The hardware stand-in for HIL tests (driver `fake`): a threaded arm at its own rate."""

    rate_hz: float = setting(125.0, min=10.0, max=1000.0, doc="controller rate of the fake arm [Hz]")
    latency_s: float = setting(0.008, min=0.0, max=1.0, doc="command latency [s]")
    call_timeout_s: float = setting(0.05, gt=0.0, max=5.0, doc="bound on each driver call [s]")

FAULTS = ("disconnect", "protective_stop", "emergency_stop", "program_stopped", "frozen", "slow", "die",
          "pose_jump", "clock_back", "late")
JUMP = np.array([0.1, 0.0, 0.0])  # `pose_jump`: the reported pose's offset from the true one [m, m, rad]
CLOCK_STEP_S = -5.0  # `clock_back`: the time stamp's step [s]
LATE_S = 0.2  # `late`: a state's delay from its sampling to its publication [s]


class _FakeArmController:
    """One arm's controller (the 'hardware').

    A real arm controller runs on its own computer: its state advances with time whatever the
    host's scheduler does. So this one is integrated *by time*: `advance(now)` runs every
    controller tick due up to host time `now`, at that tick's time (commands received, faults
    applied, the arm integrated, the state published). A thread calls it at the controller's
    rate, and the driver calls it before each look at the state, so a starved test process (its
    threads not scheduled for 0.2 s) sees the hardware's true state, not a thread's backlog.
    Only the injected faults make the state stale (``frozen``) or end the controller (``die``).
    """

    MAX_CATCH_UP_S = 2.0  # a longer gap (a suspended process) is skipped, not integrated tick by tick

    def __init__(self, name: str, pose, acceleration, rate_hz: float, latency_s: float):
        self.name = name
        self.arm = SimArm(pose, acceleration)
        self.dt = 1.0 / rate_hz
        self.latency = latency_s
        self.lock = threading.Lock()
        self.inbox: collections.deque = collections.deque()  # (host time due, seq, command)
        self.active = np.zeros(3)
        self.controller_time = 0.0
        self.acked_seq = 0
        self.faults: set[str] = set()
        self.slow_s = 0.3
        self.received: list[tuple[float, np.ndarray]] = []
        self.published = (self.arm.pose.copy(), 0.0, 0)  # pose, controller time, acked seq
        self.published_velocity = np.zeros(3)  # the arm's velocity at the published state (its measured speed)
        self.scheduled: list[tuple[float, str]] = []  # (host monotonic time, fault) applied at that tick
        self.dead = False  # the `die` fault ended the controller
        self.clock_stepped = False  # `clock_back` applied
        self.sampled: collections.deque = collections.deque()  # (tick time, state) for `late`
        self.tick_t: float | None = None  # host time of the last tick run
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name=f"fake-arm-{name}", daemon=True)

    def start(self):
        with self.lock:
            self.tick_t = time.monotonic()
        self.thread.start()

    def shutdown(self):
        self._stop.set()
        if self.thread.is_alive():
            self.thread.join(timeout=1.0)

    @property
    def alive(self) -> bool:
        return not self.dead and self.thread.is_alive()

    def advance(self, now: float) -> None:
        """Run every controller tick due up to host time `now` (call with `lock` held)."""
        if self.dead or self.tick_t is None:
            return
        if now - self.tick_t > self.MAX_CATCH_UP_S:
            self.tick_t = now - self.dt
        while self.tick_t + self.dt <= now:
            t = self.tick_t + self.dt
            self.tick_t = t
            for item in [x for x in self.scheduled if x[0] <= t]:
                self.scheduled.remove(item)
                self.faults.add(item[1])
            if "die" in self.faults:
                self.dead = True
                return
            delay = self.latency + (self.slow_s if "slow" in self.faults else 0.0)
            while self.inbox and self.inbox[0][0] + delay <= t:
                _, seq, cmd = self.inbox.popleft()
                if "disconnect" not in self.faults:
                    self.received.append((t, cmd.copy()))
                    self.active = cmd
                    self.acked_seq = seq
            stopped = self.faults & {"protective_stop", "emergency_stop", "program_stopped"}
            self.arm.halted = bool(stopped)
            if "frozen" not in self.faults:
                self.arm.step(self.dt, self.active)
                self.controller_time += self.dt
                if "clock_back" in self.faults and not self.clock_stepped:
                    self.controller_time += CLOCK_STEP_S
                    self.clock_stepped = True
                pose = self.arm.pose + JUMP if "pose_jump" in self.faults else self.arm.pose.copy()
                state = ((pose, self.controller_time, self.acked_seq), self.arm.velocity.copy())
                if "late" in self.faults:
                    self.sampled.append((t, state))
                    while len(self.sampled) > 1 and self.sampled[1][0] <= t - LATE_S:
                        self.sampled.popleft()
                    if self.sampled[0][0] > t - LATE_S:
                        continue  # nothing sampled long enough ago: the last publication stands
                    state = self.sampled[0][1]
                self.published, self.published_velocity = state

    def _run(self):
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += self.dt
            with self.lock:
                self.advance(time.monotonic())
                if self.dead:
                    return
            time.sleep(max(0.0, next_t - time.monotonic()))


class FakeRobotDriver(RobotDriver):
    """Threaded fake arms with fault injection (see module docstring)."""

    name = "fake"
    config_cls = FakeRobotConfig
    real_time_only = True
    checks_start_envelope = True

    @classmethod
    def from_config(cls, cfg: Config, clock: Clock) -> FakeRobotDriver:
        return cls(cfg, clock)

    @classmethod
    def command_horizon_s(cls, cfg: Config) -> float:
        return float(cfg.robot.fake.latency_s)

    def __init__(self, cfg: Config, clock: Clock | None = None):
        self.cfg = cfg
        self.clock = clock or RealClock()
        self.arm_names = tuple(a.name for a in cfg.robot.arms)
        self.limits = self.limits_from_config(cfg)
        self._health = HealthLatch()
        self._read_pose: np.ndarray | None = None  # the poses the last read() reported
        fc = cfg.robot.fake
        self.call_timeout = fc.call_timeout_s
        self.stale_after = max(0.05, 5.0 / fc.rate_hz)
        self.controllers = [_FakeArmController(a.name, a.start_pose, a.acceleration, fc.rate_hz, fc.latency_s)
                            for a in cfg.robot.arms]
        self._seq = 0
        self._sent_at: dict[int, float] = {}  # seq → host time sent (oldest unacknowledged)
        self._last_ts = [(-1.0, 0.0)] * len(self.controllers)  # (controller time, host time it changed)
        self._scheduled: list[tuple[float, str, str]] = []  # (run time, arm, fault)
        self._t0: float | None = None
        self._t0_host: float | None = None
        self._after_motion: list[tuple[float, str, str]] = []  # (s after the first motion, arm, fault)
        self.motion_started_at: float | None = None  # clock time of the first non-zero command
        self.connected = False
        self.commands_sent: list[tuple[float, np.ndarray]] = []
        self.stop_calls: list[float] = []  # clock times of each stop() call

    # -- fault injection ---------------------------------------------------
    def inject(self, arm: str, fault: str, at: float | None = None, after_motion: bool = False) -> None:
        """Make `arm` fail with `fault` now, or at run time `at` [s after connect; with `after_motion`, s
        after the first non-zero command: a loaded machine starts the loop late]; the arm's controller
        thread applies it at that time, whatever the loop is doing."""
        if fault not in FAULTS:
            raise ValueError(f"unknown fault {fault!r}; allowed: {', '.join(FAULTS)}")
        if arm not in self.arm_names:
            raise ValueError(f"unknown arm {arm!r}; arms: {', '.join(self.arm_names)}")
        c = self.controllers[self.arm_names.index(arm)]
        if after_motion:
            self._after_motion.append((0.0 if at is None else float(at), arm, fault))
        elif at is None:
            with c.lock:
                c.faults.add(fault)
        elif self._t0_host is None:
            self._scheduled.append((float(at), arm, fault))
        else:
            with c.lock:
                c.scheduled.append((self._t0_host + float(at), fault))

    def clear(self, arm: str, fault: str) -> None:
        c = self.controllers[self.arm_names.index(arm)]
        with c.lock:
            c.faults.discard(fault)


    # -- RobotDriver -------------------------------------------------------
    def connect(self) -> None:
        if self.connected:
            return
        for c in self.controllers:
            c.start()
        deadline = time.monotonic() + 1.0
        while True:
            for c in self.controllers:
                with c.lock:
                    c.advance(time.monotonic())
            if all(c.published[1] > 0 for c in self.controllers):
                break
            if time.monotonic() > deadline:
                raise DriverError("fake driver: controller did not start", "robot")
            time.sleep(0.002)
        self._t0 = self.clock.now()
        self._t0_host = time.monotonic()
        self._health.reset()
        self.connected = True
        self.start_envelope_pending = True
        for at, arm, fault in self._scheduled:
            self.inject(arm, fault, at=at)
        self._scheduled.clear()

    def true_pose_vector(self) -> np.ndarray:
        """The arms' true poses (what the camera sees), even when their state is frozen."""
        poses = []
        for c in self.controllers:
            with c.lock:
                c.advance(time.monotonic())
                poses.append(c.arm.pose.copy())
        return np.concatenate(poses)

    def read(self) -> RobotState:
        if not self.connected:
            raise DriverError("fake driver: read before connect", "robot")
        host_now = time.monotonic()
        arms = []
        for i, c in enumerate(self.controllers):
            with c.lock:
                c.advance(host_now)
                pose, ctime, acked = c.published
                faults = set(c.faults)
                alive = c.alive
            last_ctime, changed_at = self._last_ts[i]
            if ctime != last_ctime:
                self._last_ts[i] = (ctime, host_now)
                changed_at = host_now
            reason = ""
            connected = "disconnect" not in faults and alive
            if not alive:
                reason = "controller not responding (died)"
            elif "disconnect" in faults:
                reason = "connection lost"
            elif "emergency_stop" in faults:
                reason = "emergency stop"
            elif "protective_stop" in faults:
                reason = "protective stop"
            elif "program_stopped" in faults:
                reason = "control program not running"
            elif host_now - changed_at > self.stale_after:
                reason = f"state not updating for {host_now - changed_at:.2f} s"
            else:
                oldest = min((t for s, t in self._sent_at.items() if s > acked), default=None)
                if oldest is not None and host_now - oldest > self.call_timeout + c.latency + 2 * c.dt:
                    reason = f"command not acknowledged within {host_now - oldest:.2f} s (slow controller)"
            connected, healthy, reason = self._health.judge(c.name, reason, connected)
            arms.append(ArmState(c.name, pose.copy(), ctime, connected=connected, healthy=healthy, reason=reason))
        self._read_pose = np.concatenate([a.pose for a in arms])
        acked_all = min(c.published[2] for c in self.controllers)
        for s in [s for s in self._sent_at if s <= acked_all]:
            del self._sent_at[s]
        return RobotState(tuple(arms), self.clock.now())

    def send(self, command: np.ndarray) -> np.ndarray:
        pose = self._read_pose if self._read_pose is not None else self.true_pose_vector()
        cmd = self.gate(command, pose)  # the last line of defence: the limit verdict, else zero
        self._seq += 1
        now = time.monotonic()
        if len(self._sent_at) < 1000:
            self._sent_at[self._seq] = now
        if self.motion_started_at is None and np.any(cmd != 0):
            self.motion_started_at = self.clock.now()
            for at, arm, fault in self._after_motion:
                c = self.controllers[self.arm_names.index(arm)]
                with c.lock:
                    c.scheduled.append((now + at, fault))
            self._after_motion.clear()
        for i, c in enumerate(self.controllers):
            with c.lock:
                c.inbox.append((now, self._seq, cmd[3 * i:3 * i + 3].copy()))
        self.commands_sent.append((self.clock.now(), cmd.copy()))
        return cmd

    def stop(self, timeout: float = 0.5) -> bool:
        """Zero velocity to every arm at once (bypassing latency); True if all acknowledge in time."""
        self.stop_calls.append(self.clock.now())
        deadline = time.monotonic() + timeout
        self._seq += 1
        seq = self._seq
        for c in self.controllers:
            with c.lock:
                c.inbox.clear()
                c.inbox.append((time.monotonic() - c.latency, seq, np.zeros(3)))
        self.commands_sent.append((self.clock.now(), np.zeros(self.n_axes)))
        while time.monotonic() < deadline:
            acked = []
            for c in self.controllers:
                with c.lock:
                    c.advance(time.monotonic())
                    acked.append(c.published[2] >= seq)
            if all(acked):
                return True
            time.sleep(0.002)
        return False

    def arm_speeds(self) -> dict[str, tuple[float, float]]:
        """Each fake arm's speed at its published state (a frozen or dead controller's is NaN: unknown)."""
        out = {}
        host_now = time.monotonic()
        for i, c in enumerate(self.controllers):
            with c.lock:
                c.advance(host_now)
                v = c.published_velocity.copy()
                ctime = c.published[1]
                fresh = c.alive and "frozen" not in c.faults and "disconnect" not in c.faults
            last_ctime, changed_at = self._last_ts[i]
            if ctime != last_ctime:
                self._last_ts[i] = (ctime, host_now)
                changed_at = host_now
            if not fresh or host_now - changed_at > self.stale_after:
                out[c.name] = (float("nan"), float("nan"))
            else:
                out[c.name] = (float(np.hypot(v[0], v[1])), float(abs(v[2])))
        return out

    def disconnect(self) -> None:
        if not self.connected:
            return
        self.stop(timeout=0.2)
        for c in self.controllers:
            c.shutdown()
        self.connected = False

    def received(self, arm: str) -> list[tuple[float, np.ndarray]]:
        """Every command the arm's controller received: (host time, [vx, vy, wz])."""
        c = self.controllers[self.arm_names.index(arm)]
        with c.lock:
            return list(c.received)
