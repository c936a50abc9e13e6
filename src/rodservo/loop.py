"""The one fixed-rate loop that moves the arms: read → update → write, on an absolute schedule.

`Loop` runs any `Policy` (rodservo.controller.control.policy): the shape servo (`ShapeServo`),
the Jacobian experiment's circle (`rodservo.experiments.jacobian.CirclePolicy`), the
data-collection walk (`rodservo.learning.collect.CollectWalk`), or a user's own. Every policy
gets the same safety net and the same stop. Each cycle k starts at t_0 + k·dt (sleep, then
spin the last fraction of a millisecond):

1. read (`Observer`): the robots (any unhealthy arm is a fault), the newest camera frame
   (older than `camera.max_frame_age_s` → hold), the centerline (invalid or low confidence →
   hold), the features (non-finite → fault; outside the model's training data → hold);
2. update: ``policy.step(obs)`` → desired velocity; while holding (zero is sent) the policy is
   told ``policy.hold(obs, reason)`` instead and does not advance;
3. write: the central limits (`CommandLimiter`, the one limit verdict), then `driver.send`,
   which re-checks with the same verdict and returns what it sent; a command the driver refuses
   stops the run at once with the driver's reason;
4. the arms-following check (sent vs measured path), then the cycle's `CycleView` goes to every
   sink (run log, status display, viewer, recorder).

An overrun (a cycle that ends after the next deadline) is counted and the schedule skips
ahead to the next free slot (no burst of late cycles); too many in a row stop the run. A hold
longer than `loop.hold_timeout_s` stops the run. A stall — a cycle that starts, or is about to
send, more than `loop.max_stall_s` after its deadline (the process was stopped: SIGSTOP, a VM
pause, a swap storm) — stops the run at once: its state is stale, and nothing computed from it
is sent.

Before the first cycle after the driver connected, arms that may be anywhere (real, HIL) must
be inside the start envelope (`rodservo.drivers.base.start_envelope`: each arm inside its box,
near `start_pose`, the gripper distance allowed; the way back to `start_pose`, `ReturnToStart`,
needs only the box and the gripper distance); otherwise nothing is sent and the run is refused
(`StartRefused`, exit 2).

Every way out — the policy done, time limit, fault, exception, Ctrl-C, SIGTERM — goes through
one ``finally`` that stops the robots within `robot.stop_timeout_s`, then verifies the stop on
the arms' measured TCP speed where the driver measures it (`RobotDriver.arm_speeds`): the
summary's ``stop`` record gives each arm's last measured speed and when it reached zero, and
``stop_confirmed`` is true only when every arm acknowledged the stop and (where measured) was
still within the bound.
"""
from __future__ import annotations

import array
import collections
import gc
import math
import signal
import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from rodservo import cpus
from rodservo.clock import Clock
from rodservo.config.schema import Config
from rodservo.controller.control.limits import CommandLimiter
from rodservo.controller.control.policy import Observation, Policy, Target
from rodservo.drivers.base import STILL_SPEED, Camera, RobotDriver, refuse_outside_envelope
from rodservo.errors import Fault, RodservoError
from rodservo.observer import Observer
from rodservo.runlog import CycleRecord
from rodservo.signals import Interrupted
from rodservo.sinks import CycleView, Sink

if TYPE_CHECKING:  # pragma: no cover
    from collections.abc import Callable
    from types import FrameType

    _Handler = Callable[[int, FrameType | None], object] | int | None  # what signal.signal takes and returns

EXIT_CONVERGED, EXIT_FAULT, EXIT_USAGE, EXIT_TIME_LIMIT = 0, 1, 2, 3


@dataclass
class RunResult:
    outcome: str  # converged | completed | time_limit | fault | interrupted
    reason: str
    exit_code: int
    summary: dict = field(default_factory=dict)


def percentiles(x) -> dict:
    a = np.asarray(x, dtype=float)
    if a.size == 0:
        return {"p50": None, "p99": None, "max": None, "mean": None}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max()), "mean": float(a.mean())}


def stop_text(summary: dict) -> str:
    """The summary's stop in words: ``True (left still 0.08 s after the stop, right ...)``, or what
    was not verified (an arm still moving at the bound, or its speed unknown)."""
    confirmed = summary.get("stop_confirmed")
    rec = summary.get("stop") or {}
    if not rec.get("measured"):
        return f"{confirmed}" + ("" if confirmed is None else " (acknowledged; speed not measured by this driver)")
    parts = []
    for name, a in rec.get("arms", {}).items():
        if a.get("still_after_s") is not None:
            parts.append(f"{name} still {a['still_after_s']:.2f} s after the stop")
        elif a.get("speed_m_s") is None or a.get("angular_rad_s") is None:
            parts.append(f"{name} speed unknown (no fresh state): NOT verified")
        else:
            parts.append(f"{name} still moving {rec.get('bound_s', 0):g} s after the stop ({a['speed_m_s']:.3g} m/s, "
                         f"{a['angular_rad_s']:.3g} rad/s): NOT verified")
    if not rec.get("acknowledged"):
        parts.append("the stop was not acknowledged by every arm")
    return f"{confirmed} ({'; '.join(parts)})"


class StopRequest:
    """Set from a signal handler or another thread; the loop checks it every cycle, and the code
    around the loop (building, connecting) at each step."""

    def __init__(self):
        self.reason = ""
        self._event = threading.Event()

    def request(self, reason: str) -> None:
        if not self.reason:
            self.reason = reason
        self._event.set()

    @property
    def requested(self) -> bool:
        return self._event.is_set()

    def check(self) -> None:
        """Raise `Interrupted` when a stop was requested (call it where stopping is safe)."""
        if self.requested:
            raise Interrupted(self.reason)


STOP_SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP", "SIGQUIT", "SIGUSR1", "SIGUSR2")
                     if hasattr(signal, n))  # the same as rodservo.signals.NAMES


class install_signal_handlers:
    """Context manager: SIGINT, SIGTERM, SIGHUP, SIGQUIT, SIGUSR1 and SIGUSR2 request a stop instead of killing the
    process. The handler only records the request (an exception raised at an arbitrary point —
    inside an import, inside a driver's connect — would leave things half done); the loop and
    the code around it act on it at the next safe point, within one cycle or one poll."""

    def __init__(self, stop: StopRequest, pending: str = ""):
        self.stop = stop
        self._old: dict[signal.Signals, _Handler] = {}
        if pending:
            stop.request(pending)

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
                self._old[sig] = signal.signal(sig, self._handler)
        return self

    def _handler(self, signum, frame):
        from rodservo import signals

        reason = f"interrupted by {signal.Signals(signum).name}"
        self.stop.request(reason)
        signals.record(reason)  # the command's end sees it too, should the command end 0 all the same

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        return False


def raise_priority(nice: int, clock: Clock | None = None) -> str:
    """Give this process (and the worker processes it starts afterwards) the scheduling priority
    `nice`; '' when done (or asked for 0), else why not, in one line (the run goes on). Not on a
    simulated `clock`: a run as fast as the CPU allows has no deadline to keep, and at a raised
    priority it would starve everything else on the PC."""
    import os

    if nice >= 0 or not hasattr(os, "setpriority") or (clock is not None and clock.simulated):
        return ""
    try:
        if os.getpriority(os.PRIO_PROCESS, 0) > nice:
            os.setpriority(os.PRIO_PROCESS, 0, nice)
        return ""
    except OSError as exc:
        return (f"loop.nice {nice}: could not raise the priority ({(exc.strerror or '').lower()}; needs root or "
                f"CAP_SYS_NICE): a busy PC can starve the loop")


class Loop:
    """Runs a `Policy` against a robot driver and a camera (see module docstring)."""

    def __init__(self, cfg: Config, robot: RobotDriver, camera: Camera, policy: Policy, clock: Clock, *,
                 features=None, extractor=None, pose_tap=None, sinks: list[Sink] | tuple = (),
                 stop: StopRequest | None = None, on_cycle=None):
        self.cfg = cfg
        self.robot, self.policy, self.clock = robot, policy, clock
        self.observer = Observer(cfg, robot, camera, features if policy.needs_features else None, extractor,
                                 pose_tap)
        self.sinks = list(sinks)
        self.stop = stop or StopRequest()
        self.on_cycle = on_cycle  # test hook: called with (loop, CycleView) each cycle
        # the driver's own limits: the limiter and the driver's re-check share them (one verdict)
        self.limiter = CommandLimiter(limits=robot.limits) if robot.limits is not None else CommandLimiter(cfg)
        self.dt = 1.0 / cfg.loop.rate_hz
        # compact float64 arrays: a 30-minute run stores 54 000 cycles in ~0.4 MB per series
        self.cycle_times: array.array = array.array("d")
        self.stage_times: dict[str, array.array] = collections.defaultdict(lambda: array.array("d"))
        self.wake_lateness: array.array = array.array("d")
        self.overruns = 0
        self.cycles = 0
        self.run_cpus: list[int] = []  # the CPUs the loop's thread ran on (`run`; `rodservo.cpus`) ...
        self.run_background_cpus: list[int] = []  # ... and those the background work was pinned to
        self.holds = 0
        self.hold_since: float | None = None
        self.hold_reason = ""
        self.last_sent = np.zeros(robot.n_axes)
        self.stop_confirmed: bool | None = None
        self.stop_record: dict | None = None  # what the stop measured (`_verify_stop`)
        self.stop_latency: float | None = None
        self.fault_at: float | None = None
        self.t_start: float | None = None  # clock time of the first cycle (CycleRecord.t counts from it)
        self._phase_logged: str | None = None
        self._target_logged: Target | None = None
        self._follow: collections.deque = collections.deque()
        self._last_r: np.ndarray | None = None
        self._starts: collections.deque = collections.deque(maxlen=max(2, int(2 * cfg.loop.rate_hz)))
        self._refusals = robot.refusals
        self.axis_names = [f"{a.name}.{ax}" for a in cfg.robot.arms for ax in ("vx", "vy", "wz")]

    # -- what the observer holds ---------------------------------------------------------
    @property
    def camera(self) -> Camera:
        return self.observer.camera

    @camera.setter
    def camera(self, camera: Camera) -> None:
        self.observer.camera = camera

    @property
    def features(self):
        return self.observer.features

    @features.setter
    def features(self, features) -> None:
        self.observer.features = features

    @property
    def last_state(self):
        return self.observer.last_state

    @property
    def last_frame(self):
        return self.observer.last_frame

    @property
    def last_centerline(self):
        return self.observer.last_centerline

    @property
    def reconstruction_px(self) -> float:
        return self.observer.reconstruction_px

    @property
    def reconstruction_limit(self) -> float:
        return self.observer.reconstruction_limit

    # -- one cycle -----------------------------------------------------------
    def _event(self, name: str, **fields) -> None:
        for sink in self.sinks:
            sink.on_event(name, fields)

    def _final_event(self, name: str, **fields) -> None:
        """An event on the way out: a sink that fails now (a full disk) cannot keep the others
        from getting it, nor the run from ending (a failing run log has reported itself)."""
        for sink in self.sinks:
            try:
                sink.on_event(name, fields)
            except Exception:  # noqa: BLE001
                pass

    def _cycle(self, t0: float, t_rel: float) -> tuple[CycleRecord, Observation]:
        stages: dict[str, float] = {}
        obs = self.observer.observe(t0, stages)
        ts = time.perf_counter()
        held = bool(obs.hold) and obs.hold_kind in self.policy.holds_on
        if held:
            info = self.policy.hold(obs, obs.hold)
            hold = obs.hold
        else:
            v, info = self.policy.step(obs)
            hold = info.hold  # the policy may hold by itself (a target it cannot trust)
        if hold:
            v = np.zeros(self.robot.n_axes)
            self.holds += 1
            if self.hold_since is None:
                self.hold_since = t0
                self._event("hold", t=t_rel, reason=hold)
            self.hold_reason = hold
            if t0 - self.hold_since > self.cfg.loop.hold_timeout_s:
                self.fault_at = t0
                raise Fault(f"hold for more than {self.cfg.loop.hold_timeout_s:g} s: {hold}", "hold")
        elif self.hold_since is not None:
            self._event("resume", t=t_rel, held_s=t0 - self.hold_since)
            self.hold_since, self.hold_reason = None, ""
        stages["control"] = time.perf_counter() - ts
        self._check_stall(t0, "about to send a command computed from its state")
        ts = time.perf_counter()
        limited, linfo = self.limiter.limit(v, obs.r)
        sent = np.asarray(self.robot.send(limited), dtype=float)
        stages["send"] = time.perf_counter() - ts
        refused = ""
        if self.robot.refusals != self._refusals:
            self._refusals = self.robot.refusals
            refused = self.robot.last_refusal or "refused"
        self.last_sent = sent
        if not hold:
            self.policy.sent(sent, linfo)
        rec = CycleRecord(t=t_rel, phase=info.phase, note=info.note, r=obs.r, s=obs.s, c=obs.c, cmd=v, sent=sent,
                          e=info.e_norm, t3=info.t3, cond=info.cond, upd=info.updated,
                          hold=hold, segment=self.policy.segment, stages=stages, rec_px=self.observer.reconstruction_px,
                          sat_scale=linfo.scale, ws=list(linfo.workspace_axes), dist=linfo.distance_limited,
                          frame_age=(t0 - obs.frame_t) if obs.frame_t is not None else float("nan"), refused=refused,
                          r_frame=obs.r_frame)
        return rec, obs

    def _check_stall(self, deadline: float, doing: str) -> None:
        """Fault when the clock is more than `loop.max_stall_s` past `deadline` (a stopped or
        starved process: its state is stale)."""
        late = self.clock.now() - deadline
        if late > self.cfg.loop.max_stall_s:
            self.fault_at = self.clock.now()
            raise Fault(f"loop stalled: {late:.2f} s behind its schedule, {doing} (limit loop.max_stall_s = "
                        f"{self.cfg.loop.max_stall_s:g} s; was the process stopped (SIGSTOP, a paused VM) or the PC "
                        f"swapping?); its state is stale", "stall")

    def _check_start(self) -> None:
        """Before the first motion command after a connect: the arms inside the start envelope,
        else `StartRefused` (nothing was sent). An unhealthy arm is left to the first cycle's fault."""
        robot = self.robot
        if not (robot.checks_start_envelope and robot.start_envelope_pending):
            return
        state = robot.read()
        if state.healthy:  # with the limits the loop limits every command by (the driver's, else the config's)
            refuse_outside_envelope(self.cfg, state, self.limiter.limits,
                                    near_start=getattr(self.policy, "needs_start_pose", True))
            robot.start_envelope_pending = False

    def _verify_stop(self, t_stop: float, acknowledged: bool) -> dict:
        """After the stop command: each arm's measured TCP speed (`RobotDriver.arm_speeds`) until
        every arm is still (`STILL_SPEED`) or `robot.stop_timeout_s` after `t_stop` has passed."""
        bound = self.cfg.robot.stop_timeout_s
        arms: dict[str, dict[str, float | None]] = {}
        record: dict[str, object] = {"bound_s": bound, "acknowledged": bool(acknowledged), "measured": False,
                                     "arms": arms}
        try:
            speeds = self.robot.arm_speeds()
        except Exception:  # noqa: BLE001 - a driver that cannot measure: say so, never fail the stop
            speeds = None
        if speeds is None:
            record["verified"] = None
            return record
        record["measured"] = True
        while speeds is not None:
            now = self.clock.now()
            for name, (lin, ang) in speeds.items():
                a = arms.setdefault(name, {"speed_m_s": None, "angular_rad_s": None, "still_after_s": None})
                a["speed_m_s"] = float(lin) if math.isfinite(lin) else None
                a["angular_rad_s"] = float(ang) if math.isfinite(ang) else None
                still = math.isfinite(lin) and math.isfinite(ang) and lin <= STILL_SPEED[0] and ang <= STILL_SPEED[1]
                if not still:
                    a["still_after_s"] = None
                elif a["still_after_s"] is None:
                    a["still_after_s"] = now - t_stop
            done = all(a["still_after_s"] is not None for a in arms.values())
            if done or now - t_stop >= bound:
                break
            self.clock.sleep(min(0.005, max(0.0, t_stop + bound - now)))
            try:
                speeds = self.robot.arm_speeds()
            except Exception:  # noqa: BLE001
                break
        record["verified"] = all(a["still_after_s"] is not None and a["still_after_s"] <= bound
                                 for a in arms.values())
        return record

    def _check_following(self, t: float, r: np.ndarray) -> None:
        """Stop when motion is commanded but the arms do not move (a robot that does not follow
        its commands also starves the Jacobian updates): over the last `estimator.starved_s`,
        the path the sent commands ask for against the path the measured poses travel, per axis
        in saturation-seconds."""
        sat = self.limiter.saturation
        asked = np.abs(self.last_sent) / sat * self.dt
        moved = np.abs(r - self._last_r) / sat if self._last_r is not None else np.zeros_like(asked)
        self._last_r = np.asarray(r, dtype=float).copy()
        self._follow.append((t, asked, moved))
        window = self.cfg.estimator.starved_s
        while self._follow and t - self._follow[0][0] > window:
            self._follow.popleft()
        if len(self._follow) < 2 or t - self._follow[0][0] < 0.9 * window:
            return
        asked_sum = sum((a for _, a, _ in self._follow), np.zeros_like(asked))
        moved_sum = sum((m for _, _, m in self._follow), np.zeros_like(asked))
        i = int(np.argmax(asked_sum))
        if asked_sum[i] >= 0.3 * window and moved_sum[i] < 0.2 * asked_sum[i]:
            self.fault_at = t
            raise Fault(f"arms not following commands: axis {self.axis_names[i]} was commanded "
                        f"{asked_sum[i] * sat[i]:.4g} but moved {moved_sum[i] * sat[i]:.4g} in {window:g} s "
                        f"(Jacobian updates starved)", "robot")

    # -- the run -----------------------------------------------------------
    def run(self, max_seconds: float | None = None) -> RunResult:
        outcome, reason, code = "fault", "", EXIT_FAULT
        self._check_start()  # before anything is sent: StartRefused (exit 2) outside the start envelope
        # Everything built so far (torch, cv2, the models) is long-lived: a full collection walks
        # it in ~80 ms, more than two cycles. Freezing it keeps the collector's pauses short.
        gc.collect()
        gc.freeze()
        gc_between = bool(self.cfg.loop.gc_between_cycles)
        gc_was_enabled = gc.isenabled()
        if gc_between:
            gc.disable()  # collected between cycles instead (`_collect_garbage`)
        self._gc_full_at = self.clock.now() + self.gc_full_every_s
        self.run_background_cpus = sorted(self.background_cpus())
        cpus_before = None
        self.robot.halted = False  # a new run: the stop of an earlier one no longer holds the arms at zero
        t_start = self.t_start = self.clock.now()
        try:
            cpus_before = cpus.keep_off(self.run_background_cpus)  # (restored in the finally below)
            self.run_cpus = cpus.current()  # the CPUs the loop's thread runs on
            k = 0
            consecutive = 0
            while True:
                deadline = t_start + k * self.dt
                self.clock.sleep_until(deadline)
                self.wake_lateness.append(self.clock.now() - deadline)  # the OS's share of an overrun
                if self.stop.requested:
                    outcome, reason, code = "interrupted", self.stop.reason, EXIT_FAULT
                    self.fault_at = self.clock.now()
                    break
                self._check_stall(deadline, "at the start of a cycle")
                t0 = self.clock.now()
                w0 = time.perf_counter()
                rec, obs = self._cycle(t0, t0 - t_start)
                compute = time.perf_counter() - w0
                rec.compute = compute
                self.cycles += 1
                self.cycle_times.append(compute)
                for name, val in rec.stages.items():
                    self.stage_times[name].append(val)
                self._starts.append(t0)
                self._publish(rec, obs)
                cycle_done = getattr(self.camera, "cycle_done", None)  # (a camera with background work starts it
                if cycle_done is not None:  # now, off the compute; a camera not derived from Camera may lack it)
                    cycle_done()
                if gc_between:
                    self._collect_garbage(t_start + (k + 1) * self.dt)
                if rec.refused:
                    self.fault_at = t0
                    # the driver judged a newer state than the cycle's: one that cannot be true (a pose that
                    # jumped since the read) or an unhealthy arm is the cause to name, not the refusal it led to
                    cause = self.observer.recheck_state()
                    raise Fault(cause or f"the {self.robot.name or 'robot'} driver refused the command: {rec.refused}",
                                "robot" if cause else "limits")
                self._check_following(t0, obs.r)
                if self.policy.done:
                    outcome, reason = self.policy.outcome()
                    code = EXIT_CONVERGED
                    break
                if max_seconds is not None and t0 - t_start >= max_seconds:
                    outcome, reason, code = "time_limit", self.policy.time_limit_reason(max_seconds), EXIT_TIME_LIMIT
                    break
                k += 1
                now = self.clock.now()
                if now > t_start + k * self.dt:
                    self._check_stall(t_start + k * self.dt, "at the end of a cycle")
                    self.overruns += 1
                    consecutive += 1
                    k = int(math.floor((now - t_start) / self.dt)) + 1  # skip ahead, no burst
                    if consecutive >= self.cfg.loop.max_consecutive_overruns:
                        self.fault_at = now
                        raise Fault(f"{consecutive} loop overruns in a row (cycle {compute * 1000:.1f} ms > "
                                    f"{self.dt * 1000:.1f} ms)", "loop")
                else:
                    consecutive = 0
        except Fault as exc:
            outcome, reason, code = "fault", exc.reason, EXIT_FAULT
            if self.fault_at is None:
                self.fault_at = self.clock.now()
        except Interrupted as exc:  # a stop signal outside `run` (a bench): the command ends on it
            outcome, reason, code = "interrupted", str(exc), EXIT_FAULT
            self.fault_at = self.clock.now()
        except RodservoError as exc:
            outcome, reason, code = "fault", str(exc), EXIT_FAULT
            self.fault_at = self.clock.now()
        except Exception as exc:  # noqa: BLE001 - any exception stops the robots and ends the run
            outcome, reason, code = "fault", f"internal error: {exc.__class__.__name__}: {exc}", EXIT_FAULT
            self.fault_at = self.clock.now()
            self._final_event("exception", traceback=traceback.format_exc())
        finally:
            t_stop = self.clock.now()
            try:
                acknowledged = bool(self.robot.stop(timeout=self.cfg.robot.stop_timeout_s))
            except Exception as exc:  # noqa: BLE001
                acknowledged = False
                reason = reason or f"stop failed: {exc}"
            self.robot.halted = True  # nothing but zero reaches the arms until a new run starts
            stop_call_s = self.clock.now() - t_stop
            self.stop_record = self._verify_stop(t_stop, acknowledged)
            self.stop_confirmed = acknowledged and self.stop_record["verified"] is not False
            self.stop_latency = (t_stop - self.fault_at) if self.fault_at is not None else None
            self._final_event("stop", t=t_stop - t_start, confirmed=self.stop_confirmed, outcome=outcome,
                              reason=reason, stop_call_s=stop_call_s, measured=self.stop_record)
            gc.unfreeze()  # here, so an exception escaping the handlers above cannot skip it
            if gc_between and gc_was_enabled:
                gc.enable()
            cpus.restore(cpus_before)
        summary = self.summary(outcome, reason, self.clock.now() - t_start)
        self._final_event("summary", **summary)
        return RunResult(outcome, reason, code, summary)

    def background_cpus(self) -> set[int]:
        """The CPUs the camera's and the sinks' background work is pinned to (`rodservo.cpus`:
        `render_on_cpu` of the simulated camera, `background_cpu` of the viewer): the loop's thread
        keeps off them while it runs."""
        found = {getattr(self.camera, "render_on_cpu", None)}
        found.update(getattr(s, "background_cpu", None) for s in self.sinks)
        return {c for c in found if c is not None}

    gc_full_every_s = 10.0  # `loop.gc_between_cycles`: a full collection this often, when a cycle leaves the time
    gc_full_slack_s = 0.020  # ... this much before the next deadline (else at a later cycle)

    def _collect_garbage(self, next_deadline: float) -> None:
        """`loop.gc_between_cycles`: Python's cyclic collector between cycles, after the cycle's work
        (the young generations every cycle: ~0.01 ms; everything every `gc_full_every_s` once a cycle
        leaves `gc_full_slack_s`: ~5 ms after the freeze at the start), so that no collection falls
        into a cycle's compute."""
        now = self.clock.now()
        if now >= self._gc_full_at and next_deadline - now >= self.gc_full_slack_s:
            gc.collect()
            self._gc_full_at = now + self.gc_full_every_s
        else:
            gc.collect(1)

    def _publish(self, rec: CycleRecord, obs) -> None:
        """Phase and target events, then the cycle's view to every sink."""
        if self._phase_logged != rec.phase:
            self._phase_logged = rec.phase
            self._event("phase", t=rec.t, phase=rec.phase)
        target = self.policy.target
        if target is not None and target is not self._target_logged and rec.phase != "record_target":
            self._target_logged = target
            self._event("target", c=target.c, s=target.s, pose=target.pose)
        if not self.sinks and self.on_cycle is None:
            return
        view = CycleView(rec, frame=self.observer.last_frame if obs.frame_t is not None else None,
                         centerline=self.observer.last_centerline if obs.new_frame else None,
                         target_c=None if target is None else target.c, target_s=None if target is None else target.s,
                         saturation=self.limiter.saturation, axis_names=self.axis_names, policy=self.policy.name,
                         status=self._status(rec))
        for sink in self.sinks:
            sink.on_cycle(view)
        if self.on_cycle is not None:
            self.on_cycle(self, view)

    def _status(self, rec: CycleRecord) -> dict:
        """What the status display shows beyond the record."""
        recent = self.cycle_times[-300:]
        pc = percentiles(recent)
        flags = []
        if rec.hold:
            flags.append("HOLD: " + rec.hold)
        if rec.ws:
            flags.append("workspace limit")
        if rec.dist:
            flags.append("gripper-distance limit")
        if rec.refused:
            flags.append("REFUSED by the driver: " + rec.refused)
        if self.observer.reconstruction_px > self.observer.reconstruction_limit:
            flags.append(f"OUT OF TRAINING DATA: reconstruction {self.observer.reconstruction_px:.1f} px - collect and "
                         f"train for this rod (see the hold)")
        est = self.policy.estimator
        return {"cycles": self.cycles, "rate_hz": self._rate(), "target_hz": self.cfg.loop.rate_hz,
                "p50": pc["p50"], "p99": pc["p99"], "max": pc["max"], "overruns": self.overruns,
                "updates": est.updates if est is not None else 0, "driver": self._driver_text(), "flags": flags}

    def _driver_text(self) -> str:
        name = self.robot.describe().get("driver", "")
        state = self.observer.last_state
        if state is None:
            return name
        arms = ", ".join(f"{a.name} {'ok' if a.connected and a.healthy else a.reason}" for a in state.arms)
        return f"{name}: {arms}"

    def _rate(self) -> float:
        """Cycles per second over the last ~2 s of loop time."""
        ts = self._starts
        return (len(ts) - 1) / (ts[-1] - ts[0]) if len(ts) > 1 and ts[-1] > ts[0] else float("nan")

    def summary(self, outcome: str, reason: str, duration: float) -> dict:
        pol = self.policy
        out = {
            "outcome": outcome, "reason": reason, "converged": outcome == "converged", "policy": pol.name,
            "cycles": self.cycles, "duration_s": duration,
            "final_t3_px": None if not np.isfinite(pol.t3) else pol.t3,
            "final_e_norm": None if not np.isfinite(pol.e_norm) else pol.e_norm,
            "cycle_compute_s": percentiles(self.cycle_times),
            "wake_lateness_s": percentiles(self.wake_lateness),
            "stage_s": {k: percentiles(v) for k, v in self.stage_times.items()},
            "overruns": self.overruns, "hold_cycles": self.holds,
            "driver_refusals": self.robot.refusals,
            "stop_confirmed": self.stop_confirmed,
            "stop": self.stop_record,
            "fault_to_stop_s": self.stop_latency,
            "state_age_s": self.observer.state_check.age_summary(),
        }
        out.update(pol.summary())
        return out
