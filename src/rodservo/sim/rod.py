"""Quasi-static planar elastic rod (discrete Euler elastica) held at both ends.

Model
-----
The rod is inextensible and unshearable, of length ``L``, with bending stiffness ``EI``.
Its shape is described by the tangent angle ``theta(s)``, ``0 <= s <= L``; the centreline is
``r(s) = r0 + int_0^s (cos theta, sin theta) ds``. A gripper at each end imposes a position
and a tangent direction (a clamp): ``theta(0) = phi0``, ``theta(L) = phi1``,
``r(0) = p0`` and ``r(L) = p1``. The quasi-static shape is a *stable* minimum of the bending
energy (Euler elastica)::

    E[theta] / EI = int_0^L kappa^2 ds = int_0^L theta'(s)^2 ds            (1)

subject to the end-position constraints ``int_0^L cos theta ds = x1 - x0`` and
``int_0^L sin theta ds = y1 - y0``. (``energy`` follows this convention; the classical strain
energy ``1/2 EI int kappa^2 ds`` is half of it. Forces below are the physical ones.)

Discretisation
--------------
``n`` rigid segments of length ``ds = L/n`` with angles ``theta_1..theta_n`` (the unknowns),
so the nodes are equally spaced by construction. Read as piecewise-linear finite elements for
``theta`` whose nodes are the segment midpoints plus the two clamped ends (half-length end
elements), energy (1) is exactly::

    E = sum_{i=1}^{n-1} (theta_{i+1} - theta_i)^2 / ds
        + (theta_1 - phi0)^2 / (ds/2) + (phi1 - theta_n)^2 / (ds/2)               (2)

and the constraints are the midpoint rule ``c(theta) = ds * sum_i (cos theta_i, sin theta_i)
- (dx, dy) = 0`` (3), which is also exactly where the chain's last node lies. The scheme is
second-order accurate in ``ds``.

Solver
------
Newton's method on the KKT conditions of (2)-(3), ``grad E + A^T mu = 0``, ``c = 0``, with
``A = dc/dtheta`` (2 x n). The Hessian of the Lagrangian is tridiagonal,
``H = K + diag(-ds (mu_x cos theta_i + mu_y sin theta_i))`` with ``K`` the constant stiffness
matrix of (2), so each Newton step is one O(n) LDL^T factorisation of ``H`` (Thomas algorithm)
with three right-hand sides and a 2 x 2 Schur complement ``S = A H^-1 A^T`` for the
multipliers (solved for the increments, so round-off scales with the residual even where
``H`` itself is singular). Each solve is warm-started from the previous shape and multipliers,
extrapolated along the branch (secant predictor) during a smooth motion, so a small pose
change (a 30 Hz control step) takes 1-2 Newton iterations and the rod stays on its branch.
Converged means end-position error < 1e-8 L and Lagrangian gradient < 1e-8 of the smallest
stiffness eigenvalue (angles to ~1e-8 rad).

Stability (second-order check): the equilibrium is a strict local minimum iff the Hessian of
the Lagrangian restricted to the tangent space of the constraints is positive definite, i.e.
iff the KKT matrix has inertia (n, 2, 0). With ``H = L D L^T`` that inertia is
``In(H) + In(-S)``, so the test is ``#negative pivots of H + #positive eigenvalues of S == 2``,
which costs nothing extra.

When Newton fails (no convergence, a huge step) or lands on an unstable equilibrium -- the
branch being followed has ended at a fold or bifurcation, i.e. the rod snaps through -- the
solver falls back to an energy descent on the constraint manifold: inertia-corrected Newton
steps (the Hessian is shifted by ``sigma I`` until the inertia test passes, which makes the
step a descent direction), projection back onto the constraints and backtracking on the
energy, and a step along the direction of most negative curvature (inverse iteration) at a
saddle. It is O(n) per iteration too and reaches the neighbouring stable shape, which the
fast Newton iteration then polishes. Large pose changes are split into sub-steps
(continuation) so the quasi-static path is followed; the first solve continues from a
neutral pose (end tangents along the chord, bent to the ``buckle`` side).

Angles are unwrapped to the turn nearest the previous call's, so one call should not turn a
gripper by more than pi.

The module also gives the closed-form clamped-clamped elastica
(:func:`clamped_elastica_midheight`) used to check the solver.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from rodservo.errors import RodservoError, RodUnreachable

__all__ = [
    "ElasticRod",
    "RodShape",
    "RodSolveError",
    "REACH_MARGIN",
    "elliptic_ke",
    "clamped_elastica_modulus",
    "clamped_elastica_midheight",
    "clamped_elastica_force",
]

#: ends must be closer than ``L * (1 - REACH_MARGIN)``; beyond that the rod would have to stretch
REACH_MARGIN = 1e-4

_TWO_PI = 2.0 * math.pi


class RodSolveError(RodservoError):
    """The elastica solver found no equilibrium (should not happen for a reachable pose)."""


# --------------------------------------------------------------------------------------------
# Closed-form elastica (check of the solver)
# --------------------------------------------------------------------------------------------

def _agm(k):
    """AGM iteration for modulus k: returns ``(K(k), t(k))`` with ``E = K (1 - t)``.

    ``a_0 = 1, b_0 = sqrt(1 - k^2), c_0 = k``; ``a_{j+1} = (a_j + b_j)/2``,
    ``b_{j+1} = sqrt(a_j b_j)``, ``c_{j+1} = (a_j - b_j)/2``; ``K = pi / (2 a_inf)`` and
    ``t = sum_j 2^(j-1) c_j^2`` (accurate for small k, where t ~ k^2/2).
    """
    k = np.asarray(k, dtype=float)
    if np.any(~np.isfinite(k)) or np.any(np.abs(k) >= 1.0):
        raise ValueError("elliptic_ke: modulus must satisfy |k| < 1")
    a = np.ones_like(k)
    b = np.sqrt(1.0 - k * k)
    total = 0.5 * k * k            # 2^(-1) c_0^2
    power = 0.5
    for _ in range(60):
        c = 0.5 * (a - b)
        a, b = 0.5 * (a + b), np.sqrt(a * b)
        power *= 2.0
        total = total + power * c * c
        if np.all(np.abs(c) <= 1e-17 * a):
            break
    return np.pi / (2.0 * a), total


def elliptic_ke(k):
    """Complete elliptic integrals ``K(k)`` and ``E(k)`` of modulus ``k`` (not parameter m = k^2).

    Arithmetic-geometric mean: ``a_0 = 1, b_0 = sqrt(1 - k^2), c_0 = k``;
    ``a_{j+1} = (a_j + b_j)/2, b_{j+1} = sqrt(a_j b_j), c_{j+1} = (a_j - b_j)/2``; then
    ``K = pi / (2 a_inf)`` and ``E = K (1 - sum_j 2^(j-1) c_j^2)``. Vectorised; ``|k| < 1``.
    """
    kk, total = _agm(k)
    return kk, kk * (1.0 - total)


def clamped_elastica_modulus(d_over_L):
    """Elliptic modulus ``k`` of the first (symmetric) buckling mode of a clamped-clamped elastica.

    Both ends clamped at tangent angle 0, chord ``d``: the solution is
    ``sin(theta/2) = k sn(lambda s, k)`` with ``lambda = 4 K(k) / L`` (inflection points at L/4
    and 3L/4), whose end-to-end distance gives ``d/L = 2 E(k)/K(k) - 1``, i.e.
    ``1 - d/L = 2 t(k)`` with ``E = K (1 - t)``. Solved for ``k`` by bisection (t increases
    monotonically from 0 at k = 0), in that form so that it stays accurate near d = L.
    Vectorised.
    """
    r = np.asarray(d_over_L, dtype=float)
    if np.any(~np.isfinite(r)) or np.any(r > 1.0) or np.any(r <= -1.0):
        raise ValueError("clamped_elastica: d/L must lie in (-1, 1]")
    slack = 0.5 * (1.0 - r)
    lo = np.zeros_like(r)
    hi = np.full_like(r, 1.0 - 1e-15)
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        too_bent = _agm(mid)[1] > slack
        hi = np.where(too_bent, mid, hi)
        lo = np.where(too_bent, lo, mid)
    k = np.where(slack > 0.0, 0.5 * (lo + hi), 0.0)
    return float(k) if k.ndim == 0 else k


def clamped_elastica_midheight(d_over_L):
    """Midpoint height ``h/L`` of the clamped-clamped elastica (first mode), closed form.

    With ``sin(theta/2) = k sn(u)``, ``dy/ds = sin theta = 2 k sn(u) dn(u)``; integrating over
    the quarter from a clamp to the inflection point gives ``2k/lambda``, so the midpoint lies
    at ``h = 4k/lambda = L k / K(k)``, with ``k`` from ``d/L = 2E(k)/K(k) - 1``. Vectorised.
    """
    k = np.asarray(clamped_elastica_modulus(d_over_L), dtype=float)
    kk, _ = elliptic_ke(k)
    h = k / kk
    return float(h) if h.ndim == 0 else h


def clamped_elastica_force(d_over_L):
    """Axial compressive force ``P L^2 / EI = (4 K(k))^2`` of the clamped-clamped elastica.

    The elastica equation ``EI theta'' + P sin theta = 0`` has ``lambda^2 = P/EI`` and
    ``lambda = 4K(k)/L`` for the first mode. Vectorised.
    """
    k = np.asarray(clamped_elastica_modulus(d_over_L), dtype=float)
    kk, _ = elliptic_ke(k)
    p = (4.0 * kk) ** 2
    return float(p) if p.ndim == 0 else p


# --------------------------------------------------------------------------------------------
# Result type
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class RodShape:
    """One equilibrium shape of the rod.

    ``points`` (n+1, 2): nodes from the start to the end, spaced ``L/n`` along the rod;
    ``angles`` (n,): segment tangent angles [rad] (continuous, not wrapped);
    ``energy``: ``int kappa^2 ds`` = bending energy / EI [1/m] (eq. 1; twice the classical
    ``1/2 int kappa^2``); ``iterations``: Newton (and descent) iterations this solve used;
    ``stable``: the constrained Hessian is positive definite (a strict local minimum);
    ``start``/``end``: the imposed poses (x, y, phi) with the angles as used (unwrapped);
    ``force``: force / EI [1/m^2] that the *end* gripper applies to the rod (the start gripper
    applies the opposite); negative along the chord = compression;
    ``method``: how it was found: "newton" (the fast path), "substeps" (a large pose change
    split into sub-steps), "descent" (energy descent: the branch ended, a snap-through),
    "cold" (first solve: continuation from a neutral pose), "cached" (same pose again).
    """

    points: np.ndarray
    angles: np.ndarray
    energy: float
    iterations: int
    stable: bool
    start: tuple[float, float, float]
    end: tuple[float, float, float]
    force: np.ndarray = field(default_factory=lambda: np.zeros(2))
    method: str = "newton"

    @property
    def n_segments(self) -> int:
        return len(self.angles)

    @property
    def length(self) -> float:
        """Rod length: n times the (equal) segment length."""
        return float(np.hypot(*(self.points[1] - self.points[0]))) * len(self.angles)

    @property
    def curvature(self) -> np.ndarray:
        """Curvature [1/m] at the n-1 interior nodes, ``(theta_{i+1} - theta_i) / ds``."""
        ds = self.length / self.n_segments
        return np.diff(self.angles) / ds

    def point_at(self, s) -> np.ndarray:
        """Centreline point(s) at arc length ``s`` from the start (linear between nodes)."""
        s = np.asarray(s, dtype=float)
        grid = np.linspace(0.0, self.length, len(self.points))
        out = np.stack([np.interp(s, grid, self.points[:, 0]), np.interp(s, grid, self.points[:, 1])], axis=-1)
        return out

    def resample(self, n_points: int) -> np.ndarray:
        """``n_points`` centreline points at equal arc length, both ends included (n_points >= 2)."""
        if n_points < 2:
            raise ValueError("resample: n_points must be >= 2")
        return self.point_at(np.linspace(0.0, self.length, int(n_points)))


def _freeze(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=float)
    a.setflags(write=False)
    return a


# --------------------------------------------------------------------------------------------
# O(n) tridiagonal LDL^T solve with three right-hand sides (the hot path)
# --------------------------------------------------------------------------------------------

def _tridiag_solve3(diag, off, r0, r1, r2, tiny):
    """Solve ``T x = r`` for three right-hand sides, T symmetric tridiagonal (no pivoting).

    LDL^T (Thomas algorithm) on Python floats: for n ~ 100 this beats numpy's per-call
    overhead and LAPACK's dense solve. Returns ``(x0, x1, x2, n_negative_pivots)``; the count
    of negative pivots is the number of negative eigenvalues of T (Sylvester). A pivot smaller
    than ``tiny`` in magnitude is replaced by ``+-tiny`` (the Newton iteration absorbs it).
    """
    dg = diag.tolist()
    of = off.tolist()
    a = r0.tolist()
    b = r1.tolist()
    c = r2.tolist()
    n = len(dg)
    piv = [0.0] * n
    d = dg[0]
    if -tiny < d < tiny:
        d = tiny if d >= 0.0 else -tiny
    piv[0] = d
    neg = 1 if d < 0.0 else 0
    ya, yb, yc = a[0], b[0], c[0]
    for i in range(1, n):
        e = of[i - 1]
        m = e / d
        d = dg[i] - m * e
        if -tiny < d < tiny:
            d = tiny if d >= 0.0 else -tiny
        piv[i] = d
        if d < 0.0:
            neg += 1
        ya = a[i] - m * ya
        yb = b[i] - m * yb
        yc = c[i] - m * yc
        a[i] = ya
        b[i] = yb
        c[i] = yc
    xa, xb, xc = ya / d, yb / d, yc / d
    a[-1], b[-1], c[-1] = xa, xb, xc
    for i in range(n - 2, -1, -1):
        e = of[i]
        d = piv[i]
        xa = (a[i] - e * xa) / d
        xb = (b[i] - e * xb) / d
        xc = (c[i] - e * xc) / d
        a[i] = xa
        b[i] = xb
        c[i] = xc
    return np.array(a), np.array(b), np.array(c), neg


# --------------------------------------------------------------------------------------------
# The rod
# --------------------------------------------------------------------------------------------

def _parse_pose(name: str, pose) -> tuple[float, float, float]:
    try:
        vals = tuple(float(v) for v in pose)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected (x, y, phi), got {pose!r}") from exc
    if len(vals) != 3:
        raise ValueError(f"{name}: expected (x, y, phi), got {len(vals)} values")
    if not all(math.isfinite(v) for v in vals):
        raise ValueError(f"{name}: pose must be finite, got {vals}")
    return vals


def _nearest_turn(angle: float, ref: float) -> float:
    """``angle + 2 pi m`` closest to ``ref``."""
    return angle + _TWO_PI * round((ref - angle) / _TWO_PI)


class ElasticRod:
    """Planar inextensible elastic rod clamped at both ends; quasi-static, warm-started.

    ``ElasticRod(length, n_segments=100, buckle="up")``; ``solve(start, end)`` returns the
    stable equilibrium (:class:`RodShape`) for the end poses ``(x, y, phi)``, continuing the
    branch of the previous solve (see the module docstring for the model and method).
    ``buckle`` ("up" or "down") is the side of the start->end chord a compressed rod bends to
    when there is no previous shape (first solve, or after :meth:`reset`).
    """

    #: Newton iterations before the fast path gives up and the descent fallback runs
    max_newton_iter = 12
    #: a fast-path Newton step larger than this [rad] is treated as a failure (fold nearby)
    max_newton_step = 0.3
    #: pose changes larger than these are split into sub-steps (continuation)
    substep_translation = 0.05   # fraction of the rod length
    substep_rotation = 0.25      # rad
    max_substeps = 64

    def __init__(self, length: float = 0.5, n_segments: int = 100, buckle: str = "up"):
        length = float(length)
        if not math.isfinite(length) or length <= 0.0:
            raise ValueError(f"ElasticRod: length must be a positive finite number, got {length}")
        if int(n_segments) != n_segments or n_segments < 4:
            raise ValueError(f"ElasticRod: n_segments must be an integer >= 4, got {n_segments}")
        self._L = length
        self._n = n = int(n_segments)
        self._ds = ds = length / n
        # eq. (2): E = sum_j w_j (ext_{j+1} - ext_j)^2, ext = [phi0, theta_1..theta_n, phi1]
        w = np.full(n + 1, 1.0 / ds)
        w[0] = w[-1] = 2.0 / ds
        self._w = w
        self._kdiag = 2.0 * (w[:-1] + w[1:])          # diagonal of K = Hessian of (2)
        self._koff = -2.0 * w[1:-1]                    # off-diagonal of K
        # smallest stiffness eigenvalue ~ 2 pi^2 ds / L^2: the scale of well-conditioned modes
        self._kmin = 2.0 * math.pi ** 2 * ds / length ** 2
        self._tiny_pivot = 1e-13 * float(self._kdiag.max())
        self._gtol = 1e-8 * self._kmin                # gradient tolerance (~1e-8 rad error)
        self._ctol = 1e-8 * length                    # end-position tolerance [m]
        self._buckle = self._check_buckle(buckle)
        self._state: dict | None = None
        self._last: RodShape | None = None

    # -- public ----------------------------------------------------------------------------

    @property
    def length(self) -> float:
        return self._L

    @property
    def n_segments(self) -> int:
        return self._n

    @property
    def ds(self) -> float:
        """Segment length L/n [m]."""
        return self._ds

    @property
    def buckle(self) -> str:
        return self._buckle

    @property
    def last_shape(self) -> RodShape | None:
        """The shape of the last successful solve, or None after construction / reset."""
        return self._last

    def reset(self, buckle: str | None = None) -> None:
        """Forget the warm start (the next solve starts cold); optionally change ``buckle``."""
        if buckle is not None:
            self._buckle = self._check_buckle(buckle)
        self._state = None
        self._last = None

    def reachable(self, start, end) -> bool:
        """True when the end positions are closer than ``L (1 - REACH_MARGIN)``."""
        x0, y0, _ = _parse_pose("start", start)
        x1, y1, _ = _parse_pose("end", end)
        return math.hypot(x1 - x0, y1 - y0) < self._L * (1.0 - REACH_MARGIN)

    def solve(self, start, end) -> RodShape:
        """Stable equilibrium of the rod for the end poses, continuing the previous branch.

        ``start = (x0, y0, phi0)``: first end's position [m] and the tangent there, pointing
        into the rod [rad]; ``end = (x1, y1, phi1)``: second end's position and tangent,
        oriented along the rod from start to end. Angles may differ from the previous call's
        by whole turns; they are unwrapped to the nearest continuation.
        Raises ``RodUnreachable`` when the ends are too far apart for the rod, ``ValueError``
        for non-finite or malformed input, ``RodSolveError`` if no equilibrium is found.
        """
        x0, y0, p0 = _parse_pose("start", start)
        x1, y1, p1 = _parse_pose("end", end)
        dist = math.hypot(x1 - x0, y1 - y0)
        limit = self._L * (1.0 - REACH_MARGIN)
        if dist >= limit:
            raise RodUnreachable(
                f"grippers are {dist:.4f} m apart but the {self._L:g} m rod reaches at most "
                f"{limit:.4f} m: move them closer")
        st = self._state
        if st is not None:
            q0, q1 = st["pose"][2], st["pose"][5]
            p0 = _nearest_turn(p0, q0)
            p1 = _nearest_turn(p1, q1)
        else:
            chord = math.atan2(y1 - y0, x1 - x0) if dist > 0.0 else p0
            p0 = _nearest_turn(p0, chord)
            p1 = _nearest_turn(p1, chord)
        pose = (x0, y0, p0, x1, y1, p1)

        if st is None:
            theta, mu, stable, iters = self._cold_solve(pose)
            method = "cold"
        elif pose == st["pose"]:
            theta, mu, stable, iters, method = st["theta"], st["mu"], st["stable"], 0, "cached"
        else:
            theta, mu, stable, iters, method = self._continue(st, pose)

        # the previous state feeds the secant predictor when the motion is smooth
        prev = (st["pose"], st["theta"], st["mu"]) if st is not None and method == "newton" else None
        self._state = {"pose": pose, "theta": theta, "mu": mu, "stable": stable, "prev": prev}
        self._last = self._make_shape(theta, mu, pose, iters, stable, method)
        return self._last

    # -- internals ---------------------------------------------------------------------------

    @staticmethod
    def _check_buckle(buckle: str) -> str:
        if buckle not in ("up", "down"):
            raise ValueError(f"buckle must be 'up' or 'down', got {buckle!r}")
        return buckle

    def _continue(self, st: dict, pose: tuple):
        """Warm-started solve from the previous state, in sub-steps if the pose jumped."""
        old = st["pose"]
        move = max(math.hypot(pose[0] - old[0], pose[1] - old[1]),
                   math.hypot(pose[3] - old[3], pose[4] - old[4])) / self._L
        turn = max(abs(pose[2] - old[2]), abs(pose[5] - old[5]))
        m = max(1, math.ceil(max(move / self.substep_translation, turn / self.substep_rotation) - 1e-12))
        m = min(m, self.max_substeps)
        theta, mu = st["theta"], st["mu"]
        total = 0
        method = "newton" if m == 1 else "substeps"
        stable = st["stable"]
        for j in range(1, m + 1):
            t = j / m
            sub = pose if j == m else tuple(a + t * (b - a) for a, b in zip(old, pose, strict=False))
            res = None
            if m == 1 and st.get("prev") is not None:
                guess = self._secant_predictor(st, pose)
                if guess is not None:
                    res = self._newton(guess[0], guess[1], sub, 4)
                    if res is not None and res[2] is False:
                        res = None            # not the stable neighbour: start from theta_k
            if res is None:
                res = self._newton(theta, mu, sub, self.max_newton_iter)
            if res is not None:
                th, mu_n, stable_n, it = res
                total += it
                if stable_n is None:          # converged without refactorising: unchanged
                    stable_n = stable
                if stable_n:
                    theta, mu, stable = th, mu_n, True
                    continue
            # Newton failed or reached an unstable equilibrium: the branch has ended here
            # (snap-through) or the step was too hard; descend to the neighbouring minimum.
            theta, mu, stable, it = self._robust(theta, sub)
            total += it
            method = "descent"
        return theta, mu, stable, total, method

    def _secant_predictor(self, st: dict, pose: tuple):
        """Extrapolate along the branch: ``theta_k + a (theta_k - theta_{k-1})`` where ``a`` is
        the component of this pose change along the previous one (least squares). During a
        smooth motion this puts the first Newton iterate within the second-order change of the
        pose, so one Newton step usually converges. None when there is nothing to extrapolate."""
        prev_pose, prev_theta, prev_mu = st["prev"]
        cur = st["pose"]
        inv_l = 1.0 / self._L
        num = den = 0.0
        for i in range(6):
            scale = 1.0 if i in (2, 5) else inv_l
            d_prev = (cur[i] - prev_pose[i]) * scale
            d_now = (pose[i] - cur[i]) * scale
            num += d_prev * d_now
            den += d_prev * d_prev
        if den <= 0.0:
            return None
        a = num / den
        if not 0.0 < a <= 2.0:
            return None
        return st["theta"] + a * (st["theta"] - prev_theta), st["mu"] + a * (st["mu"] - prev_mu)

    def _cold_solve(self, pose: tuple):
        """First solve, by continuation from a neutral pose.

        The neutral pose has the same end positions and both end tangents along the chord,
        where the rod is the symmetric first mode bent to the ``buckle`` side (an initial
        guess and energy descent find it reliably). The end angles are then turned to the
        requested ones in sub-steps, as if the grippers had rotated quasi-statically.
        """
        x0, y0, p0, x1, y1, _ = pose
        chord = math.atan2(y1 - y0, x1 - x0) if (x1, y1) != (x0, y0) else p0
        neutral = (x0, y0, chord, x1, y1, chord)
        theta, mu, stable, iters = self._robust(self._initial_guess(neutral), neutral)
        if pose == neutral:
            return theta, mu, stable, iters
        st = {"pose": neutral, "theta": theta, "mu": mu, "stable": stable}
        theta, mu, stable, more, _ = self._continue(st, pose)
        return theta, mu, stable, iters + more

    def _initial_guess(self, pose: tuple) -> np.ndarray:
        """Tangent angles in the chord frame: linear between the end angles plus a first-mode
        bump ``a sin(2 pi s / L)`` whose amplitude makes the chord length about right; the bump
        lies on the +y side of the chord for buckle="up", -y for "down"."""
        x0, y0, p0, x1, y1, p1 = pose
        dist = math.hypot(x1 - x0, y1 - y0)
        chord = math.atan2(y1 - y0, x1 - x0) if dist > 0.0 else p0
        s = (np.arange(self._n) + 0.5) / self._n
        base = (p0 - chord) * (1.0 - s) + (p1 - chord) * s
        bump = np.sin(_TWO_PI * s)
        target = dist / self._L
        sign = 1.0 if self._buckle == "up" else -1.0

        def chord_len(a):
            return float(np.mean(np.cos(base + sign * a * bump)))

        lo, hi = 0.0, 2.4   # chord_len decreases in a on [0, 2.4] for moderate end angles
        if chord_len(lo) > target:
            if chord_len(hi) > target:
                lo = hi
            for _ in range(50):
                mid = 0.5 * (lo + hi)
                if chord_len(mid) > target:
                    lo = mid
                else:
                    hi = mid
        return chord + base + sign * lo * bump

    # fast path ---------------------------------------------------------------------------

    def _newton(self, theta: np.ndarray, mu: np.ndarray, pose: tuple, max_iter: int):
        """Newton iteration on the KKT system of (2)-(3), O(n) per iteration.

        Returns ``(theta, mu, stable, iterations)`` or None on failure. ``stable`` is the
        inertia test of the last factorisation (None if none was needed).
        """
        x0, y0, p0, x1, y1, p1 = pose
        dx, dy = x1 - x0, y1 - y0
        ds, w = self._ds, self._w
        kdiag, koff = self._kdiag, self._koff
        theta = np.array(theta, dtype=float)
        mux, muy = float(mu[0]), float(mu[1])
        ext = np.empty(self._n + 2)
        ext[0], ext[-1] = p0, p1
        stable = None
        for it in range(max_iter + 1):
            cs = np.cos(theta)
            sn = np.sin(theta)
            ext[1:-1] = theta
            wd = w * np.diff(ext)
            g_e = 2.0 * (wd[:-1] - wd[1:])                 # grad of (2)
            a1 = -ds * sn                                   # rows of A = dc/dtheta
            a2 = ds * cs
            cx = ds * float(cs.sum()) - dx
            cy = ds * float(sn.sum()) - dy
            grad = g_e + mux * a1 + muy * a2                # grad of the Lagrangian
            # converged: constraints met and gradient below tolerance (or its round-off floor)
            gtol = max(self._gtol, 1e-12 * (float(np.abs(g_e).max()) + ds * (abs(mux) + abs(muy))))
            if abs(cx) < self._ctol and abs(cy) < self._ctol and float(np.abs(grad).max()) < gtol:
                return theta, np.array([mux, muy]), stable, it
            if it == max_iter:
                return None
            hdiag = kdiag - ds * (mux * cs + muy * sn)
            # solve for the multiplier *increments* with the Lagrangian gradient on the right:
            # errors then scale with the residual even when H itself is nearly singular
            u, v1, v2, neg = _tridiag_solve3(hdiag, koff, grad, a1, a2, self._tiny_pivot)
            s11 = float(a1 @ v1)
            s12 = float(a1 @ v2)
            s21 = float(a2 @ v1)
            s22 = float(a2 @ v2)
            s12 = s21 = 0.5 * (s12 + s21)
            det = s11 * s22 - s12 * s21
            if not math.isfinite(det) or abs(det) <= 1e-300:
                return None
            r1 = cx - float(a1 @ u)
            r2 = cy - float(a2 @ u)
            dmx = (s22 * r1 - s12 * r2) / det
            dmy = (s11 * r2 - s21 * r1) / det
            mux += dmx
            muy += dmy
            delta = -u - dmx * v1 - dmy * v2
            step = float(np.abs(delta).max())
            if not math.isfinite(step) or step > self.max_newton_step:
                return None
            # positive eigenvalues of the 2x2 Schur complement S
            tr = s11 + s22
            pos_s = 1 if det < 0.0 else (2 if tr > 0.0 else 0)
            stable = (neg + pos_s) == 2
            theta = theta + delta
            if step < 1e-11:                                # at round-off level
                return theta, np.array([mux, muy]), stable, it + 1
        return None

    # robust path -------------------------------------------------------------------------

    def _robust(self, theta: np.ndarray, pose: tuple):
        """Energy descent to a stable minimum, then Newton polish. Returns
        ``(theta, mu, stable, iterations)``; raises RodSolveError if nothing converges."""
        total = 0
        handover = 0.05
        best = None
        for _ in range(4):
            theta, mu, it = self._descend(theta, pose, handover)
            total += it
            res = self._newton(theta, mu, pose, 30)
            if res is not None:
                th, mu_n, stable, it2 = res
                total += it2
                if stable is None:
                    stable = self._kkt_step(th, mu_n, pose, 0.0)[3]
                if stable:
                    return th, mu_n, True, total
                best = (th, mu_n)
                theta = th                  # an unstable equilibrium: descend from it again
            handover *= 0.1                 # get closer before handing over to Newton
        if best is not None:
            return best[0], best[1], False, total
        raise RodSolveError(
            f"elastica solver did not converge for start={pose[:3]}, end={pose[3:]} "
            "(reset() starts again from a fresh shape)")

    def _energy(self, theta: np.ndarray, p0: float, p1: float) -> float:
        """Discrete bending energy (2), ``int kappa^2 ds``."""
        d = np.diff(np.concatenate(([p0], theta, [p1])))
        return float(np.sum(self._w * d * d))

    def _project(self, theta: np.ndarray, dx: float, dy: float):
        """Restore the end-position constraints (3) by minimum-norm Gauss-Newton corrections."""
        ds = self._ds
        for _ in range(40):
            cs, sn = np.cos(theta), np.sin(theta)
            cx, cy = ds * float(cs.sum()) - dx, ds * float(sn.sum()) - dy
            if abs(cx) < self._ctol and abs(cy) < self._ctol:
                return theta, True
            a1, a2 = -ds * sn, ds * cs
            g11, g12, g22 = float(a1 @ a1), float(a1 @ a2), float(a2 @ a2)
            reg = 1e-12 * (g11 + g22)
            g11 += reg
            g22 += reg
            det = g11 * g22 - g12 * g12
            y1 = (g22 * cx - g12 * cy) / det
            y2 = (g11 * cy - g12 * cx) / det
            corr = a1 * y1 + a2 * y2
            big = float(np.abs(corr).max())
            if big > 0.5:
                corr *= 0.5 / big
            theta = theta - corr
        return theta, False

    def _kkt_step(self, theta, mu, pose, sigma, rhs=None):
        """One shifted KKT solve: ``[H + sigma I, A^T; A, 0] [delta; mu'] = -[grad E; c]``.

        ``mu`` sets the Hessian ``H`` (eq. in the module docstring). With ``rhs`` given
        (a vector v), solves ``[H + sigma I, A^T; A, 0] [x; l] = [v; 0]`` instead (inverse
        iteration). Returns ``(delta_or_x, mu_new, grad_E, inertia_ok)`` where inertia_ok
        means the reduced Hessian of ``H + sigma I`` is positive definite; None if singular.
        """
        x0, y0, p0, x1, y1, p1 = pose
        ds = self._ds
        cs, sn = np.cos(theta), np.sin(theta)
        d = np.diff(np.concatenate(([p0], theta, [p1])))
        wd = self._w * d
        g_e = 2.0 * (wd[:-1] - wd[1:])
        a1, a2 = -ds * sn, ds * cs
        hdiag = self._kdiag - ds * (mu[0] * cs + mu[1] * sn) + sigma
        first = g_e + mu[0] * a1 + mu[1] * a2 if rhs is None else rhs
        u, v1, v2, neg = _tridiag_solve3(hdiag, self._koff, first, a1, a2, self._tiny_pivot)
        s11, s12, s21, s22 = float(a1 @ v1), float(a1 @ v2), float(a2 @ v1), float(a2 @ v2)
        s12 = s21 = 0.5 * (s12 + s21)
        det = s11 * s22 - s12 * s21
        if not math.isfinite(det) or abs(det) <= 1e-300:
            return None
        if rhs is None:
            r1 = ds * float(cs.sum()) - (x1 - x0) - float(a1 @ u)
            r2 = ds * float(sn.sum()) - (y1 - y0) - float(a2 @ u)
            sign = -1.0
        else:
            r1, r2 = float(a1 @ u), float(a2 @ u)
            sign = 1.0
        m1 = (s22 * r1 - s12 * r2) / det
        m2 = (s11 * r2 - s21 * r1) / det
        x = sign * u - m1 * v1 - m2 * v2
        if rhs is None:
            m1, m2 = m1 + mu[0], m2 + mu[1]
        pos_s = 1 if det < 0.0 else (2 if s11 + s22 > 0.0 else 0)
        return x, np.array([m1, m2]), g_e, (neg + pos_s) == 2

    def _ls_multipliers(self, theta, g_e):
        """Least-squares multipliers ``mu = -(A A^T)^-1 A grad E`` (2 x 2 solve)."""
        ds = self._ds
        a1, a2 = -ds * np.sin(theta), ds * np.cos(theta)
        g11, g12, g22 = float(a1 @ a1), float(a1 @ a2), float(a2 @ a2)
        b1, b2 = float(a1 @ g_e), float(a2 @ g_e)
        det = g11 * g22 - g12 * g12
        if det <= 1e-300:
            return np.zeros(2)
        return -np.array([(g22 * b1 - g12 * b2) / det, (g11 * b2 - g12 * b1) / det])

    def _negative_curvature(self, theta, mu, pose, sigma, iters: int = 12):
        """Direction of most negative curvature of the reduced Hessian (inverse iteration on
        the KKT matrix shifted by ``sigma``, which makes the reduced matrix positive definite)."""
        rng = np.random.default_rng(12345)             # deterministic symmetry breaking
        v = rng.standard_normal(self._n)
        for _ in range(iters):
            res = self._kkt_step(theta, mu, pose, sigma, rhs=v)
            if res is None:
                break
            x = res[0]
            nrm = float(np.abs(x).max())
            if not math.isfinite(nrm) or nrm == 0.0:
                break
            v = x / nrm
        return v

    def _descend(self, theta: np.ndarray, pose: tuple, handover: float = 0.05,
                 max_iter: int = 400):
        """Energy descent on the constraint manifold (inertia-corrected Newton), O(n) a step.

        Each iteration: least-squares multipliers; the smallest shift ``sigma`` in
        ``{0, s0, 4 s0, ...}`` for which the reduced Hessian of ``H + sigma I`` is positive
        definite (inertia test); the KKT step with that Hessian, a descent direction of the
        energy on the manifold; projection back onto the constraints and backtracking on the
        energy. At a saddle (tiny step with sigma > 0) it moves along the direction of most
        negative curvature. Stops when sigma = 0 and the step is below ``handover`` [rad]:
        the iterate is then in the basin of a stable minimum, which Newton polishes.
        """
        x0, y0, p0, x1, y1, p1 = pose
        dx, dy = x1 - x0, y1 - y0
        theta, _ = self._project(np.array(theta, dtype=float), dx, dy)
        energy = self._energy(theta, p0, p1)
        s0 = self._kmin
        sigma_prev = 0.0
        mu = np.zeros(2)
        it = 0
        for it in range(1, max_iter + 1):  # noqa: B007 - the count is read after the loop
            d = np.diff(np.concatenate(([p0], theta, [p1])))
            wd = self._w * d
            mu = self._ls_multipliers(theta, 2.0 * (wd[:-1] - wd[1:]))
            sigma = 0.0 if sigma_prev < 4.0 * s0 else sigma_prev / 4.0
            res = None
            for _ in range(60):
                res = self._kkt_step(theta, mu, pose, sigma)
                if res is not None and res[3]:
                    break
                sigma = max(4.0 * sigma, s0)
            if res is None or not res[3]:
                break
            delta, mu_k, g_e, _ = res
            sigma_prev = sigma
            step = float(np.abs(delta).max())
            if sigma == 0.0 and step < handover:
                mu = mu_k
                break
            pred = -float(g_e @ delta)
            if sigma > 0.0 and step < 1e-3:
                # (near) a saddle: leave along the most negative curvature, either way
                v = self._negative_curvature(theta, mu, pose, sigma)
                best = None
                for sgn in (1.0, -1.0):
                    trial, ok = self._project(theta + 0.1 * sgn * v, dx, dy)
                    if ok:
                        e_t = self._energy(trial, p0, p1)
                        if e_t < energy and (best is None or e_t < best[1]):
                            best = (trial, e_t)
                if best is None:
                    break
                theta, energy = best
                continue
            if step > 0.3:
                delta = delta * (0.3 / step)
                pred *= 0.3 / step
            alpha = 1.0
            accepted = False
            for _ in range(30):
                trial, ok = self._project(theta + alpha * delta, dx, dy)
                if ok:
                    e_t = self._energy(trial, p0, p1)
                    if e_t <= energy - 1e-4 * alpha * max(pred, 0.0) and e_t <= energy:
                        theta, energy, accepted = trial, e_t, True
                        break
                alpha *= 0.5
            if not accepted:
                break
        return theta, mu, it

    def _make_shape(self, theta, mu, pose, iters, stable, method) -> RodShape:
        x0, y0, p0, x1, y1, p1 = pose
        ds = self._ds
        pts = np.empty((self._n + 1, 2))
        pts[0] = (x0, y0)
        pts[1:, 0] = x0 + ds * np.cumsum(np.cos(theta))
        pts[1:, 1] = y0 + ds * np.cumsum(np.sin(theta))
        force = -0.5 * np.asarray(mu, dtype=float)
        return RodShape(points=_freeze(pts), angles=_freeze(theta), energy=self._energy(theta, p0, p1),
                        iterations=int(iters), stable=bool(stable), start=(x0, y0, p0), end=(x1, y1, p1),
                        force=_freeze(force), method=method)
