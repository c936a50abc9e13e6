"""Online estimators of the deformation Jacobian J (p × q), paper eq. (8)-(13).

The model is s_k ≈ s_{k−1} + J_k u_k (eq. 8) with y_k = s_k − s_{k−1} and u_k = r_k − r_{k−1}
(eq. 9). Every update below satisfies the secant condition J_k u_k = y_k exactly.

The paper prints (11)-(13) for a square J; for p ≠ q they are undefined (their numerators
are p × p, their denominators matrices). We use the dimensionally consistent forms of
`shared/docs/paper_notes.md`, which keep the quasi-Newton structure on the p × p side and
right-multiply by J. With r = y − J u and scalar denominators:

* R1   (eq. 10, Broyden):  J + r uᵀ / (uᵀu)
* SR1  (eq. 11):           J + r rᵀ J / (rᵀ J u)
* DFP  (eq. 12):           J + (r yᵀ J + y rᵀ J)/(yᵀ J u) − (rᵀ J u) y yᵀ J / (yᵀ J u)²
* BFGS (eq. 13):           J − (J u)(J u)ᵀ J / ‖J u‖² + y yᵀ J / (yᵀ J u)

SR1, DFP and BFGS only change J inside the column space of J and y, so a J_0 of full rank
(from `initial_jacobian`, the least-squares fit of small exploratory motions) matters.

Guards: an update is skipped when u is too small to carry information, when its
denominator is near zero relative to the norms involved, when the result is not finite,
or when it would make J's condition number exceed a bound. DFP and BFGS divide by yᵀJu (the
analogue of the quasi-Newton curvature condition sᵀy > 0): they are also skipped when the
measured change y and the predicted one Ju disagree, cos∠(y, Ju) < `min_agreement` — near the
target a step's y is mostly camera noise, and one such update can turn J the wrong way.
SR1 additionally falls back to R1 (same secant condition, the smallest change) when its step
would amplify R1's by more than 1/`sr1_min_cos` (|cos∠(Jᵀr, u)| < `sr1_min_cos`, default 0.3; see
`sr1_update`). Once J is good, r is mostly camera noise and nearly orthogonal to J u, and plain
SR1 then makes arbitrarily large changes: from rendered images it reached 12 of 20 targets
(`rodservo bench control --seed 17 --targets 20 --set perception.source=image --estimators sr1`,
three misses ending in a divergence fault at T3 31-55 px), with the fallback 20/20 (median time
÷ saturation bound 1.02, max final T3 0.66 px); from the simulator's truth (seed 1) 13/20 → 20/20.
Measured at 0.1, 0.2, 0.3 and 0.5: every value reached 20/20 (image seeds 17 and 2) and 50/50
(truth seed 3); 0.3 gave the best times (0.1 from images: median 1.10-1.28 × the bound). About half of
SR1's updates stay SR1 at 0.3. `UpdateResult.form` says which form was applied.
Each `update` returns an `UpdateResult` saying what happened.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ESTIMATORS = ("r1", "sr1", "dfp", "bfgs")
SR1_FALLBACK = "r1 fallback"  # the reason of an SR1 step made as R1 (applied: the secant condition holds)
DEFAULT_SR1_MIN_COS = 0.3  # SR1 falls back to R1 below this |cos∠(Jᵀr, u)| (measured: see sr1_update)


@dataclass(frozen=True)
class UpdateResult:
    applied: bool
    reason: str = ""  # why skipped: 'small step', 'degenerate denominator', 'disagreeing step', 'non-finite',
    # 'ill-conditioned'
    form: str = ""  # the update applied: the estimator's kind, or 'r1' for an SR1 step that fell back to R1


def r1_update(J, u, y, eps=1e-9):
    """Broyden's rank-one update (eq. 10). Returns (J_new or None, reason)."""
    uu = float(u @ u)
    if uu <= eps:
        return None, "degenerate denominator"
    r = y - J @ u
    return J + np.outer(r, u) / uu, ""


def sr1_update(J, u, y, eps=1e-9, min_cos=0.0):
    """Symmetric-rank-one form (eq. 11, consistent reading): J + r rᵀJ / (rᵀJu).

    Its change has norm ‖r‖‖Jᵀr‖/|rᵀJu| = (R1's minimal change ‖r‖/‖u‖) / |cos∠(Jᵀr, u)|: when
    the residual r, pulled back by Jᵀ, is nearly orthogonal to the motion u, SR1 makes an
    arbitrarily large change to explain a small misprediction. That is the usual case once J is
    good (r is then mostly camera noise). Below `min_cos` (and on a vanishing denominator) the
    step falls back to R1 (eq. 10), which satisfies the same secant condition with the smallest
    change; the reason returned is then 'r1 fallback'. `min_cos` = 0 is the plain SR1 update
    (a vanishing denominator is then refused, 'degenerate denominator').
    """
    r = y - J @ u
    if np.linalg.norm(r) <= eps * np.linalg.norm(y):
        return J.copy(), ""  # the model already predicts y: nothing to change
    Jtr = J.T @ r
    den = float(Jtr @ u)  # rᵀ J u
    scale = float(np.linalg.norm(Jtr) * np.linalg.norm(u))
    degenerate = abs(den) <= eps * (np.linalg.norm(r) * np.linalg.norm(J @ u) + 1e-300) or abs(den) < 1e-300
    if min_cos > 0 and (degenerate or abs(den) < min_cos * scale):
        Jn, reason = r1_update(J, u, y, eps)
        return Jn, (reason or SR1_FALLBACK)
    if degenerate:
        return None, "degenerate denominator"
    return J + np.outer(r, Jtr) / den, ""


def _disagrees(y, Ju, den, min_agreement):
    """DFP/BFGS guard: cos∠(y, Ju) = den / (‖y‖‖Ju‖) below `min_agreement` (0 = off)."""
    return min_agreement > 0 and den < min_agreement * np.linalg.norm(y) * np.linalg.norm(Ju)


def dfp_update(J, u, y, eps=1e-9, min_agreement=0.0):
    """DFP form (eq. 12, consistent reading)."""
    r = y - J @ u
    Ju = J @ u
    den = float(y @ Ju)
    if _disagrees(y, Ju, den, min_agreement):
        return None, "disagreeing step"
    if abs(den) <= eps * (np.linalg.norm(y) * np.linalg.norm(Ju) + 1e-300) or abs(den) < 1e-300:
        return None, "degenerate denominator"
    yJ = y @ J
    rJ = r @ J
    rJu = float(r @ Ju)
    Jn = J + (np.outer(r, yJ) + np.outer(y, rJ)) / den - rJu * np.outer(y, yJ) / den**2
    return Jn, ""


def bfgs_update(J, u, y, eps=1e-9, min_agreement=0.0):
    """BFGS form (eq. 13, consistent reading): J − (Ju)(Ju)ᵀJ/‖Ju‖² + y yᵀJ/(yᵀJu)."""
    Ju = J @ u
    nJu = float(Ju @ Ju)
    den = float(y @ Ju)
    if _disagrees(y, Ju, den, min_agreement):
        return None, "disagreeing step"
    if nJu <= 1e-300 or abs(den) <= eps * (np.linalg.norm(y) * np.sqrt(nJu) + 1e-300):
        return None, "degenerate denominator"
    Jn = J - np.outer(Ju, Ju @ J) / nJu + np.outer(y, y @ J) / den
    return Jn, ""


_UPDATES = {"r1": r1_update, "sr1": sr1_update, "dfp": dfp_update, "bfgs": bfgs_update}
_AGREEMENT_GUARDED = ("dfp", "bfgs")  # the updates that take `min_agreement`


def initial_jacobian(U: np.ndarray, Y: np.ndarray, ridge: float = 1e-9) -> np.ndarray:
    """J_0 as the least-squares fit of exploratory pairs: min_J Σ ‖J u_i − y_i‖².

    U is (m, q) motions, Y is (m, p) feature changes, m ≥ q non-collinear motions.
    """
    U = np.asarray(U, dtype=float)
    Y = np.asarray(Y, dtype=float)
    if U.ndim != 2 or Y.ndim != 2 or len(U) != len(Y):
        raise ValueError("initial_jacobian: U (m, q) and Y (m, p) with the same m are needed")
    q = U.shape[1]
    if len(U) < q or np.linalg.matrix_rank(U) < q:
        raise ValueError(f"initial_jacobian: {len(U)} motions of rank {np.linalg.matrix_rank(U)}; "
                         f"at least {q} non-collinear motions are needed")
    G = U.T @ U + ridge * np.eye(q)
    return np.linalg.solve(G, U.T @ Y).T


class JacobianEstimator:
    """Holds J and applies one of the four updates with the guards above.

    `update(u, y)` expects u and y accumulated over enough motion: the caller (the loop)
    accumulates per-cycle changes until ‖u‖ ≥ min_step, which keeps camera noise from
    dominating y on tiny steps.
    """

    def __init__(self, kind: str, J0: np.ndarray, *, min_step: float = 0.0, eps: float = 1e-9,
                 max_condition: float = 1e6, min_agreement: float = 0.0,
                 sr1_min_cos: float = DEFAULT_SR1_MIN_COS):
        if kind not in _UPDATES:
            raise ValueError(f"unknown estimator {kind!r}; allowed: {', '.join(ESTIMATORS)}")
        self.kind = kind
        self.J = np.array(J0, dtype=float)
        self.min_step = float(min_step)
        self.eps = float(eps)
        self.max_condition = float(max_condition)
        self.min_agreement = float(min_agreement)
        self.sr1_min_cos = float(sr1_min_cos)
        self.updates = 0
        self.fallbacks = 0  # SR1 steps made as R1 (counted in `updates` too)
        self.skipped: dict[str, int] = {}

    @classmethod
    def from_config(cls, kind: str, J0: np.ndarray, ec) -> JacobianEstimator:
        """An estimator with the guards of an `EstimatorConfig` (`cfg.estimator`)."""
        return cls(kind, J0, min_step=ec.min_step, eps=ec.eps, max_condition=ec.max_condition,
                   min_agreement=ec.min_agreement, sr1_min_cos=ec.sr1_min_cos)

    @property
    def condition(self) -> float:
        s = np.linalg.svd(self.J, compute_uv=False)
        return float(s[0] / s[-1]) if s[-1] > 0 else float("inf")

    def update(self, u: np.ndarray, y: np.ndarray) -> UpdateResult:
        u = np.asarray(u, dtype=float)
        y = np.asarray(y, dtype=float)
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
            return self._skip("non-finite")
        if np.linalg.norm(u) < self.min_step:
            return self._skip("small step")
        if self.kind in _AGREEMENT_GUARDED:
            guard = {"min_agreement": self.min_agreement}
        elif self.kind == "sr1":
            guard = {"min_cos": self.sr1_min_cos}
        else:
            guard = {}
        Jn, reason = _UPDATES[self.kind](self.J, u, y, self.eps, **guard)
        if Jn is None:
            return self._skip(reason)
        form = "r1" if reason == SR1_FALLBACK else self.kind
        if not np.all(np.isfinite(Jn)):
            return self._skip("non-finite")
        s = np.linalg.svd(Jn, compute_uv=False)
        if s[-1] <= 0 or (s[0] / s[-1] > self.max_condition and s[0] / s[-1] > self.condition):
            return self._skip("ill-conditioned")  # (an update that lowers an already high cond is let through)
        self.J = Jn
        self.updates += 1
        self.fallbacks += form != self.kind
        return UpdateResult(True, form=form)

    def _skip(self, reason: str) -> UpdateResult:
        self.skipped[reason] = self.skipped.get(reason, 0) + 1
        return UpdateResult(False, reason)
