"""The deep autoencoder (DAE) feature map of the paper (Section III-A, IV-A, V-B).

Architecture (paper): MLP encoder [2N-1200-160-128-64-p], mirrored decoder
[p-64-128-160-1200-2N], ReLU after every hidden layer, optionally batch-normalisation after
each hidden linear layer (the paper's experiment; order Linear → BN → ReLU). The latent
layer and the output layer are linear.

Inputs are normalised as x = (c̄ − μ) / σ with μ the per-coordinate mean of the training
centerlines and σ one scalar (the overall standard deviation). A whitening normalisation
x = (c̄ − μ) P (see `rodservo.learning.train`) is folded by the trainer into the first encoder
layer and the last decoder layer, leaving σ = 1 here. The features s are dimensionless.

In the loop only the encoder runs, on the CPU. `DAEFeatures` holds the trained network in
*inference form*: every batch-norm is folded into the linear layer before it (exact in
evaluation mode) and the normalisation into the first layer, and the layers are run as
numpy matrix products in float32 (a frame takes a few tens of microseconds; torch's
per-call overhead alone is larger). torch is needed only to train (`rodservo.learning.network`
builds the network and folds it into this form) and to read model files (`rodservo.models`).
"""
from __future__ import annotations

from typing import Literal

import numpy as np

from rodservo.controller.features.base import FeatureMap

DEFAULT_HIDDEN = (1200, 160, 128, 64)


def _relu_(x: np.ndarray) -> np.ndarray:
    np.maximum(x, 0.0, out=x)
    return x


class DAEFeatures(FeatureMap):
    """Encoder s = f(c̄) and decoder ĉ = g(s) of a trained DAE (numpy inference)."""

    kind: Literal["dae"] = "dae"

    def __init__(self, mean: np.ndarray, scale: float, enc: list[tuple[np.ndarray, np.ndarray]],
                 dec: list[tuple[np.ndarray, np.ndarray]], meta: dict | None = None):
        mean = np.asarray(mean, dtype=np.float64).reshape(-1)
        n_points = mean.size // 2
        p = int(np.asarray(enc[-1][0]).shape[1])
        super().__init__(n_points, p, meta)
        self.mean = mean
        self.scale = float(scale)
        # Weights as (in, out) so a row vector x maps to x @ W + b; float32 for speed.
        self.enc = [(np.ascontiguousarray(w, dtype=np.float32), np.ascontiguousarray(b, dtype=np.float32))
                    for w, b in enc]
        self.dec = [(np.ascontiguousarray(w, dtype=np.float32), np.ascontiguousarray(b, dtype=np.float32))
                    for w, b in dec]
        if self.enc[0][0].shape[0] != 2 * n_points or self.dec[-1][0].shape[1] != 2 * n_points:
            raise ValueError("encoder/decoder sizes do not match the normalisation's 2N")
        if self.dec[0][0].shape[0] != p:
            raise ValueError("decoder input size does not match the encoder's p")
        # Normalisation folded into the first encoder layer: x_raw @ W0' + b0'.
        w0, b0 = self.enc[0]
        self._w0 = np.ascontiguousarray(w0 / self.scale, dtype=np.float32)
        self._b0 = (b0 - (mean / self.scale).astype(np.float32) @ w0).astype(np.float32)

    # ---- inference -------------------------------------------------------------------
    def _run_encoder(self, x: np.ndarray) -> np.ndarray:
        h = x.astype(np.float32, copy=False) @ self._w0
        h += self._b0
        _relu_(h)
        last = len(self.enc) - 1
        for i, (w, b) in enumerate(self.enc[1:], start=1):
            h = h @ w
            h += b
            if i < last:
                _relu_(h)
        return h

    def encode_batch(self, centerlines: np.ndarray) -> np.ndarray:
        c = np.asarray(centerlines)
        x = c.reshape(len(c), -1)
        if x.shape[1] != 2 * self.n_points:
            raise ValueError(f"centerlines have {x.shape[1] // 2} points, the model expects {self.n_points}")
        return self._run_encoder(x).astype(np.float64)

    def encode(self, centerline: np.ndarray) -> np.ndarray:
        """One (N, 2) centerline → (p,) features: the loop's call (no torch, ~tens of µs)."""
        c = np.asarray(centerline)
        if c.shape != (self.n_points, 2):
            raise ValueError(f"centerline has shape {c.shape}, the feature model expects ({self.n_points}, 2)")
        return self._run_encoder(c.reshape(1, -1))[0].astype(np.float64)

    def decode_batch(self, features: np.ndarray) -> np.ndarray:
        h = np.asarray(features, dtype=np.float32).reshape(-1, self.p)
        last = len(self.dec) - 1
        for i, (w, b) in enumerate(self.dec):
            h = h @ w + b
            if i < last:
                _relu_(h)
        x = h.astype(np.float64) * self.scale + self.mean
        return x.reshape(len(x), self.n_points, 2)

    # ---- model file ------------------------------------------------------------------
    def state(self) -> dict:
        dtype = np.float16 if self.meta.get("storage_dtype") == "float16" else np.float32
        st: dict = {"mean": self.mean, "scale": np.array(self.scale),
                    "n_enc": np.array(len(self.enc)), "n_dec": np.array(len(self.dec))}
        for tag, layers in (("enc", self.enc), ("dec", self.dec)):
            for i, (w, b) in enumerate(layers):
                st[f"{tag}{i}_w"] = w.astype(dtype)
                st[f"{tag}{i}_b"] = b.astype(np.float32)
        return st

    @classmethod
    def from_state(cls, state: dict, meta: dict) -> DAEFeatures:
        n_enc, n_dec = int(state["n_enc"]), int(state["n_dec"])
        enc = [(np.asarray(state[f"enc{i}_w"], np.float32), np.asarray(state[f"enc{i}_b"], np.float32))
               for i in range(n_enc)]
        dec = [(np.asarray(state[f"dec{i}_w"], np.float32), np.asarray(state[f"dec{i}_b"], np.float32))
               for i in range(n_dec)]
        return cls(state["mean"], float(np.asarray(state["scale"])), enc, dec, meta)

    def parameter_count(self) -> int:
        return int(sum(w.size + b.size for w, b in self.enc + self.dec))
