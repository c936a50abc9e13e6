"""The red-team matrix of issue 19, findings 8-17 (the command side), as tests: every case at the
command line in a subprocess, as a user meets it. Each asserts its exit code, one line on stderr
for a refusal (the last line where the command printed figures or a status first), no
"Traceback" and no "internal error"; a case that does not end within its time limit is a hang.

``python tests/test_command_matrix.py`` runs the same cases outside pytest and prints the counts
the issue's closing note asks for: cases, internal errors, tracebacks, hangs, wrong exit codes.
"""
from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config" / "dual_ur5.yaml"
PCA6 = ROOT / "src" / "rodservo" / "models" / "pca_p6.pt"
DAE6 = ROOT / "src" / "rodservo" / "models" / "dae_p6.pt"
HANG_S = 150.0  # a case still running after this long is a hang (a busy 2-core machine: generous)


@dataclass
class Case:
    id: str
    finding: int
    argv: list  # "{tmp}" and the fixture names below are filled in
    code: int
    words: tuple = ()  # in the last stderr line (or in stdout, for `out_words`)
    out_words: tuple = ()
    one_line: bool = True  # stderr is exactly one line
    signal: tuple | None = None  # (signal, text to wait for in the output before sending it, delay s)
    head: int = 0  # stdout+stderr piped into `head -N`: the pipe closes after N lines
    stdout: str = ""  # "full": stdout is /dev/full
    env: dict = field(default_factory=dict)
    fsize: int | None = None  # RLIMIT_FSIZE (ulimit -f), SIGXFSZ left at its default
    close_fd: int | None = None  # started with this descriptor closed (`>&-`)
    max_s: float | None = None  # the case must end within this long (after the signal, if any)
    check: object = None  # f(tmp, result) for what else must hold


def _env(extra=None):
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.update(extra or {})
    return env


@dataclass
class Result:
    code: int | None
    out: str
    err: str
    hung: bool
    took: float


def run_case(case: Case, tmp: Path, files: dict) -> Result:
    """Run one case; `files` maps placeholder names to paths."""
    subst = {"tmp": str(tmp), **{k: str(v) for k, v in files.items()}}
    argv = [a.format(**subst) if isinstance(a, str) else a for a in case.argv]
    cmd = [sys.executable, "-m", "rodservo.cli", *argv]
    stdout = open("/dev/full", "w") if case.stdout == "full" else subprocess.PIPE

    def pre():
        if case.fsize is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (case.fsize, case.fsize))
        if case.close_fd is not None:
            os.close(case.close_fd)

    env = _env(dict(case.env, PYTHONUNBUFFERED="1") if case.signal else case.env)  # the ready text comes at once
    proc = subprocess.Popen(cmd, stdout=stdout, stderr=subprocess.STDOUT if case.head else subprocess.PIPE,
                            text=True, errors="replace", env=env, cwd=tmp,
                            preexec_fn=pre if case.fsize is not None or case.close_fd is not None else None)
    out, err = [], []

    def reader(stream, sink, limit=None):
        for i, line in enumerate(stream):
            sink.append(line)
            if limit and i + 1 >= limit:
                stream.close()  # like `head -N`: the reader goes away
                return

    threads = []
    if proc.stdout is not None:
        threads.append(threading.Thread(target=reader, args=(proc.stdout, out, case.head or None), daemon=True))
    if proc.stderr is not None:
        threads.append(threading.Thread(target=reader, args=(proc.stderr, err), daemon=True))
    for t in threads:
        t.start()
    t0 = time.monotonic()
    if case.signal is not None:
        sig, ready, delay = case.signal
        while time.monotonic() - t0 < HANG_S and proc.poll() is None and ready not in "".join(out + err):
            time.sleep(0.05)
        time.sleep(delay)
        t0 = time.monotonic()
        if proc.poll() is None:
            proc.send_signal(sig)
    try:
        proc.wait(timeout=HANG_S)
        hung = False
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        hung = True
    took = time.monotonic() - t0
    for t in threads:
        t.join(5)
    if stdout is not subprocess.PIPE:
        stdout.close()
    return Result(proc.returncode, "".join(out), "".join(err), hung, took)


def problems(case: Case, r: Result, tmp: Path) -> list[str]:
    """What is wrong with the result of `case` (empty: it passed)."""
    bad = []
    text = r.out + r.err
    if r.hung:
        return [f"hang: still running after {HANG_S:g} s"]
    if "Traceback" in text:
        bad.append("traceback")
    if "internal error" in text:
        bad.append("internal error")
    if r.code != case.code:
        bad.append(f"exit {r.code}, expected {case.code}")
    lines = [x for x in (r.err if not case.head else r.out).splitlines() if x.strip()]
    last = lines[-1] if lines else ""
    if case.one_line and case.code != 0 and len(lines) != 1:
        bad.append(f"{len(lines)} stderr lines, expected 1")
    for w in case.words:
        if w not in last:
            bad.append(f"{w!r} not in the last line {last!r}")
    for w in case.out_words:
        if w not in r.out:
            bad.append(f"{w!r} not in stdout")
    if case.max_s is not None and r.took > case.max_s:
        bad.append(f"took {r.took:.1f} s, at most {case.max_s:g} s")
    if case.check is not None and not bad:
        msg = case.check(tmp, r)
        if msg:
            bad.append(msg)
    return bad


# --- input files the cases need -------------------------------------------------------------------

def _dataset(folder: Path, scale: float = 1.0, nan: bool = False) -> Path:
    from rodservo.learning.dataset import write_chunk

    rng = np.random.default_rng(0)
    u = np.linspace(200, 440, 50)
    c = np.stack([np.stack([u, 240 + 20 * np.sin(u / 40 + k / 10)], axis=1) for k in range(300)])
    c = c + rng.normal(scale=0.5, size=c.shape)
    c = c * scale
    if nan:
        c[7, 3, 0] = np.nan
    write_chunk(folder, 0, c, rng.normal(scale=0.01, size=(300, 6)), np.arange(300) * 0.1,
                {"n_points": 50, "image_size": [640, 480]})
    return folder


def _model(path: Path, src: Path, how: str) -> Path:
    import torch

    payload = torch.load(str(src), map_location="cpu", weights_only=True)
    state = payload["state"]
    if how == "nan":
        state["mean"] = state["mean"].clone()
        state["mean"].view(-1)[0] = float("nan")
    elif how == "inf":
        k = next(k for k in state if k.endswith("_w"))
        state[k] = state[k].clone()
        state[k].view(-1)[0] = float("inf")
    elif how == "huge":  # finite, but encoding overflows float32
        for k in [k for k in state if k.endswith("_w")]:
            state[k] = state[k].float() * 1e30
    torch.save(payload, str(path))
    return path


def _run_log(tmp: Path) -> Path:
    """A short real run log (sim driver, simulated clock)."""
    subprocess.run([sys.executable, "-m", "rodservo.cli", "run", "--driver", "sim", "--sim-time", "--max-seconds", "4",
                    "--quiet", "--log-dir", str(tmp / "src")], env=_env(), cwd=ROOT, timeout=HANG_S, check=False)
    return next((tmp / "src").glob("*/run.jsonl"))


def make_files(tmp: Path) -> dict:
    files = {}
    fifo = tmp / "fifo"
    os.mkfifo(fifo)
    (tmp / "fifodir").mkdir()
    os.mkfifo(tmp / "fifodir" / "a.png")
    (tmp / "afile").write_text("x")
    (tmp / "afolder").mkdir()
    files.update(fifo=fifo, fifodir=tmp / "fifodir", afile=tmp / "afile", afolder=tmp / "afolder")
    files["data"] = _dataset(tmp / "data")
    files["nandata"] = _dataset(tmp / "nandata", nan=True)
    files["hugedata"] = _dataset(tmp / "hugedata", scale=1e30)
    files["nanmodel"] = _model(tmp / "nan.pt", PCA6, "nan")
    files["infmodel"] = _model(tmp / "inf.pt", DAE6, "inf")
    files["hugemodel"] = _model(tmp / "huge.pt", DAE6, "huge")
    np.save(tmp / "complex.npy", (np.random.default_rng(1).uniform(100, 400, (50, 2))).astype(complex))
    files["complex"] = tmp / "complex.npy"
    log = _run_log(tmp)
    rows = log.read_text().splitlines()
    (tmp / "deep.jsonl").write_text("\n".join(rows[:3] + ["[" * 200_000 + "]" * 200_000] + rows[3:]) + "\n")
    head = json.loads(rows[0])
    head["config"]["robot"] = [1, 2]
    head["config"]["camera"] = "x"
    head["config"]["convergence"] = {"t3_px": {"a": [1]}}
    (tmp / "badhead.jsonl").write_text("\n".join([json.dumps(head)] + rows[1:]) + "\n")
    cycles = [json.loads(x) for x in rows if '"cycle"' in x]
    big = [json.loads(x) for x in rows if '"cycle"' not in x and '"summary"' not in x]
    for k in range(60):  # a long log, for a signal during `view --save`
        big += [dict(c, t=c["t"] + 10 * k) for c in cycles]
    (tmp / "big.jsonl").write_text("\n".join(json.dumps(r) for r in big) + "\n")
    files.update(deep=tmp / "deep.jsonl", badhead=tmp / "badhead.jsonl", big=tmp / "big.jsonl")
    (tmp / "é").mkdir()
    (tmp / "é" / "run.jsonl").write_text(log.read_text())
    files["nonascii_log"] = tmp / "é" / "run.jsonl"
    text = CONFIG.read_text(encoding="utf-8").replace("name: left", "name: linké")
    (tmp / "nonascii.yaml").write_text(text.replace("192.0.2.101", "127.0.0.62").replace("192.0.2.102", "127.0.0.62"),
                                       encoding="utf-8")
    files["nonascii"] = tmp / "nonascii.yaml"
    return files


# --- the cases --------------------------------------------------------------------------------------

def _summary_outcome(name: str, want: str, stop=True):
    def check(tmp: Path, r: Result):
        logs = sorted((tmp / name).glob("*/run.jsonl"))
        if not logs:
            return f"no run log under {name}"
        last = json.loads(logs[-1].read_text().splitlines()[-1])
        if last.get("type") != "summary" or last.get("outcome") != want:
            return f"run log ends with {last.get('type')} {last.get('outcome')}, expected summary {want}"
        if stop and last.get("stop_confirmed") is not True:
            return f"stop_confirmed {last.get('stop_confirmed')}"
        return ""
    return check


def _no_file(name: str):
    def check(tmp: Path, r: Result):
        return f"{name} was written" if (tmp / name).exists() else ""
    return check


C_LOCALE = {"LC_ALL": "C", "LANG": "C", "PYTHONUTF8": "0", "PYTHONCOERCECLOCALE": "0", "PYTHONIOENCODING": ""}
SIM_RUN = ["run", "--driver", "sim", "--no-status", "--max-seconds", "3"]

CASES = [
    # 8: blocking waits no signal interrupted
    Case("8-replay-fifo", 8, [*SIM_RUN, "--camera", "replay", "--set", "camera.replay.path={fifo}", "--set",
                              f"features.model={PCA6}", "--log-dir", "{tmp}/runs"], 2, ("pipe (FIFO)",), max_s=60),
    Case("8-replay-folder-with-fifo", 8, ["snapshot", "--camera", "replay", "--set", "camera.replay.path={fifodir}",
                                          "--out", "{tmp}/a.png"], 2, ("holds a.png",), max_s=60),
    Case("8-robot-replay-fifo", 8, ["run", "--driver", "replay", "--camera", "sim", "--no-status", "--set",
                                    "robot.replay.path={fifo}", "--log-dir", "{tmp}/runs"], 2, ("pipe or device",),
         max_s=60),
    Case("8-bench-control-first-sigint", 8, ["bench", "control", "--targets", "4", "--estimators", "r1,bfgs"], 1,
         ("interrupted by SIGINT",), signal=(signal.SIGINT, "bench control", 2.0), max_s=10),
    Case("8-bench-control-first-sigterm", 8, ["bench", "control", "--targets", "4", "--estimators", "r1,bfgs"], 1,
         ("interrupted by SIGTERM",), signal=(signal.SIGTERM, "bench control", 2.0), max_s=10),
    Case("8-config-fifo", 8, ["run", "--config", "{fifo}", "--log-dir", "{tmp}/runs"], 2, ("--config", "pipe (FIFO)"),
         max_s=60),
    Case("8-train-config-fifo", 8, ["train", "--data", "{data}", "--out", "{tmp}/m.pt", "--config", "{fifo}"], 2,
         ("--config", "pipe (FIFO)"), max_s=60),
    Case("8-collect-step-inf", 8, ["collect", "--out", "{tmp}/c", "--step-s", "inf"], 2, ("--step-s",)),
    # 9: a closed stderr never turns a fault into 0
    Case("9-fault-into-head", 9, ["run", "--driver", "fake", "--no-status", "--inject-fault", "right:protective_stop@3",
                                  "--log-dir", "{tmp}/headruns"], 1, head=2, one_line=False,
         check=_summary_outcome("headruns", "fault")),
    # 10: signals and limits
    Case("10-sigusr1-run", 10, ["run", "--driver", "fake", "--no-status", "--log-dir", "{tmp}/usr1"], 1,
         ("interrupted by SIGUSR1",), one_line=False, signal=(signal.SIGUSR1, "record_target", 0.5), max_s=10,
         check=_summary_outcome("usr1", "interrupted")),
    Case("10-sigquit-soak", 10, ["bench", "soak", "--seconds", "120", "--interval", "2"], 1,
         ("interrupted by SIGQUIT",), signal=(signal.SIGQUIT, "bench loop:", 1.0), max_s=10),
    Case("10-sigint-view-save", 10, ["view", "{big}", "--save", "{tmp}/v.rrd"], 1, ("interrupted by SIGINT",),
         signal=(signal.SIGINT, "saving the stream", 1.0), max_s=20),
    Case("10-ulimit-f-0", 10, [*SIM_RUN, "--log-dir", "{tmp}/ulimit"], 2, ("file too large",), fsize=0),
    # 11: train
    Case("11-train-out-dev-full", 11, ["train", "--data", "{data}", "--out", "/dev/full"], 2, ("--out", "device")),
    Case("11-train-out-missing-folder", 11, ["train", "--data", "{data}", "--out", "/proc/nope/m.pt"], 2,
         ("--out", "cannot write")),
    Case("11-train-out-folder", 11, ["train", "--data", "{data}", "--out", "{afolder}"], 2, ("is a folder",)),
    Case("11-train-nan-data", 11, ["train", "--data", "{nandata}", "--out", "{tmp}/m.pt", "--no-progress"], 2,
         ("non-finite centerlines",), check=_no_file("m.pt")),
    Case("11-train-diverges", 11, ["train", "--data", "{hugedata}", "--out", "{tmp}/m2.pt", "--no-progress", "--lr",
                                   "1", "--epochs", "3", "--hidden", "16", "--batch-size", "100"], 2,
         ("training diverged",), one_line=False, check=_no_file("m2.pt")),
    Case("11-train-lr-1e6", 11, ["train", "--data", "{data}", "--out", "{tmp}/m.pt", "--lr", "1e6"], 2, ("--lr",)),
    Case("11-train-lr-nan", 11, ["train", "--data", "{data}", "--out", "{tmp}/m.pt", "--lr", "nan"], 2, ("--lr",)),
    Case("11-train-device", 11, ["train", "--data", "{data}", "--out", "{tmp}/m.pt", "--device", "cpu:99;rm"], 2,
         ("--device",)),
    Case("11-train-hidden-huge", 11, ["train", "--data", "{data}", "--out", "{tmp}/m.pt", "--hidden", "100000000"], 2,
         ("--hidden",)),
    Case("11-train-max-minutes-nan", 11, ["train", "--data", "{data}", "--out", "{tmp}/m.pt", "--max-minutes", "nan"],
         2, ("--max-minutes",)),
    Case("11-train-seed-negative", 11, ["train", "--data", "{data}", "--out", "{tmp}/m.pt", "--seed", "-1"], 2,
         ("--seed",)),
    # 12: collect
    Case("12-collect-step-nan", 12, ["collect", "--out", "{tmp}/c", "--step-s", "nan"], 2, ("--step-s",)),
    Case("12-collect-seed-negative", 12, ["collect", "--out", "{tmp}/c", "--seed", "-1"], 2, ("--seed",)),
    Case("12-collect-out-file", 12, ["collect", "--out", "{afile}"], 2, ("--out", "not a folder")),
    Case("12-collect-out-dev-full", 12, ["collect", "--out", "/dev/full"], 2, ("--out", "not a folder")),
    # 13: output paths and streams, checked before the work
    Case("13-snapshot-out-proc", 13, ["snapshot", "--out", "/proc/nope/a.png"], 2, ("--out", "cannot write")),
    Case("13-snapshot-raw-dev-full", 13, ["snapshot", "--out", "{tmp}/a.png", "--raw", "/dev/full"], 2, ("--raw",)),
    Case("13-check-json-dev-full", 13, ["check", "--driver", "sim", "--no-camera", "--json"], 1,
         ("cannot write the output to stdout", "no space"), stdout="full"),
    Case("13-config-dev-full", 13, ["config"], 1, ("cannot write the output to stdout",), stdout="full"),
    Case("13-config-stdout-closed", 13, ["config"], 1, ("cannot write the output to stdout", "closed"), close_fd=1),
    Case("13-fault-stderr-closed", 13, ["run", "--driver", "fake", "--no-status", "--inject-fault",
                                        "right:protective_stop@1", "--log-dir", "{tmp}/closed"], 1, one_line=False,
         close_fd=2, check=_summary_outcome("closed", "fault")),
    Case("13-soak-json-proc", 13, ["bench", "soak", "--json", "/proc/nope/x.json"], 2, ("--json", "cannot write"),
         max_s=30),
    Case("13-control-json-dev-full", 13, ["bench", "control", "--json", "/dev/full"], 2, ("--json", "device"),
         max_s=30),
    Case("13-features-json-folder", 13, ["bench", "features", "--json", "{afolder}"], 2, ("--json", "is a folder"),
         max_s=30),
    # 14: run logs a reader must survive, and bounded sizes
    Case("14-plot-deep-line", 14, ["plot", "{deep}", "--out", "{tmp}/p1"], 0, out_words=("1 unreadable line",)),
    Case("14-view-deep-line", 14, ["view", "{deep}", "--save", "{tmp}/d.rrd"], 0, out_words=("d.rrd",)),
    Case("14-plot-bad-header", 14, ["plot", "{badhead}", "--out", "{tmp}/p2"], 0, out_words=("malformed",)),
    Case("14-view-bad-header", 14, ["view", "{badhead}", "--save", "{tmp}/b.rrd"], 0, out_words=("b.rrd",)),
    Case("14-plot-transitions-huge", 14, ["plot", "{deep}", "--transitions", "1000000000"], 2, ("--transitions",),
         max_s=30),
    # 15: minor
    Case("15-snapshot-frames-0", 15, ["snapshot", "--out", "{tmp}/a.png", "--frames", "0"], 2, ("--frames",)),
    Case("15-snapshot-frames-negative", 15, ["snapshot", "--out", "{tmp}/a.png", "--frames", "-3"], 2, ("--frames",)),
    Case("15-snapshot-timeout-nan", 15, ["snapshot", "--out", "{tmp}/a.png", "--timeout", "nan"], 2, ("--timeout",)),
    Case("15-check-camera-timeout-nan", 15, ["check", "--camera-timeout", "nan"], 2, ("--camera-timeout",)),
    Case("15-run-log-dir-empty", 15, [*SIM_RUN, "--log-dir", ""], 2, ("--log-dir", "empty")),
    Case("15-complex-target", 15, [*SIM_RUN, "--set", "target.mode=file", "--set", "target.file={complex}",
                                   "--log-dir", "{tmp}/runs"], 2, ("complex",)),
    Case("15-experiment-arm-host", 15, ["experiment", "jacobian", "--config", str(CONFIG), "--arm-host",
                                        "left=127.0.0.2", "--out", "{tmp}/j"], 2, ("--arm-host", "simulator only")),
    Case("15-experiment-set-host", 15, ["experiment", "jacobian", "--set", "robot.arms[0].host=127.0.0.2", "--out",
                                        "{tmp}/j"], 2, ("simulator only",)),
    # 16: a non-ASCII arm name (and file name) in the C locale
    Case("16-nonascii-arm-c-locale", 16, ["check", "--config", "{nonascii}"], 2, ("both name the controller",),
         env=C_LOCALE),
    Case("16-nonascii-run-log-c-locale", 16, ["plot", "{nonascii_log}", "--out", "{tmp}/p3"], 0,
         out_words=("wrote",), env=C_LOCALE),
    # 17: models
    Case("17-model-nan-weights", 17, [*SIM_RUN, "--set", "features.kind=pca", "--set", "features.model={nanmodel}",
                                      "--log-dir", "{tmp}/runs"], 2,
         ("non-finite parameters",)),
    Case("17-model-inf-weights", 17, [*SIM_RUN, "--set", "features.model={infmodel}", "--log-dir", "{tmp}/runs"], 2,
         ("non-finite parameters",)),
    Case("17-model-encodes-inf", 17, [*SIM_RUN, "--set", "features.model={hugemodel}", "--log-dir", "{tmp}/runs"], 2,
         ("straight centerline",)),
    Case("17-replay-camera-without-a-model", 17, [*SIM_RUN, "--camera", "replay", "--set",
                                                  "camera.replay.path={afile}", "--log-dir", "{tmp}/runs"], 2,
         ("packaged models were made from simulated images",)),
    # every bench through the same guard
    Case("guard-bench-sim-seed", 0, ["bench", "sim", "--seed", "-1"], 2, ("--seed",)),
    Case("guard-bench-centerline-frames", 0, ["bench", "centerline", "--frames", "-1"], 2, ("--frames",)),
    Case("guard-bench-control-nan", 0, ["bench", "control", "--max-seconds", "nan"], 2, ("--max-seconds",)),
    Case("guard-bench-sim-length-inf", 0, ["bench", "sim", "--length", "inf"], 2, ("--length",)),
]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("matrix")
    return make_files(tmp)


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_command_matrix(case, files, tmp_path):
    if case.argv[0] == "view":
        pytest.importorskip("rerun")
    r = run_case(case, tmp_path, files)
    bad = problems(case, r, tmp_path)
    assert not bad, f"{case.id}: {'; '.join(bad)}\nstdout: {r.out[-2000:]}\nstderr: {r.err[-3000:]}"


def test_the_matrix_covers_every_command_finding():
    assert {c.finding for c in CASES} >= set(range(8, 18))


# --- the pieces of the guarded entry, at their own level ---------------------------------------------

class _Failing:
    """A text stream whose writes fail with `errno` (EPIPE: the reader left; ENOSPC: /dev/full)."""

    def __init__(self, err: int):
        self.err, self.encoding = err, "ascii"

    def write(self, text):
        raise OSError(self.err, os.strerror(self.err))

    def flush(self):
        pass


def test_a_guarded_stream_escapes_what_the_encoding_cannot_show():
    import io

    from rodservo.streams import GuardedStream

    raw = io.BytesIO()
    s = GuardedStream(io.TextIOWrapper(raw, encoding="ascii"), "stderr")
    s.write("arm 'linké' and 'link\udcc3'\n")
    s.flush()
    assert raw.getvalue() == b"arm 'link\\xe9' and 'link\\xc3'\n" and s.lost is None  # a name's byte: \\xNN


@pytest.mark.parametrize("err,code,want", [(32, 0, 0), (32, 1, 1), (28, 0, 1), (28, 3, 3)])
def test_lost_output_never_turns_a_failure_into_success(err, code, want, monkeypatch):
    """EPIPE (the reader left) keeps the command's code; ENOSPC on stdout turns 0 into 1, never 1 into 0."""
    import io

    from rodservo.streams import guarded_streams

    err_buf = io.StringIO()
    monkeypatch.setattr(sys, "stdout", _Failing(err))
    monkeypatch.setattr(sys, "stderr", err_buf)
    with guarded_streams() as g:
        print("the product")  # never raises
        assert g.finish(code) == want
    assert ("cannot write the output to stdout" in err_buf.getvalue()) == (err == 28 and code == 0)


def test_output_paths_are_checked_without_leaving_anything_behind(tmp_path):
    from rodservo.commands.common import check_output_file, check_output_folder

    (tmp_path / "f").write_text("x")
    assert check_output_file(str(tmp_path / "new" / "deeper" / "m.pt")) == tmp_path / "new" / "deeper" / "m.pt"
    assert check_output_folder(str(tmp_path / "out" / "x")) == tmp_path / "out" / "x"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]  # the probes left nothing, made no folder
    for bad, why in [("", "empty"), (str(tmp_path), "is a folder"), ("/dev/full", "device or pipe"),
                     ("/proc/nope/a.png", "cannot write"), (str(tmp_path / "f" / "x.png"), "cannot write")]:
        with pytest.raises(ValueError, match=why):
            check_output_file(bad)
    with pytest.raises(ValueError, match="must end in .png"):
        check_output_file(str(tmp_path / "a.txt"), (".png",))
    for bad, why in [("", "empty"), (str(tmp_path / "f"), "not a folder"), ("/proc/nope", "cannot write")]:
        with pytest.raises(ValueError, match=why):
            check_output_folder(bad)


def test_a_damaged_run_log_is_read_in_the_writers_shape(tmp_path):
    from rodservo.runlog import load_run

    cycle = {"type": "cycle", "t": 0.0, "phase": "servo", "c": [[1, 2], [3, 4]]}
    rows = [{"type": "header", "config": {"robot": [1, 2], "camera": "x", "convergence": {"t3_px": {"a": 1}},
                                          "estimator": {"kind": "r1"}}, "argv": ["--record", 5]},
            {"type": "event", "name": "target", "c": [[1, "x"]], "s": [[1]]}, cycle, dict(cycle, t=float("inf"))]
    text = "\n".join(json.dumps(r) for r in rows) + "\n" + "[" * 100_000 + "]" * 100_000 + "\n"
    (tmp_path / "run.jsonl").write_text(text)
    run = load_run(tmp_path)
    assert run.skipped_lines == 1 and len(run.cycles) == 1
    from rodservo.config import to_mapping
    from rodservo.config.schema import Config

    default = to_mapping(Config())  # a part of the wrong shape: its default; the rest as written
    assert run.config["estimator"] == {"kind": "r1"}
    assert run.config["robot"] == default["robot"] and run.config["camera"] == default["camera"]
    assert run.config["convergence"]["t3_px"] == default["convergence"]["t3_px"]
    assert run.header["argv"] == ["--record"] and run.target is None and run.events[0]["s"] is None
    assert any("malformed" in n for n in run.notes)


def test_a_fifo_replay_path_is_refused_without_opening_it(tmp_path):
    from rodservo.drivers.camera_replay import check_replay_path
    from rodservo.errors import InputError

    os.mkfifo(tmp_path / "v.mp4")
    (tmp_path / "d").mkdir()
    os.mkfifo(tmp_path / "d" / "0001.png")
    with pytest.raises(InputError, match="pipe"):
        check_replay_path(tmp_path / "v.mp4")
    with pytest.raises(InputError, match="holds 0001.png"):
        check_replay_path(tmp_path / "d")
    check_replay_path(tmp_path / "missing.mp4")  # missing: connect names it


def main() -> int:
    tmp = Path(tempfile.mkdtemp(prefix="rodservo-matrix-"))
    files = make_files(tmp)
    counts = {"cases": 0, "passed": 0, "internal errors": 0, "tracebacks": 0, "hangs": 0, "other failures": 0}
    for case in CASES:
        work = tmp / case.id
        work.mkdir()
        r = run_case(case, work, files)
        bad = problems(case, r, work)
        counts["cases"] += 1
        counts["passed"] += not bad
        counts["internal errors"] += "internal error" in bad
        counts["tracebacks"] += "traceback" in bad
        counts["hangs"] += any(b.startswith("hang") for b in bad)
        counts["other failures"] += bool([b for b in bad if b not in ("internal error", "traceback")
                                          and not b.startswith("hang")])
        print(f"{'ok  ' if not bad else 'FAIL'} {case.id:<36} exit {r.code}  {r.took:5.1f} s"
              + (f"  {'; '.join(bad)}" if bad else ""), flush=True)
    print("; ".join(f"{k} {v}" for k, v in counts.items()))
    return 0 if counts["passed"] == counts["cases"] else 1


if __name__ == "__main__":
    sys.exit(main())
