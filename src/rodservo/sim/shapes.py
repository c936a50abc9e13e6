"""Simulated rod shapes from a random-waypoint walk of the grippers: the fast path of
`rodservo collect` (paper Section IV-A, V-B) and the shapes PCA features are fitted on at
start-up when no model is packaged (`rodservo.session.load_features`).

The walk (see `rodservo.learning.collect` for the whole story): waypoints drawn uniformly inside
every arm's workspace box and accepted only when the safety limits accept them
(`CommandLimiter.pose_violation`), reached in straight small steps of at most `step_s` seconds
of saturation speed per axis; after each step the rod is solved (`SimWorld`) and the centerline
taken from the simulator's truth or from the rendered image through the image pipeline. Chunk i
is a walk of its own seeded by (seed, i). Pure computation: no files, no processes.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from rodservo.errors import InputError, RodUnreachable
from rodservo.sim.rod import RodSolveError as _RodSolveError

if TYPE_CHECKING:  # pragma: no cover
    from rodservo.config.schema import Config


def _camera(cfg: Config):
    from rodservo.sim.camera import PinholeCamera

    return PinholeCamera(cfg.camera.sim, cfg.camera.width, cfg.camera.height)


def _limits(cfg: Config):
    from rodservo.controller.control.limits import CommandLimiter

    return CommandLimiter(cfg)


class PoseSampler:
    """Random safe poses and safe straight-line steps (see module docstring)."""

    def __init__(self, cfg: Config, rng: np.random.Generator, margin: float = 0.0):
        arms = cfg.robot.arms
        self.lo = np.concatenate([a.workspace_min for a in arms]).astype(float)
        self.hi = np.concatenate([a.workspace_max for a in arms]).astype(float)
        pad = margin * (self.hi - self.lo)
        self.lo, self.hi = self.lo + pad, self.hi - pad
        self.start = np.concatenate([a.start_pose for a in arms]).astype(float)
        self.limiter = _limits(cfg)
        self.rng = rng

    def safe(self, r: np.ndarray) -> bool:
        return not self.limiter.pose_violation(r)

    def waypoint(self, tries: int = 1000) -> np.ndarray:
        for _ in range(tries):
            r = self.rng.uniform(self.lo, self.hi)
            if self.safe(r):
                return r
        raise InputError("collect: no pose inside the workspace boxes satisfies robot.gripper_distance "
                         "(check the arms' workspace_min/max and robot.gripper_distance)")


def step_sizes(cfg: Config, step_s: float) -> np.ndarray:
    """Largest step per axis: `step_s` seconds at each axis's saturation speed."""
    return np.concatenate([a.saturation for a in cfg.robot.arms]).astype(float) * float(step_s)


def _inside(c: np.ndarray, cfg: Config, margin: float = 2.0) -> bool:
    """Every point inside the image (a real camera sees nothing else)."""
    return bool(np.all(c >= margin) and np.all(c[:, 0] <= cfg.camera.width - 1 - margin)
                and np.all(c[:, 1] <= cfg.camera.height - 1 - margin))


class _Extractor:
    """Centerline from a rendered image through the project's image pipeline."""

    def __init__(self, cfg: Config):
        from rodservo.controller.perception.image_pipeline import ImagePipeline

        self.impl = ImagePipeline(cfg.perception, cfg.camera.width, cfg.camera.height)

    def __call__(self, image):
        res = self.impl.extract(image)
        return (np.asarray(res.points) if res.valid else None), (res.reason or "invalid centerline")

    def reset(self):
        self.impl.reset()


@dataclass
class ChunkResult:
    index: int
    centerlines: np.ndarray
    poses: np.ndarray
    t: np.ndarray
    skipped: int = 0
    reasons: dict = field(default_factory=dict)
    seconds: float = 0.0
    stopped: str = ""  # the robot path: why the chunk ended before its last sample ('' = it is whole)


def sim_chunk(cfg: Config, index: int, n_samples: int, *, seed: int, source: str = "truth",
              step_s: float = 0.3, progress=None, max_skip_fraction: float = 0.5) -> ChunkResult:
    """One chunk of `n_samples` valid samples from its own random walk (see module docstring).
    `progress(k)` is called with the number of new samples now and then."""
    from rodservo.sim.camera import render_scene, true_centerline_px
    from rodservo.sim.world import SimWorld

    t0 = time.perf_counter()
    rng = np.random.default_rng([int(seed), int(index)])
    world = SimWorld(cfg)
    world.reset()
    camera = _camera(cfg)
    sampler = PoseSampler(cfg, rng)
    dmax = step_sizes(cfg, step_s)
    extractor = _Extractor(cfg) if source == "image" else None
    n = cfg.perception.n_points

    cs = np.empty((n_samples, n, 2), np.float32)
    ps = np.empty((n_samples, len(dmax)))
    ts = np.empty(n_samples)
    k = skipped = 0
    reasons: dict[str, int] = {}
    t_sim = 0.0
    r = sampler.start.copy()
    if not sampler.safe(r):
        raise InputError(f"collect: the start poses are outside the safety limits "
                         f"({sampler.limiter.pose_violation(r)})")
    reported = 0
    while k < n_samples:
        goal = sampler.waypoint()
        steps = int(np.ceil(np.max(np.abs(goal - r) / dmax)))
        origin = r.copy()
        for j in range(1, steps + 1):
            nxt = origin + (goal - origin) * (j / steps)
            if not sampler.safe(nxt):
                break  # this leg leaves the limits (distance is not convex): new waypoint
            r = nxt
            t_sim += step_s
            try:
                points = world.rod_points(r)
            except (RodUnreachable, _RodSolveError) as exc:
                why = "unreachable" if isinstance(exc, RodUnreachable) else "solver did not converge"
                skipped += 1
                reasons[why] = reasons.get(why, 0) + 1
                world.reset()
                continue
            if extractor is None:
                c = true_centerline_px(camera, points, n)
                ok = bool(np.all(np.isfinite(c)))
                why = "not finite"
                if ok and not _inside(c, cfg):
                    ok, why = False, "outside the image"
            else:
                image = render_scene(camera, cfg.camera.sim, points, world.marker_grippers(r), rng=rng)
                c, why = extractor(image)
                ok = c is not None and c.shape == (n, 2) and bool(np.all(np.isfinite(c)))
            if not ok:
                skipped += 1
                reasons[why] = reasons.get(why, 0) + 1
                if skipped > max(100, max_skip_fraction * n_samples):
                    raise InputError(f"collect: chunk {index}: {skipped} invalid centerlines "
                                     f"(most common: {max(reasons, key=lambda k: reasons[k])!r})")
                continue
            cs[k], ps[k], ts[k] = c, r, t_sim
            k += 1
            if progress is not None and k - reported >= 50:
                progress(k - reported)
                reported = k
            if k >= n_samples:
                break
    if progress is not None and k > reported:
        progress(k - reported)
    return ChunkResult(index, cs, ps, ts, skipped, reasons, time.perf_counter() - t0)


def collect_arrays(cfg: Config, n_samples: int, *, seed: int = 0, source: str = "truth", step_s: float = 0.3,
                   chunk_size: int = 2000) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """In-memory collection (no files): (centerlines (M, N, 2), poses (M, q), t (M,))."""
    out = []
    for i in range(int(np.ceil(n_samples / chunk_size))):
        m = min(chunk_size, n_samples - i * chunk_size)
        out.append(sim_chunk(cfg, i, m, seed=seed, source=source, step_s=step_s))
    return (np.concatenate([o.centerlines for o in out]).astype(np.float64),
            np.concatenate([o.poses for o in out]), np.concatenate([o.t for o in out]))
