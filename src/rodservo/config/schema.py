"""The configuration schema: every key a YAML file may hold, with its type, range and meaning.

`Config()` (all defaults) *is* the packaged simulated dry-run configuration; the file
`config/sim.yaml` spells the same values out for users to copy and edit (a test checks that
the two agree). Units: metres, radians, seconds, pixels.

Poses: each arm's gripper pose is ``(x, y, theta)`` in that arm's *base frame* (what the
UR controller reports). ``base_pose`` places each arm's base in a common table frame; it is
used by the simulator and by the gripper-distance safety limit (the controller itself never
uses it: no calibration is needed to servo).
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

from rodservo.config.addresses import host_problem, parse_ip
from rodservo.config.caps import (
    _UNITS,
    MAX_RECONSTRUCTION_PX,
    MAX_TURN_RAD,
    STOP_COMMAND_RESERVE_S,
    UR5_REACH_M,
    CapsConfig,
    cap_message,
)
from rodservo.config.fields import BlockSection, blocks_setting, setting
from rodservo.config.perception_schema import CameraConfig, PerceptionConfig
from rodservo.errors import ConfigError

if TYPE_CHECKING:  # pragma: no cover
    import numpy as np


@dataclass
class ArmConfig:
    """One arm: where it is, where it starts, where it may go and how fast."""

    name: str = setting("arm", doc="arm name used in messages and logs")
    host: str = setting("127.0.0.1", doc="controller address (ur5 driver): an IPv4/IPv6 literal or a host name "
                                         "that resolves; no port, no URL; one controller per arm")
    base_pose: list[float] = setting([0.0, 0.0, 0.0], length=3, min=-10.0, max=10.0,
                                     doc="arm base in the table frame: x [m], y [m], yaw [rad]")
    start_pose: list[float] = setting([0.35, 0.0, 0.0], length=3, min=-10.0, max=10.0,
                                      doc="gripper start pose in the base frame (sim start; home for targets)")
    workspace_min: list[float] = setting([0.29, -0.06, -0.35], length=3, min=-10.0, max=10.0,
                                         doc="lower corner of the gripper's allowed box: x, y [m], theta [rad] "
                                             f"(within the UR5's reach, {UR5_REACH_M:g} m; theta within ±pi)")
    workspace_max: list[float] = setting([0.41, 0.06, 0.35], length=3, min=-10.0, max=10.0,
                                         doc="upper corner of the gripper's allowed box")
    saturation: list[float] = setting([0.01, 0.01, 0.1], length=3, gt=0.0,
                                      doc="velocity limits |vx|, |vy| [m/s], |wz| [rad/s] (paper: 0.01, 0.01, 0.1; "
                                          "capped by caps.linear_speed, caps.angular_speed)")
    acceleration: list[float] = setting([0.1, 1.0], length=2, gt=0.0,
                                        doc="acceleration limits: linear [m/s^2], angular [rad/s^2] (capped by "
                                            "caps.linear_acceleration, caps.angular_acceleration)")

    def validate(self) -> None:
        problem = host_problem(self.host)
        if problem:
            raise ConfigError(f"host: {self.host!r} (arm '{self.name}') {problem}")
        for i, ax in enumerate("x y".split()):
            for corner, box in (("workspace_min", self.workspace_min), ("workspace_max", self.workspace_max)):
                if abs(box[i]) > UR5_REACH_M:
                    raise ConfigError(f"{corner}.{ax}: {box[i]:g} m is beyond a UR5's reach ({UR5_REACH_M:g} m "
                                      f"from its base); the box must lie within it")
        for corner, box in (("workspace_min", self.workspace_min), ("workspace_max", self.workspace_max)):
            if abs(box[2]) > MAX_TURN_RAD:
                raise ConfigError(f"{corner}.theta: {box[2]:g} rad is not allowed; the gripper may turn at most "
                                  f"pi rad either way (further twists the rod)")
        for i, ax in enumerate("x y theta".split()):
            if self.workspace_min[i] >= self.workspace_max[i]:
                raise ConfigError(f"workspace_min.{ax}: {self.workspace_min[i]} must be below "
                                  f"workspace_max.{ax} ({self.workspace_max[i]})")
            if not (self.workspace_min[i] <= self.start_pose[i] <= self.workspace_max[i]):
                raise ConfigError(f"start_pose[{i}]: {self.start_pose[i]} is outside the workspace "
                                  f"[{self.workspace_min[i]}, {self.workspace_max[i]}]")


def _default_arms() -> list[ArmConfig]:
    return [
        ArmConfig(name="left", host="192.0.2.101", base_pose=[-0.55, 0.0, 0.0]),
        ArmConfig(name="right", host="192.0.2.102", base_pose=[0.55, 0.0, math.pi]),
    ]


def _robot_driver_names():
    from rodservo.config.driver_table import robot_driver_names

    return robot_driver_names()


@dataclass
class RobotConfig(BlockSection):
    """The arms, their limits, and the driver that talks to them (one block per robot driver:
    ``robot.sim``, ``robot.fake``, ``robot.ur5``, ... beside each driver, see drivers/registry.py)."""

    driver: str = setting("sim", choices=_robot_driver_names, doc="robot driver")
    arms: list[ArmConfig] = setting(default_factory=_default_arms, doc="one entry per arm (1 or 2)")
    gripper_distance: list[float] = setting([0.25, 0.47], length=2, gt=0.0, max=10.0,
                                            doc="allowed distance between the two grippers [m]: [min, max] with "
                                                "0 < min < max < rod.length (the rod is never stretched)")
    stop_timeout_s: float = setting(0.5, gt=0.0, max=5.0, doc="bound on stopping every arm [s]")
    pose_jump_m: float = setting(0.003, gt=0.0, max=0.01,
                                 doc="a measured TCP position that moves more than 1.5 x the saturation allows between "
                                     "two states, plus this, stops the run (a bad encoder, a re-homed controller) [m]")
    pose_jump_rad: float = setting(0.03, gt=0.0, max=0.1,
                                   doc="the same for the TCP's yaw [rad]")
    max_state_age_s: float = setting(0.2, gt=0.0, max=0.3,
                                     doc="an arm state whose time stamp lags the host's clock by more than this beyond "
                                         "the freshest state of the run stops the run [s]")
    blocks: dict = blocks_setting()

    @classmethod
    def block_classes(cls) -> dict[str, type]:
        from rodservo.config.driver_table import robot_config_blocks

        return robot_config_blocks()

    def validate(self) -> None:
        if not 1 <= len(self.arms) <= 2:
            raise ConfigError(f"arms: {len(self.arms)} arms given; 1 or 2 are allowed")
        names = [a.name for a in self.arms]
        if len(set(names)) != len(names):
            raise ConfigError(f"arms: names {names} must be distinct")
        if self.gripper_distance[0] >= self.gripper_distance[1]:
            raise ConfigError(f"gripper_distance: {self.gripper_distance} must be [min, max] with min < max")
        if getattr(type(self.blocks.get(self.driver)), "connects_to_hosts", False):
            seen: dict[str, str] = {}
            for arm in self.arms:  # the same controller spelled twice (resolved names: addresses.py)
                ip = parse_ip(arm.host)
                ident = str(ip) if ip is not None else arm.host.lower().rstrip(".")
                if ident in seen:
                    raise ConfigError(f"arms: arms '{seen[ident]}' and '{arm.name}' both name the controller "
                                      f"{arm.host!r}; each arm needs its own")
                seen[ident] = arm.name


@dataclass
class RodConfig:
    """The simulated rod (sim only; the controller knows nothing of it)."""

    length: float = setting(0.5, gt=0.0, max=5.0,
                            doc="rod length [m] (the sim's rod; robot.gripper_distance must stay below it)")
    segments: int = setting(100, min=8, max=2000, doc="segments of the discretised elastica")
    mode: Literal["dual", "single"] = setting("dual", doc="dual: both ends held; single: first end fixed (paper's sim)")
    fixed_end: list[float] = setting([-0.2, 0.0, 0.0], length=3, min=-10.0, max=10.0,
                                     doc="table-frame pose of the fixed end in mode 'single'")
    buckle: Literal["up", "down"] = setting("up", doc="initial buckling direction of a compressed rod")


@dataclass
class FeaturesConfig:
    """Shape features s = f(c̄) (paper Section III-A)."""

    kind: Literal["dae", "pca"] = setting("dae", doc="feature extractor: the paper's deep autoencoder, or the PCA "
                                                     "baseline")
    p: int = setting(6, min=1, max=64, doc="feature dimension (paper: 4; >= q so every pose direction is seen)")
    model: str | None = setting(None, path=True,
                                doc="model file (a relative path in a config file is relative to that file's folder); "
                                    "null = the packaged model for kind/p (pca without a model is fitted on simulated "
                                    "shapes); a model file records its kind and p, which then replace kind and p here")
    max_reconstruction_px: float = setting(8.0, gt=0.0, max=MAX_RECONSTRUCTION_PX, doc="mean reconstruction error [px] "
                                                                                       "above which a shape counts as "
                                                                                       "outside "
                                                           "the model's training data: flagged and held (no motion); "
                                                           "raised to 2× the model's validation p99 / 3× its mean "
                                                           "where larger")


@dataclass
class ExplorationConfig:
    """Small non-collinear motions that give J_0 by least squares."""

    step_s: float = setting(0.2, gt=0.0, max=5.0,
                            doc="each motion lasts this long at saturation speed along one axis [s] (0.2: the 2q "
                                "motions take about 4 s; 0.3 took 5.3 s, too long against the shortest targets' "
                                "3x bound counted from the start of work: docs/results/features.md)")
    settle_cycles: int = setting(2, min=0, max=100, doc="cycles waited after each motion before measuring")


@dataclass
class EstimatorConfig:
    """Online Jacobian estimator (paper eq. 9-13, see controller/control/estimators.py)."""

    kind: Literal["r1", "sr1", "dfp", "bfgs"] = setting("r1", doc="Broyden-type update (r1 tracks best: rodservo "
                                                                  "experiment jacobian)")
    min_step: float = setting(0.4, gt=0.0, max=10.0,
                              doc="accumulated motion (in saturation-seconds) needed before an update")
    eps: float = setting(1e-9, gt=0.0, max=0.1, doc="relative threshold under which an update's denominator counts as "
                                                    "zero")
    max_condition: float = setting(300.0, gt=1.0, max=1e8, doc="updates that would raise cond(J) above this are "
                                                               "refused "
                                                       "(the packaged models' true J: cond 3-30)")
    min_agreement: float = setting(0.0, min=0.0, max=1.0,
                                   doc="dfp/bfgs: skip an update when cos∠(measured y, predicted J u) is below this")
    sr1_min_cos: float = setting(0.3, min=0.0, max=1.0,
                                 doc="sr1: a step with |cos∠(Jᵀr, u)| below this is made as R1 (keeps the secant "
                                     "condition; plain SR1 would amplify it by 1/cos); 0 = plain SR1")
    initial: Literal["prior", "explore"] = setting(
        "prior", doc="J_0: from the feature model's training data (its Jacobian prior; servoing starts on the first "
                     "cycle), exploring where the data does not cover the pose or the model has no prior; "
                     "'explore': always the small exploratory motions")
    prior_min_support: float = setting(1.0, gt=0.0, max=100.0,
                                       doc="use the prior's J_0 where its support (data coverage) is at least this; "
                                           "higher is stricter")
    exploration: ExplorationConfig = setting(default_factory=ExplorationConfig)
    divergence_factor: float = setting(3.0, gt=1.0, max=100.0,
                                       doc="stop when ‖e‖ stays above this × its best value so far (diverging "
                                           "estimate), counted while T3 is above convergence.t3_px (at the "
                                           "target ‖e‖ is noise)")
    divergence_s: float = setting(1.5, gt=0.0, max=60.0, doc="... for this long [s]")
    starved_s: float = setting(2.0, gt=0.0, max=60.0,
                               doc="stop when the arms travel less than a fifth of the path the sent commands ask "
                                   "for over this window [s] (arms not following; updates starved)")


@dataclass
class MPCConfig:
    """Velocity command by MPC (paper eq. 15-19; exact minimiser of (17))."""

    horizon: int = setting(10, min=1, max=1000, doc="prediction horizon H [cycles]")
    alpha: float = setting(0.9, gt=0.0, max=1.0, doc="discount α in (0, 1]")
    rho: float = setting(0.3, gt=0.0, max=100.0, doc="sliding-surface rate ρ (β = e^-ρ)")
    q: list[float] = setting([0.05], min=0.0, max=1e6,
                             doc="Q: one weight (Q = q·I) or one per command axis, in saturation-scaled units")
    coefficients: Literal["exact", "paper"] = setting("exact", doc="exact minimiser of (17), or the paper's (19)")


@dataclass
class ConvergenceConfig:
    """When the shape counts as reached."""

    t3_px: float = setting(1.5, gt=0.0, max=100.0, doc="mean per-point distance to the target centerline [px]")
    hold_s: float = setting(0.5, min=0.0, max=60.0, doc="the error must stay below threshold this long [s]")


@dataclass
class WaypointConfig:
    """One shape of a sequence: recorded at a pose, or read from a centerline file."""

    pose: list[float] | None = setting(None, min=-10.0, max=10.0,
                                       doc="gripper poses (3 per arm, base frames) to record the shape at")
    file: str | None = setting(None, path=True,
                               doc="centerline file (.npy or .json, N×2 pixels; `rodservo snapshot --save-target`)")

    def validate(self) -> None:
        if (self.pose is None) == (self.file is None):
            raise ConfigError("a waypoint needs exactly one of pose or file")


@dataclass
class TargetConfig:
    """The target shape c̄*: recorded at a pose (paper V-D), read from a file, a random reachable
    pose, or a sequence of shapes servoed in turn."""

    mode: Literal["pose", "file", "random", "sequence"] = setting("random", doc="how the target is obtained")
    pose: list[float] | None = setting(None, min=-10.0, max=10.0, doc="target gripper poses (3 per arm, base frames) "
                                                                      "for mode 'pose'")
    file: str | None = setting(None, path=True, doc="centerline file (.npy or .json, N×2 pixels) for mode 'file'")
    seed: int = setting(1, min=0, max=2**32 - 1, doc="seed of mode 'random'")
    record_speed: float = setting(1.0, gt=0.0, max=1.0, doc="fraction of saturation used to move to / from the target "
                                                            "pose")
    sequence: list[WaypointConfig] = setting(
        default_factory=list, doc="mode 'sequence': the shapes in order, each reached (its own convergence) before "
                                  "the next; the poses are recorded first, then J_0, then one shape after the other")


@dataclass
class LoopConfig:
    """The fixed-rate servo loop."""

    rate_hz: float = setting(30.0, min=1.0, max=500.0, doc="loop rate [Hz]")
    max_consecutive_overruns: int = setting(30, min=1, max=100,
                                            doc="this many overruns in a row stop the run (30 = 1 s without one cycle "
                                                "on time; the arms' own command hold stops them sooner if commands "
                                                "stop)")
    max_seconds: float = setting(120.0, gt=0.0, doc="time limit of a run [s] (exit 3); always finite, capped by "
                                                    "caps.run_time_s")
    hold_timeout_s: float = setting(2.0, gt=0.0, doc="a 'hold' fault that lasts longer stops the run [s] (capped by "
                                                     "caps.hold_timeout_s)")
    max_stall_s: float = setting(0.5, gt=0.0, max=1.0,
                                 doc="a cycle that starts (or sends) more than this after its deadline stops the run "
                                     "[s]: the process was stopped or starved (SIGSTOP, a VM pause, swapping) and its "
                                     "state is stale; at most 1 s")
    nice: int = setting(-10, min=-20, max=0,
                        doc="scheduling priority of the run's process and its driver workers (Unix nice value; "
                            "below 0 needs root or CAP_SYS_NICE: without it the run keeps the normal priority and the "
                            "status says so); a busy PC then does not starve the loop")
    gc_between_cycles: bool = setting(True, doc="Python's cyclic garbage collector runs between cycles, after a "
                                                "cycle's "
                                                "work (the young objects every cycle, all of them every 10 s when the "
                                                "cycle leaves 20 ms), not when an allocation in a cycle's compute "
                                                "triggers it (a collection there took 0.8-2 ms, some 3 % of cycles); "
                                                "false: Python's own schedule")


@dataclass
class Config:
    """A whole rodservo configuration (see docs/configuration.md)."""

    loop: LoopConfig = setting(default_factory=LoopConfig)
    robot: RobotConfig = setting(default_factory=RobotConfig)
    rod: RodConfig = setting(default_factory=RodConfig)
    camera: CameraConfig = setting(default_factory=CameraConfig)
    perception: PerceptionConfig = setting(default_factory=PerceptionConfig)
    features: FeaturesConfig = setting(default_factory=FeaturesConfig)
    estimator: EstimatorConfig = setting(default_factory=EstimatorConfig)
    mpc: MPCConfig = setting(default_factory=MPCConfig)
    convergence: ConvergenceConfig = setting(default_factory=ConvergenceConfig)
    target: TargetConfig = setting(default_factory=TargetConfig)
    caps: CapsConfig = setting(default_factory=CapsConfig)

    def validate(self) -> None:
        check_caps(self)
        if len(self.robot.arms) == 2 and self.robot.gripper_distance[1] >= self.rod.length:
            raise ConfigError(f"robot.gripper_distance: max {self.robot.gripper_distance[1]:g} m is not below "
                              f"rod.length = {self.rod.length:g} m (the grippers would stretch the rod); "
                              f"allowed: 0 < min < max < rod.length")
        q = 3 * len(self.robot.arms)
        if len(self.mpc.q) not in (1, q):
            raise ConfigError(f"mpc.q: {self.mpc.q} has {len(self.mpc.q)} entries; 1 or {q} (one per command axis) "
                              f"allowed")
        if self.target.mode == "pose":
            if self.target.pose is None or len(self.target.pose) != q:
                raise ConfigError(f"target.pose: {self.target.pose!r} must list {q} numbers (3 per arm) for mode "
                                  f"'pose'")
        if self.target.mode == "file" and not self.target.file:
            raise ConfigError("target.file: null; a centerline file is needed for mode 'file'")
        if self.target.mode == "sequence":
            if not self.target.sequence:
                raise ConfigError("target.sequence: empty; mode 'sequence' needs a list of waypoints (pose or file)")
            for i, w in enumerate(self.target.sequence):
                if w.pose is not None and len(w.pose) != q:
                    raise ConfigError(f"target.sequence[{i}].pose: {w.pose!r} must list {q} numbers (3 per arm)")
        if self.rod.mode == "single" and len(self.robot.arms) != 1:
            raise ConfigError(f"rod.mode: 'single' needs exactly one arm, {len(self.robot.arms)} given")
        if self.rod.mode == "dual" and len(self.robot.arms) != 2:
            raise ConfigError(f"rod.mode: 'dual' needs exactly two arms, {len(self.robot.arms)} given")

    @property
    def n_axes(self) -> int:
        return 3 * len(self.robot.arms)

    def files_in_use(self) -> list[tuple[str, str]]:
        """(key, path) of every file this config's run reads before it moves anything: the feature model,
        the target file or the sequence's files (the replay drivers report their own recordings)."""
        out = [("features.model", self.features.model)] if self.features.model else []
        if self.target.mode == "file" and self.target.file:
            out.append(("target.file", self.target.file))
        if self.target.mode == "sequence":
            out += [(f"target.sequence[{i}].file", w.file) for i, w in enumerate(self.target.sequence) if w.file]
        return out

    def check_files(self) -> None:
        """A file the run reads that is not there: ConfigError naming the key and the path tried."""
        import os

        for key, path in self.files_in_use():
            if path and not os.path.exists(path):
                raise ConfigError(f"{key}: {os.path.abspath(path)}: file not found (a relative path in a config "
                                  f"file is relative to that file's folder; on the command line, to the current "
                                  f"folder)")


def home_pose(cfg: Config) -> np.ndarray:
    """The arms' start poses as one vector (3 per arm, base frames): where a run starts and `home` returns."""
    import numpy as np  # (the config itself needs no numpy)

    return np.concatenate([a.start_pose for a in cfg.robot.arms]).astype(float)


# -- the caps' checks of a whole config (the caps themselves: rodservo.config.caps) ----------------------------


@dataclass(frozen=True)
class _Capped:
    key: str  # the dotted key of the checked value
    value: float
    cap: str  # field of CapsConfig
    unit: str


def _capped_values(cfg: Config) -> Iterator[_Capped]:
    for i, arm in enumerate(cfg.robot.arms):
        for j, ax in enumerate(("vx", "vy")):
            yield _Capped(f"robot.arms[{i}].saturation[{j}] ({arm.name} {ax})", arm.saturation[j], "linear_speed",
                          "m/s")
        yield _Capped(f"robot.arms[{i}].saturation[2] ({arm.name} wz)", arm.saturation[2], "angular_speed", "rad/s")
        yield _Capped(f"robot.arms[{i}].acceleration[0] ({arm.name} linear)", arm.acceleration[0],
                      "linear_acceleration", "m/s^2")
        yield _Capped(f"robot.arms[{i}].acceleration[1] ({arm.name} angular)", arm.acceleration[1],
                      "angular_acceleration", "rad/s^2")
    ur5 = cfg.robot.blocks.get("ur5")
    if ur5 is not None:
        yield _Capped("robot.ur5.acceleration", ur5.acceleration, "linear_acceleration", "m/s^2")
    yield _Capped("loop.hold_timeout_s", cfg.loop.hold_timeout_s, "hold_timeout_s", "s")
    yield _Capped("camera.max_frame_age_s", cfg.camera.max_frame_age_s, "frame_age_s", "s")
    yield _Capped("loop.max_seconds", cfg.loop.max_seconds, "run_time_s", "s")


def check_caps(cfg: Config) -> None:
    """Refuse (ConfigError, one line naming the cap) every safety value above its cap, and every
    deceleration too weak to stop the arms within ``robot.stop_timeout_s`` (`check_stop_bound`)."""
    for c in _capped_values(cfg):
        cap = getattr(cfg.caps, c.cap)
        if c.value is not None and c.value > cap:
            raise ConfigError(cap_message(c.key, c.value, c.cap, cap, c.unit))
    check_stop_bound(cfg)


def _decelerations(cfg: Config) -> Iterator[tuple[str, str, float, float, str]]:
    """(key, arm, deceleration, the arm's top speed it must stop from, unit) for every value that
    sets how fast an arm stops: robot.ur5.stop_deceleration (the stop) and robot.ur5.acceleration
    (every zero speedL: a hold, a command not renewed; speedL decelerates the rotation at the same
    value, rad/s^2) for the ur5 driver's arms; robot.arms[].acceleration for the fake driver's (each
driver's values where that driver runs: a dry run's sim arms stop as the config's real ones would
not, so `rodservo run` on the arms refuses what `--driver sim` accepts)."""
    ur5 = cfg.robot.blocks.get("ur5") if cfg.robot.driver == "ur5" else None
    for i, arm in enumerate(cfg.robot.arms):
        sat = arm.saturation
        # the limits saturate each axis on its own: the TCP moves at up to hypot(vx, vy), not max(vx, vy)
        linear = math.hypot(sat[0], sat[1])
        if ur5 is not None:
            top, unit = (linear, "m/s") if linear >= sat[2] else (sat[2], "rad/s")
            for key in ("stop_deceleration", "acceleration"):
                yield f"robot.ur5.{key}", arm.name, getattr(ur5, key), top, unit
        if cfg.robot.driver == "fake":
            yield f"robot.arms[{i}].acceleration[0]", arm.name, arm.acceleration[0], linear, "m/s"
            yield f"robot.arms[{i}].acceleration[1]", arm.name, arm.acceleration[1], sat[2], "rad/s"


def check_stop_bound(cfg: Config) -> None:
    """Floors on every value that lengthens a stop: an arm at its saturation speed must come to
    rest within ``robot.stop_timeout_s`` less `STOP_COMMAND_RESERVE_S` (ConfigError, one line
    naming the key, the arm, the time it would take and the least value allowed)."""
    bound = cfg.robot.stop_timeout_s
    budget = bound - STOP_COMMAND_RESERVE_S
    for key, arm, decel, top, unit in _decelerations(cfg):
        if decel is None or top <= 0:
            continue
        t = top / decel
        if budget <= 0 or t > budget * (1 + 1e-9):
            if budget <= 0:
                raise ConfigError(f"robot.stop_timeout_s: {bound:g} s leaves no time to decelerate (the stop command "
                                  f"itself takes up to {STOP_COMMAND_RESERVE_S:g} s to reach the arm); allowed: more "
                                  f"than {STOP_COMMAND_RESERVE_S:g} s")
            acc_unit = unit + "^2" if unit == "m/s" else "rad/s^2"
            raise ConfigError(f"{key}: {decel:g} stops arm '{arm}' from its saturation {top:.3g} {unit} in {t:.3g} s, "
                              f"more than robot.stop_timeout_s = {bound:g} s less {STOP_COMMAND_RESERVE_S:g} s for "
                              f"the stop command; allowed: at least {top / budget:.3g} {acc_unit} (or lower the "
                              f"saturation, or raise robot.stop_timeout_s)")
    ur5 = cfg.robot.blocks.get("ur5") if cfg.robot.driver == "ur5" else None
    if ur5 is not None and budget > 0 and 1.0 / ur5.watchdog_hz > budget * (1 + 1e-9):
        # an arm that no stop can reach (its link dropped) is stopped by its controller's watchdog alone
        raise ConfigError(f"robot.ur5.watchdog_hz: {ur5.watchdog_hz:g} Hz lets an arm that no stop command can reach "
                          f"(its link dropped) move for {1.0 / ur5.watchdog_hz:.3g} s before its controller stops it, "
                          f"more than robot.stop_timeout_s = {bound:g} s less {STOP_COMMAND_RESERVE_S:g} s; allowed: "
                          f"at least {1.0 / budget:.3g} Hz (or raise robot.stop_timeout_s)")


def check_run_time(seconds: float, cfg: Config, key: str = "--max-seconds") -> float:
    """A run's time limit: finite, > 0 and within caps.run_time_s (ConfigError otherwise)."""
    if not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and seconds > 0):
        raise ConfigError(f"{key}: {seconds!r} is not allowed; expected a finite number of seconds > 0")
    if seconds > cfg.caps.run_time_s:
        raise ConfigError(cap_message(key, seconds, "run_time_s", cfg.caps.run_time_s, "s"))
    return float(seconds)


def overrides_in_force(cfg: Config) -> list[str]:
    """The caps this config raises above their defaults, one line each, e.g.
    ``caps.linear_speed = 0.1 m/s (default 0.05 m/s, ceiling 0.25 m/s)``: for the status display
    and the run log's header. Empty when every cap is at its default (or lower)."""
    out = []
    for f in dataclasses.fields(CapsConfig):
        value, default = getattr(cfg.caps, f.name), f.default
        if value > default:
            unit = _UNITS[f.name]
            out.append(f"caps.{f.name} = {value:g} {unit} (default {default:g} {unit}, "
                       f"ceiling {f.metadata['max']:g} {unit})")
    return out
