"""Issue 29, item 7 (and the paths of item 8): every command that takes a path, given a name that
is not UTF-8 (the byte 0xE9, Latin-1 'é', in a UTF-8 locale) and a non-ASCII name in the C locale
(UTF-8 'é' with Python's file system encoding ASCII: ``LC_ALL=C PYTHONUTF8=0
PYTHONCOERCECLOCALE=0``), at the command line in the process a user runs.

The options come from the parsers themselves: every option whose type has a path role
(`rodservo.commands.common.path_role`) must be covered by a case below, or the matrix fails
(`test_every_path_option_of_every_parser_is_in_the_matrix`); and an option that looks like a
path by its name, metavar or help but has no path type fails too
(`test_no_option_names_a_file_without_a_path_type`), so a new path option cannot escape.

Each case runs the command for real on files it made under such names (a config, a dataset, a
run log, a model, a video, labelled photographs) and writes every output under such names; it
passes when the command ends with its success code, no signal (the OpenCV crash was SIGSEGV,
nothing printed), no traceback, no internal error, and every output it names exists at exactly
those bytes, non-empty. One invocation covers several options of a command.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SIM_YAML = ROOT / "config" / "sim.yaml"
PCA6 = ROOT / "src" / "rodservo" / "models" / "pca_p6.pt"
DAE6 = ROOT / "src" / "rodservo" / "models" / "dae_p6.pt"
HANG_S = 600.0
C_LOCALE = {"LC_ALL": "C", "LANG": "C", "PYTHONUTF8": "0", "PYTHONCOERCECLOCALE": "0", "PYTHONIOENCODING": ""}
NAMES = {"latin1": (b"\xe9", {}), "c_locale": ("é".encode(), C_LOCALE)}  # the bytes of 'é' in the name; the env

try:
    import rerun  # noqa: F401

    HAVE_RERUN = True
except ImportError:  # pragma: no cover - the viz extra is optional
    HAVE_RERUN = False


def parser_options() -> dict[str, dict[str, str]]:
    """{command path ('run', 'bench photos'): {dest: path role}} for every path option of every parser."""
    from rodservo.cli import build_parser
    from rodservo.commands.common import path_role

    out: dict[str, dict[str, str]] = {}

    def walk(p: argparse.ArgumentParser, prefix: list[str]) -> None:
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sub in a.choices.items():
                    walk(sub, prefix + [name])
            elif path_role(a):
                out.setdefault(" ".join(prefix), {})[a.dest] = path_role(a)

    walk(build_parser(), [])
    return out


def every_option():
    from rodservo.cli import build_parser

    def walk(p, prefix):
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sub in a.choices.items():
                    yield from walk(sub, prefix + [name])
            else:
                yield " ".join(prefix), a

    yield from walk(build_parser(), [])


# --- the cases -----------------------------------------------------------------------------------------

@dataclass
class Case:
    command: str  # as parser_options names it
    covers: tuple  # the dests whose paths this invocation gives a bad name
    argv: list  # "{NAME}" placeholders: the fixture or output of that name (see `Files`)
    codes: tuple = (0,)
    outputs: tuple = ()  # placeholders that must exist afterwards (a file non-empty, a folder not empty)
    needs_rerun: bool = False
    needs: str = ""  # a module the command needs (an optional extra); skipped without it
    note: str = ""


SIM_RUN = ["--driver", "sim", "--sim-time", "--no-status", "--quiet"]
JACOBIAN = ["--seconds", "4", "--ramp", "3", "--radius", "0.005", "--rot-amplitude", "0.02", "--estimators", "r1"]

CASES = [
    Case("run", ("config", "summary_json", "log_dir", "record"),
         ["run", "--config", "{config}", *SIM_RUN, "--max-seconds", "1", "--summary-json", "{out_json}",
          "--log-dir", "{out_dir}", "--record", "{out_avi}"], (0, 3), ("out_json", "out_dir", "out_avi")),
    Case("run", ("view_save",), ["run", *SIM_RUN, "--max-seconds", "1", "--log-dir", "{out_dir}",
                                 "--view-save", "{out_rrd}"], (0, 3), ("out_rrd",), needs_rerun=True),
    Case("bench loop", ("config", "json"), ["bench", "loop", "--config", "{config}", "--seconds", "1", "--interval",
                                            "1", "--json", "{out_json}"], (0,), ("out_json",)),
    Case("bench loop", ("view_save",), ["bench", "loop", "--seconds", "1", "--interval", "1", "--view-save",
                                        "{out_rrd}"], (0,), ("out_rrd",), needs_rerun=True),
    Case("bench soak", ("config", "json"), ["bench", "soak", "--config", "{config}", "--seconds", "1", "--interval",
                                            "1", "--json", "{out_json}"], (0,), ("out_json",)),
    Case("bench soak", ("view_save",), ["bench", "soak", "--seconds", "1", "--interval", "1", "--view-save",
                                        "{out_rrd}"], (0,), ("out_rrd",), needs_rerun=True),
    Case("bench control", ("config", "json"), ["bench", "control", "--config", "{config}", "--targets", "1",
                                               "--estimators", "r1", "--max-seconds", "3", "--json", "{out_json}"],
         (0, 1), ("out_json",)),
    Case("bench centerline", ("json",), ["bench", "centerline", "--frames", "1", "--repeat", "1", "--skip-slow",
                                         "--sequence", "2", "--json", "{out_json}"], (0,), ("out_json",)),
    Case("bench features", ("config", "data", "json"),  # (the data's last chunk is held out: two chunks)
         ["bench", "features", "--config", "{config}", "--data", "{data2}", "--p", "2", "--epochs", "1", "--test", "10",
          "--timing-frames", "1", "--threads", "1", "--json", "{out_json}"], (0,), ("out_json",)),
    Case("bench mujoco", ("config", "json"), ["bench", "mujoco", "--config", "{config}", "--presets", "stiff_rod",
                                              "--targets", "1", "--json", "{out_json}"], (0,), ("out_json",),
         needs="mujoco"),
    Case("bench occlusion", ("json",), ["bench", "occlusion", "--frames", "1", "--hold-frames", "1", "--json",
                                        "{out_json}"], (0,), ("out_json",)),
    Case("bench robustness", ("config", "out"),
         ["bench", "robustness", "--config", "{config}", "--targets", "1", "--estimators", "r1", "--cells", "ideal",
          "--workers", "1", "--out", "{out_dir}"], (0, 1), ("out_dir",)),
    Case("bench segmentation", ("json",), ["bench", "segmentation", "--sequences", "1", "--frames", "2", "--hard", "0",
                                           "--json", "{out_json}"], (0,), ("out_json",)),
    Case("bench photos", ("dirs", "json", "frames_out"),
         ["bench", "photos", "{photos}", "--repeat", "1", "--json", "{out_json}", "--frames-out", "{out_dir}"], (0,),
         ("out_json", "out_dir")),
    Case("check", ("config",), ["check", "--config", "{config}", "--no-camera"], (0,)),
    Case("home", ("config",), ["home", "--config", "{config}"], (0,)),
    Case("snapshot", ("config", "out", "raw", "save_target"),
         ["snapshot", "--config", "{config}", "--out", "{out_png}", "--raw", "{out_raw}", "--save-target",
          "{out_json}"], (0,), ("out_png", "out_raw", "out_json")),
    Case("collect", ("config", "out"), ["collect", "--config", "{config}", "--out", "{out_dir}", "--samples", "20",
                                        "--chunk-size", "20", "--no-progress"], (0,), ("out_dir",)),
    Case("collect", ("view_save",), ["collect", "--out", "{out_dir2}", "--samples", "20", "--chunk-size", "20",
                                     "--no-progress", "--view-save", "{out_rrd}"], (0,), ("out_rrd",),
         needs_rerun=True),
    Case("train", ("data", "out", "config"), ["train", "--data", "{data}", "--out", "{out_pt}", "--config", "{config}",
                                              "--features", "pca", "--no-progress"], (0, 1), ("out_pt",),
         note="exit 1: a model run would not take, written all the same"),
    Case("train", ("prior_only",), ["train", "--data", "{data}", "--out", "{out_pt}", "--prior-only", "{model}",
                                    "--no-progress"], (0, 1), ("out_pt",)),
    Case("train", ("init",), ["train", "--data", "{data}", "--out", "{out_pt}", "--init", "{dae}", "--epochs", "1",
                              "--no-progress"], (0, 1), ("out_pt",)),
    Case("plot", ("runlog", "out"), ["plot", "{runlog}", "--out", "{out_dir}"], (0,), ("out_dir",)),
    Case("view", ("runlog", "save", "video"), ["view", "{runlog}", "--save", "{out_rrd}", "--video", "{video}"], (0,),
         ("out_rrd",), needs_rerun=True),
    Case("experiment jacobian", ("config", "out"),
         ["experiment", "jacobian", "--config", "{config}", *JACOBIAN, "--out",
          "{out_dir}"], (0,), ("out_dir",)),
    Case("experiment jacobian", ("view_save",),
         ["experiment", "jacobian", *JACOBIAN, "--out", "{out_dir2}", "--view-save",
          "{out_rrd}"], (0,), ("out_rrd",), needs_rerun=True),
    Case("config", ("config",), ["config", "--config", "{config}"], (0,)),
    Case("init", ("out",), ["init", "--config", "sim.yaml", "--out", "{out_yaml}"], (0,), ("out_yaml",)),
]


# --- the files under bad names ---------------------------------------------------------------------------

class Files:
    """Inputs made once per name kind (under names with the kind's byte), outputs named per case."""

    def __init__(self, root: Path, kind: str):
        self.root, self.kind = root, kind
        self.mark = NAMES[kind][0]
        self.inputs = self._make_inputs()

    def name(self, stem: str, suffix: str = "") -> Path:
        """``root/<stem>-caf<é bytes><suffix>`` as a str path of this (UTF-8) test process."""
        return self.root / os.fsdecode(stem.encode() + b"-caf" + self.mark + suffix.encode())

    def _make_inputs(self) -> dict[str, Path]:
        from test_command_matrix import _dataset
        from test_real_frames import H, W, draw_cable, scene  # noqa: F401

        from rodservo.cvio import write_image

        d: dict[str, Path] = {}
        d["config"] = self.name("config", ".yaml")
        shutil.copyfile(SIM_YAML, d["config"])
        d["data"] = _dataset(self.name("data"))
        d["data2"] = _dataset(self.name("data2"))
        from rodservo.learning.dataset import write_chunk

        rng = np.random.default_rng(1)
        u = np.linspace(200, 440, 50)
        c = np.stack([np.stack([u, 240 + 20 * np.sin(u / 40 + k / 13)], axis=1) for k in range(200)])
        write_chunk(d["data2"], 1, c + rng.normal(scale=0.5, size=c.shape), rng.normal(scale=0.01, size=(200, 6)),
                    np.arange(200) * 0.1, {"n_points": 50, "image_size": [640, 480]})
        d["model"] = self.name("model", ".pt")
        shutil.copyfile(PCA6, d["model"])
        d["dae"] = self.name("dae", ".pt")
        shutil.copyfile(DAE6, d["dae"])
        log_dir = self.name("runs")
        subprocess.run([sys.executable, "-m", "rodservo.cli", "run", *SIM_RUN, "--max-seconds", "2", "--log-dir",
                        str(log_dir)], env=_env(), cwd=ROOT, timeout=HANG_S, check=False, capture_output=True)
        d["runlog"] = next(log_dir.glob("*/run.jsonl"))
        import cv2

        d["video"] = self.name("video", ".avi")
        w = cv2.VideoWriter(str(self.root / "plain.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (640, 480))
        for k in range(10):
            w.write(np.full((480, 640, 3), 20 * k, np.uint8))
        w.release()
        shutil.move(self.root / "plain.avi", d["video"])
        d["photos"] = self.name("photos")
        d["photos"].mkdir()
        img, rod, _colour = scene("dark_pieces")
        photo = os.fsdecode(b"00000-" + self.mark)
        assert write_image(d["photos"] / f"{photo}.jpg", np.clip(img + 0.5, 0, 255).astype(np.uint8))
        r = np.round(rod).astype(int)
        (d["photos"] / f"{photo}.txt").write_text(f"{len(r)} " + " ".join(f"{x} {y}" for x, y in r) + "\n")
        return d

    def subst(self, case: Case, work: Path) -> tuple[list[bytes], dict[str, Path]]:
        outs = {"out_json": ("out", ".json"), "out_dir": ("outdir", ""), "out_dir2": ("outdir2", ""),
                "out_avi": ("video-out", ".avi"), "out_rrd": ("stream", ".rrd"), "out_png": ("snap", ".png"),
                "out_raw": ("raw", ".png"), "out_pt": ("model-out", ".pt"), "out_yaml": ("init", ".yaml")}
        paths = dict(self.inputs)
        for key, (stem, suffix) in outs.items():
            paths[key] = work / self.name(stem, suffix).name
        argv = []
        for a in case.argv:
            if a.startswith("{") and a.endswith("}"):
                argv.append(os.fsencode(paths[a[1:-1]]))
            else:
                argv.append(a.encode())
        return argv, paths


def _env(extra=None):
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    env.update(extra or {})
    return env


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    made = {}

    def get(kind: str) -> Files:
        if kind not in made:
            made[kind] = Files(tmp_path_factory.mktemp(f"paths-{kind}"), kind)
        return made[kind]

    return get


def problems(case: Case, proc, paths: dict, err: str) -> list[str]:
    bad = []
    if proc.returncode < 0:
        bad.append(f"killed by signal {-proc.returncode} (nothing printed: the OpenCV crash)")
    elif proc.returncode not in case.codes:
        bad.append(f"exit {proc.returncode}, expected one of {case.codes}")
    if "Traceback" in err:
        bad.append("traceback")
    if "internal error" in err:
        bad.append("internal error")
    if "UnicodeEncodeError" in err or "surrogates not allowed" in err:
        bad.append("a library met the name's bytes")
    for key in case.outputs:
        p = paths[key]
        if not p.exists():
            bad.append(f"{key} not written at its name {os.fsencode(p)!r}")
        elif p.is_dir() and not any(p.iterdir()):
            bad.append(f"{key}: folder {os.fsencode(p)!r} is empty")
        elif p.is_file() and p.stat().st_size == 0:
            bad.append(f"{key}: {os.fsencode(p)!r} is empty")
    return bad


@pytest.mark.slow
@pytest.mark.parametrize("kind", list(NAMES))
@pytest.mark.parametrize("case", CASES, ids=[f"{c.command.replace(' ', '-')}-{'+'.join(c.covers)}" for c in CASES])
def test_path_matrix(case, kind, files, tmp_path):
    if case.needs_rerun and not HAVE_RERUN:
        pytest.skip("the viz extra is not installed")
    if case.needs:
        pytest.importorskip(case.needs)
    f = files(kind)
    argv, paths = f.subst(case, tmp_path)
    env = _env(NAMES[kind][1])
    env["XDG_CONFIG_HOME"], env["XDG_DATA_HOME"] = str(tmp_path / "xdg-config"), str(tmp_path / "xdg-data")
    proc = subprocess.run([os.fsencode(sys.executable), b"-m", b"rodservo.cli", *argv], capture_output=True,
                          env=env, cwd=tmp_path, timeout=HANG_S)
    err = proc.stderr.decode("utf-8", "replace")
    bad = problems(case, proc, paths, err)
    assert not bad, f"{case.command} {case.covers} ({kind}): {'; '.join(bad)}\nstderr: {err[-3000:]}"


def test_every_path_option_of_every_parser_is_in_the_matrix():
    covered: dict[str, set] = {}
    for c in CASES:
        covered.setdefault(c.command, set()).update(c.covers)
    missing = [f"{cmd} {dest}" for cmd, dests in parser_options().items() for dest in dests
               if dest not in covered.get(cmd, set())]
    assert not missing, f"path options without a case in tests/test_path_matrix.py: {missing}"
    stale = [f"{c.command} {d}" for c in CASES for d in c.covers if d not in parser_options().get(c.command, {})]
    assert not stale, f"cases for options that are not path options (any more): {stale}"


PATH_WORDS = ("file", "folder", "path", "dir", "yaml", "json", "video", "model", "rrd", "png", "runlog", "log",
              "config", "data", "out", "save", "record", "raw", "init")
NOT_PATHS = {("init", "config"): "a packaged config's name, not a path (rodservo init --config sim.yaml)",
             ("check", "json"): "a flag: the results as JSON on stdout",
             ("run", "overwrite_summary"): "a flag", ("view", "no_video"): "a flag",
             ("collect", "record_every"): "a count of cycles",
             ("bench photos", "busy"): "folder names among the DIRs (which sets are busy backgrounds), not paths"}


def test_no_option_names_a_file_without_a_path_type():
    """An option whose dest, metavar or help speaks of a file, a folder or a path has a path type
    (so the guard and this matrix see it); the exceptions are named with their reason."""
    from rodservo.commands.common import path_role

    suspicious = []
    for cmd, a in every_option():
        if path_role(a) or isinstance(a, argparse._SubParsersAction) or a.dest in ("help", "version"):
            continue
        if (cmd, a.dest) in NOT_PATHS or a.nargs == 0 or isinstance(a, argparse.BooleanOptionalAction):
            continue
        if a.choices is not None or a.type in (int, float):
            continue
        words = set(a.dest.lower().split("_")) | set(str(a.metavar or "").lower().split("_"))
        help_text = (a.help or "").lower()
        names_it = bool(words & set(PATH_WORDS)) or any(
            phrase in help_text for phrase in ("to this file", "file to", "folder", "this path", "file name",
                                               "a path", "model file", "write it", "dataset"))
        if names_it:
            suspicious.append(f"{cmd} {a.option_strings or a.dest} (metavar {a.metavar}): {a.help}")
    assert not suspicious, "options that name a file or folder without a path type (rodservo.commands.common): " + \
        "\n".join(suspicious)


@pytest.mark.slow
def test_the_matrix_reads_what_it_wrote(files, tmp_path):
    """The run case's outputs are what they claim: the video has frames, the summary is JSON."""
    from rodservo.cvio import open_video_capture

    f = files("latin1")
    case = CASES[0]
    argv, paths = f.subst(case, tmp_path)
    proc = subprocess.run([os.fsencode(sys.executable), b"-m", b"rodservo.cli", *argv], capture_output=True,
                          env=_env(), cwd=tmp_path, timeout=HANG_S)
    assert proc.returncode in (0, 3), proc.stderr.decode(errors="replace")[-2000:]
    cap = open_video_capture(paths["out_avi"])
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    assert n >= 10
    assert json.loads(paths["out_json"].read_text())["cycles"] >= 10
