"""A feature model for the rod in view, made in simulation (`rodservo train --from-sim`).

No arm moves. The simulator makes the shapes a rod of the config's ``rod.length`` takes inside the
rig's workspace and gripper-distance limits, and `rodservo.sim.shapes_from_sim` turns them into
the centerlines an uncalibrated camera would give of the rod measured `rod_length_px` long in the
frame (scale, rotation, offset, tilt, distortion and the pipeline's error randomised per sample);
the DAE is trained on those (`rodservo.learning.train.train_dae`, whitened inputs). The model's
meta records that it came from simulation (``source: simulation``) and for which rod
(``from_sim``: the measured length and width in pixels, the rod's length in metres, the bands).

Such a model has no Jacobian prior from data (there is no arm data): the servo takes the simulator's
J_0, through a camera fitted to the first frame, from the first cycle where the servo's first steps confirm
it (`rodservo.learning.sim_prior`, `rodservo.controller.control.sim_prior`), else explores. `train` then gives
the verdict `rodservo.learning.verdict.from_sim_verdict` (exit 1 when `run` would refuse the model).
`fine_tune` refines it later on a short collection on the arms, whose data then also gives the prior.
"""
from __future__ import annotations

import time

import numpy as np

from rodservo.errors import InputError
from rodservo.learning.sim_prior import SOURCE, sim_prior_for  # noqa: F401 - re-exported
from rodservo.sim.shapes_from_sim import (
    NominalView,
    Randomisation,
    fit_placement,
    nominal_view,
    start_shape,
    view_centerlines,
    walk_shapes,
)

DEFAULT_SAMPLES = 16000
DEFAULT_EPOCHS = 30
DEFAULT_LR = 5e-4  # from the packaged DAE's weights (warm start)


def rod_length_px_for(cfg, given: float | None) -> tuple[float | None, str]:
    """(length [px], where it came from): the given --rod-length-px, else the config's
    perception.expected_length_px (what `snapshot --tune` measures), else None (measure a frame)."""
    if given is not None:
        return float(given), "--rod-length-px"
    if cfg.perception.expected_length_px:
        return float(cfg.perception.expected_length_px), "perception.expected_length_px"
    return None, ""


def check_length(cfg, rod_length_px: float) -> None:
    """A measured length the image and the rig can hold: positive, and the rod at the measured scale
    no longer than the image's diagonal."""
    diag = float(np.hypot(cfg.camera.width, cfg.camera.height))
    if not (np.isfinite(rod_length_px) and 20.0 <= rod_length_px <= 2.0 * diag):
        raise InputError(f"--rod-length-px: {rod_length_px:g} is not allowed; expected the rod's length in the "
                         f"image, 20..{2 * diag:.0f} px for {cfg.camera.width}x{cfg.camera.height} frames")


def placement_from_frame(cfg, centerline_px) -> tuple[tuple[float, float], float]:
    """(center, yaw) of the nominal view from the first frame's centerline at the start poses."""
    center, yaw, _ = fit_placement(start_shape(cfg), centerline_px, cfg.camera.width, cfg.camera.height)
    return center, yaw


def simulate(cfg, rod_length_px: float, samples: int, *, seed: int = 0, rand: Randomisation | None = None,
             step_s: float = 0.3, progress=None, placement=None) -> tuple[np.ndarray, np.ndarray, NominalView]:
    """(centerlines (M, N, 2) px, poses (M, q), the nominal view) for the measured rod."""
    rand = rand or Randomisation()
    rand.check()
    view = nominal_view(cfg, rod_length_px, placement)
    rng = np.random.default_rng([int(seed), 21])
    poses, shapes = walk_shapes(cfg, samples, rng, step_s=step_s, progress=progress)
    c = view_centerlines(shapes, view, cfg.perception.n_points, rng, rand)
    return c, poses, view


def from_sim_meta(cfg, rod_length_px: float, length_from: str, rod_width_px: float | None, view: NominalView,
                  rand: Randomisation, samples: int, seed: int, seconds: float, placed: bool = False) -> dict:
    """What a from-sim model records about how it was made (model meta ``from_sim``)."""
    return {"rod_length_px": float(rod_length_px), "length_from": length_from,
            "rod_width_px": None if rod_width_px is None else float(rod_width_px),
            "rod_length_m": float(cfg.rod.length), "px_per_m": view.px_per_m,
            "center": list(view.center), "yaw": view.yaw,
            "placement": "fitted to the first frame" if placed else "default (image centre on (0, 0.05) m, yaw 0)",
            "randomisation": rand.as_dict(),
            "samples": int(samples), "seed": int(seed), "simulate_seconds": round(seconds, 2),
            "workspace_min": [list(map(float, a.workspace_min)) for a in cfg.robot.arms],
            "workspace_max": [list(map(float, a.workspace_max)) for a in cfg.robot.arms],
            "gripper_distance": [float(v) for v in cfg.robot.gripper_distance]}


def training_set(cfg, rod_length_px: float, *, samples: int = DEFAULT_SAMPLES, seed: int = 0,
                 rand: Randomisation | None = None, length_from: str = "given", rod_width_px: float | None = None,
                 progress=None, placement=None) -> tuple[np.ndarray, np.ndarray, dict]:
    """(centerlines (M, N, 2) px, poses (M, q), the model meta) for the measured rod: the meta says
    ``source: simulation`` and, under ``from_sim``, for which rod and with which bands."""
    from rodservo.models import camera_meta

    rand = rand or Randomisation()
    check_length(cfg, rod_length_px)
    if samples < 100:
        raise InputError(f"--samples: {samples} is not allowed with --from-sim; expected >= 100")
    t0 = time.perf_counter()
    c, poses, view = simulate(cfg, rod_length_px, samples, seed=seed, rand=rand, progress=progress,
                              placement=placement)
    meta = {"image_size": [int(cfg.camera.width), int(cfg.camera.height)], "camera": camera_meta(cfg),
            "source": SOURCE, "driver": "none (no arm motion)", "n_arms": len(cfg.robot.arms),
            "rod": {"mode": cfg.rod.mode, "length": float(cfg.rod.length), "segments": int(cfg.rod.segments)},
            "from_sim": from_sim_meta(cfg, rod_length_px, length_from, rod_width_px, view, rand, samples, seed,
                                      time.perf_counter() - t0, placement is not None)}
    return c, poses, meta


def warm_start_model(p: int):
    """The packaged DAE for `p` features (itself made in simulation, of the packaged 0.5 m rod seen by the
    packaged camera), the starting weights of a from-sim model; None when none is packaged for p."""
    from rodservo.models import load_feature_map, packaged_model_path

    path = packaged_model_path("dae", p)
    if not path.is_file():
        return None
    fm = load_feature_map(path)
    return fm if fm.n_points == 50 else None


def train_on(c: np.ndarray, settings, meta: dict, init=None, progress=None):
    """Train the DAE on simulated centerlines: from `init`'s weights (`fine_tune_dae`, recorded as
    ``warm_start``) when given, else from scratch (`train_dae`)."""
    from rodservo.learning.train import fine_tune_dae, train_dae

    if init is None:
        return train_dae(c, settings, meta, progress)
    if init.n_points != c.shape[1] or init.p != settings.p:
        raise InputError(f"from-sim: the starting model has N = {init.n_points}, p = {init.p}; the data N = "
                         f"{c.shape[1]} and p = {settings.p} are asked for")
    return fine_tune_dae(init, c, settings, meta, progress, record="warm_start")


def train_from_sim(cfg, rod_length_px: float, settings, *, samples: int = DEFAULT_SAMPLES, seed: int = 0,
                   rand: Randomisation | None = None, progress=None, init="packaged", placement=None):
    """Simulate and train (`training_set`, then `train_on`; `init` 'packaged': from the packaged DAE's
    weights where there is one, None: from scratch, or a `DAEFeatures`): the `TrainResult`."""
    c, _, meta = training_set(cfg, rod_length_px, samples=samples, seed=seed, rand=rand, placement=placement)
    if isinstance(init, str):
        init = warm_start_model(settings.p)
    return train_on(c, settings, meta, init, progress)


def measure_rod(cfg, frames: int = 5, timeout: float = 5.0, camera=None) -> tuple[float, float, np.ndarray]:
    """(length, width) [px] of the rod in the config's camera's first valid frames (median over
    `frames`), through the image pipeline, and their mean centerline; the arms stay where they are
    (at their start poses: `placement_from_frame`)."""
    from rodservo.clock import RealClock
    from rodservo.controller.perception.image_pipeline import ImagePipeline
    from rodservo.drivers.camera import open_camera
    from rodservo.errors import DriverError

    camera = camera if camera is not None else open_camera(cfg, RealClock())
    pipe = ImagePipeline(cfg.perception, cfg.camera.width, cfg.camera.height)
    lengths: list[float] = []
    widths: list[float] = []
    shapes: list[np.ndarray] = []
    last: int | None = None
    camera.connect()
    try:
        deadline = time.monotonic() + timeout
        while len(lengths) < frames and time.monotonic() < deadline:
            f = camera.read_latest()
            if f is None or f.image is None or f.index == last:
                time.sleep(0.005)
                continue
            last = f.index
            res = pipe.extract(f.image, timestamp=f.timestamp)
            if res.valid:
                lengths.append(float(res.length_px))
                widths.append(2.0 * float(res.half_width_px))
                shapes.append(np.asarray(res.points, float))
    finally:
        camera.disconnect()
    if not lengths:
        raise DriverError(f"train --from-sim: no valid centerline from camera '{cfg.camera.driver}' within "
                          f"{timeout:g} s to measure the rod; give --rod-length-px (rodservo snapshot --tune "
                          f"measures it)", "camera")
    return float(np.median(lengths)), float(np.median(widths)), np.mean(shapes, axis=0)

