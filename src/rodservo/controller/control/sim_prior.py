"""The simulator's Jacobian prior, confirmed by exploration motions (pure numpy, no I/O).

A model made in simulation (`rodservo train --from-sim`) has no arm data, so no Jacobian prior from
data. The simulator gives one, J_sim = ∂f(c̄(r̃))/∂r̃ through the feature model
(`rodservo.sim.shapes_from_sim.sim_jacobian`), but only through a pose → pixel map that is
calibration, and so only estimated (from the first frame). This module decides whether the
arms agree with it: each exploration motion u_k (saturation-scaled, mostly along one axis: one
column of J) and the feature change y_k it made are compared with J_sim's prediction ŷ_k = J_sim u_k
(paper eq. 8):

* cos_k = ŷ_k·y_k / (‖ŷ_k‖ ‖y_k‖), the column's direction in feature space;
* ρ_k = ‖y_k‖ / ‖ŷ_k‖, its gain;
* e_k = ‖y_k − ŷ_k‖ / ‖y_k‖, the relative prediction error (reported).

J_sim is used where every motion has cos_k ≥ `min_cos` and ρ_k within [1/`max_ratio`, `max_ratio`].
The thresholds (0.85 and 1.5), measured on the rig of ``bench/rig_differs.yaml`` (webcam frames, a
camera the map was not told; docs/features.md, *No collection*): through the fitted map the worst of the six
motions has cos 0.96 with 0.3 s motions and 0.90 with 0.2 s ones (the default: the feature noise
grows as the motion shrinks, 1 − cos about ∝ 1/amplitude²), gains 0.76-1.27; through a map turned
90° the worst motion has cos −0.42 and gains 0.21-0.35 (20 runs, 0.2 s motions), mirrored −0.61 and
0.18-0.34 (2 runs). 0.85 and 1.5 sit between,
with a margin on both sides (a thin one on the right map's side: the first-day dry run of a 0.45 m rod
had cos min 0.86; a refusal there costs the six −e_i motions, not safety); the confirmed motions'
prediction errors e_k were 0.25-0.35 (median) and ≤ 0.74 — a first estimate the Broyden updates
(eq. 9-13) correct within the first updates, as they do the explored J₀'s own 0.12-0.24 error.
Otherwise the exploration goes on and J₀ is its least-squares fit, the paper's procedure.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_MIN_COS = 0.85
DEFAULT_MAX_RATIO = 1.5


@dataclass(frozen=True)
class SimPriorCheck:
    """The verdict on J_sim against the measured motions (module docstring)."""

    accepted: bool
    cos: np.ndarray  # per motion
    ratio: np.ndarray  # ‖y‖ / ‖J_sim u‖ per motion
    error: np.ndarray  # ‖y − J_sim u‖ / ‖y‖ per motion
    reason: str = ""

    def line(self) -> str:
        """One line for logs and the run's summary."""
        head = "confirmed" if self.accepted else f"refused ({self.reason})"
        return (f"{head}: {len(self.cos)} motions, cos min {np.min(self.cos):.2f} (median {np.median(self.cos):.2f}), "
                f"gain {np.min(self.ratio):.2f}-{np.max(self.ratio):.2f}, prediction error median "
                f"{np.median(self.error):.2f} (max {np.max(self.error):.2f})")


def check_sim_jacobian(J_sim: np.ndarray, U: np.ndarray, Y: np.ndarray, *, min_cos: float = DEFAULT_MIN_COS,
                       max_ratio: float = DEFAULT_MAX_RATIO) -> SimPriorCheck:
    """Compare J_sim (p × q) with the measured motions U (K × q, scaled) and feature changes Y (K × p)."""
    J = np.asarray(J_sim, dtype=float)
    U = np.atleast_2d(np.asarray(U, dtype=float))
    Y = np.atleast_2d(np.asarray(Y, dtype=float))
    if U.shape[0] != Y.shape[0] or U.shape[0] == 0 or J.shape != (Y.shape[1], U.shape[1]):
        raise ValueError(f"check_sim_jacobian: J {J.shape}, U {U.shape}, Y {Y.shape} do not fit")
    P = U @ J.T
    tiny = 1e-12
    ny, npred = np.linalg.norm(Y, axis=1), np.linalg.norm(P, axis=1)
    cos = np.sum(P * Y, axis=1) / np.maximum(ny * npred, tiny)
    ratio = ny / np.maximum(npred, tiny)
    error = np.linalg.norm(Y - P, axis=1) / np.maximum(ny, tiny)
    if not np.all(np.isfinite(J)):
        return SimPriorCheck(False, cos, ratio, error, "J_sim is not finite")
    bad_cos = np.flatnonzero(~(cos >= min_cos))
    bad_gain = np.flatnonzero(~((ratio >= 1.0 / max_ratio) & (ratio <= max_ratio)))
    reasons = []
    if bad_cos.size:
        reasons.append(f"{bad_cos.size} of {len(cos)} motions point elsewhere: cos {np.min(cos):.2f} < {min_cos:g}")
    if bad_gain.size:
        reasons.append(f"{bad_gain.size} of {len(cos)} motions' gain outside 1/{max_ratio:g}..{max_ratio:g}")
    return SimPriorCheck(not reasons, cos, ratio, error, "; ".join(reasons))
