"""Velocity command by model predictive control, paper eq. (15)-(19), and saturation.

The cost (17) is

    ½ [ Σ_{w=0..H} α^w ‖(1 − β^w) e_k − w J u‖² + uᵀ Q u ],   β = e^(−ρ),

whose exact minimiser (set the gradient (18) to zero) is

    u_k = (A JᵀJ + Q)⁻¹ Jᵀ (B − C) e_k,
    A = Σ w² α^w,  B = Σ w α^w,  C = Σ w (αβ)^w        (sums over w = 0..H).

The paper's (19) writes the integrals ∫₀ᴴ of the same terms (undefined at α = 1) and the form
(aJ + J^{T+}Q)⁺(b − c)e, which is not the minimiser of (17) when p ≠ q; it is kept as
`coefficients="paper"` for comparison only.

`saturate` scales the whole command so every axis is within its limit, keeping its direction
(clipping each axis would turn it).
"""
from __future__ import annotations

import math

import numpy as np


def mpc_coefficients(horizon: int, alpha: float, rho: float) -> tuple[float, float, float]:
    """(A, B, C) of the exact minimiser (sums over w = 0..H)."""
    w = np.arange(horizon + 1, dtype=float)
    beta = math.exp(-rho)
    aw = alpha**w
    return float(np.sum(w**2 * aw)), float(np.sum(w * aw)), float(np.sum(w * (alpha * beta) ** w))


def paper_coefficients(horizon: int, alpha: float, rho: float) -> tuple[float, float, float]:
    """(a, b, c) of the paper's eq. (19): integrals over [0, H]; needs α < 1."""
    if not 0 < alpha < 1:
        raise ValueError("the paper's coefficients (19) need 0 < alpha < 1 (they divide by ln α)")
    H = float(horizon)
    la = math.log(alpha)
    lab = math.log(alpha * math.exp(-rho))
    b = (H * alpha**H * la - alpha**H + 1) / la**2
    a = (H**2 * alpha**H - 2 * b) / la
    ab = alpha * math.exp(-rho)
    c = (H * ab**H * lab - ab**H + 1) / lab**2
    return a, b, c


def mpc_cost(u, J, e, horizon, alpha, rho, Q) -> float:
    """The cost (17) itself (for tests and diagnostics)."""
    beta = math.exp(-rho)
    total = 0.0
    for w in range(horizon + 1):
        eps = (1 - beta**w) * e - w * (J @ u)
        total += alpha**w * float(eps @ eps)
    return 0.5 * (total + float(u @ Q @ u))


class MPCController:
    """u_k from J_k and e_k = s* − s_k (eq. 19, exact form by default)."""

    def __init__(self, horizon: int = 10, alpha: float = 0.9, rho: float = 0.3, q=0.05,
                 n_axes: int = 6, coefficients: str = "exact"):
        self.horizon, self.alpha, self.rho = int(horizon), float(alpha), float(rho)
        q = np.atleast_1d(np.asarray(q, dtype=float))
        self.Q = np.diag(np.broadcast_to(q, (n_axes,)).copy()) if q.size in (1, n_axes) else None
        if self.Q is None:
            raise ValueError(f"Q needs 1 or {n_axes} weights, got {q.size}")
        self.coefficients = coefficients
        if coefficients == "exact":
            self.A, self.B, self.C = mpc_coefficients(self.horizon, self.alpha, self.rho)
        elif coefficients == "paper":
            self.A, self.B, self.C = paper_coefficients(self.horizon, self.alpha, self.rho)
        else:
            raise ValueError(f"coefficients must be 'exact' or 'paper', not {coefficients!r}")

    def command(self, J: np.ndarray, e: np.ndarray) -> np.ndarray:
        """The unsaturated increment u_k (same units as J's columns)."""
        J = np.asarray(J, dtype=float)
        e = np.asarray(e, dtype=float)
        if self.coefficients == "exact":
            M = self.A * (J.T @ J) + self.Q
            return np.linalg.solve(M, J.T @ ((self.B - self.C) * e))
        # the paper's printed form: (aJ + J^{T+} Q)^+ (b − c) e
        JTp = np.linalg.pinv(J.T)
        return np.linalg.pinv(self.A * J + JTp @ self.Q) @ ((self.B - self.C) * e)


def saturate(command: np.ndarray, limits: np.ndarray) -> tuple[np.ndarray, float]:
    """Scale `command` so |command_i| ≤ limits_i for all i, keeping its direction.

    Returns (scaled command, scale factor in (0, 1]).
    """
    c = np.asarray(command, dtype=float)
    lim = np.asarray(limits, dtype=float)
    ratio = float(np.max(np.abs(c) / lim)) if c.size else 0.0
    if ratio <= 1.0 or not math.isfinite(ratio):
        return c.copy(), 1.0
    return c / ratio, 1.0 / ratio
