"""`rodservo train`: fit the DAE (paper) or PCA feature model on a collected dataset."""
from __future__ import annotations

import argparse

from rodservo.commands.common import device, input_path, integer, number, output_file, seed

DEFAULT_HIDDEN_ARG = "1200,160,128,64"
# the wall-clock safety caps [min]: far above what the epochs take (300 epochs on 40 000 samples: about 8 min on a
# quiet 2-core PC, 30 epochs --from-sim: under 1 min), so that only a stalled or starved machine meets them
SAFETY_CAP_MINUTES = {"data": 120.0, "from-sim": 30.0}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=input_path, help="dataset folder written by 'rodservo collect' (not with "
                                                        "--from-sim)")
    parser.add_argument("--out", required=True, type=output_file(), help="model file to write (.pt); checked before "
                                                                         "training")
    parser.add_argument("--features", choices=["dae", "pca"], default="dae", help="model kind (default dae)")
    parser.add_argument("--p", type=integer(1, 64), default=None, help="feature dimension p (default 6, the configs' "
                                                                       "features.p; the paper's is 4)")
    parser.add_argument("--k", type=integer(1, 64), default=None, help="PCA components (same as --p for --features "
                                                                       "pca)")
    parser.add_argument("--epochs", type=integer(1, 100_000), default=None,
                        help="most epochs (early stopping ends sooner; default 300, 30 with --from-sim, 20 with "
                             "--init)")
    parser.add_argument("--schedule", choices=["cosine", "plateau"], default="cosine",
                        help="learning rate after the initial 0.001: cosine to 1e-5 over --epochs (default), "
                             "or halved when validation stalls")
    parser.add_argument("--patience", type=integer(1, 100_000), default=25, help="epochs without validation gain "
                                                                                 "before stopping")
    parser.add_argument("--hidden", default=DEFAULT_HIDDEN_ARG,
                        help="encoder hidden layer sizes (paper: 1200,160,128,64; the decoder mirrors them)")
    parser.add_argument("--batch-size", type=integer(2, 1_000_000), default=None,
                        help="mini-batch (paper and default: 500; 100 with --init)")
    parser.add_argument("--lr", type=number(0, 1, low_open=True), default=None,
                        help="Adam initial learning rate, in (0, 1] (paper and default: 0.001; 3e-5 with --init)")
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
    parser.add_argument("--val-fraction", type=number(0, 0.9), default=0.1, help="held-out validation share (default "
                                                                                 "0.1)")
    parser.add_argument("--device", type=device, default="cpu", help="cpu (default), or cuda / cuda:N where CUDA is "
                                                                     "there")
    parser.add_argument("--threads", type=integer(1, 1024), default=None,
                        help="torch CPU threads (default 1: the same model on every PC, and on a busy one 6x faster "
                             "than two threads fighting over its cores, measured; more on a quiet many-core PC)")
    parser.add_argument("--seed", type=seed, default=0, help="seed: same data + seed → same model")
    parser.add_argument("--samples", type=integer(1, 2 ** 31 - 1), default=None, help="use only the first this many "
                                                                                      "samples")
    parser.add_argument("--float16", action="store_true", help="store weights as float16 (half the file size)")
    parser.add_argument("--max-minutes", type=number(0, 10_080, low_open=True), default=None,
                        help="a wall-clock safety cap, at most a week (default: "
                             f"{SAFETY_CAP_MINUTES['data']:g} min, {SAFETY_CAP_MINUTES['from-sim']:g} with "
                             "--from-sim): the epochs decide how long training runs, so the model is the same on a "
                             "quiet or a busy PC; a cap that cuts training short says so and exits 3 (the best "
                             "epoch's weights written)")
    parser.add_argument("--config", type=input_path, help="check the data against this config (N, image size) before "
                                                          "training")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                        help="override a config key, as on every other command (YAML value), e.g. --set "
                             "rod.length=0.55; applies to --config (the packaged sim.yaml with --from-sim, the "
                             "defaults with --data)")
    parser.add_argument("--prior", action=argparse.BooleanOptionalAction, default=True,
                        help="store the Jacobian prior (J_0 from this data, so the servo need not explore) "
                             "in the model file (default on)")
    parser.add_argument("--prior-only", metavar="MODEL", type=input_path,
                        help="train nothing: fit the Jacobian prior on --data for the model file MODEL and write "
                             "MODEL with it to --out (the weights stay bit-identical)")
    parser.add_argument("--from-sim", action="store_true",
                        help="no data, no arm motion: train the DAE on simulated shapes of the rod measured in the "
                             "frame (--rod-length-px, else perception.expected_length_px, else one frame of the "
                             "config's camera), the camera's placement, tilt and lens randomised; --config gives the "
                             "rod's length in metres, the workspace and the gripper-distance limits")
    parser.add_argument("--rod-length-px", type=float, default=None,
                        help="with --from-sim: the rod's length in the image [px] (rodservo snapshot --tune prints it)")
    parser.add_argument("--init", metavar="MODEL", type=input_path,
                        help="with --data: fine-tune this DAE model file (e.g. one made --from-sim) on the data "
                             "instead of training from scratch (lr 3e-5, batch 100, 20 epochs by default); the data "
                             "also gives the prior")


def run(args) -> int:
    import time

    from rodservo.errors import InputError
    from rodservo.learning.dataset import load_dataset
    from rodservo.learning.train import TrainSettings, fit_pca

    if args.from_sim == bool(args.data):
        raise InputError("give --data DIR (a collection) or --from-sim (no collection), one of them")
    if args.init and (args.features == "pca" or args.prior_only):
        raise InputError("--init fine-tunes a DAE; --features pca and --prior-only train none")
    if args.epochs is None:
        args.epochs = 30 if args.from_sim else (20 if args.init else 300)
    if args.batch_size is None:
        args.batch_size = 100 if (args.init and not args.from_sim) else 500
    p = args.p if args.p is not None else (args.k if args.k is not None else 6)
    if args.p is not None and args.k is not None and args.p != args.k:
        raise InputError(f"--p {args.p} and --k {args.k} disagree; give one")
    if not 1 <= p <= 64:
        raise InputError(f"--p: {p} is not allowed; expected 1..64")
    if not args.whiten_floor_px > 0:
        raise InputError(f"--whiten-floor-px: {args.whiten_floor_px} is not allowed; expected > 0")
    if (args.epochs < 1 or args.batch_size < 2 or not 0 <= args.val_fraction < 0.9
            or (args.lr is not None and args.lr <= 0)):
        raise InputError("--epochs >= 1, --batch-size >= 2, 0 <= --val-fraction < 0.9 and --lr > 0 are required")
    try:
        hidden = tuple(int(h) for h in args.hidden.split(","))
    except ValueError:
        hidden = ()
    if not hidden or min(hidden) < 1 or max(hidden) > MAX_HIDDEN or len(hidden) > MAX_LAYERS:
        raise InputError(f"--hidden: {args.hidden[:60]!r} is not allowed; expected 1 to {MAX_LAYERS} sizes from 1 to "
                         f"{MAX_HIDDEN}, like 1200,160,128,64")
    if args.from_sim:
        return _from_sim(args, p, hidden)
    t0 = time.perf_counter()
    ds = load_dataset(args.data, limit=args.samples)
    _check_finite_data(ds, args.data)
    cfg = None
    if args.config or args.overrides:
        cfg = _config(args, args.config)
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
        _save(fm, args.out, _fit_prior(args, ds, fm, cfg))
        print(f"PCA k = {p}: validation mean per-point error {fm.meta['val_mean_px']:.3f} px → {args.out}")
        return _verdict(args, fm, len(ds), cfg, ds.meta)
    settings = TrainSettings(p=p, hidden=hidden, batchnorm=args.batchnorm, epochs=args.epochs,
                             batch_size=args.batch_size, lr=args.lr or 1e-3, val_fraction=args.val_fraction,
                             patience=args.patience, schedule=args.schedule, seed=args.seed,
                             device=args.device, threads=args.threads or 1,
                             storage_dtype="float16" if args.float16 else "float32",
                             normalisation=args.normalise, whiten_floor_px=args.whiten_floor_px,
                             max_seconds=_cap_seconds(args, "data"))
    if args.init:
        return _fine_tune(args, ds, settings, meta, cfg)
    res = _train_with_bar(ds.centerlines, settings, meta, not args.no_progress)
    _save(res.model, args.out, _fit_prior(args, ds, res.model, cfg))
    m = res.model.meta
    print(f"DAE p = {p}: {m['epochs_run']} epochs in {res.seconds:.1f} s ({res.stopped}); best epoch {res.best_epoch}, "
          f"validation RMS {m['val_rms_px']:.3f} px, mean per-point error {m['val_mean_px']:.3f} px → {args.out}")
    code = _verdict(args, res.model, len(ds), cfg, ds.meta)
    return _capped(args, res, settings) or code


def _cap_seconds(args, kind: str) -> float:
    """The wall-clock safety cap [s]: --max-minutes, else the default for `kind` ('data', 'from-sim')."""
    return 60.0 * (args.max_minutes if args.max_minutes else SAFETY_CAP_MINUTES[kind])


def _capped(args, res, settings) -> int:
    """0 when the epochs (or early stopping) ended training; when the wall-clock safety cap cut it short, one
    line saying so (the model then depends on the PC's speed and load) and 3, the time-limit exit."""
    import sys

    if not str(res.stopped).startswith("time limit"):
        return 0
    ran = res.model.meta.get("epochs_run", len(res.history))
    print(f"rodservo: train: the wall-clock safety cap ({settings.max_seconds / 60:g} min, --max-minutes) cut "
          f"training short after {ran} of {settings.epochs} epochs: this model depends on the PC's speed and load "
          f"(the epochs decide it otherwise); the best epoch's weights are in {args.out}; train again on a quieter "
          f"PC or with a larger --max-minutes", file=sys.stderr)
    return 3


def _save(fm, out, prior=None) -> None:
    """save_feature_map, with the line a failed write (a full disk) gives: the model at `out` before stays."""
    from pathlib import Path

    from rodservo.errors import WriteError
    from rodservo.models import save_feature_map

    existed = Path(out).is_file()
    try:
        save_feature_map(fm, out, jacobian_prior=prior)
    except WriteError as exc:
        kept = f"the model already at {out} is unchanged" if existed else "nothing was written"
        raise WriteError(f"train: {exc}; {kept} (the trained weights are lost: free some space and train "
                         f"again)") from None


def _verdict(args, fm, n_samples: int, cfg, data_meta: dict | None = None) -> int:
    """Whether `run` will take the model just written (rodservo.learning.verdict), and the next command (with
    the device options the data was collected with, `data_meta['collected_with']`)."""
    import sys

    from rodservo.learning.verdict import model_verdict, next_command

    v = model_verdict(fm.meta, n_samples, cfg.features.max_reconstruction_px if cfg else None, fm.kind)
    print(v.line, file=sys.stderr)
    carried = (data_meta or {}).get("collected_with")
    print(f"next: {next_command(v, args, n_samples, fm.meta, fm.kind, carried)}", file=sys.stderr)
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


def _train_with_bar(c, settings, meta, show, init=None):
    import functools
    import sys

    from rodservo.learning.from_sim import train_on

    train_dae = functools.partial(train_on, init=init)  # from scratch, or from init's weights
    if not show:
        return train_dae(c, settings, meta)
    if not sys.stdout.isatty():  # a log file: a line every 10 epochs
        def line(epoch, epochs, tr, va, lr):
            if epoch % 10 == 0 or epoch == 1:
                print(f"epoch {epoch}/{epochs}: train {tr:.3f} px, val {va:.3f} px (RMS), lr {lr:.0e}", flush=True)

        return train_dae(c, settings, meta, progress=line)
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    with Progress(TextColumn("[bold]train DAE"), BarColumn(), MofNCompleteColumn(), TextColumn("epochs"),
                  TextColumn("train {task.fields[tr]} px  val {task.fields[va]} px  lr {task.fields[lr]}"),
                  TimeElapsedColumn(), TimeRemainingColumn()) as bar:
        task = bar.add_task("train", total=settings.epochs, tr="-", va="-", lr="-")

        def progress(epoch, epochs, tr, va, lr):
            bar.update(task, completed=epoch, tr=f"{tr:.3f}", va=f"{va:.3f}", lr=f"{lr:.0e}")

        return train_dae(c, settings, meta, progress=progress)


def _config(args, path):
    """The config at `path` (None: the defaults) with the command line's --set overrides, validated."""
    if not args.overrides:
        from rodservo.config import load_config

        return load_config(path) if path else None
    import argparse

    from rodservo.commands.common import load_with_overrides

    return load_with_overrides(argparse.Namespace(**{**vars(args), "config": path}), resolve_hosts=False)


def _from_sim(args, p, hidden) -> int:
    """--from-sim: simulate the measured rod's shapes and train the DAE on them (no arm motion); then the
    verdict (`rodservo.learning.verdict.from_sim_verdict`): exit 1 when `run` would not take the model."""
    import sys
    import time

    import numpy as np

    from rodservo.errors import InputError
    from rodservo.learning import from_sim
    from rodservo.learning.train import TrainSettings

    if args.features != "dae" or args.prior_only:
        raise InputError("--from-sim trains a DAE; --features pca and --prior-only need --data")
    t_start = time.perf_counter()
    cfg = _config(args, args.config or "sim.yaml")
    length, where = from_sim.rod_length_px_for(cfg, args.rod_length_px)
    width, placement, first = cfg.perception.expected_width_px, None, None
    if length is None:
        length, width, first = from_sim.measure_rod(cfg)
        placement = from_sim.placement_from_frame(cfg, first)
        where = f"measured in the first frames of camera '{cfg.camera.driver}'"
    from_sim.check_length(cfg, length)
    samples = args.samples or from_sim.DEFAULT_SAMPLES
    print(f"from-sim: rod {length:.1f} px long in the image ({where}), {cfg.rod.length:g} m (rod.length): "
          f"{length / cfg.rod.length:.0f} px/m; {samples} simulated shapes in the workspace and gripper-distance "
          f"limits of {args.config or 'sim.yaml'}", flush=True)
    t0 = time.perf_counter()
    done = [0]

    def sim_line(k):
        done[0] += k
        if not args.no_progress and done[0] % 5000 == 0:
            print(f"simulate: {done[0]}/{samples} shapes ({time.perf_counter() - t0:.1f} s)", flush=True)

    c, _, meta = from_sim.training_set(cfg, length, samples=samples, seed=args.seed, length_from=where,
                                       rod_width_px=width, progress=sim_line, placement=placement)
    fs = meta["from_sim"]
    print(f"simulate: {len(c)} shapes, camera and pipeline randomised, in {time.perf_counter() - t0:.1f} s; "
          f"placement: {fs['placement']} (table point ({fs['center'][0]:.3f}, {fs['center'][1]:.3f}) m at the "
          f"image centre, yaw {fs['yaw']:.3f} rad)", flush=True)
    from rodservo.models import load_feature_map

    scratch = args.hidden != DEFAULT_HIDDEN_ARG  # another architecture: from scratch
    init = load_feature_map(args.init) if args.init else (None if scratch else from_sim.warm_start_model(p))
    if init is not None and init.kind != "dae":
        raise InputError(f"--init {args.init}: a {init.kind!r} model; only a DAE can be trained on further")
    settings = TrainSettings(p=p, hidden=hidden, batchnorm=args.batchnorm, epochs=args.epochs,
                             batch_size=args.batch_size, lr=args.lr or (from_sim.DEFAULT_LR if init else 1e-3),
                             val_fraction=args.val_fraction, patience=args.patience, schedule=args.schedule,
                             seed=args.seed, device=args.device, threads=args.threads or 1,
                             storage_dtype="float16" if args.float16 else "float32", normalisation=args.normalise,
                             whiten_floor_px=args.whiten_floor_px, max_seconds=_cap_seconds(args, "from-sim"))
    meta["data"] = "simulation"
    print(f"train: from the weights of {args.init or 'the packaged DAE'} (it knows the rod's shapes, not this rod or "
          f"camera)" if init is not None else "train: from scratch", flush=True)
    res = _train_with_bar(c, settings, meta, not args.no_progress, init)
    _save(res.model, args.out)
    m = res.model.meta
    print(f"DAE p = {p} from simulation: {m['epochs_run']} epochs in {res.seconds:.1f} s ({res.stopped}); "
          f"validation mean per-point error {m['val_mean_px']:.3f} px (p95 {m['val_p95_px']:.3f}, "
          f"p99 {m['val_p99_px']:.3f}); total {time.perf_counter() - t_start:.1f} s → {args.out}")
    from rodservo.learning.verdict import from_sim_verdict

    first_err = None if first is None else float(res.model.reconstruction_error(np.asarray(first)[None])[0])
    v = from_sim_verdict(m, len(c), cfg.features.max_reconstruction_px, first_err)
    print(v.line, file=sys.stderr)
    from rodservo.streams import shell_word

    conf = f" --config {shell_word(args.config)}" if args.config else ""
    capped = _capped(args, res, settings)
    if not v.usable:
        return capped or 1
    print(f"next: rodservo run{conf} --set {shell_word(f'features.model={args.out}')}   (J0 from the simulator, "
          f"servoing from the first cycle where its first steps confirm it, else by exploration: no arm data yet; "
          f"later a short 'rodservo collect' and 'rodservo train --data DIR --init {shell_word(args.out)}' refine it)",
          file=sys.stderr)
    return capped


def _fine_tune(args, ds, settings, meta, cfg) -> int:
    """--init MODEL: refine MODEL on the data (and fit the data's Jacobian prior)."""
    import dataclasses

    from rodservo.controller.features import DAEFeatures
    from rodservo.errors import InputError
    from rodservo.learning.train import fine_tune_dae
    from rodservo.models import load_feature_map

    fm = load_feature_map(args.init)
    if not isinstance(fm, DAEFeatures):
        raise InputError(f"--init {args.init}: a {fm.kind!r} model; only a DAE can be fine-tuned")
    if args.p is not None and args.p != fm.p:
        raise InputError(f"--init {args.init}: the model has p = {fm.p}, --p asks for {args.p}")
    # a short collection on a trained model: small steps (3e-5: 1e-4 and more only lose what the model knew), small
    # batches; one torch thread (two fight over a busy machine's cores: 10x slower measured)
    settings = dataclasses.replace(settings, lr=args.lr or 3e-5, min_lr=(args.lr or 3e-5) / 10,
                                   threads=args.threads or 1)
    res = fine_tune_dae(fm, ds.centerlines, settings, meta)
    _save(res.model, args.out, _fit_prior(args, ds, res.model, cfg))
    m = res.model.meta
    ft = m["fine_tuned"]
    print(f"fine-tuned {args.init} on {len(ds)} samples: {ft['epochs_run']} epochs in {res.seconds:.1f} s "
          f"({res.stopped}); validation RMS {ft['val_rms_px_before']:.3f} → {m['val_rms_px']:.3f} px, mean per-point "
          f"error {m['val_mean_px']:.3f} px (p99 {m['val_p99_px']:.3f}) → {args.out}")
    return _capped(args, res, settings)
