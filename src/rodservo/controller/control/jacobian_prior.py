"""J_0 from the feature model's training data: a Jacobian prior (pure numpy, no I/O).

The servo's model is s_k ≈ s_{k−1} + J u_k (paper eq. 8) with J = ∂s/∂r̃, p × q, in features per
saturation-scaled pose unit (r̃ = r / v_max, one unit = one second at full speed on that axis).
The data of `rodservo collect` — centerlines c̄_i at poses r_i along continuous random walks —
already holds it. `JacobianPrior` estimates J at the current pose and shape from those samples,
so servoing can start on the first cycle (the Broyden updates of eq. 9-13 refine it online),
and says where the data does not cover the pose so the servo explores instead.

How (measured against the simulator's true J in bench/jacobian_prior.py, where the choice was made):

1. The data's centerlines are kept as their first `n_modes` principal coordinates z_i
   (c̄ ≈ μ + V z; the rod's shape has 6 degrees of freedom, 20 modes leave 0.01 px), beside the
   scaled poses r̃_i and the model's features s_i = f(c̄_i).
2. Neighbours in the joint space (r̃, s): d_i² = ‖r̃_i − r̃‖² + λ² ‖(s_i − s) / σ_s‖². The same
   pose can hold the rod on two equilibrium branches (buckled one way or the other, after a
   snap-through); neighbours in pose alone mix them (a linear fit of s on r̃ over them: median
   error 1.39; over joint neighbours 0.19), the feature term keeps to the observed branch.
3. A local quadratic least-squares fit z ≈ a + B Δr̃ + ½ Δr̃ᵀ H Δr̃ over the k nearest (a small
   ridge on the quadratic terms) gives the shape there, c̄(r̃) ≈ μ + V a, and the centerline
   Jacobian J_c = V B (2N × q, pixels per scaled unit): the smooth geometry of the rod.
4. The chain rule through the model's own encoder at that fitted shape:
   J = ∂f/∂c̄ · J_c, by central differences f(c̄ ± h J_c e_j) (one batch of 2q encodings).
   A ReLU encoder is rough at small scales (its true J changes by ~10 % over 0.3 scaled units),
   so a fit of s against r̃ directly averages the roughness away and misses the local J by 19 %
   (median); the chain rule keeps it (median 0.9 %). It is taken at the fitted shape, not at the
   observed one: a frame's own error (pipeline bias, noise) moves the encoder across its kinks
   (through rendered images: median 0.043 at the observed centerline, 0.0085 at the fitted one).

Coverage (`PriorSupport`): the fit is trusted only where three checks pass, each against a
limit in its own units: the query pose against its neighbours (`outside`: the Mahalanobis
distance of r̃ from the neighbours' centroid in their own covariance — ≈ 0-2 amid the data,
large where every neighbour lies to one side: no data around this pose and shape), the fit's
leave-one-out residual (`fit_px`, RMS per centerline point: the neighbours do not follow one
smooth shape — mixed branches, a snap-through inside the neighbourhood), and the observed
centerline against the fit's shape at r̃ (`offset_px`: the rod is on a branch the data does not
hold here). `score` is the smallest limit/value ratio; covered means score ≥ `min_support`
(default 1). Where not covered, `jacobian` returns None and a one-line reason: explore.

`distance(s)` says how far a shape is, in the model's feature space (per-feature standard
deviations of the data), from every shape in the data; `distance_limit` is the 99.9th
percentile of that distance between data shapes and their nearest other data shape. Above it a
target is "never seen". `shape_distance_px(c̄)` gives the same in pixels.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

PRIOR_FORMAT = "rodservo-jacobian-prior/1"

DEFAULT_NEIGHBOURS = 60
DEFAULT_SHAPE_WEIGHT = 4.0  # λ: one feature standard deviation counts as 4 scaled pose units
DEFAULT_RIDGE = 1e-3  # on the quadratic terms, per neighbour
DEFAULT_H = 0.01  # chain-rule difference step [scaled units], as `experiments.jacobian.true_jacobian`
DEFAULT_MAX_FIT_PX = 1.5
DEFAULT_MAX_OFFSET_PX = 2.0
DEFAULT_MAX_OUTSIDE = 4.5


@dataclass(frozen=True)
class LocalShape:
    """The local fit at a pose: the data's shape there (N, 2) px and ∂c̄/∂r̃ (2N × q, px per data-scaled
    unit), with the fit's leave-one-out residual and the pose's distance from its neighbours."""

    shape: np.ndarray | None  # None when the neighbours do not span every pose direction
    jacobian: np.ndarray | None
    fit_px: float
    outside: float
    radius: float  # farthest neighbour in pose [data-scaled units]


@dataclass(frozen=True)
class PriorSupport:
    """How well the data covers a pose and shape (see the module docstring)."""

    covered: bool
    score: float  # min over the checks of limit / value: ≥ 1 (min_support) is covered
    fit_px: float  # leave-one-out residual of the local fit, RMS per centerline point [px]
    offset_px: float  # observed shape vs the fit's shape at r̃, RMS per point [px]
    outside: float  # Mahalanobis distance of the pose from its neighbours' centroid (large: extrapolating)
    radius: float  # farthest neighbour in pose [scaled units]
    neighbours: int
    reason: str = ""  # one line when not covered

    def line(self) -> str:
        """One line for logs and the status."""
        head = "covered" if self.covered else f"not covered ({self.reason})"
        return (f"{head}: support {self.score:.2f}, fit {self.fit_px:.2f} px, offset {self.offset_px:.2f} px, "
                f"outside {self.outside:.2f}, {self.neighbours} neighbours within {self.radius:.2f} s")


def _quantise(a: np.ndarray) -> dict:
    """Per-column int16 quantisation (offset + step): ~1.5e-5 of each column's range."""
    a = np.asarray(a, dtype=np.float64)
    lo, hi = a.min(axis=0), a.max(axis=0)
    step = np.where(hi > lo, (hi - lo) / 65534.0, 1.0)
    q = np.round((a - lo) / step) - 32767
    return {"q": q.astype(np.int16), "lo": lo, "step": step}


def _dequantise(d: dict) -> np.ndarray:
    return (np.asarray(d["q"], dtype=np.float64) + 32767) * np.asarray(d["step"]) + np.asarray(d["lo"])


class JacobianPrior:
    """J_0 at a pose and shape from a feature model's training data (see the module docstring).

    `poses` (M, q) are the data's poses in the robots' units (m, rad) and `saturation` (q,) the
    speed limits that scale them; `modes` (M, k) the centerlines' principal coordinates on
    `basis` (2N, k) around `mean` (2N,); `features` (M, p) = f(c̄_i). `encode_batch` is the
    feature map's (B, N, 2) → (B, p) (`FeatureMap.encode_batch`), needed by `jacobian`.
    """

    def __init__(self, poses, saturation, modes, basis, mean, features, *, encode_batch=None,
                 neighbours: int = DEFAULT_NEIGHBOURS, shape_weight: float = DEFAULT_SHAPE_WEIGHT,
                 ridge: float = DEFAULT_RIDGE, h: float = DEFAULT_H, max_fit_px: float = DEFAULT_MAX_FIT_PX,
                 max_offset_px: float = DEFAULT_MAX_OFFSET_PX, max_outside: float = DEFAULT_MAX_OUTSIDE,
                 min_support: float = 1.0, distance_limit: float | None = None, meta: dict | None = None):
        self.saturation = np.asarray(saturation, dtype=np.float64).reshape(-1)
        self.r = np.asarray(poses, dtype=np.float64) / self.saturation  # scaled poses r̃_i
        self.z = np.asarray(modes, dtype=np.float64)
        self.basis = np.asarray(basis, dtype=np.float64)
        self.mean = np.asarray(mean, dtype=np.float64).reshape(-1)
        self.s = np.asarray(features, dtype=np.float64)
        m, q = self.r.shape
        if not (len(self.z) == len(self.s) == m and self.basis.shape == (self.mean.size, self.z.shape[1])
                and self.saturation.size == q and np.all(self.saturation > 0)):
            raise ValueError("JacobianPrior: poses (M, q), saturation (q,), modes (M, k), basis (2N, k), "
                             "mean (2N,) and features (M, p) of matching sizes are needed")
        self.q, self.p, self.n_points = q, self.s.shape[1], self.mean.size // 2
        self.s_scale = np.maximum(self.s.std(axis=0), 1e-12)
        self.encode_batch = encode_batch
        self.neighbours = int(min(max(neighbours, 1 + q + q * (q + 1) // 2 + 1), m))
        self.shape_weight = float(shape_weight)
        self.ridge, self.h = float(ridge), float(h)
        self.max_fit_px, self.max_offset_px = float(max_fit_px), float(max_offset_px)
        self.max_outside, self.min_support = float(max_outside), float(min_support)
        self.meta = dict(meta or {})
        self.distance_limit = float(distance_limit) if distance_limit is not None else self._distance_limit()
        self._iu = np.triu_indices(q)

    def __len__(self) -> int:
        return int(len(self.r))

    # -- the lookup ---------------------------------------------------------------------------------
    def jacobian(self, r: np.ndarray, s: np.ndarray, centerline: np.ndarray,
                 saturation: np.ndarray | None = None) -> tuple[np.ndarray | None, PriorSupport]:
        """(J, support) at poses `r` (robot units) with the observed features `s` and centerline c̄
        (N × 2 px). J (p × q) is in units scaled by `saturation` (default: the data's), i.e. the
        servo's; None where the data does not cover this pose and shape."""
        c_obs = np.asarray(centerline, dtype=np.float64).reshape(-1)
        if c_obs.size != self.mean.size or not np.all(np.isfinite(c_obs)):
            raise ValueError(f"JacobianPrior.jacobian: a finite ({self.n_points}, 2) centerline is needed")
        local = self.local_shape(r, s)
        if local.shape is None:
            return None, self._support(np.inf, np.inf, np.inf, local.radius,
                                       "neighbours do not span every pose direction")
        offset_px = float(np.linalg.norm(c_obs - local.shape.reshape(-1)) / np.sqrt(self.n_points))
        support = self._support(local.fit_px, offset_px, local.outside, local.radius)
        if not support.covered:
            return None, support
        # the encoder's derivative at the fitted shape, not at the observed one (see the module docstring)
        assert local.jacobian is not None  # fitted with the shape
        J = self.chain(local.shape, local.jacobian, saturation)
        if not np.all(np.isfinite(J)):
            return None, dataclasses.replace(support, covered=False, score=0.0, reason="non-finite Jacobian")
        return J, support

    def local_shape(self, r: np.ndarray, s: np.ndarray) -> LocalShape:
        """Steps 2-3 of the module docstring at poses `r` (robot units) and features `s`: the data's shape
        there and its centerline Jacobian."""
        r_s = np.asarray(r, dtype=np.float64).reshape(-1) / self.saturation
        s = np.asarray(s, dtype=np.float64).reshape(-1)
        if r_s.size != self.q or s.size != self.p or not (np.all(np.isfinite(r_s)) and np.all(np.isfinite(s))):
            raise ValueError(f"JacobianPrior: finite r ({self.q},) and s ({self.p},) are needed")
        k = self.neighbours
        idx = np.argpartition(self._joint_d2(r_s, s), k - 1)[:k]
        dr = self.r[idx] - r_s
        radius = float(np.sqrt(np.max(np.einsum("ij,ij->i", dr, dr))))
        X = np.concatenate([np.ones((k, 1)), dr, (dr[:, :, None] * dr[:, None, :])[:, self._iu[0], self._iu[1]]],
                           axis=1)
        n_quad = X.shape[1] - 1 - self.q
        G = X.T @ X + np.diag(np.r_[np.zeros(1 + self.q), np.full(n_quad, self.ridge * k)])
        try:
            Gi = np.linalg.inv(G)
        except np.linalg.LinAlgError:
            return LocalShape(None, None, float("inf"), float("inf"), radius)
        Z = self.z[idx]
        B = Gi @ (X.T @ Z)
        lev = np.einsum("ij,jk,ik->i", X, Gi, X)
        loo = (Z - X @ B) / np.clip(1.0 - lev, 1e-3, None)[:, None]  # leave-one-out residuals
        return LocalShape(shape=(self.mean + self.basis @ B[0]).reshape(self.n_points, 2),
                          jacobian=self.basis @ B[1:1 + self.q].T,
                          fit_px=float(np.sqrt(np.mean(np.sum(loo ** 2, axis=1)) / self.n_points)),
                          outside=self._outside(dr), radius=radius)

    def chain(self, centerline: np.ndarray, jacobian_c: np.ndarray, saturation: np.ndarray | None = None) -> np.ndarray:
        """Step 4: J = ∂f/∂c̄ · J_c at `centerline`, by central differences of the encoder along J_c's
        columns; per data-scaled unit, or per unit scaled by `saturation`."""
        if self.encode_batch is None:
            raise ValueError("JacobianPrior needs the feature map's encode_batch")
        c0 = np.asarray(centerline, dtype=np.float64).reshape(-1)
        h = self.h
        batch = np.concatenate([c0 + h * jacobian_c.T, c0 - h * jacobian_c.T]).reshape(2 * self.q, self.n_points, 2)
        F = np.asarray(self.encode_batch(batch), dtype=np.float64)
        J = ((F[:self.q] - F[self.q:]) / (2 * h)).T
        if saturation is not None:  # per data-scaled unit → per servo-scaled unit
            J = J * (np.asarray(saturation, dtype=np.float64).reshape(-1) / self.saturation)
        return J

    def _support(self, fit_px, offset_px, outside, radius, reason="") -> PriorSupport:
        # in order of cause: a pose outside the data also spoils the fit and the shape there
        checks = [(self.max_outside / max(outside, 1e-12), f"outside the data: no samples around this pose and "
                   f"shape (the pose lies {outside:.3g} neighbourhood spreads from its neighbours' centre, "
                   f"> {self.max_outside:g})"),
                  (self.max_fit_px / max(fit_px, 1e-12), f"fit residual {fit_px:.3g} px > {self.max_fit_px:g} px: "
                   "the neighbours do not follow one smooth shape"),
                  (self.max_offset_px / max(offset_px, 1e-12), f"observed shape {offset_px:.3g} px from the data's "
                   f"shape at this pose > {self.max_offset_px:g} px: another branch")]
        score = float(min(min(c[0] for c in checks), 1e6))
        covered = not reason and score >= self.min_support
        why = next((text for ratio, text in checks if ratio < self.min_support), "")
        return PriorSupport(covered, score if not reason else 0.0, float(fit_px), float(offset_px), float(outside),
                            float(radius), self.neighbours, "" if covered else (reason or why))

    @staticmethod
    def _outside(dr: np.ndarray) -> float:
        """Mahalanobis distance of the query (the origin of dr) from its neighbours' centroid, in the
        neighbours' own covariance: ≈ 0 amid the data, large where every neighbour lies to one side."""
        mean = dr.mean(axis=0)
        cov = np.cov(dr.T) + 1e-12 * np.eye(dr.shape[1])
        try:
            return float(np.sqrt(max(mean @ np.linalg.solve(cov, mean), 0.0)))
        except np.linalg.LinAlgError:
            return float("inf")

    def _joint_d2(self, r_s: np.ndarray, s: np.ndarray) -> np.ndarray:
        ds = (self.s - s) / self.s_scale
        dr = self.r - r_s
        return np.einsum("ij,ij->i", dr, dr) + self.shape_weight ** 2 * np.einsum("ij,ij->i", ds, ds)

    # -- "never seen?" -----------------------------------------------------------------------------
    def distance(self, s: np.ndarray) -> float:
        """Distance of features s to the nearest shape in the data, in per-feature standard deviations
        of the data (compare with `distance_limit`)."""
        s = np.asarray(s, dtype=np.float64).reshape(-1)
        if s.size != self.p:
            raise ValueError(f"JacobianPrior.distance: s of size {self.p} is needed")
        ds = (self.s - s) / self.s_scale
        return float(np.sqrt(np.min(np.einsum("ij,ij->i", ds, ds))))

    def shape_distance_px(self, centerline: np.ndarray) -> float:
        """RMS per-point distance [px] of a centerline to the nearest shape in the data (on the stored
        modes, plus what lies outside them)."""
        c = np.asarray(centerline, dtype=np.float64).reshape(-1)
        if c.size != self.mean.size:
            raise ValueError(f"JacobianPrior.shape_distance_px: a ({self.n_points}, 2) centerline is needed")
        z = self.basis.T @ (c - self.mean)
        outside = float(np.sum((c - self.mean - self.basis @ z) ** 2))
        dz = self.z - z
        return float(np.sqrt((np.min(np.einsum("ij,ij->i", dz, dz)) + outside) / self.n_points))

    def seen(self, s: np.ndarray) -> bool:
        return self.distance(s) <= self.distance_limit

    def _distance_limit(self, n_probe: int = 2000) -> float:
        """99.9th percentile of the distance from data shapes to their nearest *other* data shape."""
        m = len(self.s)
        if m < 2:
            return float("inf")
        sn = self.s / self.s_scale
        pick = np.linspace(0, m - 1, min(n_probe, m)).round().astype(int)
        out = np.empty(len(pick))
        for j, i in enumerate(pick):
            d = np.einsum("ij,ij->i", sn - sn[i], sn - sn[i])
            d[i] = np.inf
            out[j] = np.sqrt(d.min())
        return float(np.percentile(out, 99.9))

    # -- plain data for the model file ------------------------------------------------------------
    def state(self) -> dict:
        """Plain data (numpy arrays, numbers, strings): poses, modes and features as int16."""
        return {
            "format": PRIOR_FORMAT,
            "saturation": self.saturation.copy(),
            "poses": _quantise(self.r * self.saturation),
            "modes": _quantise(self.z),
            "features": _quantise(self.s),
            "basis": self.basis.astype(np.float32),
            "mean": self.mean.copy(),
            "settings": {"neighbours": self.neighbours, "shape_weight": self.shape_weight, "ridge": self.ridge,
                         "h": self.h, "max_fit_px": self.max_fit_px, "max_offset_px": self.max_offset_px,
                         "max_outside": self.max_outside, "min_support": self.min_support,
                         "distance_limit": self.distance_limit},
            "meta": dict(self.meta),
        }

    @classmethod
    def from_state(cls, state: dict, encode_batch=None, **overrides) -> JacobianPrior:
        """The prior from `state()`'s plain data (ValueError when it is not one); `overrides`
        replace stored settings (e.g. min_support)."""
        if not isinstance(state, dict) or state.get("format") != PRIOR_FORMAT:
            raise ValueError(f"not a Jacobian prior (format {PRIOR_FORMAT!r} expected)")
        settings = dict(state.get("settings") or {})
        settings.update(overrides)
        check = (state.get("meta") or {}).get("model_check")
        if encode_batch is not None and check is not None:
            mean = np.asarray(state["mean"], dtype=np.float64)
            got = np.asarray(encode_batch(mean.reshape(1, -1, 2)), dtype=np.float64).reshape(-1)
            want = np.asarray(check, dtype=np.float64)
            if got.shape != want.shape or not np.allclose(got, want, rtol=1e-4, atol=1e-4):
                raise ValueError("the prior was made with another feature model (its features of the data's "
                                 "mean shape differ)")
        return cls(_dequantise(state["poses"]), state["saturation"], _dequantise(state["modes"]),
                   np.asarray(state["basis"], dtype=np.float64), state["mean"], _dequantise(state["features"]),
                   encode_batch=encode_batch, meta=state.get("meta"), **settings)
