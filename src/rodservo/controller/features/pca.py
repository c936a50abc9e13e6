"""PCA shape features, the paper's baseline (Section III-A, Table I).

PCA features are the projection coefficients of (c̄ − mean) on the first k principal
directions, in pixels (not whitened), so ‖e‖ = ‖s* − s‖ is the pixel distance between the
two shapes' projections.
"""
from __future__ import annotations

from typing import Literal

import numpy as np

from rodservo.controller.features.base import FeatureMap, data_hash


class PCAFeatures(FeatureMap):
    """PCA on flattened centerlines: s = Vᵀ(c̄ − μ) (k = p components, pixels)."""

    kind: Literal["pca"] = "pca"

    def __init__(self, mean: np.ndarray, components: np.ndarray, meta: dict | None = None):
        mean = np.asarray(mean, dtype=np.float64).reshape(-1)
        components = np.asarray(components, dtype=np.float64)
        super().__init__(mean.size // 2, components.shape[0], meta)
        self.mean = mean
        self.components = components  # (p, 2N), orthonormal rows

    @classmethod
    def fit(cls, centerlines: np.ndarray, k: int, meta: dict | None = None) -> PCAFeatures:
        x = np.asarray(centerlines, dtype=np.float64).reshape(len(centerlines), -1)
        if len(x) < 2:
            raise ValueError("PCA needs at least two centerlines")
        mean = x.mean(axis=0)
        _, _, vt = np.linalg.svd(x - mean, full_matrices=False)
        meta = dict(meta or {})
        meta.setdefault("data_hash", data_hash(x))
        meta.setdefault("samples", int(len(x)))
        return cls(mean, vt[:k], meta)

    def encode_batch(self, centerlines):
        x = np.asarray(centerlines, dtype=np.float64).reshape(len(centerlines), -1)
        return (x - self.mean) @ self.components.T

    def decode_batch(self, features):
        s = np.asarray(features, dtype=np.float64).reshape(-1, self.p)
        return (s @ self.components + self.mean).reshape(len(s), self.n_points, 2)

    def state(self):
        return {"mean": self.mean, "components": self.components}
