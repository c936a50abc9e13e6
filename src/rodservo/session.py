"""Assemble a run from a config: clock, simulator, drivers, perception, features, target, loop.

`build_session` is what `rodservo run`, the benchmarks and the HIL tests use; library users
can call it too, or assemble the pieces themselves.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from rodservo.clock import Clock, RealClock
from rodservo.config.schema import Config, home_pose  # noqa: F401 - home_pose: kept importable from here
from rodservo.controller.control.servo import ShapeServo, Target, shape_error_px
from rodservo.errors import ConfigError, InputError
from rodservo.pipeline import make_extractor, set_opencv_threads  # noqa: F401 - kept importable from here

if TYPE_CHECKING:
    from rodservo.drivers.base import Camera, RobotDriver


@dataclass
class Session:
    """A run's pieces: devices (not connected yet), perception, features and the servo policy."""

    cfg: Config
    clock: Clock
    robot: RobotDriver
    camera: Camera
    features: object
    servo: ShapeServo
    extractor: object = None
    pose_tap: object = None

    def loop(self, policy=None, **kw):
        """The one loop over this session's devices, running `policy` (default: the servo)."""
        from rodservo.loop import Loop

        return Loop(self.cfg, self.robot, self.camera, policy if policy is not None else self.servo, self.clock,
                    features=self.features, extractor=self.extractor, pose_tap=self.pose_tap, **kw)


def sim_camera_model(cfg: Config):
    from rodservo.sim.camera import PinholeCamera

    return PinholeCamera(cfg.camera.sim, cfg.camera.width, cfg.camera.height)


def feature_model_path(cfg: Config):
    """The model file the config's features come from (None: PCA fitted at start-up)."""
    from rodservo.models import packaged_model_path

    if cfg.features.model:
        return Path(cfg.features.model)
    from rodservo.drivers.registry import camera_simulated

    path = packaged_model_path(cfg.features.kind, cfg.features.p)
    return path if path.is_file() and camera_simulated(cfg) else None


def load_prior(cfg: Config, features):
    """The feature model's Jacobian prior (J_0 from its training data), or None: none stored, a
    model fitted at start-up, or ``estimator.initial: explore``."""
    from rodservo.models import load_jacobian_prior

    path = feature_model_path(cfg)
    if path is None or cfg.estimator.initial != "prior":
        return None
    return load_jacobian_prior(path, features, min_support=cfg.estimator.prior_min_support)


def prior_note(cfg: Config, features, prior) -> str:
    """Why the run has no data prior for J_0 ('' where it has one, or ``estimator.initial: explore`` asks for
    none), with what would give one: the run's summary says it (``j0_why``)."""
    if prior is not None or cfg.estimator.initial != "prior":
        return ""
    path = feature_model_path(cfg)
    if (getattr(features, "meta", None) or {}).get("source") == "simulation":
        return ("the model was made in simulation (no arm data, so no data prior): a short collection and "
                f"'rodservo train --data DIR --init {path}' give it one")
    if path is None:
        return ("the features are fitted at start-up (no model file, so no data): 'rodservo train --data DIR' makes a "
                "model with a data prior")
    return (f"the model file {path} holds no Jacobian prior: 'rodservo train --prior-only {path} --data DIR --out "
            "FILE' adds one from the collection it was trained on")


def load_features(cfg: Config, fit_samples: int = 2000):
    """The feature map the config asks for: ``features.model``, else the packaged model for
    kind/p, else (pca only) PCA fitted on `fit_samples` simulated shapes of this config (a few
    seconds) — the last two only for the simulated camera, since the packaged models were made
    from simulated images."""
    from rodservo.controller.features import PCAFeatures
    from rodservo.drivers.registry import camera_simulated
    from rodservo.models import camera_meta, load_for_config, packaged_model_path

    fc = cfg.features
    if fc.model:
        return load_for_config(fc.model, cfg)
    if not camera_simulated(cfg):
        raise InputError(f"features.model: null, but the packaged models were made from simulated images; "
                         f"make one of this rod and camera ('rodservo collect', 'rodservo train') "
                         f"and set features.model (camera.driver {cfg.camera.driver!r} is a real camera: it does "
                         f"not declare simulated images)")
    path = packaged_model_path(fc.kind, fc.p)
    if path.is_file():
        return load_for_config(path, cfg)
    if fc.kind == "pca":
        from rodservo.sim.shapes import collect_arrays

        c, _, _ = collect_arrays(cfg, fit_samples, seed=0)
        return PCAFeatures.fit(c, fc.p, meta={"image_size": [cfg.camera.width, cfg.camera.height],
                                              "camera": camera_meta(cfg), "source": "fitted at start-up"})
    raise InputError(f"features.model: null and no packaged DAE model for p = {fc.p} "
                     f"(packaged: p = 4, 6); train one with 'rodservo train --p {fc.p}' and set features.model")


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
    if c is not None and np.asarray(c).dtype.kind not in "biuf":  # complex, strings, records: not pixels
        raise InputError(f"{p}: target centerline of {np.asarray(c).dtype} values; expected real numbers (pixels)")
    c = np.asarray(c, dtype=float) if c is not None else np.zeros((0,))
    if c.shape != (n_points, 2) or not np.all(np.isfinite(c)):
        raise InputError(f"{p}: target centerline has shape {c.shape}; expected ({n_points}, 2) finite pixels")
    return c


def _allowed_pose(cfg: Config, pose, key: str) -> np.ndarray:
    from rodservo.controller.control.limits import CommandLimiter

    pose = np.asarray(pose, dtype=float)
    bad = CommandLimiter(cfg).pose_violation(pose)
    if bad:
        from rodservo.config.fields import numbers

        raise ConfigError(f"{key}: {numbers(pose)} is not allowed by the safety limits ({bad})")
    return pose


def target_pose_for(cfg: Config) -> np.ndarray | None:
    """The pose to record the target at (mode 'pose' or 'random'); None for the other modes."""
    from rodservo.sim.sampling import random_reachable_pose

    t = cfg.target
    if t.mode == "pose":
        return _allowed_pose(cfg, t.pose, "target.pose")
    if t.mode == "random":
        return random_reachable_pose(cfg, np.random.default_rng(t.seed))
    return None


def target_items(cfg: Config) -> list:
    """The targets in order: a centerline file's path (str) or the pose to record the shape at."""
    t = cfg.target
    if t.mode == "file":
        return [t.file]
    if t.mode == "sequence":
        return [w.file if w.file is not None else _allowed_pose(cfg, w.pose, f"target.sequence[{i}].pose")
                for i, w in enumerate(t.sequence)]
    return [target_pose_for(cfg)]


def target_check(cfg: Config, features, prior=None):
    """The check every target passes before the servo moves toward it: a shape the feature
    model cannot reconstruct, or (with the model's prior) far from every shape of its training
    data, was never seen — maybe unreachable."""
    limit = features.reconstruction_limit(cfg.features.max_reconstruction_px)
    advice = "reachable? collect data around it ('rodservo collect') and train ('rodservo train'), or choose " \
             "another target"

    def check(target: Target) -> str:
        err = shape_error_px(features.decode(target.s), target.c)
        if err > limit:
            return (f"target shape never seen in the feature model's data (reconstruction error {err:.1f} px > "
                    f"{limit:g} px): {advice}")
        if prior is not None and not prior.seen(target.s):
            return (f"target shape never seen: {prior.distance(target.s):.2f} σ from every shape in the model's data "
                    f"(limit {prior.distance_limit:.2f}; {prior.shape_distance_px(target.c):.1f} px): {advice}")
        return ""
    return check


def simulated_target(cfg: Config, pose: np.ndarray, features) -> Target:
    """c̄* as the paper records it, computed directly in the simulator (for benchmarks)."""
    from rodservo.sim.camera import true_centerline_px
    from rodservo.sim.sampling import rod_at_pose

    c = true_centerline_px(sim_camera_model(cfg), rod_at_pose(cfg, pose), cfg.perception.n_points)
    return Target(c, np.asarray(features.encode(c), dtype=float), np.asarray(pose, dtype=float))


def sim_rig(cfg: Config, clock: Clock | None = None):
    """(clock, rig, extractor): the simulated arms and camera on one (simulated) clock."""
    from rodservo.clock import SimClock
    from rodservo.drivers.registry import build_rig

    clock = clock or SimClock()
    return clock, build_rig(cfg, clock), make_extractor(cfg)


def build_session(cfg: Config, clock: Clock | None = None, *, precomputed_target: bool = False,
                  features=None, estimator: str | None = None, render: bool = False) -> Session:
    """Everything a run needs; nothing is connected yet (`render`: the sim camera renders images
    even for perception from the simulator's truth, e.g. for a video)."""
    from rodservo.drivers.registry import build_rig, camera_ground_truth

    clock = clock or RealClock()
    extractor = make_extractor(cfg)
    if extractor is None and not camera_ground_truth(cfg):
        raise ConfigError(f"perception.source: 'truth' needs a camera whose frames carry the true centerline "
                          f"(camera.driver {cfg.camera.driver!r} does not declare ground_truth); use "
                          f"perception.source: image")
    rig = build_rig(cfg, clock, render=render)
    features = features if features is not None else load_features(cfg)
    if precomputed_target and not camera_ground_truth(cfg):
        raise ConfigError("a precomputed target needs a camera that gives the true centerline (the simulated one)")
    sequence = []
    for item in target_items(cfg):  # a Target (file), or the pose to record one at
        if isinstance(item, str):
            c = load_target_file(item, cfg.perception.n_points)
            sequence.append(Target(c, np.asarray(features.encode(c), dtype=float)))
        else:
            sequence.append(simulated_target(cfg, item, features) if precomputed_target else item)
    prior = load_prior(cfg, features)
    from rodservo.learning.sim_prior import sim_prior_for  # a model made in simulation: J_0 from the simulator

    servo = ShapeServo(cfg, features.encode, estimator=estimator, sequence=sequence,
                       target_check=target_check(cfg, features, prior), prior=prior,
                       sim_prior=sim_prior_for(cfg, features) if prior is None else None,
                       prior_note=prior_note(cfg, features, prior))
    return Session(cfg, clock, rig.robot, rig.camera, features, servo, extractor, rig.pose_tap)
