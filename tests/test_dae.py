"""The DAE: batch-norm folding, determinism, model file, speed of the loop's encoder."""
from __future__ import annotations

import time

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from rodservo.errors import InputError  # noqa: E402
from rodservo.learning.network import build_autoencoder, dae_from_module  # noqa: E402
from rodservo.learning.train import TrainSettings, train_dae  # noqa: E402
from rodservo.models import load_feature_map, save_feature_map  # noqa: E402


def _shapes(n=600, N=20, seed=0):
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, N)
    a = rng.normal(size=(n, 2))
    u = np.broadcast_to(100 + 300 * t, (n, N))
    v = 240 - 60 * np.sin(np.pi * t) * (1 + 0.3 * np.tanh(a[:, :1])) + 20 * np.sin(2 * np.pi * t) * a[:, 1:2]
    return np.stack([u, v], axis=-1)


SMALL = dict(hidden=(32, 16), epochs=3, batch_size=100, seed=3, threads=1)


def test_folded_numpy_encoder_matches_torch_module():
    torch.manual_seed(0)
    model = build_autoencoder(20, 3, (32, 16), batchnorm=True)
    model.train()
    with torch.no_grad():  # give batch-norm non-trivial running statistics
        for _ in range(5):
            model(torch.randn(64, 40) * 2 + 1)
    model.eval()
    mean = np.linspace(0, 1, 40)
    fm = dae_from_module(model, mean, 7.0)
    c = np.random.default_rng(1).normal(size=(10, 20, 2)) * 7 + mean.reshape(20, 2)
    x = torch.as_tensor((c.reshape(10, -1) - mean) / 7.0, dtype=torch.float32)
    with torch.no_grad():
        s_ref = model.encoder(x).numpy()
        rec_ref = model(x).numpy() * 7.0 + mean
    assert np.allclose(fm.encode_batch(c), s_ref, atol=1e-4)
    assert np.allclose(fm.encode(c[0]), s_ref[0], atol=1e-4)
    assert np.allclose(fm.decode_batch(fm.encode_batch(c)).reshape(10, -1), rec_ref, atol=1e-3)


def test_training_is_deterministic_with_a_seed_and_learns():
    c = _shapes()
    a = train_dae(c, TrainSettings(p=2, **SMALL))
    b = train_dae(c, TrainSettings(p=2, **SMALL))
    for (wa, ba), (wb, bb) in zip(a.model.enc + a.model.dec, b.model.enc + b.model.dec, strict=False):
        assert np.array_equal(wa, wb) and np.array_equal(ba, bb)
    other = train_dae(c, TrainSettings(p=2, **dict(SMALL, seed=4)))
    assert not np.array_equal(other.model.enc[0][0], a.model.enc[0][0])
    assert a.history[-1][1] < a.history[0][1]  # training loss went down
    m = a.model.meta
    assert m["architecture"] == [40, 32, 16, 2] and m["batchnorm"] is True and "data_hash" in m


def test_model_file_round_trip_float32_and_float16(tmp_path):
    c = _shapes()
    res = train_dae(c, TrainSettings(p=2, **SMALL), meta={"image_size": [640, 480]})
    path = tmp_path / "dae.pt"
    save_feature_map(res.model, path)
    fm = load_feature_map(path)
    assert fm.kind == "dae" and fm.p == 2 and fm.n_points == 20
    assert np.array_equal(fm.encode_batch(c[:5]), res.model.encode_batch(c[:5]))
    res16 = train_dae(c, TrainSettings(p=2, storage_dtype="float16", **SMALL))
    save_feature_map(res16.model, tmp_path / "dae16.pt")
    fm16 = load_feature_map(tmp_path / "dae16.pt")
    assert np.allclose(fm16.encode_batch(c[:5]), res16.model.encode_batch(c[:5]), atol=1e-6)
    assert (tmp_path / "dae16.pt").stat().st_size < path.stat().st_size * 0.9 or fm16.meta["storage_dtype"] == "float32"
    with pytest.raises(InputError, match="N = 20"):
        fm.check_compatible(50, (640, 480), source="dae.pt")
    with pytest.raises(InputError, match="640x480"):
        fm.check_compatible(20, (320, 240))


def test_loop_encoder_is_fast_at_full_size():
    torch.manual_seed(0)
    model = build_autoencoder(50, 6, batchnorm=True).eval()
    fm = dae_from_module(model, np.zeros(100), 50.0)
    c = np.random.default_rng(0).normal(size=(50, 2)) * 50
    for _ in range(200):
        fm.encode(c)
    ts = []
    for _ in range(1000):
        t0 = time.perf_counter()
        fm.encode(c)
        ts.append(time.perf_counter() - t0)
    assert np.median(ts) < 0.3e-3, f"median encode {np.median(ts) * 1e3:.3f} ms"


def test_train_command_end_to_end(tmp_path):
    from rodservo.cli import main
    from rodservo.config.schema import Config
    from rodservo.learning.collect import collect_to_folder

    data = tmp_path / "data"
    collect_to_folder(Config(), data, 600, chunk_size=300, show_progress=False)
    out = tmp_path / "m.pt"
    assert main(["train", "--data", str(data), "--p", "3", "--hidden", "32,16", "--epochs", "2",
                 "--threads", "1", "--no-progress", "--out", str(out)]) == 1  # written, but too coarse for run: exit 1
    fm = load_feature_map(out)
    assert fm.kind == "dae" and fm.p == 3 and fm.meta["image_size"] == [640, 480]
    assert fm.meta["camera"]["focal_px"] == 1000.0 and len(fm.meta["data_hash"]) == 16
    fm.check_compatible(50, (640, 480))
    assert main(["train", "--data", str(data), "--features", "pca", "--k", "4", "--out", str(tmp_path / "p.pt")]) == 0
    assert load_feature_map(tmp_path / "p.pt").p == 4
    assert main(["train", "--data", str(tmp_path / "nothing"), "--out", str(out)]) == 2


def test_whitening_normalises_the_principal_axes_with_a_floor():
    from rodservo.learning.train import whitening

    x = _shapes(n=800).reshape(800, -1)
    mean, P, P_inv = whitening(x, floor_px=5.0)
    np.testing.assert_allclose(P @ P_inv, np.eye(x.shape[1]), atol=1e-8)
    z = (x - mean) @ P
    sd = z.std(axis=0, ddof=1)
    spread = np.sqrt(np.clip(np.linalg.eigvalsh(np.cov((x - mean).T)), 0, None))
    big = spread >= 5.0
    assert big.sum() >= 2  # the two shape modes of _shapes
    np.testing.assert_allclose(np.sort(sd[big]), 1.0, rtol=1e-6)  # whitened
    assert np.all(sd[~big] < 1.0)  # small spreads are not amplified past the floor
    with pytest.raises(InputError, match="floor"):
        whitening(x, 0.0)


@pytest.mark.parametrize("normalisation", ["scalar", "whiten"])
def test_folded_model_reproduces_the_trained_networks_validation_error(normalisation):
    """The numpy model (batch-norm and the normalisation folded into its first and last layers)
    gives the validation RMS the torch network had in training: the folding is exact."""
    from rodservo.learning.train import split_blocks

    c = _shapes(n=1000)
    st = TrainSettings(p=2, normalisation=normalisation, whiten_floor_px=5.0, **dict(SMALL, epochs=4))
    fm = train_dae(c, st).model
    _, va = split_blocks(len(c), st.val_fraction, st.seed)
    rms = float(np.sqrt(np.mean((fm.decode_batch(fm.encode_batch(c[va])) - c[va]) ** 2)))
    assert rms == pytest.approx(fm.meta["val_rms_px"], rel=1e-3)
    assert rms < float(np.sqrt(np.mean((c[va] - c.mean(axis=0)) ** 2)))  # better than the mean shape
    assert ("whitened" in fm.meta["normalisation"]) == (normalisation == "whiten")
