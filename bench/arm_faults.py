"""Arm faults mid-run, at the fakes: `rodservo run --driver ur5` against two loopback fake UR controllers
(the real ur_rtde wheel in the driver's workers), one fault injected into the left controller once both
arms move, then what each controller received and did.

    python bench/arm_faults.py [--repeats 3] [--faults drop_return,jump,...] [--command run|collect|home]

Per fault and run: the exit code and the stop line; for each arm the first stop after the fault (a
speedStop, a zero speedL, a stopScript or a dashboard `stop` it received, or the controller's own stop:
a protective stop, an e-stop, a stopped program, its watchdog, its death), when it was still (its
integrated velocity zero; a controller that died measures nothing: the other arm), and any non-zero
speedL it received with its program running after its first stop (must be none). `outside_box` drifts
the arm out of its box by itself (a push), so it never becomes still: its first stop is what counts.
The table gives min / median / max over the runs of fault → first stop (the later of the two arms) and
fault → both arms still, against `robot.stop_timeout_s`.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from ur_fixtures import free_loopback_hosts, wait_until  # noqa: E402

from rodservo.config import load_config  # noqa: E402
from rodservo.testing.fake_ur import FakeURProcess, tool_down_pose  # noqa: E402

CONFIG = ROOT / "config" / "dual_ur5.yaml"

# fault name -> (control-channel lines for the left controller, the words the stop line must hold)
FAULTS: dict[str, tuple[list[str], str]] = {
    "protective_stop": (["protective_stop"], "protective stop"),
    "estop": (["estop"], "emergency stop"),
    "stop_program": (["stop_program"], "program not running"),
    "drop": (["drop 5"], "connection"),
    "drop_return": (["drop 0.3"], "connection"),
    "drop_at_once": (["drop 0"], "connection"),
    "die": (["die"], "connection"),
    "freeze": (["freeze"], "stale"),
    "jump": (["offset 0.1,0"], "jumped"),
    "clock_back_5s": (["clock_step -5"], "clock"),
    "clock_back_50ms": (["clock_step -0.05"], "clock"),
    "clock_fast": (["clock_rate 1.5"], "clock"),
    "latency_200ms": (["latency 0.2"], "late"),
    "outside_box": (["drift 0.02,0"], "outside its workspace box"),
}


def _records(path: Path, host: str) -> list[dict]:
    rows = []
    if not path.exists():
        return rows
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            row = json.loads(line)
        except ValueError:
            continue
        if row.get("host") == host:
            rows.append(row)
    return rows


def first_stop(rows: list[dict], t: float, stop_decel: float) -> tuple[float, str] | None:
    """(mono time, what) of the first stop a controller received after `t`: a speedStop, a stopScript, a zero
    speedL at the stop deceleration (the driver's stop), a dashboard `stop`, or its own watchdog."""
    found = []
    for r in rows:
        if r["mono"] <= t:
            continue
        k = r.get("kind")
        if k == "command" and r["name"] in ("speedStop", "stopScript"):
            found.append((r["mono"], r["name"]))
        elif k == "command" and r["name"] == "speedL" and not any(r["xd"]) and r["acceleration"] == stop_decel:
            found.append((r["mono"], "zero speedL"))  # the stop's: at the stop deceleration
        elif k == "dashboard" and r["line"] == "stop":
            found.append((r["mono"], "dashboard stop"))
        elif k == "event" and r.get("event") == "program_stopped":  # the controller's own stop (a protective
            found.append((r["mono"], f"controller: {r.get('why', '')}"))  # stop, an e-stop, its watchdog, ...)
        elif k == "event" and r.get("event") == "died":
            found.append((r["mono"], "controller died"))
    return min(found) if found else None


def moves_after(rows: list[dict], t: float) -> list[dict]:
    """The non-zero speedL a controller received after `t` with its program running (one that arrives at a
    controller that stopped itself, a protective stop, moves nothing)."""
    return [r for r in rows if r.get("kind") == "command" and r["name"] == "speedL" and any(r["xd"]) and r["mono"] > t
            and r.get("running", True)]


def died(rows: list[dict]) -> bool:
    return any(r.get("kind") == "event" and r.get("event") == "died" for r in rows)


def still_at(rows: list[dict], t: float) -> float | None:
    """When the controller's arm was still after `t`: `t` itself if it was still then (its last `moving` /
    `still` event before `t` says so), else its first `still` event after `t`; None if it never was."""
    before = [r for r in rows if r.get("kind") == "event" and r.get("event") in ("moving", "still") and r["mono"] <= t]
    if before and before[-1]["event"] == "still":
        return t
    for r in rows:
        if r.get("kind") == "event" and r.get("event") == "still" and r["mono"] > t:
            return r["mono"]
    return None


def one(fault: str, command: str, tmp: Path, timeout_s: float = 60.0, sets: tuple = ()) -> dict:
    lines, words = FAULTS[fault]
    cfg = load_config(CONFIG)
    hosts = dict(zip(("left", "right"), free_loopback_hosts(2), strict=True))
    record = tmp / "fakes.jsonl"
    fakes = {}
    try:
        for arm in cfg.robot.arms:
            x, y, th = arm.start_pose
            fakes[arm.name] = FakeURProcess(hosts[arm.name], tool_down_pose(x, y, th, z=0.2), record=record,
                                          start_timeout=60.0)
        cmd = [sys.executable, "-m", "rodservo.cli", command, "--config", str(CONFIG), "--driver", "ur5",
               "--camera", "sim", "--set", "camera.sim.preset=ideal"]
        for item in sets:
            cmd += ["--set", item]
        if command == "run":
            cmd += ["--no-status", "--max-seconds", "40", "--log-dir", str(tmp / "runs")]
        elif command == "collect":
            cmd += ["--samples", "2000", "--out", str(tmp / "data"), "--no-status"]
        for name, host in hosts.items():
            cmd += ["--arm-host", f"{name}={host}"]
        env = dict(os.environ, PYTHONPATH=str(ROOT / "src"))
        if command == "home":  # start away from start_pose so that home moves
            fakes["left"].command("pose " + ",".join(map(str, tool_down_pose(0.33, 0.02, 0.0, z=0.2))))
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp)

        def moving():
            if p.poll() is not None:
                return True
            rows = fakes["left"].records("command")
            return sum(1 for r in rows if r["name"] == "speedL" and any(r["xd"])) >= 20

        ok, _ = wait_until(moving, timeout_s, step=0.05)
        if not ok or p.poll() is not None:
            out, err = p.communicate(timeout=30)
            return {"fault": fault, "error": f"the {command} did not get to moving the arms: {err[-500:]}"}
        t_fault = time.monotonic()
        for line in lines:
            try:
                fakes["left"].command(line, timeout=1.0)
            except OSError:
                pass
        try:
            out, err = p.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            out, err = p.communicate()
        time.sleep(0.6)  # the fakes record the stops' effect (still)
        res = {"fault": fault, "exit": p.returncode, "t_fault": t_fault,
               "line": next((ln for ln in reversed(err.splitlines()) if ln.startswith("rodservo:")), err[-300:]),
               "arms": {}}
        res["words_ok"] = words in res["line"]
        for name in ("left", "right"):
            rows = _records(record, hosts[name])
            st = first_stop(rows, t_fault, cfg.robot.ur5.stop_deceleration)
            still = still_at(rows, t_fault)
            after = moves_after(rows, st[0]) if st else moves_after(rows, t_fault)
            res["arms"][name] = {"died": died(rows), "first_stop_s": None if st is None else st[0] - t_fault,
                                 "how": None if st is None else st[1],
                                 "still_s": None if still is None else still - t_fault,
                                 "moves_after_stop": len(after),
                                 "after_fault": [{k: v for k, v in r.items() if k not in ("host", "wall")}
                                                 for r in rows if r["mono"] > t_fault - 0.05][:60]}
        return res
    finally:
        for f in fakes.values():
            f.stop()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--faults", default=",".join(FAULTS))
    ap.add_argument("--command", default="run", choices=("run", "collect", "home"))
    ap.add_argument("--json", help="write every run's record here")
    ap.add_argument("--set", action="append", default=[], help="a config override for the runs (KEY=VALUE)")
    args = ap.parse_args()
    bound = load_config(CONFIG).robot.stop_timeout_s
    faults = [f for f in args.faults.split(",") if f]
    unknown = [f for f in faults if f not in FAULTS]
    if unknown:
        print(f"arm_faults: unknown fault(s) {unknown}; known: {', '.join(FAULTS)}", file=sys.stderr)
        return 2
    all_runs = []
    print(f"rodservo {args.command} --driver ur5 against two fake controllers; fault in 'left'; "
          f"robot.stop_timeout_s {bound:g} s; {args.repeats} run(s) each")
    print(f"{'fault':<16} {'exits':<10} {'fault->first stop (both arms) min/med/max':>44} "
          f"{'fault->both still min/med/max':>32}  moves after stop  line")
    for fault in faults:
        runs = []
        for _ in range(args.repeats):
            with tempfile.TemporaryDirectory(prefix="arm-faults-") as tmp:
                runs.append(one(fault, args.command, Path(tmp), sets=tuple(args.set)))
        all_runs += runs
        good = [r for r in runs if "error" not in r]
        if not good:
            print(f"{fault:<16} {runs[0]['error']}")
            continue

        def worst(r, key):  # (a controller that died stops nothing and measures nothing: the other arm)
            vals = [a[key] for a in r["arms"].values() if key == "first_stop_s" or not a.get("died")]
            return None if any(v is None for v in vals) else max(vals)

        stops = [worst(r, "first_stop_s") for r in good]
        stills = [worst(r, "still_s") for r in good]

        def mmm(v):
            if any(x is None for x in v):
                return f"missing in {sum(x is None for x in v)} run(s)"
            return f"{min(v) * 1000:.0f} / {statistics.median(v) * 1000:.0f} / {max(v) * 1000:.0f} ms"

        exits = ",".join(str(r["exit"]) for r in good)
        after = sum(a["moves_after_stop"] for r in good for a in r["arms"].values())
        print(f"{fault:<16} {exits:<10} {mmm(stops):>44} {mmm(stills):>32}  {after:>16}  {good[-1]['line'][:150]}")
    if args.json:
        Path(args.json).write_text(json.dumps(all_runs, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
