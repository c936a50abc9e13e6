"""The ends of `collect` and `train` a user meets: Ctrl-C in the middle of a chunk keeps the samples taken
before it (byte for byte) and `--resume` goes on from the last one (issue 30, item 3); a full disk during
`collect` or `train` is one line, no temporary file is left, and nothing already written is lost — the
previous model above all (issue 29, items 5 and 6).

The full-disk cases run on a real, small file system: a tmpfs mounted for the test (root: CI runs as root);
where it cannot be mounted the test says why and is skipped."""
from __future__ import annotations

import hashlib
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from cli_steps import BUSY, HOME_THEN, controllers_first, follow_home_then_resume
from cli_steps import cli as _cli
from cli_steps import next_line as _next
from ur_fixtures import FakePair, needs_ur_rtde, wait_until

from rodservo.config.schema import Config
from rodservo.learning import dataset as dsio
from rodservo.learning.collect import CollectInterrupted, collect_to_folder
from rodservo.sinks import Sink


def _sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# ------------------------------------------------------------------------------------ Ctrl-C in a chunk

class _SignalAt(Sink):
    """Sends this process a real SIGINT (as Ctrl-C does) at the loop's `at`-th cycle of the first run."""

    def __init__(self, at: int):
        self.at, self.cycles, self.sent = at, 0, False

    def on_cycle(self, view) -> None:
        self.cycles += 1
        if self.cycles == self.at and not self.sent:
            self.sent = True
            os.kill(os.getpid(), signal.SIGINT)


def _sim_arms_config() -> Config:
    cfg = Config()  # the simulated arms and camera, through the one loop on a simulated clock: deterministic
    cfg.perception.source = "image"
    return cfg


def test_ctrl_c_in_the_middle_of_a_chunk_keeps_its_samples_byte_for_byte_and_resume_goes_on(tmp_path):
    """The robot path (the loop, the limits; the simulated arms on a simulated clock, so the same command
    gives the same samples): an uninterrupted collection is the reference; the same collection with a real
    SIGINT in the middle of its only chunk keeps exactly the reference's first samples, bit for bit, says so,
    and --resume continues from the next one to the full count."""
    cfg = _sim_arms_config()
    kw = dict(chunk_size=90, via_drivers=True, record_every=1, show_progress=False, seed=2)
    ref = collect_to_folder(cfg, tmp_path / "ref", 90, **kw)
    assert ref.complete
    reference, _ = dsio.read_chunk(tmp_path / "ref" / "chunk_00000.npz")

    out = tmp_path / "d"
    with pytest.raises(CollectInterrupted) as err:
        collect_to_folder(cfg, out, 90, sinks=[_SignalAt(45)], **kw)
    kept, header = dsio.read_chunk(out / "chunk_00000.npz")
    k = header["samples"]
    assert 20 <= k < 90, k  # the middle of the chunk
    line = err.value.line
    assert line == (f"collect: chunk 0 interrupted by SIGINT after {k} of 90 samples (the {k} samples taken before "
                    f"the stop are kept in chunk_00000.npz; --resume continues from sample {k + 1})")
    assert header["stopped"] == "interrupted by SIGINT"
    for key in ("centerlines", "poses", "t"):  # the samples before Ctrl-C are the reference's, byte for byte
        assert kept[key].tobytes() == reference[key][:k].tobytes(), key
    manifest = dsio.read_manifest(out)
    assert manifest["complete"] is False and manifest["samples"] == k
    assert not [f.name for f in out.iterdir() if ".tmp-" in f.name]

    rep = collect_to_folder(cfg, out, 90, resume=True, **kw)
    assert rep.complete and rep.samples == 90 and rep.continued == k
    after, header = dsio.read_chunk(out / "chunk_00000.npz")
    assert header["samples"] == 90 and "stopped" not in header
    for key in ("centerlines", "poses", "t"):
        assert after[key][:k].tobytes() == kept[key].tobytes(), key  # kept as they were
    assert np.all(np.isfinite(after["centerlines"][k:]))  # (the simulated clock starts again at 0 on resume)


@needs_ur_rtde
def test_ctrl_c_during_a_collection_on_the_fake_arms_keeps_the_chunk_and_says_home_then_resume(tmp_path):
    """In the user's process, on two fake UR controllers through the real ur_rtde wheel: Ctrl-C once the arms
    are moving; exit 1, the last line says how many samples are kept and where, `next:` says to bring the arms
    home before --resume; both commands, pasted from that line, work, and the kept samples stay byte for byte."""
    pair = FakePair(tmp_path)
    controllers_first(f.proc.pid for f in pair.fakes.values())
    work = tmp_path / "lab"
    work.mkdir()
    try:
        arms = ["--arm-host", f"left={pair.hosts['left']}", "--arm-host", f"right={pair.hosts['right']}",
                "--camera", "sim", *BUSY]
        cmd = ["collect", "--config", "dual_ur5.yaml", "--samples", "300", "--out", "data/rod1", "--no-progress", *arms]
        env = {k: v for k, v in os.environ.items() if k != "COLUMNS"}
        proc = subprocess.Popen([sys.executable, "-m", "rodservo.cli", *cmd], cwd=work, env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            # 4 s of motion (speedL commands at the fakes): about 40 samples of the chunk's 300
            moving, _ = wait_until(lambda: len(pair.commands("left", "speedL")) > 0, 120)
            assert moving, "the collection never moved the arms"
            time.sleep(4.0)
            proc.send_signal(signal.SIGINT)
            _, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert proc.returncode == 1, err[-3000:]
        assert "Traceback" not in err
        chunk = work / "data" / "rod1" / "chunk_00000.npz"
        assert chunk.is_file(), err[-3000:]
        kept, header = dsio.read_chunk(chunk)
        k = header["samples"]
        assert 0 < k < 300
        assert err.strip().splitlines()[-1] == (
            f"rodservo: collect: chunk 0 interrupted by SIGINT after {k} of 300 samples (the {k} samples taken "
            f"before the stop are kept in chunk_00000.npz; --resume continues from sample {k + 1})")
        nxt = _next(err)
        home, _, resume = nxt.removeprefix("next: ").partition(HOME_THEN)
        resume = resume.split("   (")[0]
        assert shlex.split(home) == ["rodservo", "home", "--config", "dual_ur5.yaml", "--camera", "sim", *arms[:4],
                                     *arms[6:]]  # the same config, arms, camera and --set options
        assert shlex.split(resume) == ["rodservo", *cmd, "--resume"]
        assert not [f.name for f in chunk.parent.iterdir() if ".tmp-" in f.name]
        follow_home_then_resume(nxt, work)
        after, header = dsio.read_chunk(chunk)
        assert header["samples"] == 300 and "stopped" not in header
        for key in ("centerlines", "poses", "t"):
            assert after[key][:k].tobytes() == kept[key].tobytes(), key
        assert np.all(np.diff(after["t"]) > 0)
    finally:
        pair.close()


# ------------------------------------------------------------------------------------ a full disk

@pytest.fixture
def small_disk(tmp_path):
    """mount(size) → a folder on a real tmpfs of that size (root needed; else the test is skipped, saying why)."""
    mounted = []

    def mount(size: str) -> Path:
        where = tmp_path / f"disk{len(mounted)}"
        where.mkdir()
        if os.geteuid() != 0:
            pytest.skip("a full disk needs a small file system of its own: mounting a tmpfs needs root (CI is root)")
        p = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True,
                           text=True, timeout=30)
        if p.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here: {p.stderr.strip()[:200]}")
        mounted.append(where)
        return where

    yield mount
    for where in mounted:
        subprocess.run(["umount", "-l", str(where)], capture_output=True, timeout=30)


def _resize(where: Path, size: str) -> None:
    p = subprocess.run(["mount", "-o", f"remount,size={size}", str(where)], capture_output=True, text=True,
                       timeout=30)
    assert p.returncode == 0, p.stderr


def test_collect_on_a_full_disk_is_one_line_keeps_the_finished_chunks_and_resume_works(small_disk, tmp_path):
    disk = small_disk("400k")  # a few chunks of 200 samples (~90 kB each), not ten
    cmd = ["collect", "--driver", "sim", "--samples", "2000", "--chunk-size", "200", "--workers", "1",
           "--out", str(disk / "d"), "--no-progress"]
    p = _cli(*cmd, cwd=tmp_path)
    assert p.returncode == 1, p.stderr[-3000:]
    assert "Traceback" not in p.stderr and "internal error" not in p.stderr
    last = p.stderr.strip().splitlines()[-1]
    assert last.startswith(f"rodservo: collect: dataset {disk / 'd'}: cannot write {disk / 'd'}/chunk_000")
    assert "(the disk is full: no space left on device); the chunks written before it are kept" in last
    assert _next(p.stderr) == (f"next: free some space, then rodservo {' '.join(cmd)} --resume   (continues from the "
                               f"last chunk on disk)")
    assert not [f.name for f in (disk / "d").iterdir() if ".tmp-" in f.name]  # no .chunk_*/.manifest temporaries
    before = {i: path.read_bytes() for i, path in dsio.scan_chunks(disk / "d").items()}
    assert 1 <= len(before) < 10
    for path in dsio.scan_chunks(disk / "d").values():
        assert dsio.read_chunk(path)[1]["samples"] == 200  # each one whole

    _resize(disk, "4m")  # space freed
    p = _cli(*cmd, "--resume", cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    after = {i: path.read_bytes() for i, path in dsio.scan_chunks(disk / "d").items()}
    assert len(after) == 10 and all(after[i] == b for i, b in before.items())
    assert len(dsio.load_dataset(disk / "d")) == 2000 and dsio.read_manifest(disk / "d")["complete"]


def test_train_on_a_full_disk_leaves_the_previous_model_byte_for_byte(small_disk, tmp_path):
    """A model already at --out, a disk with room for it but not for a second one beside it: the new model
    cannot be written; the old one survives byte for byte (sha256 before and after), no temporary file is left,
    and the reason is one line, exit 1."""
    from rodservo.models import MODELS_DIR

    data = tmp_path / "data"
    assert _cli("collect", "--driver", "sim", "--samples", "400", "--workers", "1", "--out", str(data),
                "--no-progress", cwd=tmp_path).returncode == 0
    old = MODELS_DIR / "dae_p6.pt"
    size = old.stat().st_size
    disk = small_disk(f"{size + size // 3}")  # the old model fits, the new one (same size) beside it does not
    out = disk / "rod1.pt"
    out.write_bytes(old.read_bytes())
    sha_before = _sha(out)
    p = _cli("train", "--data", str(data), "--out", str(out), "--epochs", "2", "--threads", "1", "--no-progress",
             cwd=tmp_path)
    assert p.returncode == 1, p.stderr[-3000:]
    assert "Traceback" not in p.stderr and "internal error" not in p.stderr
    lines = p.stderr.strip().splitlines()
    assert lines[-1] == (f"rodservo: train: model file: cannot write {out} (the disk is full: no space left on "
                         f"device); the model already at {out} is unchanged (the trained weights are lost: free some "
                         f"space and train again)")
    assert _sha(out) == sha_before
    assert sorted(f.name for f in disk.iterdir()) == ["rod1.pt"]  # no temporary file beside it
    print(f"the model at --out before: sha256 {sha_before}; after the failed save: {_sha(out)}")

    _resize(disk, f"{3 * size}")  # room again: the same command writes the new model
    p = _cli("train", "--data", str(data), "--out", str(out), "--epochs", "2", "--threads", "1", "--no-progress",
             cwd=tmp_path)
    assert p.returncode in (0, 1), p.stderr[-3000:]  # (2 epochs: the verdict may refuse it; it is written)
    assert _sha(out) != sha_before and sorted(f.name for f in disk.iterdir()) == ["rod1.pt"]


# ------------------------------------------------------------------------------------ a signal in the last moments

def _signal_on_disconnect(monkeypatch, sig):
    """The simulated arms' disconnect (the last step of every command that moves them) delivers a real `sig` to
    this process, as a user's Ctrl-C or a service manager's SIGTERM in the last moments of the command."""
    from rodservo.drivers.sim import SimRobotDriver

    real = SimRobotDriver.disconnect
    sent = []

    def disconnect(self):
        if not sent:
            sent.append(sig)
            os.kill(os.getpid(), sig)
        return real(self)

    monkeypatch.setattr(SimRobotDriver, "disconnect", disconnect)
    return sent


def _command(argv):
    from rodservo.cli import build_parser

    args = build_parser().parse_args(argv)
    return args, __import__(args._module, fromlist=["run"])


def test_sigint_as_home_ends_is_exit_1_with_its_line(monkeypatch, capsys):
    """Issue 29, item 10: SIGINT in `home` after the arms got back (the verified stop, the disconnect) gave 0."""
    sent = _signal_on_disconnect(monkeypatch, signal.SIGINT)
    args, module = _command(["home", "--driver", "sim"])
    assert module.run(args) == 1 and sent
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == ("rodservo: home: interrupted by SIGINT as the arms were stopped at their start_pose and "
                       "disconnected")
    assert not any(x.startswith("next: ") for x in err)


def test_sigterm_as_a_collection_ends_is_exit_1_with_its_line_and_keeps_every_sample(monkeypatch, capsys, tmp_path):
    """Issue 29, item 10: SIGTERM at the end of `collect` (every chunk on disk, the arms back) gave -15."""
    sent = _signal_on_disconnect(monkeypatch, signal.SIGTERM)
    args, module = _command(["collect", "--driver", "sim", "--via-drivers", "--samples", "30", "--record-every", "1",
                             "--out", str(tmp_path / "d"), "--no-progress"])
    assert module.run(args) == 1 and sent
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == ("rodservo: collect: every sample is saved and the arms are back at their start_pose; "
                       "interrupted by SIGTERM while they were stopped and disconnected")
    assert len(dsio.load_dataset(tmp_path / "d")) == 30 and dsio.read_manifest(tmp_path / "d")["complete"]


# ------------------------------------------------------------------------------------ training budgets

def test_a_model_is_the_same_quiet_or_beside_two_cpu_hogs(tmp_path):
    """Issue 30, item 1: the epochs decide how long `train` trains, not the wall clock, and it trains on one
    torch thread by default: the same data and seed give the same weights and the same validation figures with
    two `yes > /dev/null` beside it."""
    from rodservo.models import load_feature_map

    data = tmp_path / "data"
    assert _cli("collect", "--driver", "sim", "--samples", "600", "--workers", "1", "--out", str(data),
                "--no-progress", cwd=tmp_path).returncode == 0
    cmd = ["train", "--data", str(data), "--epochs", "6", "--no-prior", "--no-progress"]
    p = _cli(*cmd, "--out", str(tmp_path / "quiet.pt"), cwd=tmp_path)
    assert p.returncode in (0, 1), p.stderr[-2000:]
    hogs = [subprocess.Popen(["yes"], stdout=subprocess.DEVNULL) for _ in range(2)]
    try:
        p = _cli(*cmd, "--out", str(tmp_path / "busy.pt"), cwd=tmp_path)
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    assert p.returncode in (0, 1), p.stderr[-2000:]
    quiet, busy = load_feature_map(tmp_path / "quiet.pt"), load_feature_map(tmp_path / "busy.pt")
    for key, value in quiet.state().items():
        if isinstance(value, np.ndarray):
            assert np.array_equal(value, busy.state()[key]), key
    for key in ("val_mean_px", "val_p99_px", "epochs_run", "best_epoch", "stopped"):
        assert quiet.meta[key] == busy.meta[key], key
    assert quiet.meta["stopped"] == "epochs"


def test_the_wall_clock_cap_says_it_cut_training_short_and_exits_3(tmp_path):
    data = tmp_path / "data"
    assert _cli("collect", "--driver", "sim", "--samples", "2000", "--workers", "1", "--out", str(data),
                "--no-progress", cwd=tmp_path).returncode == 0
    out = tmp_path / "m.pt"
    p = _cli("train", "--data", str(data), "--max-minutes", "0.0001", "--no-prior", "--no-progress", "--out", str(out),
             cwd=tmp_path)
    assert p.returncode == 3, p.stderr[-2000:]
    last = p.stderr.strip().splitlines()[-1]
    assert last.startswith("rodservo: train: the wall-clock safety cap (0.0001 min, --max-minutes) cut training "
                           "short after 1 of 300 epochs: this model depends on the PC's speed and load")
    assert f"the best epoch's weights are in {out}" in last and out.is_file()
