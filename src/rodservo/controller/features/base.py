"""Shape features s = f(c̄) (paper Section III-A): the `FeatureMap` interface.

A `FeatureMap` turns an ordered centerline c̄ (N × 2 pixels) into a feature vector s ∈ R^p
and back (ĉ = g(s)). Two kinds: `PCAFeatures` (`pca.py`, the paper's baseline, linear) and
the deep autoencoder (`dae.py`, `DAEFeatures`, the paper's method). Pure numpy: reading and
writing model files is `rodservo.models`' job.
"""
from __future__ import annotations

import hashlib
from abc import ABC, abstractmethod

import numpy as np

from rodservo.errors import InputError


class FeatureMap(ABC):
    """s = f(c̄) and ĉ = g(s) for centerlines of `n_points` points."""

    kind: str = ""

    def __init__(self, n_points: int, p: int, meta: dict | None = None):
        self.n_points = int(n_points)
        self.p = int(p)
        self.meta = dict(meta or {})

    @abstractmethod
    def encode_batch(self, centerlines: np.ndarray) -> np.ndarray:
        """(B, N, 2) centerlines → (B, p) features."""

    @abstractmethod
    def decode_batch(self, features: np.ndarray) -> np.ndarray:
        """(B, p) features → (B, N, 2) reconstructed centerlines."""

    def encode(self, centerline: np.ndarray) -> np.ndarray:
        """One (N, 2) centerline → (p,) features (the loop's call)."""
        c = np.asarray(centerline, dtype=np.float64)
        if c.shape != (self.n_points, 2):
            raise ValueError(f"centerline has shape {c.shape}, the feature model expects ({self.n_points}, 2)")
        return self.encode_batch(c[None])[0]

    def decode(self, features: np.ndarray) -> np.ndarray:
        return self.decode_batch(np.asarray(features, dtype=np.float64)[None])[0]

    def reconstruction_limit(self, floor_px: float) -> float:
        """The mean reconstruction error [px] above which a shape counts as outside the model's
        training data: `floor_px` (``features.max_reconstruction_px``), raised to 2× the model's
        validation p99 / 3× its validation mean where larger (a coarse model is not "out of data"
        everywhere)."""
        return max(float(floor_px), 2.0 * float(self.meta.get("val_p99_px", 0.0)),
                   3.0 * float(self.meta.get("val_mean_px", 0.0)))

    def reconstruction_error(self, centerlines: np.ndarray) -> np.ndarray:
        """Mean per-point distance ‖c̄ − ĉ‖ / N in pixels, per centerline ((B, N, 2) → (B,))."""
        c = np.asarray(centerlines, dtype=np.float64)
        rec = self.decode_batch(self.encode_batch(c))
        return np.linalg.norm(rec - c, axis=2).mean(axis=1)

    @abstractmethod
    def state(self) -> dict:
        """Plain-data parameters (numpy arrays allowed) for the model file."""

    def check_compatible(self, n_points: int, image_size: tuple[int, int] | None = None, source: str = "") -> None:
        """Refuse a model that does not fit the configuration (other N, other image size)."""
        where = f"{source}: " if source else ""
        if self.n_points != n_points:
            raise InputError(f"{where}model was made for N = {self.n_points} centerline points, "
                             f"the config asks for perception.n_points = {n_points}")
        size = self.meta.get("image_size")
        if image_size is not None and size is not None and tuple(size) != tuple(image_size):
            raise InputError(f"{where}model was made for {size[0]}x{size[1]} images, "
                             f"the camera gives {image_size[0]}x{image_size[1]}")


def data_hash(array: np.ndarray) -> str:
    """A short content hash of a dataset (recorded in model files)."""
    a = np.ascontiguousarray(np.asarray(array, dtype=np.float32))
    return hashlib.sha256(a.tobytes()).hexdigest()[:16]
