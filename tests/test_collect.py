"""Data collection: safe random motions, chunked files, interruption and resume."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rodservo.config.schema import Config
from rodservo.controller.control.limits import CommandLimiter
from rodservo.errors import InputError
from rodservo.learning import dataset as dsio
from rodservo.learning.collect import collect_to_folder, limit_blas_threads, sim_chunk, step_sizes

ROOT = Path(__file__).resolve().parent.parent


def test_sim_chunk_poses_safe_small_steps_and_oriented():
    cfg = Config()
    res = sim_chunk(cfg, 0, 300, seed=3)
    lim = CommandLimiter(cfg)
    assert res.centerlines.shape == (300, cfg.perception.n_points, 2)
    assert all(lim.pose_violation(r) == "" for r in res.poses)
    steps = np.abs(np.diff(res.poses, axis=0))
    assert np.all(steps <= step_sizes(cfg, 0.3) * (1 + 1e-9) + 1e-12)
    assert np.all(np.diff(res.t) > 0)
    # first point at the right gripper: the right arm's gripper has the larger table x
    assert np.all(res.centerlines[:, 0, 0] > res.centerlines[:, -1, 0])
    assert np.all((res.centerlines >= 0) & (res.centerlines[..., :1] < cfg.camera.width))


def test_sim_chunk_deterministic_per_seed_and_index():
    cfg = Config()
    a = sim_chunk(cfg, 2, 100, seed=1)
    b = sim_chunk(cfg, 2, 100, seed=1)
    c = sim_chunk(cfg, 3, 100, seed=1)
    assert np.array_equal(a.centerlines, b.centerlines)
    assert not np.array_equal(a.centerlines, c.centerlines)


def test_collect_folder_manifest_refuse_and_resume(tmp_path):
    cfg = Config()
    out = tmp_path / "d"
    rep = collect_to_folder(cfg, out, 450, chunk_size=200, show_progress=False)
    assert rep.complete and rep.samples == 450 and rep.chunks_total == 3
    man = dsio.read_manifest(out)
    assert man["complete"] and man["samples"] == 450 and [c["samples"] for c in man["chunks"]] == [200, 200, 50]
    ds = dsio.load_dataset(out)
    assert ds.centerlines.shape == (450, 50, 2) and ds.poses.shape == (450, 6)
    with pytest.raises(InputError, match="--resume"):
        collect_to_folder(cfg, out, 450, chunk_size=200, show_progress=False)
    with pytest.raises(InputError, match="seed"):
        collect_to_folder(cfg, out, 450, chunk_size=200, seed=5, resume=True, show_progress=False)
    rep2 = collect_to_folder(cfg, out, 650, chunk_size=200, resume=True, show_progress=False)
    assert rep2.resumed_chunks == 2 and rep2.samples == 650  # chunk 2 grows from 50 to 200, chunk 3 is new


def test_collect_refuses_an_unknown_source_before_it_writes(tmp_path):
    """A library call's source other than 'image' / 'truth' is refused in one line; it used to collect
    the simulator's truth silently and write the unknown name into the manifest as the data's source."""
    out = tmp_path / "d"
    with pytest.raises(InputError, match="source: 'images' is not allowed; expected 'image' or 'truth'"):
        collect_to_folder(Config(), out, 20, chunk_size=20, source="images", show_progress=False)
    assert not out.exists() or not any(out.iterdir())


def _chunk_bytes(folder: Path) -> dict[int, bytes]:
    return {i: p.read_bytes() for i, p in dsio.scan_chunks(folder).items()}


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_interrupted_collect_resumes_without_losing_chunks(tmp_path, sig):
    out = tmp_path / "d"
    cmd = [sys.executable, "-m", "rodservo.cli", "collect", "--samples", "2400", "--chunk-size", "80",
           "--out", str(out), "--no-progress", "--workers", "2", "--seed", "4"]
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src"))
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 20
    while time.time() < deadline and len(dsio.scan_chunks(out)) < 3:
        time.sleep(0.01)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=20)
    assert proc.returncode != 0, "the run must not report success when interrupted"
    before = _chunk_bytes(out)
    assert 3 <= len(before) < 30, f"kill came too late ({len(before)} chunks)"
    assert not list(out.glob(".chunk_*"))  # no temporaries left
    man = dsio.read_manifest(out)
    assert not man["complete"] and {c["index"] for c in man["chunks"]} == set(before)
    r = subprocess.run(cmd + ["--resume"], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    after = _chunk_bytes(out)
    assert len(after) == 30 and all(after[i] == b for i, b in before.items())  # finished chunks kept as they were
    ds = dsio.load_dataset(out)
    assert len(ds) == 2400 and dsio.read_manifest(out)["complete"]
    # the resumed dataset is the one an uninterrupted run gives
    before_threads = limit_blas_threads(1)  # as the collect command runs the solver
    try:
        ref = sim_chunk(Config(), 29, 80, seed=4)
    finally:
        if before_threads:
            limit_blas_threads(before_threads)
    assert np.array_equal(ds.centerlines[-80:], ref.centerlines)


def test_robot_path_through_drivers_and_limiter(tmp_path):
    """The path used on real arms (factory driver + CommandLimiter at the loop rate), on the sim driver."""
    cfg = Config()
    rep = collect_to_folder(cfg, tmp_path / "d", 40, chunk_size=20, via_drivers=True, record_every=2,
                            show_progress=False)
    assert rep.complete and rep.samples == 40
    ds = dsio.load_dataset(tmp_path / "d")
    lim = CommandLimiter(cfg)
    assert all(lim.pose_violation(r) == "" for r in ds.poses)
    assert ds.meta["path"] == "robot"
    speed = np.abs(np.diff(ds.poses[:20], axis=0)) / np.diff(ds.t[:20])[:, None]
    assert np.all(speed <= np.tile([0.01, 0.01, 0.1], 2) * 1.05)  # never above the saturation


def test_image_source_gives_centerlines_close_to_truth():
    cfg = Config()
    img = sim_chunk(cfg, 0, 8, seed=2, source="image")
    truth = sim_chunk(cfg, 0, 8, seed=2, source="truth")
    if img.skipped == 0:
        assert np.abs(img.centerlines - truth.centerlines).mean() < 1.5
    assert img.centerlines.shape == (8, 50, 2)
