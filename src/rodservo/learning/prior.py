"""Fitting the Jacobian prior (`rodservo.controller.control.jacobian_prior`) from a dataset.

The prior keeps an evenly spread subset of the collected samples (every ⌈M / max_samples⌉-th
along the random walks, so every walk and branch the data visited stays represented): their
poses, the first `n_modes` principal coordinates of their centerlines (the basis is fitted on
all samples) and their features under the model the prior belongs to. 8 000 samples of q = 6
poses, 20 modes and p = 6 features, stored as int16, take 0.5 MB; the default 6 000 (every 7th of
40 000: 5 715) 0.37 MB. Measured on 61 poses (not the bench's) against the simulator's true J:
with the default 60 neighbours the subset's wider neighbourhoods suit the quadratic fit better than
all 40 000 samples do (median error 0.0045 with 8 000, 0.0048 with 5 715, 0.011 with all);
with the chain rule at the true centerline, 10 modes gave 0.042, 16 modes 0.009, 20 and 24
modes 0.004.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from rodservo.controller.control.jacobian_prior import JacobianPrior
from rodservo.controller.features import FeatureMap, data_hash
from rodservo.errors import InputError

DEFAULT_MAX_SAMPLES = 6000
DEFAULT_N_MODES = 20


def data_saturation(cfg=None) -> np.ndarray:
    """The speed limits that scale the poses: the config's (default config without one)."""
    if cfg is None:
        from rodservo.config.schema import Config

        cfg = Config()
    return np.concatenate([a.saturation for a in cfg.robot.arms]).astype(float)


def fit_jacobian_prior(centerlines: np.ndarray, poses: np.ndarray, features: FeatureMap, saturation: np.ndarray, *,
                       max_samples: int = DEFAULT_MAX_SAMPLES, n_modes: int = DEFAULT_N_MODES,
                       meta: dict | None = None, **settings) -> JacobianPrior:
    """A `JacobianPrior` from (M, N, 2) centerlines at (M, q) poses, for `features`."""
    c = np.asarray(centerlines, dtype=np.float64)
    r = np.asarray(poses, dtype=np.float64)
    if c.ndim != 3 or c.shape[2] != 2 or r.ndim != 2 or len(r) != len(c):
        raise InputError("Jacobian prior: centerlines (M, N, 2) and poses (M, q) with the same M are needed")
    m, n, _ = c.shape
    if n != features.n_points:
        raise InputError(f"Jacobian prior: data has N = {n} points, the feature model N = {features.n_points}")
    q = r.shape[1]
    if np.asarray(saturation).size != q:
        raise InputError(f"Jacobian prior: data has q = {q} pose axes, the config's saturation has "
                         f"{np.asarray(saturation).size}")
    need = 1 + q + q * (q + 1) // 2 + 2
    if m < need:
        raise InputError(f"Jacobian prior: {m} samples; at least {need} are needed for q = {q} pose axes")
    if not 1 <= n_modes <= 2 * n:
        raise InputError(f"Jacobian prior: n_modes {n_modes} is not allowed; expected 1..{2 * n}")
    if max_samples < need:
        raise InputError(f"Jacobian prior: max_samples {max_samples} is not allowed; expected >= {need}")
    x = c.reshape(m, -1)
    mean = x.mean(axis=0)
    # principal axes of all centerlines (the 2N × 2N covariance: cheap for any M)
    lam, V = np.linalg.eigh(np.cov((x - mean).T))
    order = np.argsort(lam)[::-1]
    lam, V = np.clip(lam[order], 0.0, None), V[:, order]
    basis = V[:, :n_modes]
    stride = int(np.ceil(m / max_samples))
    keep = np.arange(0, m, stride)
    z = (x[keep] - mean) @ basis
    s = np.concatenate([features.encode_batch(c[keep[i:i + 2000]]) for i in range(0, len(keep), 2000)])
    info = dict(meta or {})
    info.update({
        "data_hash": info.get("data_hash") or data_hash(x),
        "samples": int(m), "kept": int(len(keep)), "stride": stride, "n_modes": int(n_modes),
        # RMS per point of what the modes leave out
        "modes_residual_px": float(np.sqrt(lam[n_modes:].sum() / n)),
        "features": features.kind, "p": int(features.p),
        # f(μ): lets a loader check that the prior is bound to the model it was made with
        "model_check": [float(v) for v in features.encode(mean.reshape(n, 2))],
    })
    return JacobianPrior(r[keep], saturation, z, basis, mean, s, encode_batch=features.encode_batch, meta=info,
                         **settings)


def fit_prior_from_folder(folder: str | Path, features: FeatureMap, cfg=None, **kw) -> JacobianPrior:
    """The prior from a dataset folder written by `rodservo collect`."""
    from rodservo.learning.dataset import load_dataset

    ds = load_dataset(folder)
    return fit_jacobian_prior(ds.centerlines, ds.poses, features, data_saturation(cfg),
                              meta={"data": str(folder), "source": ds.meta.get("source")}, **kw)
