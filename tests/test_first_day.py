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
        # this test protects the commands, not the loop's timing on a machine shared with other tests
        busy = ["--set", "loop.max_consecutive_overruns=100"]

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
            "features.kind 'pca' / features.p 6 choose the packaged model only when features.model is null)") in p.stderr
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
