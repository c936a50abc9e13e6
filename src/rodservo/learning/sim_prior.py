"""The servo's simulator prior for a model made in simulation (`rodservo.sim.shapes_from_sim.sim_jacobian`
wrapped for `rodservo.controller.control.servo.ShapeServo`'s ``sim_prior``; the check that confirms or
refuses it: `rodservo.controller.control.sim_prior`). Apart from `learning.from_sim` (which measures the
camera's frames) so the session can import it without a cycle."""
from __future__ import annotations

import numpy as np

from rodservo.errors import InputError

SOURCE = "simulation"  # a model's meta ``source`` when made by `rodservo train --from-sim`


def sim_prior_for(cfg, features, map_error: str = "none"):
    """For a model made in simulation (``source: simulation``) and ``estimator.initial: prior``: the
    servo's `sim_prior`, a callable (r, c̄, frames=()) → (J_sim, the fitted camera in one line)
    (`rodservo.sim.shapes_from_sim.sim_jacobian` for the rod length the model was made for, through the
    camera fitted to that centerline and to the (pose, centerline) `frames`), which the servo uses only
    where its first steps confirm it (`rodservo.controller.control.sim_prior`). None for any other model."""
    from rodservo.sim.shapes_from_sim import MAP_ERRORS, sim_jacobian

    if map_error not in MAP_ERRORS:
        raise InputError(f"sim prior map: {map_error!r} is not allowed; expected one of {', '.join(MAP_ERRORS)}")
    meta = getattr(features, "meta", None) or {}
    if meta.get("source") != SOURCE or cfg.estimator.initial != "prior":
        return None
    length = (meta.get("from_sim") or {}).get("rod_length_m", cfg.rod.length)
    sat = np.concatenate([a.saturation for a in cfg.robot.arms]).astype(float)

    def prior(r, c, frames=()):
        J, info = sim_jacobian(cfg, r, c, features.encode_batch, sat, rod_length_m=length, map_error=map_error,
                               frames=frames)
        return J, info["view_line"]

    return prior
