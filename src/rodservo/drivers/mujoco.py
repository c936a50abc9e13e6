"""Simulated arms holding a physical rod on MuJoCo (robot driver `mujoco`; the `mujoco` extra).

`MujocoRobotDriver` is the `sim` driver's arms (`rodservo.drivers.sim.SimArm`: the commanded
base-frame velocity under acceleration limits, with latency) holding a rod or cable that
MuJoCo simulates with friction against the table, gravity, inertia and, on MuJoCo 4,
plasticity (`rodservo.sim.mujoco_rod`). The rod is set in ``robot.mujoco`` (a preset, each key
left null taking the preset's value) and ``rod.length``; it starts at rest in the elastica's
equilibrium at the arms' start poses (where a lab lays it) and settles (``settle_s``, 0.25 s).

Clock. The engine advances in step with the loop's clock: every `read`, `send` and camera
read steps it, ``timestep`` at a time, up to the clock's time (the arms move and the grippers
follow them each step). On a simulated clock (`run --sim-time`, the benches) it takes what
it takes; on a real clock it must keep up: an engine more than ``max_lag_s`` behind the clock
after stepping is an arm fault (the line gives its real-time factor). `describe()` and
`engine_stats()` give the cost per step and the real-time factor (simulated ÷ wall seconds).

Faults (never a silent reset): an unstable simulation (non-finite, MuJoCo's warnings), the rod
leaving the table, an end slipping from its gripper, or an engine that cannot keep up latch
the arms unhealthy with that reason and halt them; the loop stops on the unhealthy state
(exit 1). Only a new driver (a new run) lays the rod down again.

The camera draws this rod: `scene` is a `rodservo.sim.scene.SampledScene` of every step's
state (`rodservo.drivers.registry.build_rig` hands it to the simulated camera).
"""
from __future__ import annotations

import collections
import math
import time
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Literal

import numpy as np

from rodservo.clock import Clock
from rodservo.config.fields import setting
from rodservo.drivers.base import ArmState, RobotDriver, RobotState
from rodservo.drivers.sim import SimArm
from rodservo.errors import ConfigError, DriverError

if TYPE_CHECKING:  # pragma: no cover
    from rodservo.config.schema import Config
    from rodservo.sim.mujoco_rod import MujocoRod, RodMaterial

MUJOCO_VERSIONS = ">=3.17,<5"  # what the extra allows (pyproject pins the measured one)


@dataclass
class MujocoRobotConfig:
    """The simulated arms with a physical rod on MuJoCo (driver `mujoco`): the rod's material
    (null: the preset's value), how it is simulated, and the faults' tolerances."""

    preset: Literal["stiff_rod", "soft_cable", "rubber_hose"] = setting(
        "stiff_rod", doc="the rod: 'stiff_rod' (the paper's carbon-fibre rod, 4 mm: friction/bending ≈ 0.02), "
                         "'soft_cable' (6 mm electric cable: friction/bending ≈ 7.6 at μ 0.5), 'rubber_hose' "
                         "(10 mm: ≈ 20); every key below left null takes the preset's value (rod.length: the rod's)")
    diameter: float | None = setting(None, gt=0.0, max=0.05, doc="rod diameter [m]")
    youngs_modulus: float | None = setting(None, gt=0.0, max=1.0e12, doc="Young's modulus E [Pa] (bending: E I)")
    shear_modulus: float | None = setting(None, gt=0.0, max=1.0e12, doc="shear modulus G [Pa] (twist: G J)")
    density: float | None = setting(None, gt=0.0, max=20000.0, doc="density [kg/m^3]")
    friction: float | None = setting(None, min=0.0, max=2.0, doc="friction coefficient μ of the rod on the table")
    damping_s: float | None = setting(None, min=0.0, max=1.0,
                                      doc="bending damping: the viscous moment is this × the elastic moment's rate [s]")
    yield_strain: float | None = setting(None, gt=0.0, max=0.5,
                                         doc="plasticity (MuJoCo >= 4): the surface strain beyond which a bend stays "
                                             "(ideal elasto-plastic); null: the preset's (elastic)")
    segments: int = setting(20, min=6, max=200, doc="capsules the rod is made of (cost per step grows with them)")
    timestep: float = setting(1.0 / 480.0, gt=1.0e-5, max=0.01, doc="MuJoCo's time step [s]")
    latency_s: float = setting(0.0, min=0.0, max=1.0, doc="command latency [s]")
    command_noise: float = setting(0.0, min=0.0, max=0.5, doc="relative std of multiplicative velocity noise")
    table_size: list[float] = setting([1.6, 1.0], length=2, gt=0.0, max=10.0,
                                      doc="the table's size [m] (x, y), centred on table_center")
    table_center: list[float] = setting([0.0, 0.0], length=2, min=-10.0, max=10.0, doc="the table's centre [m]")
    lift_tolerance_m: float = setting(0.01, gt=0.0, max=0.1,
                                      doc="a rod point this far above its resting height has left the table: "
                                          "an arm fault")
    slip_tolerance_m: float = setting(0.003, gt=0.0, max=0.05,
                                      doc="an end this far from its gripper has slipped: an arm fault")
    slip_tolerance_rad: float = setting(0.1, gt=0.0, max=1.0, doc="... or turned this far in it")
    settle_s: float = setting(0.25, min=0.0, max=10.0,
                              doc="the rod laid at the start poses settles this long (simulated) before the run")
    max_lag_s: float = setting(0.1, gt=0.0, max=1.0,
                               doc="a real clock: the engine more than this behind the clock is an arm fault "
                                   "(it cannot keep up; a simulated clock never falls behind)")

    ROD_KEYS = ("diameter", "youngs_modulus", "shear_modulus", "density", "friction", "damping_s", "yield_strain")

    def material(self, length: float) -> RodMaterial:
        """The rod's `RodMaterial`: each null key from the preset."""
        from rodservo.sim.mujoco_rod import PRESETS, RodMaterial

        preset = PRESETS[self.preset]
        values = {k: (getattr(self, k) if getattr(self, k) is not None else preset[k]) for k in self.ROD_KEYS}
        return RodMaterial(length=float(length), segments=int(self.segments), timestep=float(self.timestep), **values)


def _import_mujoco():
    try:
        import mujoco
    except ImportError as exc:
        raise ConfigError(f"robot.driver: 'mujoco' needs the mujoco extra (pip install -e '.[mujoco]'; MuJoCo "
                          f"{MUJOCO_VERSIONS}): {exc}") from None
    return mujoco


class MujocoScene:
    """The rod as the camera sees it (`rodservo.sim.scene.RodScene`): `record` advances the
    engine to the camera's read time; the rest reads the driver's recorded states."""

    quasi_static = False

    def __init__(self, driver: MujocoRobotDriver):
        self.driver = driver

    @property
    def samples(self):
        return self.driver.samples

    def record(self, now: float) -> None:
        self.driver._advance(now)

    def latest_t(self) -> float:
        return self.driver.samples.latest_t()

    def poses_at(self, t: float) -> np.ndarray:
        return self.driver.samples.poses_at(t)

    def grippers_at(self, t: float) -> np.ndarray:
        return self.driver.samples.grippers_at(t)

    def rod_at(self, t: float) -> np.ndarray:
        return self.driver.samples.rod_at(t)

    def fork(self):
        return self.driver.samples


class MujocoRobotDriver(RobotDriver):
    """Simulated arms holding a MuJoCo rod, on the loop's clock (module docstring)."""

    name = "mujoco"
    config_cls = MujocoRobotConfig
    simulated = True
    ground_truth = True

    @classmethod
    def from_config(cls, cfg: Config, clock: Clock) -> MujocoRobotDriver:
        return cls(cfg, clock)

    @classmethod
    def command_horizon_s(cls, cfg: Config) -> float:
        return float(cfg.robot.mujoco.latency_s)

    def __init__(self, cfg: Config, clock: Clock, rng: np.random.Generator | None = None):
        _import_mujoco()
        from rodservo.sim.scene import SampledScene
        from rodservo.sim.world import SimWorld

        if cfg.rod.mode != "dual" or len(cfg.robot.arms) != 2:
            raise ConfigError("robot.driver: 'mujoco' holds the rod with two arms (rod.mode: dual)")
        self.cfg = cfg
        self.clock = clock
        self.mc = cfg.robot.mujoco
        self.material = self.mc.material(cfg.rod.length)
        self.arm_names = tuple(a.name for a in cfg.robot.arms)
        self.limits = self.limits_from_config(cfg)
        self.arms = [SimArm(a.start_pose, a.acceleration) for a in cfg.robot.arms]
        self.world = SimWorld(cfg)  # the grippers' table-frame poses, and the elastica the rod is laid in
        self.latency = self.mc.latency_s
        self.command_noise = self.mc.command_noise
        self.rng = rng or np.random.default_rng(0)
        self._pending: collections.deque = collections.deque()  # (t_apply, command)
        self._active = np.zeros(3 * len(self.arms))
        self._t: float | None = None
        self._read_pose: np.ndarray | None = None
        self._rod: MujocoRod | None = None
        self.samples = SampledScene(3 * len(self.arms), self.material.segments + 1)
        self.scene = MujocoScene(self)
        self.connected = False
        self.fault_reason = ""
        self.steps = 0
        self.step_wall_s = 0.0  # wall time spent stepping the engine [s]
        self.max_lag_s = 0.0  # how far the engine was behind a real clock after stepping, at most [s]
        self.keep_history = False
        self.sent: list[tuple[float, np.ndarray]] = []

    # -- the rod ---------------------------------------------------------------------------
    @property
    def rod(self) -> MujocoRod:
        """The MuJoCo rod (laid at the start poses on first use)."""
        if self._rod is None:
            self._build()
        assert self._rod is not None
        return self._rod

    def _poses(self) -> np.ndarray:
        return np.concatenate([a.pose for a in self.arms])

    def _build(self) -> None:
        from rodservo.sim.mujoco_rod import MujocoRod

        r = self._poses()
        grippers = self.world.marker_grippers(r)
        mc = self.mc
        self._rod = MujocoRod(self.material, self.world.rod_points(r), grippers, table_size=tuple(mc.table_size),
                             table_center=tuple(mc.table_center), lift_tolerance_m=mc.lift_tolerance_m,
                             slip_tolerance_m=mc.slip_tolerance_m, slip_tolerance_rad=mc.slip_tolerance_rad,
                             settle_s=mc.settle_s)
        fault = self._rod.fault()
        if fault:
            raise ConfigError(f"robot.mujoco: the rod cannot lie at the start poses ({fault}); check the preset, "
                              f"timestep and the arms' start_pose")

    def _record(self, t: float) -> None:
        r = self._poses()
        self.samples.add(t, r, np.asarray(self.world.marker_grippers(r), float), self.rod.points())

    def _latch(self, reason: str) -> None:
        if not self.fault_reason:
            self.fault_reason = f"mujoco: {reason}"
            for arm in self.arms:
                arm.halted = True
                arm.velocity[:] = 0.0
            self._pending.clear()
            self._active = np.zeros(self.n_axes)

    def _advance(self, t: float) -> None:
        """The arms and the rod up to clock time `t`, one engine step at a time (module docstring)."""
        if self._rod is None:
            self._build()
        if self._t is None:
            self._t = t
            self._record(t)
            return
        dt = self.material.timestep
        n = int(math.floor((t - self._t) / dt + 1e-9))
        if n <= 0 or self.fault_reason:
            return
        w0 = time.perf_counter()
        lag_before = t - self._t
        rod = self.rod
        for _ in range(n):
            t_next = self._t + dt
            while self._pending and self._pending[0][0] <= t_next:
                self._active = self._pending.popleft()[1]
            for i, arm in enumerate(self.arms):
                arm.step(dt, self._active[3 * i:3 * i + 3])
            rod.set_grippers(self.world.marker_grippers(self._poses()))
            rod.step(1)
            self._t = t_next
            self.steps += 1
            fault = rod.fault()
            self._record(t_next)
            if fault:
                self._latch(fault)
                break
        self.step_wall_s += time.perf_counter() - w0
        if not self.clock.simulated and not self.fault_reason:
            lag = self.clock.now() - self._t
            self.max_lag_s = max(self.max_lag_s, lag)
            # behind by more than allowed, and further behind than before these steps: it cannot keep up (an engine
            # that catches up, after a gap such as the camera's start, is behind less after each call)
            if lag > self.mc.max_lag_s and lag >= lag_before:
                self._latch(f"the engine cannot keep up with real time ({lag:.2f} s behind the clock, allowed "
                            f"{self.mc.max_lag_s:g} s; real-time factor {self.real_time_factor():.2f}): run on a "
                            f"simulated clock (--sim-time), or fewer robot.mujoco.segments / a longer timestep")

    def real_time_factor(self) -> float:
        """Simulated seconds per wall second spent stepping (> 1: faster than real time)."""
        return (self.steps * self.material.timestep / self.step_wall_s) if self.step_wall_s > 0 else math.nan

    def engine_stats(self) -> dict:
        """The engine's cost: steps, wall seconds, µs per step, per 30 Hz-cycle equivalent, real-time factor."""
        per = self.step_wall_s / self.steps if self.steps else math.nan
        return {"mujoco": self._rod.version if self._rod is not None else None, "steps": self.steps,
                "step_us": 1e6 * per, "cycle_ms": 1e3 * per * (1.0 / self.cfg.loop.rate_hz) / self.material.timestep,
                "real_time_factor": self.real_time_factor(), "max_lag_s": self.max_lag_s,
                "segments": self.material.segments, "timestep": self.material.timestep,
                "friction_ratio": self.material.friction_ratio}

    def true_pose_vector(self) -> np.ndarray:
        """The arms' true poses now."""
        self._advance(self.clock.now())
        return self._poses()

    # -- RobotDriver ------------------------------------------------------------------------
    def connect(self) -> None:
        if self._rod is None:
            self._build()
        self.connected = True
        if self._t is None:
            self._advance(self.clock.now())

    def read(self) -> RobotState:
        if not self.connected:
            raise DriverError("mujoco driver: read before connect", "robot")
        t = self.clock.now()
        self._advance(t)
        poses = self._poses()
        self._read_pose = poses
        healthy = not self.fault_reason
        arms = tuple(ArmState(name, poses[3 * i:3 * i + 3].copy(), t, healthy=healthy, reason=self.fault_reason)
                     for i, name in enumerate(self.arm_names))
        return RobotState(arms, t)

    def send(self, command: np.ndarray) -> np.ndarray:
        t = self.clock.now()
        self._advance(t)
        pose = self._read_pose if self._read_pose is not None else self._poses()
        cmd = self.gate(command, pose, self.fault_reason)
        applied = cmd
        if self.command_noise > 0:
            applied = cmd * (1.0 + self.rng.normal(0.0, self.command_noise, cmd.shape))
        if self.latency > 0:
            self._pending.append((t + self.latency, applied))
        else:
            self._active = applied
        if self.keep_history:
            self.sent.append((t, cmd.copy()))
        return cmd

    def arm_speeds(self) -> dict[str, tuple[float, float]]:
        self._advance(self.clock.now())
        return {name: (float(np.hypot(a.velocity[0], a.velocity[1])), float(abs(a.velocity[2])))
                for name, a in zip(self.arm_names, self.arms, strict=True)}

    def stop(self, timeout: float = 0.5) -> bool:
        self._pending.clear()
        self._active = np.zeros(self.n_axes)
        return True

    def disconnect(self) -> None:
        self.stop()
        self.connected = False

    def describe(self) -> dict:
        m = self.material
        out = {"driver": type(self).__name__, "arms": list(self.arm_names), "preset": self.mc.preset,
               "rod": {f.name: getattr(m, f.name) for f in fields(m)}, "friction_ratio": m.friction_ratio}
        if self.steps:
            out["engine"] = self.engine_stats()
        return out
