"""`rodservo train`: fit the DAE (paper) or PCA feature model on a collected dataset."""
from __future__ import annotations

import argparse

from rodservo.commands.common import device, input_path, integer, number, output_file, seed


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, type=input_path, help="dataset folder written by 'rodservo collect'")
    parser.add_argument("--out", required=True, type=output_file(), help="model file to write (.pt); checked before training")
    parser.add_argument("--features", choices=["dae", "pca"], default="dae", help="model kind (default dae)")
    parser.add_argument("--p", type=integer(1, 64), default=None, help="feature dimension p (default 6, the configs' features.p; the paper's is 4)")
    parser.add_argument("--k", type=integer(1, 64), default=None, help="PCA components (same as --p for --features pca)")
    parser.add_argument("--epochs", type=integer(1, 100_000), default=300, help="most epochs (early stopping ends sooner; default 300)")
    parser.add_argument("--schedule", choices=["cosine", "plateau"], default="cosine",
                        help="learning rate after the initial 0.001: cosine to 1e-5 over --epochs (default), "
                             "or halved when validation stalls")
    parser.add_argument("--patience", type=integer(1, 100_000), default=25, help="epochs without validation gain before stopping")
    parser.add_argument("--hidden", default="1200,160,128,64",
                        help="encoder hidden layer sizes (paper: 1200,160,128,64; the decoder mirrors them)")
    parser.add_argument("--batch-size", type=integer(2, 1_000_000), default=500, help="mini-batch (paper: 500)")
    parser.add_argument("--lr", type=number(0, 1, low_open=True), default=1e-3,
                        help="Adam initial learning rate, in (0, 1] (paper: 0.001)")
    parser.add_argument("--batchnorm", action=argparse.BooleanOptionalAction, default=True,
                        help="batch-norm after each hidden layer (paper's experiment; default on)")
    from rodservo.learning import DEFAULT_NORMALISATION, DEFAULT_WHITEN_FLOOR_PX

    parser.add_argument("--normalise", choices=["whiten", "scalar"], default=DEFAULT_NORMALISATION,
                        help="input normalisation: whiten (default): principal axes, each divided by its spread "
                             "(at least --whiten-floor-px), so the encoder resolves every shape mode; or scalar: "
                             "(c − mean)/std (better reconstruction for p below the shape's degrees of freedom)")
    parser.add_argument("--whiten-floor-px", type=number(0, 1e6, low_open=True), default=DEFAULT_WHITEN_FLOOR_PX,
                        help="with --normalise whiten: spreads below this [px] are not amplified "
                             f"(default {DEFAULT_WHITEN_FLOOR_PX:g})")
    parser.add_argument("--val-fraction", type=number(0, 0.9), default=0.1, help="held-out validation share (default 0.1)")
    parser.add_argument("--device", type=device, default="cpu", help="cpu (default), or cuda / cuda:N where CUDA is there")
    parser.add_argument("--threads", type=integer(1, 1024), default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--seed", type=seed, default=0, help="seed: same data + seed → same model")
    parser.add_argument("--samples", type=integer(1, 2 ** 31 - 1), default=None, help="use only the first this many samples")
    parser.add_argument("--float16", action="store_true", help="store weights as float16 (half the file size)")
    parser.add_argument("--max-minutes", type=number(0, 10_080, low_open=True), default=None,
                        help="stop training after this long (at most a week)")
    parser.add_argument("--config", type=input_path, help="check the data against this config (N, image size) before training")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--prior", action=argparse.BooleanOptionalAction, default=True,
                        help="store the Jacobian prior (J_0 from this data, so the servo need not explore) "
                             "in the model file (default on)")
    parser.add_argument("--prior-only", metavar="MODEL", type=input_path,
                        help="train nothing: fit the Jacobian prior on --data for the model file MODEL and write "
                             "MODEL with it to --out (the weights stay bit-identical)")


def run(args) -> int:
    import time

    from rodservo.models import save_feature_map
    from rodservo.errors import InputError
    from rodservo.learning.dataset import load_dataset
    from rodservo.learning.train import TrainSettings, fit_pca

    p = args.p if args.p is not None else (args.k if args.k is not None else 6)
    if args.p is not None and args.k is not None and args.p != args.k:
        raise InputError(f"--p {args.p} and --k {args.k} disagree; give one")
    if not 1 <= p <= 64:
        raise InputError(f"--p: {p} is not allowed; expected 1..64")
    if not args.whiten_floor_px > 0:
        raise InputError(f"--whiten-floor-px: {args.whiten_floor_px} is not allowed; expected > 0")
    if args.epochs < 1 or args.batch_size < 2 or not 0 <= args.val_fraction < 0.9 or args.lr <= 0:
        raise InputError("--epochs >= 1, --batch-size >= 2, 0 <= --val-fraction < 0.9 and --lr > 0 are required")
    try:
        hidden = tuple(int(h) for h in args.hidden.split(","))
    except ValueError:
        hidden = ()
    if not hidden or min(hidden) < 1 or max(hidden) > MAX_HIDDEN or len(hidden) > MAX_LAYERS:
        raise InputError(f"--hidden: {args.hidden[:60]!r} is not allowed; expected 1 to {MAX_LAYERS} sizes from 1 to "
                         f"{MAX_HIDDEN}, like 1200,160,128,64")
    t0 = time.perf_counter()
    ds = load_dataset(args.data, limit=args.samples)
    _check_finite_data(ds, args.data)
    cfg = None
    if args.config:
        from rodservo.config import load_config

        cfg = load_config(args.config)
        if ds.n_points != cfg.perception.n_points:
            raise InputError(f"{args.data}: data has N = {ds.n_points} points, {args.config} asks for "
                             f"perception.n_points = {cfg.perception.n_points}")
        size = ds.meta.get("image_size")
        if size and list(size) != [cfg.camera.width, cfg.camera.height]:
            raise InputError(f"{args.data}: data is from {size[0]}x{size[1]} images, {args.config} has "
                             f"{cfg.camera.width}x{cfg.camera.height}")
    meta = {k: ds.meta[k] for k in ("image_size", "camera", "source", "driver", "rod", "n_arms") if k in ds.meta}
    meta["data"] = str(args.data)
    print(f"data: {len(ds)} samples, N = {ds.n_points}, from {args.data} (loaded in {time.perf_counter() - t0:.1f} s)")
    if args.prior_only:
        return _prior_only(args, ds, cfg)
    if args.features == "pca":
        fm = fit_pca(ds.centerlines, p, meta, seed=args.seed, val_fraction=args.val_fraction)
        save_feature_map(fm, args.out, jacobian_prior=_fit_prior(args, ds, fm, cfg))
        print(f"PCA k = {p}: validation mean per-point error {fm.meta['val_mean_px']:.3f} px → {args.out}")
        return _verdict(args, fm, len(ds), cfg)
    settings = TrainSettings(p=p, hidden=hidden, batchnorm=args.batchnorm, epochs=args.epochs, batch_size=args.batch_size,
                             lr=args.lr, val_fraction=args.val_fraction, patience=args.patience, schedule=args.schedule, seed=args.seed,
                             device=args.device, threads=args.threads,
                             storage_dtype="float16" if args.float16 else "float32",
                             normalisation=args.normalise, whiten_floor_px=args.whiten_floor_px,
                             max_seconds=args.max_minutes * 60 if args.max_minutes else None)
    res = _train_with_bar(ds.centerlines, settings, meta, not args.no_progress)
    save_feature_map(res.model, args.out, jacobian_prior=_fit_prior(args, ds, res.model, cfg))
    m = res.model.meta
    print(f"DAE p = {p}: {m['epochs_run']} epochs in {res.seconds:.1f} s ({res.stopped}); best epoch {res.best_epoch}, "
          f"validation RMS {m['val_rms_px']:.3f} px, mean per-point error {m['val_mean_px']:.3f} px → {args.out}")
    return _verdict(args, res.model, len(ds), cfg)


def _verdict(args, fm, n_samples: int, cfg) -> int:
    """Whether `run` will take the model just written (rodservo.learning.verdict), and the next command."""
    import sys

    from rodservo.learning.verdict import next_command, model_verdict

    v = model_verdict(fm.meta, n_samples, cfg.features.max_reconstruction_px if cfg else None, fm.kind)
    print(v.line, file=sys.stderr)
    print(f"next: {next_command(v, args, n_samples, fm.meta, fm.kind)}", file=sys.stderr)
    return 0 if v.usable else 1


MAX_HIDDEN = 16384  # units per hidden layer (the paper's widest: 1200)
MAX_LAYERS = 16


def _check_finite_data(ds, where) -> None:
    """Refuse a dataset with NaN or inf centerlines or poses (InputError, before training)."""
    import numpy as np

    from rodservo.errors import InputError

    for name, a in (("centerlines", ds.centerlines), ("poses", ds.poses)):
        bad = ~np.isfinite(np.asarray(a, dtype=float).reshape(len(a), -1)).all(axis=1)
        if bad.any():
            raise InputError(f"{where}: {int(bad.sum())} of {len(a)} samples have non-finite {name} (NaN or inf; "
                             f"the first is sample {int(np.argmax(bad))}); collect again or remove them")


def _fit_prior(args, ds, fm, cfg):
    """The Jacobian prior of `fm` on the dataset (None with --no-prior), with a line saying so."""
    if not args.prior:
        return None
    import time

    from rodservo.learning.prior import data_saturation, fit_jacobian_prior

    t0 = time.perf_counter()
    prior = fit_jacobian_prior(ds.centerlines, ds.poses, fm, data_saturation(cfg),
                               meta={"data": str(args.data), "source": ds.meta.get("source")})
    m = prior.meta
    print(f"Jacobian prior: {m['kept']} of {m['samples']} samples, {m['n_modes']} shape modes "
          f"(residual {m['modes_residual_px']:.3f} px), fitted in {time.perf_counter() - t0:.1f} s")
    return prior


def _prior_only(args, ds, cfg) -> int:
    """--prior-only MODEL: the prior for an existing model, the model's weights untouched."""
    from rodservo.errors import InputError
    from rodservo.models import add_jacobian_prior, load_feature_map

    if not args.prior:
        raise InputError("--prior-only and --no-prior contradict each other; give one")
    fm = load_feature_map(args.prior_only)
    prior = _fit_prior(args, ds, fm, cfg)
    trained_on = fm.meta.get("data_hash")
    if trained_on and trained_on != prior.meta["data_hash"]:
        print(f"note: {args.prior_only} was trained on data {trained_on}, the prior is fitted on "
              f"{prior.meta['data_hash']} (recorded in the prior)")
    add_jacobian_prior(args.prior_only, prior, args.out)
    print(f"{args.prior_only} + Jacobian prior → {args.out}")
    return 0


def _train_with_bar(c, settings, meta, show):
    from rodservo.learning.train import train_dae

    import sys

    if not show:
        return train_dae(c, settings, meta)
    if not sys.stdout.isatty():  # a log file: a line every 10 epochs
        def line(epoch, epochs, tr, va, lr):
            if epoch % 10 == 0 or epoch == 1:
                print(f"epoch {epoch}/{epochs}: train {tr:.3f} px, val {va:.3f} px (RMS), lr {lr:.0e}", flush=True)

        return train_dae(c, settings, meta, line)
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    with Progress(TextColumn("[bold]train DAE"), BarColumn(), MofNCompleteColumn(), TextColumn("epochs"),
                  TextColumn("train {task.fields[tr]} px  val {task.fields[va]} px  lr {task.fields[lr]}"),
                  TimeElapsedColumn(), TimeRemainingColumn()) as bar:
        task = bar.add_task("train", total=settings.epochs, tr="-", va="-", lr="-")

        def progress(epoch, epochs, tr, va, lr):
            bar.update(task, completed=epoch, tr=f"{tr:.3f}", va=f"{va:.3f}", lr=f"{lr:.0e}")

        return train_dae(c, settings, meta, progress)
