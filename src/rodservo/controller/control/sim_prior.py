"""A J₀ confirmed or refused by the servo's own first steps (pure numpy, no I/O).

A J₀ that did not come from the arms' own data (the simulator's J_sim through an estimated camera map:
`rodservo.learning.sim_prior`) is tried where it matters, on the servo: the MPC (eq. 15-19) commands its
first steps with it, as it would for good, and `StepsCheck` compares what J₀ predicted those steps would
do to the features with what they did (paper eq. 8): over the steps' accumulated motion ũ
(saturation-scaled, measured at the frames' capture times) the predicted change ŷ = J₀ ũ against the
measured y = s − s₀.

The verdict is about the servo, not a band on a number: J₀ is confirmed where its prediction error is
smaller than both the predicted and the measured change,

    ‖y − ŷ‖ < min(‖ŷ‖, ‖y‖)        (ε = ‖y − ŷ‖ / min(‖ŷ‖, ‖y‖) < 1),

the two things a servo needs of its model:

* ‖y − ŷ‖ < ‖y‖: J₀ predicts the arms' effect better than predicting no change at all would (ŷ = 0
  errs by ‖y‖); equivalently y·ŷ > ‖ŷ‖²/2, the steps made more than half the progress J₀ planned along
  its plan. A wrong J₀ (a camera map turned or mirrored) plans large changes the arms do not make:
  measured gains ‖y‖/‖ŷ‖ of 0.3-0.75 at cos ≤ 0.5, ε 1.7-2.6;
* ‖y − ŷ‖ < ‖ŷ‖: every MPC step lowers the feature error. The step aims at the error (ŷ = κ e, κ > 0
  small: the MPC's model), so the measured error after it, ‖e − y‖ ≤ ‖e − ŷ‖ + ‖y − ŷ‖ = (1 − κ (1 − ‖y −
  ŷ‖/‖ŷ‖)) ‖e‖, falls while the prediction error is below the prediction; equivalently y·ŷ > ‖y‖²/2, the
  steps did less than twice what was planned (no overshoot).

Together: along its plan J₀ is within a factor 2 of the arms' gain (at the right direction), or within
60° of their direction (at the right gain), the margins of a gradient step; the Broyden updates (eq.
9-13) then correct it along the motion. Measured through rendered webcam frames (README, *J₀ from the
simulator*): the simulator's J₀ through the fitted camera 0.28-0.44, through a map turned 90° or
mirrored 1.1-2.6. Where ε ≥ 1 J₀ is refused, the servo stops and explores. The measurement's own
noise (the features' frame-to-frame noise n, from the steps' frames) is counted against J₀: it is
confirmed only where ‖y − ŷ‖ + n < min(‖ŷ‖, ‖y‖), and only where the steps moved the features clearly
more than that noise (‖ŷ‖ > `MIN_SNR` n); else refused.

The steps are bounded as one exploration motion is: the check decides once the motion on some axis
reaches `step_s` saturation-seconds (`estimator.exploration.step_s`, what one exploration motion
makes), or half of that where J₀ is refused beyond the noise already (‖y − ŷ‖ − n ≥ min(‖ŷ‖, ‖y‖):
``decisive``; a confirmation always waits for the whole motion); while it is undecided the servo keeps
every axis within ± `step_s` of where the steps began (`box`): a wrong J₀ moves the arms no farther than
the exploration it replaces would, and every command still passes the central limits. Where the steps
end before that (the target is that close; `max_s` of steps), the verdict is taken on what was measured,
refused if the features moved too little to tell.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

MIN_SNR = 5.0  # the predicted change must exceed 5× the measurement noise for a confirmation
TOO_LITTLE = "the steps moved the features too little to tell"  # a refusal for want of evidence, not against J₀


def prediction_error(predicted: np.ndarray, measured: np.ndarray) -> np.ndarray:
    """ε = ‖y − ŷ‖ / min(‖ŷ‖, ‖y‖) per row of (K, p) predicted and measured changes (module docstring)."""
    P = np.atleast_2d(np.asarray(predicted, dtype=float))
    Y = np.atleast_2d(np.asarray(measured, dtype=float))
    small = np.minimum(np.linalg.norm(P, axis=1), np.linalg.norm(Y, axis=1))
    return np.linalg.norm(Y - P, axis=1) / np.maximum(small, 1e-12)


@dataclass(frozen=True)
class StepsVerdict:
    """The verdict on a J₀ from the servo's first steps (module docstring)."""

    accepted: bool
    source: str  # what J₀ was: 'sim' (the first frame's camera) or 'sim_motions' (refitted on the motions)
    error: float  # ε = ‖y − ŷ‖ / min(‖ŷ‖, ‖y‖)
    cos: float  # ∠(ŷ, y)
    gain: float  # ‖y‖ / ‖ŷ‖
    progress: float  # measured fall of ‖e‖ over the predicted fall
    motion_s: float  # the steps' largest axis motion [saturation-seconds]
    cycles: int
    noise: float  # the measurement's noise on ‖y‖ (features)
    predicted: float  # ‖ŷ‖
    reason: str = ""
    decisive: bool = False  # refused beyond the noise (‖y − ŷ‖ − n ≥ min(‖ŷ‖, ‖y‖)): no more steps could change it

    @property
    def inconclusive(self) -> bool:
        """Refused for want of evidence (the steps moved the features too little against their noise), not
        because J₀ mispredicted them."""
        return not self.accepted and self.reason.startswith(TOO_LITTLE)

    def line(self) -> str:
        """One line for logs and the run's summary."""
        head = "confirmed" if self.accepted else f"refused ({self.reason})"
        return (f"{head} by the servo's first steps ({self.motion_s:.2f} s of motion, {self.cycles} cycles): "
                f"prediction error {self.error:.2f} of the smaller of the predicted and measured changes (< 1: "
                f"better than no model, and every step lowers the error), cos {self.cos:.2f}, gain {self.gain:.2f}, "
                f"the feature error fell {self.progress:.2f}× as much as predicted")

    def as_dict(self) -> dict:
        return {"accepted": self.accepted, "source": self.source, "error": self.error, "cos": self.cos,
                "gain": self.gain, "progress": self.progress, "motion_s": self.motion_s, "cycles": self.cycles,
                "noise": self.noise, "predicted": self.predicted, "reason": self.reason}


@dataclass
class StepsCheck:
    """Watch the servo's first steps with `J0` from the scaled pose `r0` and features `s0` toward the target
    features `s_star` (module docstring); `observe` each valid observation until it returns the verdict."""

    J0: np.ndarray
    r0: np.ndarray  # saturation-scaled pose where the steps begin (at the frame's capture time)
    s0: np.ndarray
    s_star: np.ndarray
    step_s: float
    source: str = "sim"
    max_s: float = 1.5  # of steps (simulated or real seconds, the loop's clock) before a verdict is forced
    dt: float = 1.0 / 30.0
    track: list = field(default_factory=list)

    def __post_init__(self):
        self.J0 = np.asarray(self.J0, dtype=float)
        self.r0 = np.asarray(self.r0, dtype=float).copy()
        self.s0 = np.asarray(self.s0, dtype=float).copy()
        self.s_star = np.asarray(self.s_star, dtype=float)
        self.track = [(self.r0.copy(), self.s0.copy())]

    def box(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) scaled poses the steps stay within while undecided."""
        return self.r0 - self.step_s, self.r0 + self.step_s

    def limit_command(self, v_scaled: np.ndarray, r_scaled: np.ndarray) -> np.ndarray:
        """The per-cycle scaled increment `v_scaled` from `r_scaled`, cut per axis so the pose stays in `box`."""
        lo, hi = self.box()
        return np.clip(r_scaled + v_scaled, lo, hi) - r_scaled

    def observe(self, r_scaled: np.ndarray, s: np.ndarray, done: bool = False) -> StepsVerdict | None:
        """Add a valid observation (scaled pose at the frame's capture time, features); the verdict once the
        motion reached `step_s` on some axis, after `max_s`, or when `done` (the servo converged)."""
        self.track.append((np.asarray(r_scaled, dtype=float).copy(), np.asarray(s, dtype=float).copy()))
        motion = float(np.max(np.abs(self.track[-1][0] - self.r0)))
        if not done and motion < self.step_s - 1e-9 and (len(self.track) - 1) * self.dt < self.max_s:
            if motion >= 0.5 * self.step_s:  # half way: refused already where even the noise cannot excuse it
                early = self.verdict()
                if not early.accepted and early.decisive:
                    return early
            return None
        return self.verdict()

    def verdict(self) -> StepsVerdict:
        R = np.array([t[0] for t in self.track])
        S = np.array([t[1] for t in self.track])
        k = min(2, len(R) - 1)  # the steps' end: the last two frames, averaged (halves the frame noise)
        u = np.mean(R[len(R) - k:], axis=0) - self.r0 if k else np.zeros_like(self.r0)
        y = np.mean(S[len(S) - k:], axis=0) - self.s0 if k else np.zeros_like(self.s0)
        y_hat = self.J0 @ u
        noise = self._noise(R, S) * np.sqrt(1.0 + 1.0 / max(k, 1))
        tiny = 1e-12
        n_pred, n_meas = float(np.linalg.norm(y_hat)), float(np.linalg.norm(y))
        miss = float(np.linalg.norm(y - y_hat))
        eps = miss / max(min(n_pred, n_meas), tiny)
        cos = float(y_hat @ y / max(n_pred * n_meas, tiny))
        e0 = self.s_star - self.s0
        fall_pred = float(np.linalg.norm(e0) - np.linalg.norm(e0 - y_hat))
        fall_meas = float(np.linalg.norm(e0) - np.linalg.norm(e0 - y))
        progress = fall_meas / fall_pred if abs(fall_pred) > tiny else float("nan")
        motion = float(np.max(np.abs(u))) if u.size else 0.0
        decisive = False
        if not np.all(np.isfinite(self.J0)):
            accepted, reason, decisive = False, "J0 is not finite", True
        elif n_pred <= MIN_SNR * noise or n_pred <= tiny:
            accepted, reason = False, (f"{TOO_LITTLE}: predicted change "
                                       f"{n_pred:.3g} against noise {noise:.3g}")
        elif miss + noise < min(n_pred, n_meas):
            accepted, reason = True, ""
        else:
            decisive = miss - noise >= min(n_pred, n_meas)  # beyond doubt: more steps could not change it
            why = (f"J0 predicts the steps worse than no change would (they made {n_meas / max(n_pred, tiny):.2f} of "
                   f"the predicted change, at cos {cos:.2f})" if n_meas <= n_pred else
                   f"its prediction error exceeds its prediction (gain {n_meas / max(n_pred, tiny):.2f}, cos "
                   f"{cos:.2f}): a step can raise the feature error")
            accepted = False
            reason = f"prediction error {eps:.2f} ≥ 1 {'beyond' if decisive else 'with'} the noise: {why}"
        return StepsVerdict(accepted, self.source, eps, cos, n_meas / max(n_pred, tiny), progress, motion,
                            len(self.track) - 1, float(noise), n_pred, reason, decisive)

    @staticmethod
    def _noise(R: np.ndarray, S: np.ndarray) -> float:
        """The features' frame noise, as a norm over p: from their second differences frame to frame (a smooth
        motion's are near zero, a frame's noise σ gives √6 σ), the median over the steps (robust to the few
        frames where the arms accelerate); 0 with fewer than 3 frames."""
        if len(S) < 3:
            return 0.0
        d2 = np.linalg.norm(S[2:] - 2.0 * S[1:-1] + S[:-2], axis=1)
        return float(np.median(d2) / np.sqrt(6.0))
