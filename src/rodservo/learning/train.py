"""Training of the feature models: the paper's DAE (Section IV-A, V-B) and the PCA baseline.

DAE training (paper): Adam, initial learning rate 0.001 (then cosine-annealed to 1e-5 over the
epochs, or halved when the validation loss stalls: `schedule`),
batch 500, squared reconstruction loss on normalised inputs, optional batch-norm.

Normalisation (`TrainSettings.normalisation`). 'scalar': x = (c̄ − μ)/σ, one σ for all coordinates,
so the loss is the pixel error; the network then spends its capacity on the large shape modes
and its encoder barely resolves the small ones (for the default rig: shape modes of 313 … 23 px
spread, pose directions that move the centerline by only 7-12 px per saturation-second), which
leaves the feature Jacobian J nearly singular in one pose direction (cond ≈ 10³) and the servo
stalling 1.6-4.9 px short of the target. 'whiten' (default): x = (c̄ − μ) V diag(1/max(σ_k, floor))
on the principal axes of the training centerlines, so every mode with at least `whiten_floor_px`
spread weighs the same in the loss; the encoder resolves every pose direction (cond(J) ≈ 3) and
reconstructs better too (1.17 px vs 1.67 px at p = 6). Either way the normalisation is folded
into the first encoder layer and the last decoder layer of the stored model.

A held-out validation split (whole blocks of consecutive samples, so neighbours along a
random walk do not leak into it) drives early stopping; the weights of the best validation
epoch are kept. A fixed seed gives the same model (same machine, same
thread count).
"""
from __future__ import annotations

import contextlib
import copy
import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from rodservo.controller.features import DAEFeatures, PCAFeatures, data_hash
from rodservo.controller.features.dae import DEFAULT_HIDDEN
from rodservo.errors import InputError
from rodservo.learning import DEFAULT_NORMALISATION, DEFAULT_WHITEN_FLOOR_PX
from rodservo.learning.network import build_autoencoder, dae_from_module


@dataclass
class TrainSettings:
    p: int = 4
    hidden: tuple = DEFAULT_HIDDEN
    batchnorm: bool = True
    epochs: int = 300
    batch_size: int = 500
    lr: float = 1e-3
    val_fraction: float = 0.1
    patience: int = 25  # epochs without validation improvement before stopping
    schedule: str = "cosine"  # learning rate: 'cosine' (lr → min_lr over `epochs`) or 'plateau' (halve on stalls)
    lr_patience: int = 8  # plateau: epochs without improvement before the learning rate is halved
    min_lr: float = 1e-5
    seed: int = 0
    device: str = "cpu"
    threads: int | None = None
    storage_dtype: str = "float32"  # weights in the model file: float32 or float16
    max_seconds: float | None = None  # stop training after this long (best weights kept)
    # input normalisation: 'whiten' x = (c − μ) V diag(1/max(σ_k, floor)) on the principal axes of the
    # training centerlines (every shape mode with at least `whiten_floor_px` of spread weighs the same in
    # the loss, so the encoder resolves the small modes too: a well-conditioned J for servoing), or
    # 'scalar' x = (c − μ)/σ (better pixel reconstruction when p is below the number of shape modes)
    normalisation: str = DEFAULT_NORMALISATION
    whiten_floor_px: float = DEFAULT_WHITEN_FLOOR_PX


@dataclass
class TrainResult:
    model: DAEFeatures
    history: list = field(default_factory=list)  # per epoch: (epoch, train_px, val_px, lr)
    best_epoch: int = 0
    seconds: float = 0.0
    stopped: str = ""


def split_blocks(n: int, val_fraction: float, seed: int, block: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """(train, val) indices: whole blocks of `block` consecutive samples go to validation."""
    if n < 4:
        raise InputError(f"dataset has {n} samples; at least 4 are needed to train")
    n_blocks = max(2, int(np.ceil(n / block)))
    block = int(np.ceil(n / n_blocks))
    rng = np.random.default_rng([int(seed), 7])
    n_val = max(1, int(round(val_fraction * n_blocks))) if val_fraction > 0 else 0
    val_blocks = set(rng.permutation(n_blocks)[:n_val].tolist())
    b = np.arange(n) // block
    is_val = np.isin(b, list(val_blocks))
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


def _normalisation(x: np.ndarray) -> tuple[np.ndarray, float]:
    mean = x.mean(axis=0)
    scale = float(np.sqrt(np.mean((x - mean) ** 2)))
    return mean, max(scale, 1e-6)


def whitening(x: np.ndarray, floor_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean μ, P, P⁻¹) with x_n = (x − μ) P: rotation onto the principal axes of x, each axis divided by
    max(its standard deviation, floor_px). P⁻¹ maps normalised outputs back to pixels."""
    if not floor_px > 0:
        raise InputError(f"whiten floor: {floor_px} px is not allowed; expected > 0")
    mean = x.mean(axis=0)
    lam, V = np.linalg.eigh(np.cov((x - mean).T))
    sd = np.maximum(np.sqrt(np.clip(lam, 0.0, None)), float(floor_px))
    return mean, V / sd, (V * sd).T


def train_dae(centerlines: np.ndarray, settings: TrainSettings, meta: dict | None = None,
              progress=None) -> TrainResult:
    """Train a DAE on (M, N, 2) pixel centerlines. `progress(epoch, epochs, train_px, val_px, lr)`
    is called after each epoch. The losses reported are RMS per coordinate in pixels."""
    import torch

    s = settings
    c = np.asarray(centerlines, dtype=np.float64)
    m, n_points = len(c), c.shape[1]
    x_all = c.reshape(m, -1)
    tr, va = split_blocks(m, s.val_fraction, s.seed)
    if s.normalisation == "scalar":
        mean, scale = _normalisation(x_all[tr])
        P = np.eye(x_all.shape[1]) / scale
        P_inv = np.eye(x_all.shape[1]) * scale
    elif s.normalisation == "whiten":
        mean, P, P_inv = whitening(x_all[tr], s.whiten_floor_px)
        scale = 1.0
    else:
        raise InputError(f"normalisation: {s.normalisation!r} is not allowed; expected 'scalar' or 'whiten'")

    if s.device.startswith("cuda") and not torch.cuda.is_available():
        raise InputError(f"--device {s.device}: CUDA is not available (this torch build: {torch.__version__})")
    device = torch.device(s.device)
    with _torch_threads(s.threads):
        torch.manual_seed(s.seed)
        model = build_autoencoder(n_points, s.p, s.hidden, s.batchnorm).to(device)
        xn = torch.as_tensor((x_all - mean) @ P, dtype=torch.float32)
        to_px = torch.as_tensor(P_inv, dtype=torch.float32).to(device)
        x_tr = xn[torch.as_tensor(tr)].to(device)
        x_va = xn[torch.as_tensor(va)].to(device) if len(va) else x_tr
        best, history, stopped, seconds = _run_epochs(model, x_tr, x_va, to_px, s, device, progress)
        if best[2] is None:  # no epoch had a finite validation loss: nothing worth keeping
            raise InputError(f"training diverged: the validation loss was not finite in any of {len(history)} "
                             f"epoch(s) (learning rate {s.lr:g}); try a smaller --lr")
        model.load_state_dict(best[2])
        model.eval()
        model = model.to("cpu")

    meta = dict(meta or {})
    meta.update({
        "architecture": [2 * n_points, *[int(h) for h in s.hidden], int(s.p)],
        "decoder": [int(s.p), *[int(h) for h in reversed(s.hidden)], 2 * n_points],
        "activation": "relu",
        "batchnorm": bool(s.batchnorm),
        "normalisation": ("x = (c - mean) / scale (per-coordinate mean, one scalar "
                          "scale)" if s.normalisation == "scalar"
                          else f"whitened on the principal axes, floor {s.whiten_floor_px:g} px (folded into the "
                               "first encoder and last decoder layers)"),
        "optimizer": f"adam lr {s.lr:g} ({s.schedule}) batch {s.batch_size}",
        "seed": int(s.seed),
        "epochs_run": len(history),
        "best_epoch": int(best[1]),
        "val_rms_px": float(np.sqrt(best[0])),
        "train_samples": int(len(tr)),
        "val_samples": int(len(va)),
        "samples": int(m),
        "train_seconds": round(seconds, 2),
        "stopped": stopped,
        "storage_dtype": s.storage_dtype,
        "torch": str(torch.__version__),
    })
    meta.setdefault("data_hash", data_hash(x_all))
    fm = dae_from_module(model, mean, scale, meta)
    if s.normalisation == "whiten":
        fm = _fold_whitening(fm, P, P_inv)
    if s.storage_dtype == "float16":
        fm = _round_trip_float16(fm)
    _val_stats(fm, c[va] if len(va) else c[tr])
    return TrainResult(fm, history, int(best[1]), seconds, stopped)


@contextlib.contextmanager
def _torch_threads(n: int | None):
    """torch's CPU threads set to `n` (None: unchanged) for the block."""
    import torch

    old = torch.get_num_threads()
    if n:
        torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(old)


def _run_epochs(model, x_tr, x_va, to_px, s: TrainSettings, device, progress=None, keep_start: bool = False):
    """The training loop shared by `train_dae` and `fine_tune_dae`: Adam at `s.lr` with the cosine or
    plateau schedule, mini-batches of the (normalised) inputs, the squared reconstruction loss, validation
    in pixels (`to_px` maps normalised errors to pixels) after each epoch, the best epoch's weights kept
    (`keep_start`: the starting weights count as epoch 0), early stopping after `s.patience` epochs without
    gain, and `s.max_seconds` checked between batches. Returns ((val px², epoch, state, start val px²),
    history, why it stopped, seconds)."""
    import torch

    gen = torch.Generator().manual_seed(int(s.seed))
    opt = torch.optim.Adam(model.parameters(), lr=s.lr)
    sched: torch.optim.lr_scheduler.ReduceLROnPlateau | torch.optim.lr_scheduler.CosineAnnealingLR
    if s.schedule == "plateau":
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", factor=0.5,
                                                           patience=s.lr_patience, min_lr=s.min_lr)
    elif s.schedule == "cosine":
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, s.epochs), eta_min=s.min_lr)
    else:
        raise InputError(f"schedule: {s.schedule!r} is not allowed; expected 'cosine' or 'plateau'")

    def validation() -> float:
        model.eval()
        with torch.inference_mode():
            return float(torch.mean(((model(x_va) - x_va) @ to_px) ** 2))  # in pixels²

    start = validation() if keep_start else float("inf")
    best = (start, 0, copy.deepcopy(model.state_dict()) if keep_start else None)
    history = []
    t0 = time.perf_counter()
    stopped = "epochs"
    for epoch in range(1, s.epochs + 1):
        model.train()
        perm = torch.randperm(len(x_tr), generator=gen).to(device)
        total, count = 0.0, 0
        out_of_time = False
        for i in range(0, len(perm), s.batch_size):
            if s.max_seconds is not None and i and time.perf_counter() - t0 > s.max_seconds:
                out_of_time = True  # end this epoch here (a busy machine: epochs take long)
                break
            idx = perm[i:i + s.batch_size]
            if len(idx) < 2 and s.batchnorm:
                continue  # batch-norm needs two samples
            xb = x_tr[idx]
            diff = model(xb) - xb
            loss = torch.mean(diff ** 2)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            with torch.no_grad():
                total += float(torch.mean((diff @ to_px) ** 2)) * len(idx)  # pixels²
            count += len(idx)
        val = validation()
        train_px = float(np.sqrt(total / max(count, 1)))
        lr = opt.param_groups[0]["lr"]
        history.append((epoch, train_px, float(np.sqrt(val)), lr))
        if isinstance(sched, torch.optim.lr_scheduler.ReduceLROnPlateau):  # (schedule 'plateau')
            sched.step(val)
        else:
            sched.step()
        if val < best[0] * (1 - 1e-4):
            best = (val, epoch, copy.deepcopy(model.state_dict()))
        if progress is not None:
            progress(epoch, s.epochs, train_px, float(np.sqrt(val)), lr)
        if epoch - best[1] >= s.patience:
            stopped = f"early stop (no validation gain for {s.patience} epochs)"
            break
        if out_of_time or (s.max_seconds is not None and time.perf_counter() - t0 > s.max_seconds):
            stopped = f"time limit {s.max_seconds:g} s"
            break
    return (*best, start), history, stopped, time.perf_counter() - t0


def _fold_whitening(fm: DAEFeatures, P: np.ndarray, P_inv: np.ndarray) -> DAEFeatures:
    """The same network with x = (c − μ) P folded into the first encoder layer and c = x̂ P⁻¹ + μ into
    the last decoder layer, so the model file keeps the plain (mean, scale 1) form."""
    enc = [(w.astype(np.float64), b.astype(np.float64)) for w, b in fm.enc]
    dec = [(w.astype(np.float64), b.astype(np.float64)) for w, b in fm.dec]
    enc[0] = (P @ enc[0][0], enc[0][1])
    dec[-1] = (dec[-1][0] @ P_inv, dec[-1][1] @ P_inv)
    return DAEFeatures(fm.mean, 1.0, enc, dec, fm.meta)


def _round_trip_float16(fm: DAEFeatures) -> DAEFeatures:
    """The model as it will be after float16 storage of its weights (so reported accuracy is true);
    falls back to float32 storage if a weight does not fit float16."""
    st = fm.state()
    if not all(np.all(np.isfinite(v)) for k, v in st.items() if k.endswith("_w")):
        fm.meta["storage_dtype"] = "float32"
        return fm
    return DAEFeatures.from_state(st, fm.meta)


def fit_pca(centerlines: np.ndarray, k: int, meta: dict | None = None, seed: int = 0,
            val_fraction: float = 0.1) -> PCAFeatures:
    """PCA baseline fitted on the same training split as the DAE would use."""
    c = np.asarray(centerlines, dtype=np.float64)
    tr, va = split_blocks(len(c), val_fraction, seed)
    meta = dict(meta or {})
    meta.setdefault("data_hash", data_hash(c.reshape(len(c), -1)))
    meta.update({"train_samples": int(len(tr)), "val_samples": int(len(va)), "samples": int(len(c)),
                 "seed": int(seed)})
    fm = PCAFeatures.fit(c[tr], k, meta)
    _val_stats(fm, c[va] if len(va) else c[tr])
    return fm


def _val_stats(fm, c_val: np.ndarray) -> None:
    """Validation reconstruction error (mean per-point px): mean, p95, p99, max, in the meta —
    what a loop can set its out-of-training-data threshold from."""
    e = fm.reconstruction_error(c_val)
    fm.meta.update({"val_mean_px": float(e.mean()), "val_p95_px": float(np.percentile(e, 95)),
                    "val_p99_px": float(np.percentile(e, 99)), "val_max_px": float(e.max())})


def fine_tune_dae(fm: DAEFeatures, centerlines: np.ndarray, settings: TrainSettings, meta: dict | None = None,
                  progress=None, record: str = "fine_tuned") -> TrainResult:
    """Refine a trained DAE (e.g. one made in simulation, `rodservo.learning.from_sim`) on (M, N, 2)
    centerlines: the model's own layers (batch-norm already folded) as a plain MLP, re-expressed in the
    new data's whitened coordinates (x_n = (c − μ) P, as `train_dae` trains: the first layer takes x_n,
    the last gives x̂_n, so Adam's steps have the scale they had in training), trained from its weights
    (`settings.lr`, cosine to `min_lr`) on the same block split with the same loss, the best validation
    epoch kept, then folded back (`_fold_whitening`). The architecture and p of `fm` stay; its meta is
    carried over, updated with `meta`, with `record` (``fine_tuned``) saying what it started from."""
    import torch
    import torch.nn as nn

    s = settings
    c = np.asarray(centerlines, dtype=np.float64)
    m, n_points = len(c), c.shape[1]
    if n_points != fm.n_points:
        raise InputError(f"fine-tune: data has N = {n_points} points, the model N = {fm.n_points}")
    x_all = c.reshape(m, -1)
    tr, va = split_blocks(m, s.val_fraction, s.seed)
    mu, P, P_inv = whitening(x_all[tr], s.whiten_floor_px)
    enc = [(np.asarray(w, np.float64), np.asarray(b, np.float64)) for w, b in fm.enc]
    dec = [(np.asarray(w, np.float64), np.asarray(b, np.float64)) for w, b in fm.dec]
    w0, b0 = enc[0]  # h = ((c − m)/σ) W0 + b0 with c − m = x_n P⁻¹ + μ − m
    enc[0] = (P_inv @ w0 / fm.scale, b0 + ((mu - fm.mean) / fm.scale) @ w0)
    wl, bl = dec[-1]  # x̂_n = (ĉ − μ) P with ĉ = (h WL + bL) σ + m
    dec[-1] = (wl * fm.scale @ P, (bl * fm.scale + fm.mean - mu) @ P)
    with _torch_threads(s.threads):
        torch.manual_seed(s.seed)

        def mlp(layers):
            mods = []
            for i, (w, b) in enumerate(layers):
                lin = nn.Linear(w.shape[0], w.shape[1])
                with torch.no_grad():
                    lin.weight.copy_(torch.as_tensor(np.asarray(w, np.float32).T))
                    lin.bias.copy_(torch.as_tensor(np.asarray(b, np.float32)))
                mods.append(lin)
                if i < len(layers) - 1:
                    mods.append(nn.ReLU())
            return nn.Sequential(*mods)

        enc_m, dec_m = mlp(enc), mlp(dec)
        model = nn.Sequential(enc_m, dec_m)
        xn = torch.as_tensor((x_all - mu) @ P, dtype=torch.float32)
        to_px = torch.as_tensor(P_inv, dtype=torch.float32)
        x_tr, x_va = xn[torch.as_tensor(tr)], (xn[torch.as_tensor(va)] if len(va) else xn[torch.as_tensor(tr)])
        settings_ft = dataclasses.replace(s, batchnorm=False, schedule="cosine")
        best, history, stopped, seconds = _run_epochs(model, x_tr, x_va, to_px, settings_ft, torch.device("cpu"),
                                                      progress, keep_start=True)
        before = float(np.sqrt(best[3]))
        model.load_state_dict(best[2])

    def layers(seq):
        return [(mod.weight.detach().double().numpy().T.copy(), mod.bias.detach().double().numpy().copy())
                for mod in seq if isinstance(mod, nn.Linear)]

    out_meta = dict(fm.meta)
    out_meta.update(dict(meta or {}))
    out_meta[record] = {"from_data_hash": fm.meta.get("data_hash"), "from_source": fm.meta.get("source"),
                        "samples": int(m), "train_samples": int(len(tr)), "val_samples": int(len(va)),
                        "epochs_run": len(history), "best_epoch": int(best[1]), "lr": float(s.lr),
                        "seconds": round(seconds, 2), "stopped": stopped, "val_rms_px_before": before}
    out_meta.update({"data_hash": data_hash(x_all), "val_rms_px": float(np.sqrt(best[0])), "storage_dtype": "float32",
                     "train_seconds": round(seconds, 2), "epochs_run": len(history), "best_epoch": int(best[1]),
                     "samples": int(m), "train_samples": int(len(tr)), "val_samples": int(len(va))})
    out = _fold_whitening(DAEFeatures(mu, 1.0, layers(enc_m), layers(dec_m), out_meta), P, P_inv)
    _val_stats(out, c[va] if len(va) else c[tr])
    return TrainResult(out, history, int(best[1]), seconds, stopped)
