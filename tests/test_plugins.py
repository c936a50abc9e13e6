"""Plug-ins as a lab adds them: the worked example in examples/ installed with pip into a temporary
folder on the path (the running environment is left as it was), then found at start-up through its
entry points by `rodservo` in the process a user runs: listed by `--help`, run by `run --sim-time`,
its camera taken as simulated (the packaged model, `perception.source: truth`). And what goes wrong
with a plug-in is one line: a module that is not there, a name a built-in driver has."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "rodservo-plugin-example"
FAST = ["--set", "perception.source=truth", "--set", "camera.sim.preset=ideal", "--set", "target.mode=pose",
        "--set", "target.pose=[0.36, 0.012, 0.08, 0.34, -0.01, -0.06]"]


@pytest.fixture(scope="module")
def plugin_path(tmp_path_factory) -> Path:
    """The example installed (pip, no dependencies: rodservo is the one under test) into a folder of
    its own, put on the path of the processes the tests start."""
    import shutil

    target = tmp_path_factory.mktemp("plugins")
    source = tmp_path_factory.mktemp("source") / EXAMPLE.name  # built from a copy: no build/ left in the repository
    shutil.copytree(EXAMPLE, source, ignore=shutil.ignore_patterns("build", "*.egg-info"))
    proc = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
                           "--target", str(target), str(source)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (target / "rodservo_plugin_example").is_dir()
    return target


def _cli(args, path: Path | None, tmp_path: Path, timeout: float = 300):
    env = dict(os.environ)
    if path is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(path)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    return subprocess.run([sys.executable, "-m", "rodservo.cli", *args], capture_output=True, text=True, env=env,
                          cwd=tmp_path, timeout=timeout)


def test_the_installed_example_is_listed_by_help(plugin_path, tmp_path):
    proc = _cli(["--help"], plugin_path, tmp_path)
    assert proc.returncode == 0
    assert "lagarm (plug-in: rodservo-plugin-example 0.1.0)" in proc.stdout
    assert "noisysim (plug-in: rodservo-plugin-example 0.1.0)" in proc.stdout
    bare = _cli(["--help"], None, tmp_path)  # not installed here: not listed
    assert "lagarm" not in bare.stdout


def test_the_plugin_driver_runs_on_a_simulated_clock_with_no_wrapper(plugin_path, tmp_path):
    proc = _cli(["run", "--driver", "lagarm", "--sim-time", "--quiet", "--max-seconds", "40",
                 "--set", "robot.lagarm.time_constant_s=0.08", *FAST], plugin_path, tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    header = next((tmp_path / "runs").glob("*/run.jsonl")).read_text().splitlines()[0]
    assert '"driver":"lagarm"' in header and '"time_constant_s":0.08' in header


def test_a_plugin_camera_that_declares_simulation_takes_the_packaged_model_and_the_truth(plugin_path, tmp_path):
    """The checks ask what a camera is: `noisysim` declares simulated images and ground truth, so
    ``features.model: null`` and ``perception.source: truth`` are allowed with it (once refused for
    every camera not named 'sim')."""
    proc = _cli(["run", "--driver", "lagarm", "--camera", "noisysim", "--sim-time", "--quiet", "--max-seconds", "40",
                 *FAST], plugin_path, tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_a_real_camera_is_still_refused_the_packaged_model_and_the_truth(tmp_path):
    proc = _cli(["run", "--driver", "sim", "--camera", "opencv", "--sim-time", "--set", "perception.source=truth"],
                None, tmp_path)
    assert proc.returncode == 2
    assert "ground_truth" in proc.stderr and "Traceback" not in proc.stderr


def test_sim_time_is_refused_for_a_driver_that_does_not_simulate(tmp_path):
    proc = _cli(["run", "--driver", "fake", "--sim-time"], None, tmp_path)
    assert proc.returncode == 2
    assert "--sim-time" in proc.stderr and "does not simulate" in proc.stderr


def _fake_dist(root: Path, name: str, entry_points: str) -> Path:
    """A distribution's metadata by hand (what pip leaves): enough for entry points to be found."""
    d = root / f"{name.replace('-', '_')}-1.0.dist-info"
    d.mkdir(parents=True)
    (d / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 1.0\n")
    (d / "entry_points.txt").write_text(entry_points)
    return root


def test_a_plugin_that_cannot_be_imported_is_one_line_when_chosen(tmp_path):
    path = _fake_dist(tmp_path / "site", "broken-plugin",
                      "[rodservo.robot_drivers]\nbroken = not_a_module_anywhere:Driver\n")
    listed = _cli(["--help"], path, tmp_path)
    assert "broken (plug-in: broken-plugin 1.0)" in listed.stdout
    proc = _cli(["run", "--driver", "broken", "--sim-time"], path, tmp_path)
    assert proc.returncode == 2
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1 and "broken-plugin 1.0" in err[0] and "not_a_module_anywhere" in err[0], proc.stderr
    ok = _cli(["run", "--driver", "sim", "--sim-time", "--quiet", "--max-seconds", "40", *FAST], path, tmp_path)
    assert ok.returncode == 0, ok.stderr[-2000:]  # the broken plug-in costs the other drivers nothing


def test_a_plugin_cannot_replace_a_built_in_driver(tmp_path):
    path = _fake_dist(tmp_path / "site", "sneaky-plugin", "[rodservo.robot_drivers]\nur5 = sneaky:Driver\n")
    proc = _cli(["--help"], path, tmp_path)
    assert proc.returncode == 0
    assert "plug-in left out: rodservo.robot_drivers: 'ur5' from sneaky-plugin 1.0" in proc.stdout
