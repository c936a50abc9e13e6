"""The DAE's training-side network (torch): the paper's MLP autoencoder, and its folding into
the numpy inference form `rodservo.controller.features.DAEFeatures` (batch-norm folded into the
linear layer before it, exact in evaluation mode)."""
from __future__ import annotations

import numpy as np

from rodservo.controller.features.dae import DEFAULT_HIDDEN, DAEFeatures


def dae_from_module(model, mean: np.ndarray, scale: float, meta: dict | None = None) -> DAEFeatures:
    """Fold a trained `Autoencoder` (evaluation mode: BN running statistics) into numpy layers."""
    return DAEFeatures(mean, scale, _fold_sequential(model.encoder), _fold_sequential(model.decoder), meta)


def build_autoencoder(n_points: int, p: int, hidden=DEFAULT_HIDDEN, batchnorm: bool = True):
    """The paper's MLP autoencoder as a torch module with `.encoder` and `.decoder`."""
    import torch.nn as nn

    def mlp(sizes):
        layers = []
        for i in range(len(sizes) - 1):
            layers.append(nn.Linear(sizes[i], sizes[i + 1]))
            if i < len(sizes) - 2:  # hidden layer
                if batchnorm:
                    layers.append(nn.BatchNorm1d(sizes[i + 1]))
                layers.append(nn.ReLU())
        return nn.Sequential(*layers)

    class Autoencoder(nn.Module):
        def __init__(self):
            super().__init__()
            self.encoder = mlp([2 * n_points, *hidden, p])
            self.decoder = mlp([p, *reversed(hidden), 2 * n_points])

        def forward(self, x):
            return self.decoder(self.encoder(x))

    return Autoencoder()


def _fold_sequential(seq) -> list[tuple[np.ndarray, np.ndarray]]:
    """Linear (→ BatchNorm) (→ ReLU) blocks → [(W (in, out), b)] with BN folded in."""
    import torch.nn as nn

    out = []
    mods = list(seq)
    i = 0
    while i < len(mods):
        m = mods[i]
        if not isinstance(m, nn.Linear):
            raise TypeError(f"unexpected layer {m.__class__.__name__} in the DAE")
        w = m.weight.detach().double().numpy().T.copy()  # (in, out)
        b = m.bias.detach().double().numpy().copy()
        i += 1
        if i < len(mods) and isinstance(mods[i], nn.BatchNorm1d):
            bn = mods[i]
            g = bn.weight.detach().double().numpy() / np.sqrt(bn.running_var.detach().double().numpy() + bn.eps)
            w = w * g
            b = (b - bn.running_mean.detach().double().numpy()) * g + bn.bias.detach().double().numpy()
            i += 1
        if i < len(mods) and isinstance(mods[i], nn.ReLU):
            i += 1
        out.append((w, b))
    return out
