"""The packaged feature models, and the model-file format every feature model is kept in.

A model file (`save_feature_map` / `load_feature_map`, torch.save of plain data, loadable with
``weights_only=True``) carries what is needed to use the model safely: kind, N, p, the image
size and camera it was made for, normalisation and a hash of the data it was fitted on; and,
optionally, under the key ``jacobian_prior``, the Jacobian prior fitted on that data
(`rodservo.controller.control.jacobian_prior`: J_0 from data; `load_jacobian_prior`,
`add_jacobian_prior`).
`load_for_config` refuses a model that does not fit the configuration. The shipped models
(``rodservo/models/{kind}_p{p}.pt``) are made by the commands in this folder's README.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from rodservo.controller.features import DAEFeatures, FeatureMap, PCAFeatures
from rodservo.errors import InputError

if TYPE_CHECKING:  # pragma: no cover
    from rodservo.config.schema import Config

MODEL_FORMAT = "rodservo-features/1"
MODELS_DIR = Path(__file__).resolve().parent

# How many samples of a collection on the arms (`rodservo collect`: a random walk at full speed, a sample every
# 0.1 s) the DAE needs for a model `run` takes (`rodservo.learning.verdict` says so after training; the loop's
# out-of-training-data hold names the count). Measured on the two fake UR controllers with the simulated camera and
# the settings `snapshot --tune --write` gives (bench/fake_arm_collection.sh, bench/sample_count.py; the same
# figures quiet and beside two CPU hogs): docs/first_day.md, "How many samples".
MIN_SAMPLES = 5000  # ~8.5 min on the arms: validation mean 4.2 px, p99 14.9 px, limit 29.8 px (at most 30; 4000: 31.3)
RECOMMENDED_SAMPLES = 10000  # ~17 min: mean 2.5 px, p99 6.7 px, limit 13.4 px; the first day's (README step 4)
SAMPLES_PER_SECOND = 9.8  # a collection's rate on the arms (300 samples in 30.6 s on the fake arms)


def _plain(meta: dict) -> dict:
    """Meta as plain JSON-able data (what weights_only loading accepts)."""
    import json

    return json.loads(json.dumps(meta, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def _to_torch(obj):
    """Nested plain data with numpy arrays → the same with tensors (what torch.save keeps exactly)."""
    import torch

    if isinstance(obj, dict):
        return {str(k): _to_torch(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        return torch.as_tensor(obj)
    if isinstance(obj, (list, tuple)):
        return [_to_torch(v) for v in obj]
    return obj


def _to_numpy(obj):
    if isinstance(obj, dict):
        return {k: _to_numpy(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_to_numpy(v) for v in obj]
    return obj.numpy() if hasattr(obj, "numpy") else obj


def _prior_payload(prior) -> dict:
    state = prior.state()
    return _to_torch({k: (_plain(v) if k in ("meta", "settings") else v) for k, v in state.items()})


def save_feature_map(fm: FeatureMap, path: str | Path, jacobian_prior=None) -> None:
    """Write a model file (torch.save of plain data; loadable with weights_only=True), with the
    `JacobianPrior` fitted on the model's data when one is given."""
    import torch

    payload = {
        "format": MODEL_FORMAT,
        "kind": fm.kind,
        "n_points": fm.n_points,
        "p": fm.p,
        "meta": _plain(fm.meta),
        "state": {k: (torch.as_tensor(v) if isinstance(v, np.ndarray) else v) for k, v in fm.state().items()},
    }
    if jacobian_prior is not None:
        payload["jacobian_prior"] = _prior_payload(jacobian_prior)
    _write_model(payload, path)


def _write_model(payload: dict, path: str | Path) -> None:
    """torch.save of `payload` to `path` through a temporary file beside it, fsynced and renamed into place
    (`rodservo.errors.atomic_write`): on a full disk the model already at `path` survives byte for byte,
    and `WriteError` says so in one line."""
    import io

    import torch

    from rodservo.errors import atomic_write

    buf = io.BytesIO()
    torch.save(payload, buf)  # in memory first: torch's own writer reports a failed write as a RuntimeError
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        from rodservo.errors import WriteError, write_problem

        raise WriteError(f"model file: cannot make the folder {path.parent} ({write_problem(exc)})") from None
    atomic_write(path, lambda fh: fh.write(buf.getbuffer()), what="model file")


def _read_payload(path: str | Path) -> tuple[FeatureMap, dict]:
    """(feature map, raw payload) of a model file; `load_feature_map` refuses a bad file first."""
    import torch

    fm = load_feature_map(path)
    return fm, torch.load(str(path), map_location="cpu", weights_only=True)


def add_jacobian_prior(path: str | Path, prior, out: str | Path | None = None) -> None:
    """Store `prior` in the model file `path` (written to `out`, default in place), leaving every other
    entry of the file — the weights above all — exactly as it was."""
    _, payload = _read_payload(path)
    payload["jacobian_prior"] = _prior_payload(prior)
    _write_model(payload, Path(out or path))


def load_jacobian_prior(path: str | Path, features: FeatureMap | None = None, **overrides):
    """The `JacobianPrior` stored in the model file `path`, bound to `features` (default: the file's own
    feature map), or None when the file holds none. `overrides` replace its stored settings (e.g.
    min_support). A damaged prior, or one made for another feature model, raises InputError."""
    from rodservo.controller.control.jacobian_prior import JacobianPrior

    own, payload = _read_payload(path)
    if "jacobian_prior" not in payload:
        return None
    fm = features if features is not None else own
    try:
        return JacobianPrior.from_state(_to_numpy(payload["jacobian_prior"]), fm.encode_batch, **overrides)
    except Exception as exc:  # noqa: BLE001 - any bad prior is bad input
        raise InputError(f"{path}: damaged Jacobian prior ({exc.__class__.__name__}: {exc})") from None


def load_feature_map(path: str | Path) -> PCAFeatures | DAEFeatures:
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
            fm: PCAFeatures | DAEFeatures = PCAFeatures(state["mean"], state["components"], meta)
        elif kind == "dae":
            fm = DAEFeatures.from_state(state, meta)
        else:
            raise InputError(f"{p}: unknown feature model kind {kind!r}; allowed: 'pca', 'dae'")
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise InputError(f"{p}: damaged feature model ({exc.__class__.__name__}: {exc})") from None
    if fm.p != payload.get("p") or fm.n_points != payload.get("n_points"):
        raise InputError(f"{p}: damaged feature model (p/N do not match its parameters)")
    _check_finite(fm, state, p)
    return fm


def _check_finite(fm: FeatureMap, state: dict, p: Path) -> None:
    """Refuse (InputError, before anything connects) a model whose parameters are not all finite
    (NaN or inf weights: a diverged training, a damaged file), or that encodes a plain straight
    centerline to non-finite features, or decodes those to non-finite points."""
    bad = sorted(k for k, v in state.items()
                 if np.asarray(v).dtype.kind in "fc" and not np.all(np.isfinite(np.asarray(v, dtype=np.complex128))))
    if bad:
        raise InputError(f"{p}: damaged feature model: non-finite parameters in {', '.join(bad[:4])}"
                         f"{' ...' if len(bad) > 4 else ''}; train it again")
    w, h = (fm.meta.get("image_size") or [640, 480])[:2]
    try:
        u = np.linspace(0.3 * float(w), 0.7 * float(w), fm.n_points)
        probe = np.stack([u, np.full(fm.n_points, 0.5 * float(h))], axis=1)
        with np.errstate(all="ignore"):
            s = fm.encode(probe)
            ok = bool(np.all(np.isfinite(s))) and bool(np.all(np.isfinite(fm.decode(s))))
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise InputError(f"{p}: damaged feature model: a straight centerline gives non-finite features or "
                         f"reconstruction (weights too large?); train it again")


def adopt_model_features(cfg: Config) -> str:
    """A model file records its kind and p: with ``features.model`` set (and the file there), they
    replace ``features.kind`` / ``features.p`` in `cfg` (which only choose the packaged model when no
    model is given). '' when they already agreed, else one line saying what the model changed."""
    fc = cfg.features
    if not fc.model or not Path(fc.model).is_file():
        return ""  # none, or missing: the run's file check names the key and the path tried
    fm = load_feature_map(fc.model)
    was = (fc.kind, fc.p)
    fc.kind, fc.p = fm.kind, int(fm.p)
    if was == (fc.kind, fc.p):
        return ""
    return (f"features: {fm.kind} p = {fm.p} from {fc.model} (the model file's own; the config's features.kind "
            f"{was[0]!r} / features.p {was[1]} choose the packaged model only when features.model is null)")


def packaged_model_path(kind: str, p: int) -> Path:
    """Path of the shipped default model for `kind` ('dae' or 'pca') and dimension `p`
    (``rodservo/models/{kind}_p{p}.pt``; it may not exist for every p — check `.is_file()`)."""
    if kind not in ("dae", "pca"):
        raise InputError(f"features.kind: {kind!r} is not allowed; expected 'dae' or 'pca'")
    return MODELS_DIR / f"{kind}_p{int(p)}.pt"


def camera_meta(cfg: Config) -> dict:
    """What a model records about the camera it was made for: the driver, the image size, and
    (the simulated camera) its geometry: focal_px, center, yaw, height, focal length, tilt,
    distortion (`PinholeCamera.describe`)."""
    from rodservo.sim.camera import PinholeCamera

    cam = cfg.camera
    return {"driver": cam.driver, "image_size": [int(cam.width), int(cam.height)],
            **PinholeCamera(cam.sim, cam.width, cam.height).describe()}


def load_for_config(path: str | Path, cfg: Config) -> FeatureMap:
    """Load a model file and refuse it (one-line InputError) if it does not fit `cfg`:
    other N, other image size, or another p than ``features.p`` / kind than ``features.kind``, or
    validation figures in its metadata that would widen the out-of-training-data limit beyond its cap."""
    from rodservo.config.caps import check_model_validation_figures

    fm = load_feature_map(path)
    check_model_validation_figures(getattr(fm, "meta", None) or {}, str(path))
    fm.check_compatible(cfg.perception.n_points, (cfg.camera.width, cfg.camera.height), source=str(path))
    if fm.p != cfg.features.p:
        raise InputError(f"{path}: model has p = {fm.p} features, the config asks for features.p = {cfg.features.p}")
    if fm.kind != cfg.features.kind:
        raise InputError(f"{path}: model is a {fm.kind!r} model, the config asks for features.kind = "
                         f"{cfg.features.kind!r}")
    return fm
