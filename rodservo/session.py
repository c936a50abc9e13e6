"""Assemble a run from a config: clock, simulator, drivers, perception, features, target, loop.

`build_session` is what `rodservo run`, the benchmarks and the HIL tests use; library users
can call it too, or assemble the pieces themselves.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rodservo.clock import Clock, RealClock
from rodservo.config.schema import Config
from rodservo.controller.servo import ShapeServo, Target
from rodservo.errors import ConfigError, InputError


@dataclass
class Session:
    cfg: Config
    clock: Clock
    robot: object
    camera: object
    features: object
    servo: ShapeServo
    extractor: object = None
    world: object = None
    pose_tap: object = None


def home_pose(cfg: Config) -> np.ndarray:
    return np.concatenate([a.start_pose for a in cfg.robot.arms]).astype(float)


def sim_camera_model(cfg: Config):
    from rodservo.sim.camera import PinholeCamera

    return PinholeCamera(cfg.camera.sim, cfg.camera.width, cfg.camera.height)


def load_features(cfg: Config):
    """The feature map the config asks for: `features.model`, else the packaged model for
    kind/p, else (pca) PCA fitted on simulated shapes — the last two only for the simulated
    camera, since the packaged models were made from simulated images."""
    from rodservo.controller.features import feature_map_from_config

    if cfg.features.model is None and cfg.camera.driver != "sim":
        raise InputError(f"features.model: null, but the packaged models were made from simulated images; "
                         f"make one of this rod and camera ('rodservo collect', 'rodservo train') "
                         f"and set features.model (camera.driver is {cfg.camera.driver!r})")
    return feature_map_from_config(cfg)


def load_target_file(path: str, n_points: int) -> np.ndarray:
    """A target centerline file: .npy (N×2) or .json ({"centerline": [[u, v], ...]} or a bare list)."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: target file not found")
    try:
        if p.suffix == ".npy":
            c = np.load(p, allow_pickle=False)
        else:
            data = json.loads(p.read_text(encoding="utf-8"))
            c = data.get("centerline") if isinstance(data, dict) else data
            c = np.asarray(c, dtype=float)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is bad input
        raise InputError(f"{p}: not a target centerline file ({exc.__class__.__name__})") from None
    c = np.asarray(c, dtype=float) if c is not None else np.zeros((0,))
    if c.shape != (n_points, 2) or not np.all(np.isfinite(c)):
        raise InputError(f"{p}: target centerline has shape {c.shape}; expected ({n_points}, 2) finite pixels")
    return c


def target_pose_for(cfg: Config) -> np.ndarray | None:
    """The pose to record the target at (mode 'pose' or 'random'); None for mode 'file'."""
    from rodservo.controller.safety import CommandLimiter
    from rodservo.sim.sampling import random_reachable_pose

    t = cfg.target
    if t.mode == "pose":
        pose = np.asarray(t.pose, dtype=float)
        bad = CommandLimiter(cfg).pose_violation(pose)
        if bad:
            raise ConfigError(f"target.pose: {t.pose} is not allowed by the safety limits ({bad})")
        return pose
    if t.mode == "random":
        return random_reachable_pose(cfg, np.random.default_rng(t.seed))
    return None


def simulated_target(cfg: Config, pose: np.ndarray, features) -> Target:
    """c̄* as the paper records it, computed directly in the simulator (for benchmarks)."""
    from rodservo.sim.camera import true_centerline_px
    from rodservo.sim.sampling import rod_at_pose

    c = true_centerline_px(sim_camera_model(cfg), rod_at_pose(cfg, pose), cfg.perception.n_points)
    return Target(c, np.asarray(features.encode(c), dtype=float), np.asarray(pose, dtype=float))


def make_extractor(cfg: Config):
    """The image pipeline when `perception.source` is 'image', else None."""
    if cfg.perception.source != "image":
        return None
    from rodservo.controller.image_pipeline import CenterlineExtractor

    return CenterlineExtractor(cfg.perception, cfg.camera.width, cfg.camera.height)


def sim_rig(cfg: Config, clock: Clock | None = None):
    """(clock, robot, camera, extractor): the simulated arms and camera on one (simulated) clock."""
    from rodservo.clock import SimClock
    from rodservo.drivers.factory import make_camera, make_robot
    from rodservo.sim.world import SimWorld

    clock = clock or SimClock()
    robot = make_robot(cfg, clock)
    camera = make_camera(cfg, clock, world=SimWorld(cfg), robot=robot)
    return clock, robot, camera, make_extractor(cfg)


def build_session(cfg: Config, clock: Clock | None = None, *, precomputed_target: bool = False,
                  features=None, estimator: str | None = None, render: bool = False) -> Session:
    """Everything a run needs; nothing is connected yet (`render`: the sim camera renders images
    even for perception from the simulator's truth, e.g. for a video)."""
    from rodservo.drivers.factory import PoseTap, make_camera, make_robot

    clock = clock or RealClock()
    world = None
    if cfg.camera.driver == "sim":
        from rodservo.sim.world import SimWorld

        world = SimWorld(cfg)
    robot = make_robot(cfg, clock)
    pose_tap = None
    if cfg.camera.driver == "sim" and not hasattr(robot, "true_pose_vector"):
        pose_tap = PoseTap(home_pose(cfg))  # HIL: render the rod between the measured poses
    camera = make_camera(cfg, clock, world=world, pose_source=pose_tap, robot=robot, render=render)
    features = features if features is not None else load_features(cfg)
    extractor = make_extractor(cfg)
    if extractor is None and cfg.camera.driver != "sim":
        raise ConfigError(f"perception.source: 'truth' needs camera.driver 'sim' (camera.driver is "
                          f"{cfg.camera.driver!r}); use perception.source: image")
    target, target_pose = None, None
    if cfg.target.mode == "file":
        c = load_target_file(cfg.target.file, cfg.perception.n_points)
        target = Target(c, np.asarray(features.encode(c), dtype=float))
    else:
        target_pose = target_pose_for(cfg)
        if precomputed_target:
            if world is None:
                raise ConfigError("a precomputed target needs the simulated camera")
            target = simulated_target(cfg, target_pose, features)
    servo = ShapeServo(cfg, features.encode, target=target, target_pose=target_pose, estimator=estimator)
    return Session(cfg, clock, robot, camera, features, servo, extractor, world, pose_tap)
