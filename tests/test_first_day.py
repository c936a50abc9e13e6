"""The user's own command from any folder: bare config names resolve to the packaged configs,
`rodservo init` writes an editable dual_ur5.yaml, and the lab's config runs as a dry run there."""
from __future__ import annotations

import json
import os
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
import pytest  # noqa: E402
import yaml  # noqa: E402
from cli_steps import (  # noqa: E402
    BUSY,
    controllers_first,
    follow_home_then_resume,
    home_until_done,
    next_command,
    next_line,
    run_line,
)
from ur_fixtures import FakePair, free_loopback_hosts, needs_ur_rtde, wait_until  # noqa: E402

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_section() -> str:
    text = README.read_text(encoding="utf-8")
    return text[text.index("## The lab's first day"):text.index("## The loop")]


def readme_first_day() -> dict[int, str]:
    """The commands of the README's first-day table, by step (read from README.md: they cannot drift)."""
    steps = {int(n): cmd for n, cmd in re.findall(r"^\| (\d) \| `([^`]+)` \|", readme_section(), flags=re.M)}
    assert sorted(steps) == [1, 2, 3, 4, 5, 6], steps
    return steps


def readme_fakes() -> tuple[list[str], str]:
    """The README's lines that start the two fake controllers, and the options it says to add for them."""
    section = readme_section()
    starts = [x.strip() for x in section.splitlines() if "rodservo.testing.fake_ur" in x and x.strip().endswith("&")]
    assert len(starts) == 2 and "127.0.0.2" in starts[0] and "127.0.0.3" in starts[1], starts
    options = re.search(r"add `(--arm-host left=127\.0\.0\.2 --arm-host right=127\.0\.0\.3 --camera sim)`", section)
    assert options, "the README names the options for the fake arms"
    return starts, options.group(1)


def _step(cmd: str, *extra: str, cwd, timeout=240):
    return run_line(cmd, cwd, *extra, timeout=timeout)


def _next(p) -> str:
    return next_line(p.stdout + p.stderr)


def _carries(command: str, options: str) -> bool:
    """Whether `command` carries every option (flag and value) of `options`, in any order."""
    words, want = shlex.split(command), shlex.split(options)
    pairs = set(zip(words, words[1:], strict=False))
    return all((flag, value) in pairs for flag, value in zip(want[::2], want[1::2], strict=True))


def _merge(into: dict, block: dict) -> None:
    for k, v in block.items():
        if isinstance(v, dict) and isinstance(into.get(k), dict):
            _merge(into[k], v)
        else:
            into[k] = v


class ShellStartedFakes:
    """The two fake controllers started as the README shows, from a shell that then exits (so no guard of the
    tests' own can keep them tied to it), on free loopback addresses instead of the README's 127.0.0.2/3. Each
    is told a lifetime as the tests' safety net (a killed test run leaves nothing behind for long)."""

    LIFETIME_S = 7200

    def __init__(self, tmp: Path, starts: list[str], hosts: dict[str, str]):
        self.out, self.err = tmp / "fakes.out", tmp / "fakes.err"
        lines = []
        for line in starts:
            for readme_host, host in (("127.0.0.2", hosts["left"]), ("127.0.0.3", hosts["right"])):
                line = line.replace(readme_host, host)
            assert line.startswith("python "), line
            line = shlex.quote(sys.executable) + line[len("python"):]
            lines.append(line.removesuffix("&").rstrip() + f" --max-lifetime {self.LIFETIME_S} &")
        script = f"exec >{shlex.quote(str(self.out))} 2>{shlex.quote(str(self.err))} </dev/null\n" + "\n".join(lines)
        shell = subprocess.run(["bash", "-c", script], timeout=60)
        assert shell.returncode == 0  # the shell has exited; the fakes go on
        ok, _ = wait_until(lambda: self.out.exists() and self.out.read_text().count("fake_ur ready") == 2, 120)
        assert ok, (self.out.read_text() if self.out.exists() else "", self.err.read_text())
        self.pids = [int(x.split("pid=")[1]) for x in self.out.read_text().splitlines() if "fake_ur ready" in x]
        controllers_first(self.pids)

    def alive(self) -> bool:
        return all(open(f"/proc/{pid}/stat").read().split()[2] != "Z" for pid in self.pids)

    def stop(self) -> list[str]:
        """SIGTERM, as a user's Ctrl-C or kill ends them: each says why it stopped (its last line)."""
        import signal

        for pid in self.pids:
            try:
                os.kill(pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        wait_until(lambda: self.err.read_text().count("stopped: ") >= len(self.pids), 30)
        for pid in self.pids:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        return [x for x in self.err.read_text().splitlines() if "stopped: " in x]


def _summary(path: Path) -> dict:
    s = json.loads(path.read_text())
    keys = ("outcome", "final_t3_px", "j0", "prior_support", "sim_prior_check", "duration_s", "holds", "reason")
    print(f"{path.name}: " + ", ".join(f"{k} {s.get(k)!r}" for k in keys if k in s), flush=True)
    return s


LONG_TESTS = "RODSERVO_LONG_TESTS"  # =1: also the tests that run for tens of minutes (docs/development.md)


def _long_test_reason() -> str:
    """Why the whole first day is opt-in: its collection runs in real time on the fakes (the README's count at
    the arms' rate), far more than a CI run of the suite may spend on one test."""
    from rodservo.models import SAMPLES_PER_SECOND

    count = int(re.search(r"--samples (\d+)", readme_first_day()[4]).group(1))
    return (f"the README's whole first day in real time on the fake arms (collect {count} samples, "
            f"~{count / SAMPLES_PER_SECOND / 60:.0f} min, then train and two runs): set {LONG_TESTS}=1 to run it")


@needs_ur_rtde
@pytest.mark.slow
@pytest.mark.skipif(os.environ.get(LONG_TESTS) != "1", reason=_long_test_reason())
def test_the_readme_first_day_as_a_user_pastes_it_on_the_fake_arms(tmp_path):
    """Issue 30's closing note: the README's first day, whole, as a user pastes it. The fakes started as the
    README shows, from a shell that exits; `init`; `check` with the options the README gives for the fakes
    (and this test's patient limits for a shared machine, `BUSY`); then every command taken from the previous
    command's `next:` line, the options carried on: `snapshot --tune` (its settings merged into the config, or
    written by it where it offers `--write`), `collect` with the README's sample count (a stop on a busy PC
    followed as its line says: home, then --resume), `train` (its verdict: usable), `run` converging, the same
    `run` again (refused: the arms are at the target) with the `home` its line names, and `run` from home's
    `next:`, converging. Prints which J0 each run used. Long (the collection runs in real time on the fakes):
    marked slow; meant to pass beside two CPU hogs (`yes > /dev/null` x2): docs/development.md says how far it got."""
    steps = readme_first_day()
    starts, fake_options = readme_fakes()
    work = tmp_path / "lab"
    work.mkdir()
    hosts = dict(zip(("left", "right"), free_loopback_hosts(2), strict=True))
    fakes = ShellStartedFakes(tmp_path, starts, hosts)
    try:
        options = fake_options.replace("127.0.0.2", hosts["left"]).replace("127.0.0.3", hosts["right"])
        p = _step(steps[1], cwd=work, timeout=60)
        assert p.returncode == 0, p.stderr
        check = next_command(p.stderr)
        assert check == steps[2]
        for _ in range(3):  # a busy PC can starve a driver worker past the watchdog: a FAIL row; check again
            p = _step(f"{check} {options} {shlex.join(BUSY)}", cwd=work, timeout=180)
            if p.returncode == 0:
                break
            assert p.returncode == 1 and "rodservo check: FAILED (nothing was moved)" in p.stderr, p.stderr
        assert p.returncode == 0, p.stderr
        assert "rodservo check: all OK" in p.stderr
        assert fakes.alive()  # the shell that started them is long gone

        snapshot = next_command(p.stderr)
        assert snapshot.startswith(steps[3]) and _carries(snapshot, options)  # the options carried on
        write = "--write" in cli_help("snapshot")
        p = _step(snapshot + (" --write" if write else ""), cwd=work, timeout=180)
        assert p.returncode == 0, p.stderr[-3000:]
        if not write:  # the paste block, merged into the file init wrote
            block = yaml.safe_load(p.stdout.split("# paste into the config:", 1)[1])
            config = yaml.safe_load((work / "dual_ur5.yaml").read_text())
            _merge(config, block)
            (work / "dual_ur5.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
            print(f"snapshot --tune settings merged: {block}", flush=True)

        collect = next_command(p.stderr, after="then " if "then " in next_line(p.stderr) else "")
        count = re.search(r"--samples (\d+)", steps[4]).group(1)
        assert collect.startswith(steps[4]) and _carries(collect, options)
        assert f"--samples {count}" in collect, (collect, steps[4])  # the README's count, from the snapshot's line
        p = _step(collect, cwd=work, timeout=3600)
        stops = 0
        if p.returncode != 0:  # a busy PC: a safe stop; its line says what to do
            assert p.returncode == 1 and "Traceback" not in p.stderr, p.stderr[-3000:]
            p, stops = follow_home_then_resume(next_line(p.stderr), work)
        done = [x for x in p.stdout.splitlines() if x.startswith("collected ")]
        print(f"collect: {count} samples, {stops} stop(s) on the way (each followed by its home and --resume); "
              f"{done[-1][:300] if done else ''}", flush=True)

        train = next_command(p.stderr)
        assert train == steps[5]
        p = _step(train, cwd=work, timeout=3600)
        print("train: " + " / ".join(x for x in p.stderr.splitlines() if x.startswith("model ")), flush=True)
        assert p.returncode == 0, p.stderr[-3000:]
        run = next_command(p.stderr)
        assert run.startswith(steps[6]) and _carries(run, options)  # (the README's step 6, then the options)

        watch = ["--no-status", "--max-seconds", "240"]
        p = _step(run, *watch, "--summary-json", "s1.json", cwd=work, timeout=600)
        assert p.returncode == 0, p.stderr[-3000:]
        assert _summary(work / "s1.json")["outcome"] == "converged"

        p = _step(run, *watch, cwd=work, timeout=300)  # the arms are at the target: refused, nothing moved
        assert p.returncode == 2, p.stderr[-3000:]
        home = p.stderr.strip().splitlines()[-1].split("bring the arms back to their start_pose with: ", 1)[1]
        assert home.startswith("rodservo home --config dual_ur5.yaml") and _carries(home, options)
        p = home_until_done(home, work)
        again = next_command(p.stderr)
        assert again == run  # home's next: is the run that got us here, features.model included
        p = _step(again, *watch, "--summary-json", "s2.json", cwd=work, timeout=600)
        assert p.returncode == 0, p.stderr[-3000:]
        assert _summary(work / "s2.json")["outcome"] == "converged"
    finally:
        stopped = fakes.stop()
    assert len(stopped) == 2 and all(x.endswith("stopped: SIGTERM") for x in stopped), stopped


def cli_help(command: str) -> str:
    return subprocess.run([sys.executable, "-m", "rodservo.cli", command, "--help"], capture_output=True, text=True,
                          timeout=60).stdout


@needs_ur_rtde
def test_a_short_collection_is_refused_for_the_dae_and_the_pca_alternative_converges(tmp_path):
    """The README's table with a small count (300 samples): the DAE from them is refused with its reason and
    train's own alternative (PCA, seconds) is followed, each command from the previous `next:` (the fake arms'
    options carried on); a target pose from the data."""
    steps = readme_first_day()
    work = tmp_path / "lab"
    work.mkdir()
    pair = FakePair(tmp_path)
    controllers_first(f.proc.pid for f in pair.fakes.values())
    try:
        arms = ["--arm-host", f"left={pair.hosts['left']}", "--arm-host", f"right={pair.hosts['right']}",
                "--camera", "sim", *BUSY]
        assert _step(steps[1], cwd=work, timeout=60).returncode == 0
        collect = steps[4].replace(re.search(r"--samples \d+", steps[4]).group(0), "--samples 300")
        p = _step(collect, *arms, "--no-progress", cwd=work, timeout=600)
        if p.returncode != 0:
            assert p.returncode == 1 and "Traceback" not in p.stderr, p.stderr[-3000:]
            p, _ = follow_home_then_resume(next_line(p.stderr), work)
        assert next_command(p.stderr) == steps[5]

        p = _step(steps[5], cwd=work, timeout=600)
        assert p.returncode == 1, p.stderr[-3000:]  # 300 samples: too few for the DAE, and train says so
        verdict = [x for x in p.stderr.splitlines() if x.startswith("model NOT usable by 'rodservo run'")]
        assert verdict and "collect at least" in verdict[0] and "at most 30 px allowed" in verdict[0]
        nxt = _next(p)
        more = nxt.removeprefix("next: ").split("   (")[0]
        assert more.startswith("rodservo collect --config dual_ur5.yaml") and _carries(more, shlex.join(arms))
        assert "--out data/rod1 --resume" in more and "--samples 300" not in more
        pca = nxt.split("or now: ", 1)[1].split("   (")[0]
        assert pca == steps[5] + " --features pca"

        p = _step(pca, cwd=work, timeout=120)
        assert p.returncode == 0, p.stderr[-3000:]
        assert any(x.startswith("model usable by 'rodservo run'") for x in p.stderr.splitlines())
        run = next_command(p.stderr)
        assert run.startswith("rodservo run --config dual_ur5.yaml") and _carries(run, shlex.join(arms))

        poses = np.load(work / "data" / "rod1" / "chunk_00000.npz")["poses"]
        target = "[" + ",".join(f"{x:.4f}" for x in poses[len(poses) * 2 // 3]) + "]"  # a shape the data has seen
        p = _step(run, "--set", f"target.pose={target}", "--no-status", "--max-seconds", "120",
                  "--summary-json", "s.json", cwd=work, timeout=300)
        assert p.returncode == 0, p.stderr[-3000:]
        s = _summary(work / "s.json")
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
    assert "192.0.2.10" not in p.stderr and "connect sim arms (left, right)" in p.stderr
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
    assert _next(p) == (f"next: rodservo check --config dual_ur5.yaml --camera sim --arm-host left={left} --arm-host "
                        f"right={right}   (the arms' health and poses, moves nothing), then run again")  # (issue 30)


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


def test_a_pca_model_from_a_collection_as_dense_as_the_arms_servos_to_the_configs_target(tmp_path):
    """Issue 30, item 1: every run with a PCA model from the arms stopped on "target shape never seen": the
    limit was the distance between neighbouring samples of the walk, and the arms record one every 0.1 s. A
    collection as dense (the simulator's walk at 0.1 s a sample), its PCA model, and the config's own target
    (not a pose from the data): the run converges, J0 from the prior."""
    assert _cli("init", cwd=tmp_path, timeout=60).returncode == 0
    p = _cli("collect", "--config", "dual_ur5.yaml", "--driver", "sim", "--step-s", "0.1", "--samples", "3000",
             "--workers", "1", "--out", "data/rod1", "--no-progress", cwd=tmp_path, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    p = _cli("train", "--data", "data/rod1", "--config", "dual_ur5.yaml", "--out", "models/rod1.pt", "--features",
             "pca", cwd=tmp_path, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    run = next_command(p.stderr)
    assert run == "rodservo run --config dual_ur5.yaml --set features.model=models/rod1.pt --driver sim"
    p = run_line(run, tmp_path, "--sim-time", "--no-status", "--summary-json", "s.json", timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["outcome"] == "converged" and "never seen" not in (s.get("reason") or "")
    assert s["j0"] == "prior"


def _spaced(n: int) -> str:
    """10000 as the README and the docs write it: '10 000'."""
    return f"{n:,}".replace(",", " ")


def test_the_sample_counts_agree_in_the_readme_the_docs_and_the_code():
    """Issue 30: the counts measured on the fake arms (`rodservo.models`: MIN_SAMPLES, RECOMMENDED_SAMPLES, the
    rate) are the ones the README's step 4 collects (and its time), docs/first_day.md's table concludes, and
    snapshot's and train's `next:` lines name (they read the constants)."""
    from rodservo.models import MIN_SAMPLES, RECOMMENDED_SAMPLES, SAMPLES_PER_SECOND

    step4 = readme_first_day()[4]
    assert re.search(r"--samples (\d+)", step4).group(1) == str(RECOMMENDED_SAMPLES), step4
    row = next(x for x in readme_section().splitlines() if x.startswith("| 4 |"))
    minutes = round(RECOMMENDED_SAMPLES / SAMPLES_PER_SECOND / 60)
    assert f"≈ {minutes} min** for {_spaced(RECOMMENDED_SAMPLES)}" in row, row
    row5 = next(x for x in readme_section().splitlines() if x.startswith("| 5 |"))
    assert f"below {_spaced(MIN_SAMPLES)} samples" in row5, row5
    docs = (README.parent / "docs" / "first_day.md").read_text(encoding="utf-8")
    how_many = docs[docs.index("## How many samples"):docs.index("## The first day on the fake arms")]
    assert f"needs **at least {_spaced(MIN_SAMPLES)} samples**" in how_many
    assert f"take {_spaced(RECOMMENDED_SAMPLES)}" in how_many
    assert re.search(rf"\| samples \|.* {_spaced(MIN_SAMPLES)} \|", how_many)  # the table measured the minimum
    trouble = (README.parent / "docs" / "troubleshooting.md").read_text(encoding="utf-8")
    assert f"collect at least {_spaced(MIN_SAMPLES)}" in trouble
