"""Every bounded input and every capped safety value, at the command line, where users meet them.

Each case runs a command as a user types it (`rodservo.cli.main([...])` with stderr captured,
or `python -m rodservo.cli ...` in a subprocess where the process itself matters: unbounded
reads, deep nesting, CPU time), and asserts: exit code 2, exactly one non-empty line on stderr,
starting "rodservo: " and naming what was wrong, no "Traceback", and nothing connected: no
fake-controller thread, no ur5 worker process, no run log written beyond its header (and for
the refusals made while the config loads, no run folder at all).
"""
from __future__ import annotations

import json
import multiprocessing
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_bad_input import _cli  # main([...]) with stdout/stderr captured and argparse's exit caught

from rodservo.controller.features import PCAFeatures
from rodservo.models import save_feature_map

ROOT = Path(__file__).resolve().parents[1]
LAB = str(ROOT / "config" / "dual_ur5.yaml")


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """The hostile (and a few good) input files, made once."""
    d = tmp_path_factory.mktemp("inputs")
    (d / "dup.yaml").write_text("loop:\n  rate_hz: 30\n  rate_hz: 5\n")
    (d / "dup_arm.yaml").write_text("robot:\n  arms:\n    - name: left\n      saturation: [0.01, 0.01, 0.1]\n"
                                    "      saturation: [0.5, 0.5, 3]\n    - name: right\n")
    (d / "deep.yaml").write_text("loop: " + "[" * 20000 + "]" * 20000 + "\n")
    (d / "deep40.yaml").write_text("loop: " + "[" * 40 + "]" * 40 + "\n")
    items = ["&a0 [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]"] + [
        f"&a{i} [" + ", ".join([f"*a{i - 1}"] * 10) + "]" for i in range(1, 9)]
    (d / "bomb.yaml").write_text("loop: [" + ", ".join(items) + "]\n")  # ~600 bytes, 10^9 values expanded
    (d / "bigint.yaml").write_text("loop:\n  rate_hz: " + "9" * 400 + "\n")
    (d / "hold_text.yaml").write_text("loop:\n  hold_timeout_s: 1e300\n")  # YAML 1.1: a string
    (d / "hold_num.yaml").write_text("loop:\n  hold_timeout_s: 1.0e+300\n")  # a number
    (d / "latin1.yaml").write_bytes("loop:\n  rate_hz: 30 # \xe9\n".encode("latin-1"))
    (d / "same_hosts.yaml").write_text(Path(LAB).read_text().replace("192.0.2.101", "127.0.0.61")
                                       .replace("192.0.2.102", "127.0.0.61"))
    (d / "names.yaml").write_text(Path(LAB).read_text().replace("192.0.2.101", "left-ur5.invalid")
                                  .replace("192.0.2.102", "right-ur5.invalid"))
    (d / "conf_dir").mkdir()
    (d / "big.yaml").write_bytes(b"# " + b"x" * (1100 * 1024) + b"\n")  # a regular file past the size bound
    rng = np.random.default_rng(0)
    fm = PCAFeatures.fit(rng.normal(size=(40, 50, 2)), 6, meta={"image_size": [640, 480]})
    save_feature_map(fm, d / "pca_ok.pt")
    fm.meta["val_mean_px"] = 1e12
    save_feature_map(fm, d / "pca_wide.pt")
    fm.meta["val_mean_px"], fm.meta["val_p99_px"] = 1.0, float("nan")
    save_feature_map(fm, d / "pca_nan.pt")
    (d / "huge").mkdir()
    cv2.imwrite(str(d / "huge" / "f0.png"), np.zeros((12000, 12000, 3), np.uint8))
    w = cv2.VideoWriter(str(d / "wide.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (1600, 1200))
    for _ in range(3):
        w.write(np.zeros((1200, 1600, 3), np.uint8))
    w.release()
    return d


def _assert_refused(code, err, match):
    assert code == 2, (code, err)
    assert "Traceback" not in err, err
    lines = [x for x in err.splitlines() if x.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("rodservo: ") and match in lines[0], (match, lines[0])


def _no_cycles(log_dir: Path) -> bool:
    """No run folder, or run logs holding a header and no cycle (nothing was commanded)."""
    for f in log_dir.glob("*/run.jsonl") if log_dir.exists() else []:
        if any(json.loads(line).get("type") == "cycle" for line in f.read_text().splitlines()):
            return False
    return True


RUN = ["run", "--no-status", "--log-dir", "{runs}"]
FAKE = [*RUN, "--driver", "fake"]
UR5 = ["run", "--config", LAB, "--camera", "sim", "--no-status", "--log-dir", "{runs}"]
OK_HOSTS = ["--arm-host", "right=127.0.0.3"]

# (id, argv, text the one line must contain, run folder allowed (the refusal comes after the log opened))
CASES = [
    # -- the config file: size, encoding, depth, aliases, repeated keys, numbers
    ("config_dev_zero", ["config", "--config", "/dev/zero"], "is a device, not a file", False),
    ("config_too_large", ["config", "--config", "{d}/big.yaml"], "larger than 1024 KiB", False),
    ("config_is_a_folder", ["config", "--config", "{d}/conf_dir"], "cannot read config file", False),
    ("config_not_utf8", ["config", "--config", "{d}/latin1.yaml"], "not UTF-8", False),
    ("yaml_depth_40", ["config", "--config", "{d}/deep40.yaml"], "nested more than 32 levels deep", False),
    ("yaml_duplicate_key", ["config", "--config", "{d}/dup.yaml"], "duplicate key 'rate_hz' (first at line 2)",
     False),
    ("yaml_duplicate_saturation", ["run", "--config", "{d}/dup_arm.yaml", "--driver", "sim"],
     "duplicate key 'saturation'", False),
    ("int_400_digits_file", ["config", "--config", "{d}/bigint.yaml"], "loop.rate_hz: 99999", False),
    ("int_400_digits_set", ["config", "--set", "loop.rate_hz=" + "7" * 400], "loop.rate_hz: 77777", False),
    ("1e300_is_text", ["config", "--config", "{d}/hold_text.yaml"], "YAML reads this as text", False),
    ("1.0e+300_is_capped", ["config", "--config", "{d}/hold_num.yaml"], "above the cap caps.hold_timeout_s", False),
    # -- --set paths and values
    ("set_index_on_section", ["config", "--set", "loop[0].rate_hz=1"], "loop is not a list", False),
    ("set_index_out_of_range", ["config", "--set", "robot.arms[7].host=10.0.0.1"], "no item 7", False),
    ("set_list_as_section", ["config", "--set", "robot.arms.host=10.0.0.1"], "arms is not a section", False),
    ("set_empty_part", ["config", "--set", "loop..rate_hz=1"], "is not a key", False),
    ("set_negative_index", ["config", "--set", "robot.arms[-1].host=10.0.0.1"], "is not a key", False),
    ("set_self_alias", ["config", "--set", "loop.rate_hz=&a [*a]"], "loop.rate_hz", False),
    ("set_bad_yaml", ["config", "--set", "loop.rate_hz=[1"], "not valid YAML", False),
    # -- safety caps and cross-checks
    ("saturation_50x", [*RUN, "--set", "robot.arms[0].saturation=[0.5, 0.5, 3]"], "caps.linear_speed = 0.05", False),
    ("saturation_wz", [*RUN, "--set", "robot.arms[1].saturation=[0.01, 0.01, 3]"], "caps.angular_speed = 0.5",
     False),
    ("acceleration_1000", [*RUN, "--set", "robot.arms[0].acceleration=[1000, 1]"], "caps.linear_acceleration",
     False),
    ("angular_acceleration", [*RUN, "--set", "robot.arms[0].acceleration=[0.1, 100]"],
     "caps.angular_acceleration", False),
    ("speedl_acceleration", [*RUN, "--set", "robot.ur5.acceleration=1.5"], "robot.ur5.acceleration: 1.5", False),
    ("gripper_distance_0_1000", [*RUN, "--set", "robot.gripper_distance=[0, 1000]"], "gripper_distance[0]", False),
    ("gripper_distance_over_rod", [*RUN, "--set", "robot.gripper_distance=[0.25, 0.9]"], "rod.length = 0.5", False),
    ("hold_timeout_1e300", [*RUN, "--set", "loop.hold_timeout_s=1.0e+300"], "caps.hold_timeout_s = 5", False),
    ("frame_age_1e9", [*RUN, "--set", "camera.max_frame_age_s=1.0e+9"], "caps.frame_age_s = 0.3", False),
    ("watchdog_off", [*UR5, "--set", "robot.ur5.watchdog_hz=0"], "robot.ur5.watchdog_hz: 0.0", False),
    ("watchdog_vs_keepalive", [*UR5, "--set", "robot.ur5.watchdog_hz=20"], "2 x keepalive_s", False),
    ("no_time_limit", [*RUN, "--set", "loop.max_seconds=null"], "loop.max_seconds: None", False),
    ("run_time_cap", [*RUN, "--set", "loop.max_seconds=1.0e+9"], "caps.run_time_s = 1800", False),
    ("cap_over_its_ceiling", [*RUN, "--set", "caps.linear_speed=10"], "caps.linear_speed: 10", False),
    ("cap_switched_off", [*RUN, "--set", "caps.hold_timeout_s=1.0e+300"], "caps.hold_timeout_s", False),
    ("max_seconds_nan", [*RUN, "--max-seconds", "nan"], "--max-seconds: 'nan'", False),
    ("max_seconds_inf", [*RUN, "--max-seconds", "inf"], "--max-seconds: 'inf'", False),
    ("max_seconds_negative", [*RUN, "--max-seconds=-5"], "--max-seconds: '-5'", False),
    ("max_seconds_zero", [*RUN, "--max-seconds", "0"], "--max-seconds: '0'", False),
    ("max_seconds_above_cap", [*RUN, "--max-seconds", "1e9"], "--max-seconds: 1e+09 s is above the cap", False),
    ("workspace_beyond_reach", [*RUN, "--set", "robot.arms[0].workspace_max=[2.0, 0.06, 0.35]"],
     "beyond a UR5's reach", False),
    ("workspace_turns_too_far", [*RUN, "--set", "robot.arms[0].workspace_min=[0.29, -0.06, -4]"],
     "at most pi rad", False),
    ("base_pose_1e300", [*RUN, "--set", "robot.arms[0].base_pose=[1.0e+300, 0, 0]"], "base_pose[0]", False),
    ("workspace_too_large_to_sample",
     [*RUN, "--driver", "sim", "--set", "robot.arms[0].workspace_min=[0.05, -0.06, -0.35]",
      "--set", "robot.arms[0].workspace_max=[0.1, 0.06, 0.35]", "--set", "robot.arms[0].start_pose=[0.07, 0, 0]"],
     "none of 10000 random poses", True),
    # -- feature model metadata
    ("model_val_mean_1e12", [*RUN, "--driver", "sim", "--set", "features.kind=pca",
                             "--set", "features.model={d}/pca_wide.pt"], "widens the out-of-training-data limit",
     True),
    ("model_val_p99_nan", [*RUN, "--driver", "sim", "--set", "features.kind=pca",
                           "--set", "features.model={d}/pca_nan.pt"], "val_p99_px = nan", True),
    # -- addresses (ur5 driver)
    ("host_empty", [*UR5, "--arm-host", "left=", *OK_HOSTS], "'' (arm 'left') empty", False),
    ("host_unspecified_v4", [*UR5, "--arm-host", "left=0.0.0.0", *OK_HOSTS], "unspecified address", False),
    ("host_unspecified_v6", [*UR5, "--arm-host", "left=::", *OK_HOSTS], "unspecified address", False),
    ("host_broadcast", [*UR5, "--arm-host", "left=255.255.255.255", *OK_HOSTS], "broadcast", False),
    ("host_port", [*UR5, "--arm-host", "left=127.0.0.2:30004", *OK_HOSTS], "has a port", False),
    ("host_v6_port", [*UR5, "--arm-host", "left=[::1]:30004", *OK_HOSTS], "has a port or brackets", False),
    ("host_url", [*UR5, "--arm-host", "left=http://192.168.1.101", *OK_HOSTS], "is a URL", False),
    ("host_space", [*UR5, "--arm-host", "left=ur5 left", *OK_HOSTS], "contains a space", False),
    ("host_bad_ipv4", [*UR5, "--arm-host", "left=192.168.1.300", *OK_HOSTS], "not a valid IPv4", False),
    ("host_bad_name", [*UR5, "--arm-host", "left=ur5_left", *OK_HOSTS], "not a valid host name", False),
    ("host_same_twice", [*UR5, "--arm-host", "left=127.0.0.3", *OK_HOSTS], "both name the controller", False),
    ("host_same_in_file", ["run", "--config", "{d}/same_hosts.yaml", "--camera", "sim", "--no-status",
                           "--log-dir", "{runs}"], "both name the controller '127.0.0.61'", False),
    ("host_same_resolved", [*UR5, "--arm-host", "left=localhost", "--arm-host", "right=127.0.0.1"],
     "both name the controller 127.0.0.1", False),
    ("host_does_not_resolve", [*UR5, "--arm-host", "left=no-such-ur5.invalid", *OK_HOSTS],
     "(arm 'left'): 'no-such-ur5.invalid' does not resolve", False),
    ("arm_host_syntax", [*UR5, "--arm-host", "left"], "expected NAME=IP", False),
    ("arm_host_unknown_arm", [*UR5, "--arm-host", "middle=127.0.0.2"], "no arm named 'middle'", False),
    ("check_same_host", ["check", "--config", LAB, "--camera", "sim", "--arm-host", "left=127.0.0.3", *OK_HOSTS],
     "both name the controller", False),
    # -- --inject-fault
    ("fault_unknown", [*FAKE, "--inject-fault", "left:boom@3"], "unknown fault 'boom'", False),
    ("fault_unknown_arm", [*FAKE, "--inject-fault", "middle:die@3"], "no arm named 'middle'", False),
    ("fault_syntax", [*FAKE, "--inject-fault", "left-die-3"], "expected ARM:FAULT@SECONDS", False),
    ("fault_time_nan", [*FAKE, "--inject-fault", "left:die@nan"], "finite number of seconds", False),
    ("fault_time_negative", [*FAKE, "--inject-fault", "left:die@-1"], "finite number of seconds", False),
    ("fault_not_fake", [*RUN, "--driver", "sim", "--inject-fault", "left:die@3"], "only the fake driver", False),
    # -- benches that run simulated arms only
    ("bench_soak_ur5", ["bench", "soak", "--driver", "ur5", "--arm-host", "left=127.0.0.2"],
     "--driver ur5, --arm-host: not allowed with bench soak", False),
    ("bench_loop_fake", ["bench", "loop", "--driver", "fake"], "--driver fake: not allowed with bench loop", False),
    ("bench_loop_camera", ["bench", "loop", "--camera", "opencv"], "--camera opencv", False),
    ("bench_loop_set_driver", ["bench", "loop", "--set", "robot.driver=ur5"], "--set robot.driver", False),
    ("bench_loop_seconds_nan", ["bench", "loop", "--seconds", "nan"], "--seconds: 'nan'", False),
    ("bench_loop_interval_zero", ["bench", "loop", "--interval", "0"], "--interval: '0'", False),
    # -- replay frames
    ("replay_12000px_frame", [*RUN, "--driver", "sim", "--camera", "replay", "--set", "camera.replay.path={d}/huge",
                              "--set", "perception.source=image", "--set", "features.kind=pca",
                              "--set", "features.model={d}/pca_ok.pt"], "12000x12000 px", True),
    ("replay_wide_video", [*RUN, "--driver", "sim", "--camera", "replay", "--set", "camera.replay.path={d}/wide.avi",
                           "--set", "perception.source=image", "--set", "features.kind=pca",
                           "--set", "features.model={d}/pca_ok.pt"], "1600x1200 px", True),
]


def _argv(argv, d, runs):
    return [a.replace("{d}", str(d)).replace("{runs}", str(runs)) for a in argv]


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_refused_in_one_line_with_exit_2_and_nothing_connected(case, files, tmp_path):
    name, argv, match, log_allowed = case
    runs = tmp_path / "runs"
    threads = threading.active_count()
    t0 = time.perf_counter()
    code, err = _cli(_argv(argv, files, runs))
    elapsed = time.perf_counter() - t0
    _assert_refused(code, err, match)
    assert threading.active_count() <= threads + 1  # no fake controller threads (a hung name lookup at most)
    assert multiprocessing.active_children() == []  # no ur5 worker process
    assert log_allowed or not runs.exists(), "refused after the run log was opened"
    assert _no_cycles(runs)
    assert elapsed < 30, f"{name}: {elapsed:.1f} s"


# Where the process matters (unbounded reads, recursion, CPU time): a real subprocess, timed.
SUBPROCESS_CASES = [
    ("dev_zero", ["config", "--config", "/dev/zero"], "is a device, not a file"),
    ("yaml_20000_deep", ["run", "--config", "{d}/deep.yaml", "--no-status", "--log-dir", "{runs}"], "nest"),
    ("alias_bomb", ["run", "--config", "{d}/bomb.yaml", "--no-status", "--log-dir", "{runs}"],
     "more than 20000 values"),
    ("max_seconds_nan", ["run", "--driver", "sim", "--max-seconds", "nan", "--log-dir", "{runs}"], "--max-seconds"),
    ("unresolvable_host", [*UR5, "--arm-host", "left=no-such-ur5.invalid", *OK_HOSTS], "does not resolve"),
    ("bench_soak_ur5", ["bench", "soak", "--driver", "ur5", "--arm-host", "left=127.0.0.2"], "not allowed"),
]


@pytest.mark.parametrize("case", SUBPROCESS_CASES, ids=[c[0] for c in SUBPROCESS_CASES])
def test_refused_as_a_user_runs_it(case, files, tmp_path):
    name, argv, match = case
    runs = tmp_path / "runs"
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "rodservo.cli", *_argv(argv, files, runs)], capture_output=True,
                          text=True, timeout=60, cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT / "src")))
    elapsed = time.perf_counter() - t0
    _assert_refused(proc.returncode, proc.stderr, match)
    assert not runs.exists()
    assert elapsed < 15, f"{name}: {elapsed:.1f} s"  # the alias bomb took 34 s of CPU before


def test_a_hanging_name_lookup_is_bounded(files, tmp_path, monkeypatch):
    """No network: a lookup may hang. It is abandoned after robot.ur5.resolve_timeout_s."""
    def hang(*args, **kwargs):
        time.sleep(3.0)
        raise socket.gaierror("too late")

    monkeypatch.setattr(socket, "getaddrinfo", hang)
    t0 = time.perf_counter()
    code, err = _cli(["run", *UR5[1:], "--set", "robot.ur5.resolve_timeout_s=0.3", "--arm-host",
                      "left=slow-dns.example", *OK_HOSTS])
    assert time.perf_counter() - t0 < 2.0
    _assert_refused(code, err, "'slow-dns.example' did not resolve within 0.3 s")


@pytest.mark.parametrize("argv", [
    ["config", "--config", LAB, "--driver", "sim"],  # the lab's hosts: never resolved for a dry run
    ["config", "--config", "{d}/names.yaml", "--driver", "sim"],  # names that do not resolve: not looked up
    ["config", "--config", LAB, "--arm-host", "left=::1"],  # an IPv6 literal (loopback)
    ["config", "--config", LAB, "--arm-host", "left=localhost"],
    ["config", "--set", "caps.linear_speed=0.1", "--set", "robot.arms[0].saturation=[0.1, 0.1, 0.1]"],
    ["config", "--set", "camera.max_frame_age_s=0.25"],  # a simulated webcam's 0.1-0.15 s old frames
])
def test_good_inputs_are_accepted(argv, files, monkeypatch):
    looked_up = []
    real = socket.getaddrinfo
    monkeypatch.setattr(socket, "getaddrinfo", lambda *a, **k: looked_up.append(a[0]) or real(*a, **k))
    code, err = _cli(_argv(argv, files, "unused"))
    assert code == 0, err
    if "--driver" in argv:
        assert looked_up == []


def test_max_seconds_is_what_the_run_uses_and_logs(tmp_path):
    code, err = _cli(["run", "--driver", "sim", "--sim-time", "--quiet", "--log-dir", str(tmp_path),
                      "--max-seconds", "2.5", "--summary-json", str(tmp_path / "s.json")])
    assert code == 3, err
    header = json.loads(next(tmp_path.glob("*/run.jsonl")).read_text().splitlines()[0])
    assert header["config"]["loop"]["max_seconds"] == 2.5
    assert json.loads((tmp_path / "s.json").read_text())["duration_s"] == pytest.approx(2.5, abs=0.2)


def test_case_count():
    """The closing note's figures: how many command-level cases (every one refused without a traceback)."""
    n = len(CASES) + len(SUBPROCESS_CASES) + 1
    print(f"command-level refusal cases: {n} ({len(CASES)} in-process, {len(SUBPROCESS_CASES)} subprocesses, "
          f"1 hanging lookup)")
    assert n >= 80


def test_replay_frames_up_to_twice_the_camera_size_are_resized_larger_refused(tmp_path):
    from rodservo.clock import SimClock
    from rodservo.config.perception_schema import CameraConfig
    from rodservo.drivers.camera_replay import ReplayCamera
    from rodservo.errors import InputError

    ok, big = tmp_path / "ok", tmp_path / "big"
    ok.mkdir()
    big.mkdir()
    cv2.imwrite(str(ok / "f0.png"), np.full((96, 128, 3), 200, np.uint8))  # exactly 2x 64x48
    cv2.imwrite(str(big / "f0.png"), np.full((97, 128, 3), 200, np.uint8))  # one row more
    cfg = CameraConfig(driver="replay", width=64, height=48)
    cfg.replay.path, cfg.replay.rate = str(ok), 10.0
    cam = ReplayCamera(cfg, SimClock())
    cam.connect()
    assert cam.read_latest().image.shape == (48, 64, 3)
    cfg.replay.path = str(big)
    with pytest.raises(InputError, match=r"frames of 128x97 px; frames may be at most 2x .*\(128x96"):
        ReplayCamera(cfg, SimClock())  # refused before anything connects
