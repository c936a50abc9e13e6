"""Feature maps: PCA, the model file format, compatibility refusal, packaged models."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rodservo.config.schema import Config
from rodservo.controller.features import PCAFeatures
from rodservo.errors import InputError
from rodservo.models import load_feature_map, load_for_config, packaged_model_path, save_feature_map
from rodservo.session import load_features


def _shapes(n=400, N=50, seed=0):
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, N)
    a = rng.normal(size=(n, 3))
    u = 100 + 400 * t + 0 * a[:, :1]
    v = 300 - 80 * np.sin(np.pi * t) * (1 + 0.3 * a[:, :1]) + 10 * a[:, 1:2] + 5 * a[:, 2:3] * np.sin(2 * np.pi * t)
    return np.stack([np.broadcast_to(u, v.shape), v], axis=-1)


def test_pca_round_trip_and_error(tmp_path):
    c = _shapes()
    fm = PCAFeatures.fit(c, 3, meta={"image_size": [640, 480]})
    assert fm.reconstruction_error(c).max() < 1e-6  # the data has 3 degrees of freedom
    path = tmp_path / "pca.pt"
    save_feature_map(fm, path)
    fm2 = load_feature_map(path)
    assert fm2.kind == "pca" and fm2.p == 3 and fm2.n_points == 50
    assert np.allclose(fm2.encode(c[0]), fm.encode(c[0]))
    assert fm2.meta["data_hash"] == fm.meta["data_hash"]


def test_incompatible_models_refused_with_one_line(tmp_path):
    fm = PCAFeatures.fit(_shapes(N=40), 4, meta={"image_size": [640, 480]})
    path = tmp_path / "m.pt"
    save_feature_map(fm, path)
    cfg = Config()
    with pytest.raises(InputError) as exc:
        load_for_config(path, cfg)
    assert "N = 40" in str(exc.value) and "\n" not in str(exc.value)
    fm = PCAFeatures.fit(_shapes(), 6, meta={"image_size": [1280, 720]})
    save_feature_map(fm, path)
    with pytest.raises(InputError, match="1280x720"):
        load_for_config(path, cfg)
    fm = PCAFeatures.fit(_shapes(), 4, meta={"image_size": [640, 480]})
    save_feature_map(fm, path)
    with pytest.raises(InputError, match="features.p = 6"):
        load_for_config(path, cfg)
    (tmp_path / "junk.pt").write_bytes(b"not a model")
    with pytest.raises(InputError, match="not a rodservo feature model"):
        load_feature_map(tmp_path / "junk.pt")
    with pytest.raises(InputError, match="not found"):
        load_feature_map(tmp_path / "missing.pt")


@pytest.mark.parametrize("kind,p", [("dae", 4), ("dae", 6), ("pca", 4), ("pca", 6)])
def test_packaged_models_fit_the_default_config(kind, p):
    path = packaged_model_path(kind, p)
    assert path.is_file(), f"{path} missing"
    assert path.stat().st_size < 3.2e6
    cfg = Config()
    cfg = dataclasses.replace(cfg, features=dataclasses.replace(cfg.features, kind=kind, p=p))
    fm = load_features(cfg)
    assert fm.kind == kind and fm.p == p and fm.n_points == 50
    assert fm.meta["image_size"] == [640, 480] and "data_hash" in fm.meta
    from rodservo.learning.collect import sim_chunk

    c = sim_chunk(Config(), 777, 40, seed=99).centerlines.astype(float)
    err = fm.reconstruction_error(c)
    assert err.mean() < 2 * fm.meta["val_mean_px"] + 1.0  # held-out shapes fare like the validation split


def test_packaged_model_path_names():
    assert packaged_model_path("dae", 4).name == "dae_p4.pt"
    with pytest.raises(InputError):
        packaged_model_path("svm", 4)
