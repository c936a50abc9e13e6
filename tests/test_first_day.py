"""The user's own command from any folder: bare config names resolve to the packaged configs,
`rodservo init` writes an editable dual_ur5.yaml, and the lab's config runs as a dry run there."""
from __future__ import annotations

import json
import subprocess
import sys

from rodservo.config import load_config, resolve_config_path


def _cli(*args, cwd, timeout=240):
    return subprocess.run([sys.executable, "-m", "rodservo.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd)


def test_bare_names_resolve_to_the_packaged_configs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert resolve_config_path("dual_ur5.yaml").is_file() and resolve_config_path("dual_ur5").name == "dual_ur5.yaml"
    assert load_config("sim.yaml").robot.driver == "sim"
    (tmp_path / "dual_ur5.yaml").write_text("loop: {rate_hz: 20.0}\n")  # a file here wins over the packaged one
    assert load_config("dual_ur5.yaml").loop.rate_hz == 20.0
    p = _cli("config", "--config", "nope.yaml", cwd=tmp_path, timeout=60)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert "no packaged config of that name" in p.stderr and "rodservo init" in p.stderr


def test_init_then_the_lab_config_dry_run_converges_from_a_fresh_folder(tmp_path):
    p = _cli("init", cwd=tmp_path, timeout=60)
    assert p.returncode == 0, p.stderr
    written = tmp_path / "dual_ur5.yaml"
    assert written.is_file() and "# " in written.read_text()  # the comments came along
    assert "next: rodservo check --config dual_ur5.yaml" in p.stderr
    again = _cli("init", cwd=tmp_path, timeout=60)
    assert again.returncode == 2 and "already exists" in again.stderr and "Traceback" not in again.stderr
    p = _cli("run", "--config", "dual_ur5.yaml", "--driver", "sim", "--sim-time", "--no-status",
             "--summary-json", "s.json", cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-2000:]
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["outcome"] == "converged" and s["final_t3_px"] <= 1.5
    assert (tmp_path / "runs").is_dir()  # the run log went to this folder


# ---------------------------------------------------------------------------- the README's table, run as written

import re  # noqa: E402
import shlex  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from ur_fixtures import FakePair, needs_ur_rtde  # noqa: E402

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_first_day() -> dict[int, str]:
    """The commands of the README's first-day table, by step (read from README.md: they cannot drift)."""
    text = README.read_text(encoding="utf-8")
    section = text[text.index("## The lab's first day"):text.index("## The loop")]
    steps = {int(n): cmd for n, cmd in re.findall(r"^\| (\d) \| `([^`]+)` \|", section, flags=re.M)}
    assert sorted(steps) == [1, 2, 3, 4, 5, 6], steps
    return steps


def _step(cmd: str, *extra: str, cwd, timeout=240):
    argv = shlex.split(cmd)
    assert argv[0] == "rodservo"
    env = {k: v for k, v in __import__("os").environ.items() if k != "COLUMNS"}
    return subprocess.run([sys.executable, "-m", "rodservo.cli", *argv[1:], *extra], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd, env=env)


def _next(p) -> str:
    """The `next: ...` line a command printed (there must be one)."""
    lines = [x for x in (p.stdout + p.stderr).splitlines() if x.startswith("next: ")]
    assert lines, f"no 'next:' line in:\n{p.stderr[-3000:]}"
    return lines[-1]


@needs_ur_rtde
def test_the_readme_first_day_runs_as_written_on_the_fake_arms(tmp_path):
    """Steps 1-6 of the README's table, in order, in a fresh folder, against two fake UR controllers
    (RTDE, the real ur_rtde wheel) and the simulated camera: each step's exit code, and each prints
    the next step's command exactly as the README writes it. Small counts: 300 samples (a stop on
    a busy machine is resumed, as the collect line says); the DAE from them is refused with its
    reason and train's own alternative (PCA) is followed; the target is a pose from the data."""
    steps = readme_first_day()
    work = tmp_path / "lab"
    work.mkdir()
    pair = FakePair(tmp_path)
    try:
        arms = ["--arm-host", f"left={pair.hosts['left']}", "--arm-host", f"right={pair.hosts['right']}",
                "--camera", "sim"]
        # this test protects the commands, not the loop's timing on a machine shared with other tests:
        # overruns allowed, and the controllers' RTDE watchdog at its slowest allowed rate (2 Hz)
        busy = ["--set", "loop.max_consecutive_overruns=100", "--set", "robot.ur5.watchdog_hz=2.5"]

        p = _step(steps[1], cwd=work, timeout=60)
        assert p.returncode == 0, p.stderr
        assert _next(p).startswith(f"next: {steps[2]}")
        header = (work / "dual_ur5.yaml").read_text().splitlines()[1]
        assert "rodservo check --config dual_ur5.yaml" in header  # the file's own header says the same

        p = _step(steps[2], *arms, cwd=work, timeout=120)
        assert p.returncode == 0, p.stderr
        assert "rodservo check: all OK" in p.stderr and "WARN:" not in p.stderr
        assert _next(p).startswith(f"next: {steps[3]}")

        p = _step(steps[3], *arms, cwd=work, timeout=120)
        assert p.returncode == 0, p.stderr
        assert (work / "tune.png").is_file() and "rod_threshold" in p.stdout
        assert f"then {steps[4]}" in _next(p)

        collect = steps[4].replace("--samples 40000", "--samples 300")
        assert collect != steps[4]
        p = _step(collect, *arms, *busy, "--no-progress", cwd=work, timeout=300)
        for _ in range(3):  # a stop keeps what was measured; --resume goes on from there
            if p.returncode == 0:
                break
            assert p.returncode == 1 and "--resume" in _next(p), p.stderr[-3000:]
            p = _step(collect, *arms, *busy, "--no-progress", "--resume", cwd=work, timeout=300)
        assert p.returncode == 0, p.stderr[-3000:]
        assert _next(p).startswith(f"next: {steps[5]}")

        p = _step(steps[5], "--no-progress", "--threads", "1", cwd=work, timeout=300)
        assert p.returncode == 1, p.stderr[-3000:]  # 300 samples: too few for the DAE, and train says so
        verdict = [x for x in p.stderr.splitlines() if x.startswith("model NOT usable by 'rodservo run'")]
        assert verdict and "collect at least 3000 samples" in verdict[0] and "at most 30 px allowed" in verdict[0]
        nxt = _next(p)
        assert nxt.startswith("next: rodservo collect --config dual_ur5.yaml --samples 5000 --out data/rod1 --resume")
        pca = nxt.split("or now: ", 1)[1].split("   (")[0]
        assert pca == steps[5] + " --features pca"

        p = _step(pca, "--threads", "1", cwd=work, timeout=120)
        assert p.returncode == 0, p.stderr[-3000:]
        assert any(x.startswith("model usable by 'rodservo run'") for x in p.stderr.splitlines())
        assert _next(p).startswith(f"next: {steps[6]}")

        poses = np.load(work / "data" / "rod1" / "chunk_00000.npz")["poses"]
        target = "[" + ",".join(f"{x:.4f}" for x in poses[len(poses) * 2 // 3]) + "]"  # a shape the data has seen
        p = _step(steps[6], *arms, *busy, "--set", f"target.pose={target}", "--no-status", "--max-seconds", "120",
                  "--summary-json", "s.json", cwd=work, timeout=300)
        assert p.returncode == 0, p.stderr[-3000:]
        s = json.loads((work / "s.json").read_text())
        assert s["outcome"] == "converged" and s["stop_confirmed"] is True
        assert "[start] connecting the arms (ur5: left, right)" in p.stderr  # the start-up steps, shown
        assert _next(p).startswith("next: rodservo plot runs/")
    finally:
        pair.close()


def test_step_6_with_a_dae_model_takes_its_kind_from_the_file(tmp_path):
    """Issue 20, item 1: `init` writes features.kind: pca; `run --set features.model=<a DAE>` used to be
    refused ("model is a 'dae' model, the config asks for features.kind = 'pca'", exit 2). The model
    file records its kind and p: they are used, and the run says so in one line."""
    import shutil

    from rodservo.models import MODELS_DIR

    assert _cli("init", cwd=tmp_path, timeout=60).returncode == 0
    assert "kind: pca" in (tmp_path / "dual_ur5.yaml").read_text()
    (tmp_path / "models").mkdir()
    shutil.copy(MODELS_DIR / "dae_p6.pt", tmp_path / "models" / "rod1_dae_p6.pt")
    p = _cli("run", "--config", "dual_ur5.yaml", "--driver", "sim", "--set", "features.model=models/rod1_dae_p6.pt",
             "--sim-time", "--no-status", "--summary-json", "s.json", cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-2000:]
    assert ("rodservo: features: dae p = 6 from models/rod1_dae_p6.pt (the model file's own; the config's "
            "features.kind 'pca' / features.p 6 choose the packaged model only when features.model is "
            "null)") in p.stderr
    assert json.loads((tmp_path / "s.json").read_text())["outcome"] == "converged"
    log = next((tmp_path / "runs").glob("*/run.jsonl"))
    header = json.loads(log.read_text().splitlines()[0])
    assert header["config"]["features"]["kind"] == "dae"  # the run log records what ran
    assert _next(p).startswith(f"next: rodservo plot {log.relative_to(tmp_path)}")
    again = _cli("run", "--config", "dual_ur5.yaml", "--driver", "sim", "--set", "features.model=models/rod1_dae_p6.pt",
                 "--sim-time", "--no-status", "--summary-json", "s.json", cwd=tmp_path, timeout=120)
    assert again.returncode == 2 and again.stderr.strip().splitlines()[-1] == (
        "rodservo: --summary-json s.json: already exists (another run's summary?); give another name, remove it, or "
        "add --overwrite-summary")  # item 11: not overwritten silently
    assert len(list((tmp_path / "runs").iterdir())) == 1  # and the refused run left no folder behind


# ---------------------------------------------------------------------------- the small ones (items 3, 6, 8, 9, 11)

def test_version_and_the_packaged_config_header(tmp_path):
    p = _cli("--version", cwd=tmp_path, timeout=60)
    assert p.returncode == 0 and p.stdout.strip() == f"rodservo {__import__('rodservo').__version__}"
    assert _cli("init", cwd=tmp_path, timeout=60).returncode == 0
    head = "\n".join((tmp_path / "dual_ur5.yaml").read_text().splitlines()[:6])
    assert "config/dual_ur5.yaml" not in head and "rodservo check --config dual_ur5.yaml" in head
    p = _cli("check", "--config", "config/dual_ur5.yaml", cwd=tmp_path, timeout=60)  # the old header's command
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert "dual_ur5.yaml is a packaged config: give the bare name '--config dual_ur5.yaml'" in p.stderr


def test_init_of_the_simulated_config_does_not_ask_for_hosts(tmp_path):
    p = _cli("init", "--config", "sim.yaml", cwd=tmp_path, timeout=60)
    assert p.returncode == 0, p.stderr
    assert "host" not in p.stderr
    assert _next(p) == "next: rodservo run --config sim.yaml   (a dry run: simulated arms, camera and rod)"


def test_check_with_the_sim_driver_lists_no_hosts_and_a_missing_webcam_is_one_line(tmp_path):
    assert _cli("init", cwd=tmp_path, timeout=60).returncode == 0
    p = _cli("check", "--config", "dual_ur5.yaml", "--driver", "sim", "--camera", "opencv", "--set",
             "camera.device=/dev/video-none", cwd=tmp_path, timeout=120)
    assert p.returncode == 1
    assert "192.168.1.10" not in p.stderr and "connect sim arms (left, right)" in p.stderr
    assert "WARN" not in p.stderr and "ERROR" not in p.stderr and "OpenCV" not in p.stderr  # OpenCV's own lines
    assert "FAIL camera (opencv): camera '/dev/video-none': cannot open device (not present or busy)" in p.stderr
    p = _cli("snapshot", "--config", "dual_ur5.yaml", "--driver", "sim", "--camera", "opencv", "--set",
             "camera.device=/dev/video-none", "--out", "x.png", cwd=tmp_path, timeout=120)
    assert p.returncode == 1 and p.stderr.strip().splitlines() == [
        "rodservo: camera '/dev/video-none': cannot open device (not present or busy)"]


@needs_ur_rtde
def test_run_with_no_robot_names_both_arms_and_prints_no_library_noise(tmp_path):
    from ur_fixtures import free_loopback_hosts

    left, right = free_loopback_hosts(2)  # nothing listens there: connection refused
    assert _cli("init", cwd=tmp_path, timeout=60).returncode == 0
    p = _cli("run", "--config", "dual_ur5.yaml", "--camera", "sim", "--arm-host", f"left={left}", "--arm-host",
             f"right={right}", "--no-status", cwd=tmp_path, timeout=120)
    assert p.returncode == 1 and "Traceback" not in p.stderr
    assert "Connection refused" not in p.stderr  # ur_rtde's own perror line
    last = p.stderr.strip().splitlines()[-1]
    assert last.startswith("rodservo: stopped: ")
    assert f"arm 'left' ({left}): cannot connect" in last and f"arm 'right' ({right}): cannot connect" in last
    assert _next(p) == "next: rodservo check --config dual_ur5.yaml   (the arms' health and poses, moves nothing), " \
                       "then run again"


def test_an_overrun_stop_says_what_to_do(tmp_path):
    """500 Hz leaves 2 ms a cycle: the simulated webcam's frames alone take longer, so the loop
    overruns and (one overrun allowed) stops; the line before the reason says what to do about it."""
    p = _cli("run", "--driver", "sim", "--set", "loop.rate_hz=500", "--set", "loop.max_consecutive_overruns=1",
             "--set", "loop.nice=0", "--no-status", "--max-seconds", "20", cwd=tmp_path, timeout=120)
    assert p.returncode == 1, p.stderr[-2000:]
    lines = p.stderr.strip().splitlines()
    assert "loop overruns in a row" in lines[-1] and lines[-1].startswith("rodservo: stopped: ")
    advice = lines[-2]
    assert advice.startswith("rodservo: the PC did not keep up with the loop: close other jobs")
    assert "--sim-time" in advice and "camera.sim.preset=ideal" in advice


def test_the_overrun_advice_names_the_priority_right_only_when_it_was_missing():
    from rodservo.commands.common import overrun_advice
    from rodservo.config import load_config

    cfg = load_config("dual_ur5.yaml")
    assert overrun_advice("arm 'left': protective stop", cfg) == ""
    line = overrun_advice("30 loop overruns in a row (cycle 45.7 ms > 33.3 ms)", cfg)
    import os

    if os.getpriority(os.PRIO_PROCESS, 0) > cfg.loop.nice:  # this test process runs at the normal priority
        assert "give loop.nice (-10) its right" in line and "cap_sys_nice" in line
    assert "--sim-time" not in line  # the real arms: no simulated clock
    cfg.robot.driver = cfg.camera.driver = "sim"
    assert "--sim-time" in overrun_advice("30 loop overruns in a row", cfg)
    assert "camera.sim.preset" not in overrun_advice("30 loop overruns in a row", cfg, sim_time_option=False)


def test_the_viewer_hint_fits_the_install_and_is_not_doubled(tmp_path, monkeypatch):
    import rodservo.viz as viz

    assert viz.install_hint().startswith("pip install -e ")  # this checkout: an editable install
    monkeypatch.setattr(viz, "__file__", str(tmp_path / "site-packages" / "rodservo" / "viz" / "__init__.py"))
    assert viz.install_hint() == f"pip install rerun-sdk=={viz.RERUN_VERSION}"  # a wheel: the extra's package
    fake = tmp_path / "no_rerun" / "rerun"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise ImportError('rerun is not installed here')\n")
    log = tmp_path / "run.jsonl"
    log.write_text("")
    env = dict(__import__("os").environ, PYTHONPATH=str(fake.parent))
    p = subprocess.run([sys.executable, "-m", "rodservo.cli", "view", str(log)], capture_output=True, text=True,
                       timeout=60, cwd=tmp_path, env=env)
    assert p.returncode == 2
    assert p.stderr.startswith("rodservo: view: the Rerun viewer is not installed; install the viz extra: pip install")
    assert "rodservo: rodservo" not in p.stderr


def test_train_says_whether_run_will_take_the_model():
    from rodservo.learning.verdict import MIN_SAMPLES, model_verdict

    weak = model_verdict({"val_mean_px": 8.48, "val_p99_px": 27.02}, 2000)  # measured: 2000 simulated samples
    assert not weak.usable and weak.limit_px == 2 * 27.02
    assert weak.line.startswith("model NOT usable by 'rodservo run': validation mean 8.48 px, p99 27.02 px widen "
                                "the out-of-training-data limit to 54.0 px, at most 30 px allowed")
    assert f"collect at least {MIN_SAMPLES} samples" in weak.line and "--features pca" in weak.line
    ok = model_verdict({"val_mean_px": 4.37, "val_p99_px": 10.47}, 3000)
    assert ok.usable and ok.line.startswith("model usable by 'rodservo run'") and "20.9 px" in ok.line
    big = model_verdict({"val_mean_px": 12.0, "val_p99_px": 20.0}, 40000)
    assert not big.usable and "collect at least" not in big.line and "more epochs" in big.line
    pca = model_verdict({"val_mean_px": 3.2, "val_p99_px": 4.8}, 300, kind="pca")
    assert pca.usable and "fewer samples" not in pca.line
