"""`rodservo bench features`: the paper's Table I (DAE vs PCA reconstruction, p = 2..9).

For each p a DAE is trained (the same trainer as `rodservo train`, fewer epochs by default so
the whole table takes minutes on two cores) and compared on held-out shapes — shapes from
random walks that no training sample came from — with PCA at k = 2 (the paper's comparison)
and at k = p (the fair one). Two error measures, both in pixels, averaged over the test shapes:

* mean per-point distance  (1/N) Σ_i ‖c_i − ĉ_i‖   (the project's unit, as T3), and
* whole-vector norm        ‖c̄ − ĉ‖₂ over the 2N coordinates (the paper's ‖c̄ − ĉ‖).

The default (12 000 fresh simulated samples, 40 epochs per DAE) is the quick version
(about 6 CPU-minutes on two cores). The paper-sized run trains on a collected 40 000-sample set
(last chunk held out for the test shapes):
``rodservo bench features --data data/sim40k --samples 40000 --epochs 45``
(about 12 minutes on two idle cores; at the quick setting the DAEs are undertrained and lose
to PCA from p = 6 on).

Encoder inference time per frame (one centerline, the loop's call) is measured for the numpy
inference path (`DAEFeatures.encode`, batch-norm folded) and, for comparison, for the torch
module under `inference_mode` with one thread.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", help="config file (default: the packaged simulated config)")
    parser.add_argument("--data", help="dataset folder to train on (default: collect --samples simulated samples)")
    parser.add_argument("--samples", type=int, default=12000, help="training samples (default 12000)")
    parser.add_argument("--test", type=int, default=100, help="held-out test shapes (paper: 100)")
    parser.add_argument("--p", default="2-9", help="feature dimensions, e.g. '2-9' or '4,6' (default 2-9)")
    parser.add_argument("--epochs", type=int, default=40,
                        help="epochs per DAE (cosine learning-rate schedule over them; default 40)")
    parser.add_argument("--patience", type=int, default=25, help="early-stopping patience (epochs)")
    parser.add_argument("--batchnorm", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--normalise", choices=["scalar", "whiten"], default="scalar",
                        help="DAE input normalisation (as 'rodservo train --normalise'; default scalar, the paper's)")
    from rodservo.learning import DEFAULT_WHITEN_FLOOR_PX

    parser.add_argument("--whiten-floor-px", type=float, default=DEFAULT_WHITEN_FLOOR_PX,
                        help=f"with --normalise whiten (default {DEFAULT_WHITEN_FLOOR_PX:g}, as 'rodservo train')")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None, help="torch threads for training (default: torch's)")
    parser.add_argument("--timing-frames", type=int, default=3000, help="frames timed per encoder")
    parser.add_argument("--json", help="also write the results to this JSON file")


def _parse_ps(text: str) -> list[int]:
    from rodservo.errors import InputError

    try:
        out: list = []
        for part in text.split(","):
            if "-" in part:
                a, b = part.split("-")
                out.extend(range(int(a), int(b) + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise InputError(f"--p: {text!r} is not allowed; expected e.g. '2-9' or '4,6'") from None
    if not out or min(out) < 1:
        raise InputError(f"--p: {text!r} is not allowed; dimensions must be >= 1")
    return out


def errors_px(c: np.ndarray, rec: np.ndarray) -> tuple[float, float]:
    """(mean per-point distance, mean whole-vector norm) in pixels over a batch."""
    d = c - rec
    return float(np.linalg.norm(d, axis=2).mean()), float(np.linalg.norm(d.reshape(len(d), -1), axis=1).mean())


def time_encoder(fm, frames: np.ndarray, n: int) -> tuple[float, float]:
    """(median, p99) seconds of fm.encode on single frames."""
    for c in frames[:50]:
        fm.encode(c)
    ts = np.empty(n)
    m = len(frames)
    for i in range(n):
        c = frames[i % m]
        t0 = time.perf_counter()
        fm.encode(c)
        ts[i] = time.perf_counter() - t0
    return float(np.median(ts)), float(np.percentile(ts, 99))


def time_torch_encoder(fm, frames: np.ndarray, n: int) -> tuple[float, float]:
    """The same encoder as a torch module (folded layers), inference_mode, 1 thread."""
    import torch

    layers: list = []
    for i, (w, b) in enumerate(fm.enc):
        lin = torch.nn.Linear(w.shape[0], w.shape[1])
        with torch.no_grad():
            lin.weight.copy_(torch.as_tensor(w.T))
            lin.bias.copy_(torch.as_tensor(b))
        layers.append(lin)
        if i < len(fm.enc) - 1:
            layers.append(torch.nn.ReLU())
    net = torch.nn.Sequential(*layers).eval()
    mean = torch.as_tensor(fm.mean, dtype=torch.float32)
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        def enc(c):
            with torch.inference_mode():
                x = (torch.from_numpy(np.asarray(c, np.float32).reshape(-1)) - mean) / fm.scale
                return net(x).numpy().astype(np.float64)

        for c in frames[:50]:
            enc(c)
        ts = np.empty(n)
        for i in range(n):
            t0 = time.perf_counter()
            enc(frames[i % len(frames)])
            ts[i] = time.perf_counter() - t0
    finally:
        torch.set_num_threads(old)
    return float(np.median(ts)), float(np.percentile(ts, 99))


def held_out(cfg, n_test: int, seed: int) -> np.ndarray:
    """`n_test` shapes spread along random walks of their own (chunk indices no training set uses)."""
    from rodservo.learning.collect import sim_chunk

    walk = sim_chunk(cfg, 900_000 + seed, n_test * 20, seed=seed + 12345)
    return walk.centerlines[::20][:n_test].astype(np.float64)


def run(args) -> int:

    from rodservo.config import load_config
    from rodservo.errors import InputError
    from rodservo.learning.collect import collect_arrays, limit_blas_threads
    from rodservo.learning.train import TrainSettings, fit_pca, train_dae

    ps = _parse_ps(args.p)
    cfg = load_config(args.config)
    t_start = time.perf_counter()
    blas = limit_blas_threads(1)
    if args.data:
        from rodservo.learning.dataset import load_dataset

        ds = load_dataset(args.data)
        chunks = np.unique(ds.chunk)
        if len(chunks) < 2:
            raise InputError(f"{args.data}: needs at least two chunks (the last one is held out for testing)")
        test_pool = ds.centerlines[ds.chunk == chunks[-1]].astype(np.float64)
        step = max(1, len(test_pool) // args.test)
        test = test_pool[::step][:args.test]
        train = ds.centerlines[ds.chunk != chunks[-1]][:args.samples].astype(np.float64)
        where = f"{args.data} (last chunk held out)"
    else:
        train, _, _ = collect_arrays(cfg, args.samples, seed=args.seed)
        test = held_out(cfg, args.test, args.seed)
        where = f"simulated, Config{' ' + args.config if args.config else '()'}"
    if blas:
        limit_blas_threads(blas)
    t_data = time.perf_counter() - t_start
    print(f"settings: train {len(train)} samples ({where}), test {len(test)} held-out shapes, N = {train.shape[1]}, "
          f"p = {ps}, DAE epochs <= {args.epochs} (patience {args.patience}), batch 500, Adam 1e-3 cosine, "
          f"batchnorm {'on' if args.batchnorm else 'off'}, seed {args.seed}; data in {t_data:.1f} s")

    pca2 = fit_pca(train, 2, val_fraction=0.0)
    pca2_err = errors_px(test, pca2.decode_batch(pca2.encode_batch(test)))
    rows = []
    header = (f"{'p':>2} | {'DAE pt px':>9} {'PCA k=p':>8} {'PCA k=2':>8} | {'DAE vec px':>10} {'PCA k=p':>8} "
              f"{'PCA k=2':>8} | {'enc p50 ms':>10} {'p99 ms':>7} {'torch p50':>9} | {'epochs':>6} {'train s':>7}")
    print(header)
    print("-" * len(header))
    for p in ps:
        st = TrainSettings(p=p, batchnorm=args.batchnorm, epochs=args.epochs, patience=args.patience,
                           seed=args.seed, threads=args.threads,
                           normalisation=args.normalise, whiten_floor_px=args.whiten_floor_px)
        res = train_dae(train, st)
        fm = res.model
        dae = errors_px(test, fm.decode_batch(fm.encode_batch(test)))
        pca = fit_pca(train, p, val_fraction=0.0)
        pcap = errors_px(test, pca.decode_batch(pca.encode_batch(test)))
        med, p99 = time_encoder(fm, test, args.timing_frames)
        tmed, _ = time_torch_encoder(fm, test, min(args.timing_frames, 1000))
        row = {"p": p, "dae_point_px": dae[0], "pca_p_point_px": pcap[0], "pca_2_point_px": pca2_err[0],
               "dae_vector_px": dae[1], "pca_p_vector_px": pcap[1], "pca_2_vector_px": pca2_err[1],
               "encode_median_ms": med * 1e3, "encode_p99_ms": p99 * 1e3, "torch_encode_median_ms": tmed * 1e3,
               "epochs": len(res.history), "train_s": res.seconds}
        rows.append(row)
        print(f"{p:>2} | {dae[0]:>9.3f} {pcap[0]:>8.3f} {pca2_err[0]:>8.3f} | {dae[1]:>10.2f} {pcap[1]:>8.2f} "
              f"{pca2_err[1]:>8.2f} | {med * 1e3:>10.3f} {p99 * 1e3:>7.3f} {tmed * 1e3:>9.3f} | "
              f"{len(res.history):>6} {res.seconds:>7.1f}", flush=True)
    beats_eq = [r["p"] for r in rows if r["dae_point_px"] < r["pca_p_point_px"]]
    beats_2 = [r["p"] for r in rows if r["dae_point_px"] < r["pca_2_point_px"]]
    print(f"DAE < PCA(k=p) for p in {beats_eq}; DAE < PCA(k=2) for p in {beats_2} (mean per-point px)")
    print(f"total {time.perf_counter() - t_start:.0f} s")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump({"settings": {k: v for k, v in vars(args).items() if not k.startswith("_")},
                       "train_samples": len(train), "test_shapes": len(test), "rows": rows}, fh, indent=1)
    return 0
