"""Shape features s = f(c̄) (paper Section III-A).

A `FeatureMap` turns an ordered centerline c̄ (N × 2 pixels) into a feature vector s ∈ R^p
and back (ĉ = g(s)). Two kinds: `PCAFeatures` (the paper's baseline, linear) and the deep
autoencoder (`rodservo.controller.dae.DAEFeatures`, the paper's method). Both are saved in
one model-file format (`save_feature_map` / `load_feature_map`) that carries what is needed to
use the model safely: kind, N, p, the image size it was made for, normalisation and a hash
of the data it was fitted on.

PCA features are the projection coefficients of (c̄ − mean) on the first k principal
directions, in pixels (not whitened), so ‖e‖ = ‖s* − s‖ is the pixel distance between the
two shapes' projections.
"""
from __future__ import annotations

import hashlib
from abc import ABC, abstractmethod
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from rodservo.errors import InputError

if TYPE_CHECKING:  # pragma: no cover
    from rodservo.config.schema import Config

MODEL_FORMAT = "rodservo-features/1"
MODELS_DIR = Path(__file__).resolve().parent.parent / "models"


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


class PCAFeatures(FeatureMap):
    """PCA on flattened centerlines: s = Vᵀ(c̄ − μ) (k = p components, pixels)."""

    kind = "pca"

    def __init__(self, mean: np.ndarray, components: np.ndarray, meta: dict | None = None):
        mean = np.asarray(mean, dtype=np.float64).reshape(-1)
        components = np.asarray(components, dtype=np.float64)
        super().__init__(mean.size // 2, components.shape[0], meta)
        self.mean = mean
        self.components = components  # (p, 2N), orthonormal rows

    @classmethod
    def fit(cls, centerlines: np.ndarray, k: int, meta: dict | None = None) -> "PCAFeatures":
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


def data_hash(array: np.ndarray) -> str:
    """A short content hash of a dataset (recorded in model files)."""
    a = np.ascontiguousarray(np.asarray(array, dtype=np.float32))
    return hashlib.sha256(a.tobytes()).hexdigest()[:16]


def _plain(meta: dict) -> dict:
    """Meta as plain JSON-able data (what weights_only loading accepts)."""
    import json

    return json.loads(json.dumps(meta, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def save_feature_map(fm: FeatureMap, path: str | Path) -> None:
    """Write a model file (torch.save of plain data; loadable with weights_only=True)."""
    import torch

    payload = {
        "format": MODEL_FORMAT,
        "kind": fm.kind,
        "n_points": fm.n_points,
        "p": fm.p,
        "meta": _plain(fm.meta),
        "state": {k: (torch.as_tensor(v) if isinstance(v, np.ndarray) else v) for k, v in fm.state().items()},
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    torch.save(payload, str(path))


def load_feature_map(path: str | Path) -> FeatureMap:
    """Read a model file written by `save_feature_map`; bad files raise InputError (one line)."""
    import torch

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: feature model file not found")
    try:
        payload = torch.load(str(p), map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is bad input
        raise InputError(f"{p}: not a rodservo feature model ({exc.__class__.__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != MODEL_FORMAT:
        raise InputError(f"{p}: not a rodservo feature model (format {MODEL_FORMAT!r} expected)")
    kind = payload.get("kind")
    state = {k: (v.numpy() if hasattr(v, "numpy") else v) for k, v in dict(payload.get("state") or {}).items()}
    meta = dict(payload.get("meta") or {})
    try:
        if kind == "pca":
            fm: FeatureMap = PCAFeatures(state["mean"], state["components"], meta)
        elif kind == "dae":
            from rodservo.controller.dae import DAEFeatures

            fm = DAEFeatures.from_state(state, meta)
        else:
            raise InputError(f"{p}: unknown feature model kind {kind!r}; allowed: 'pca', 'dae'")
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise InputError(f"{p}: damaged feature model ({exc.__class__.__name__}: {exc})") from None
    if fm.p != payload.get("p") or fm.n_points != payload.get("n_points"):
        raise InputError(f"{p}: damaged feature model (p/N do not match its parameters)")
    return fm


def packaged_model_path(kind: str, p: int) -> Path:
    """Path of the shipped default model for `kind` ('dae' or 'pca') and dimension `p`
    (``rodservo/models/{kind}_p{p}.pt``; it may not exist for every p — check `.is_file()`)."""
    if kind not in ("dae", "pca"):
        raise InputError(f"features.kind: {kind!r} is not allowed; expected 'dae' or 'pca'")
    return MODELS_DIR / f"{kind}_p{int(p)}.pt"


def camera_meta(cfg: "Config") -> dict:
    """What a model records about the camera it was made for (and the loop checks)."""
    cam = cfg.camera
    return {
        "driver": cam.driver,
        "image_size": [int(cam.width), int(cam.height)],
        "focal_px": float(cam.sim.focal_px),
        "center": [float(v) for v in cam.sim.center],
        "yaw": float(cam.sim.yaw),
    }


def load_for_config(path: str | Path, cfg: "Config") -> FeatureMap:
    """Load a model file and refuse it (one-line InputError) if it does not fit `cfg`:
    other N, other image size, or another p than ``features.p`` / kind than ``features.kind``."""
    fm = load_feature_map(path)
    fm.check_compatible(cfg.perception.n_points, (cfg.camera.width, cfg.camera.height), source=str(path))
    if fm.p != cfg.features.p:
        raise InputError(f"{path}: model has p = {fm.p} features, the config asks for features.p = {cfg.features.p}")
    if fm.kind != cfg.features.kind:
        raise InputError(f"{path}: model is a {fm.kind!r} model, the config asks for features.kind = "
                         f"{cfg.features.kind!r}")
    return fm


def feature_map_from_config(cfg: "Config", fit_samples: int = 2000) -> FeatureMap:
    """The loop's feature map: ``features.model``, else the packaged model for kind/p, else
    (pca only) PCA fitted on `fit_samples` simulated shapes of this config (a few seconds)."""
    fc = cfg.features
    if fc.model:
        return load_for_config(fc.model, cfg)
    path = packaged_model_path(fc.kind, fc.p)
    if path.is_file():
        return load_for_config(path, cfg)
    if fc.kind == "pca":
        from rodservo.learning.collect import collect_arrays

        c, _, _ = collect_arrays(cfg, fit_samples, seed=0)
        return PCAFeatures.fit(c, fc.p, meta={"image_size": [cfg.camera.width, cfg.camera.height],
                                              "camera": camera_meta(cfg), "source": "fitted at start-up"})
    raise InputError(f"features.model: null and no packaged DAE model for p = {fc.p} "
                     f"(packaged: p = 4, 6); train one with 'rodservo train --p {fc.p}' and set features.model")
