"""YAML configs load into validated objects; bad ones give one clear line."""
import subprocess
import sys
from pathlib import Path

import pytest

from rodservo.config import Config, ConfigError, config_from_mapping, load_config, to_mapping

ROOT = Path(__file__).resolve().parents[1]


def test_shipped_sim_yaml_is_the_packaged_default():
    assert to_mapping(load_config(ROOT / "config" / "sim.yaml")) == to_mapping(Config())


def test_lab_config_loads_with_the_experiment_saturation():
    cfg = load_config(ROOT / "config" / "dual_ur5.yaml")
    assert cfg.robot.driver == "ur5"
    assert [a.saturation for a in cfg.robot.arms] == [[0.01, 0.01, 0.1]] * 2
    assert len({a.host for a in cfg.robot.arms}) == 2


@pytest.mark.parametrize("data,match", [
    ({"loop": {"rate_hz": -3}}, r"loop\.rate_hz: -3.* >= 1"),
    ({"loop": {"rate": 30}}, r"loop\.rate: unknown key; allowed keys here: .*rate_hz"),
    ({"mpc": {"alpha": "x"}}, r"mpc\.alpha: 'x' is not allowed"),
    ({"mpc": {"alpha": 1.5}}, r"mpc\.alpha: 1\.5 .*<= 1"),
    ({"robot": {"arms": [{"name": "a", "saturation": [1, 2]}]}}, r"robot\.arms\[0\]\.saturation: .*length 3"),
    ({"robot": {"driver": "abb"}}, r"robot\.driver: 'abb' .*'sim', 'fake', 'ur5'"),
    ({"estimator": {"kind": "newton"}}, r"estimator\.kind"),
    ({"loop": {"max_consecutive_overruns": True}}, r"an integer"),
    ({"target": {"mode": "pose", "pose": [0.3, 0, 0]}}, r"target\.pose.*6 numbers"),
    ({"robot": {"arms": [{"name": "a", "start_pose": [9, 0, 0]}, {"name": "b"}]}}, r"start_pose\[0\].*outside"),
    ([1, 2], r"expected a mapping"),
])
def test_bad_values_name_key_value_and_what_is_allowed(data, match):
    with pytest.raises(ConfigError, match=match):
        config_from_mapping(data, "x.yaml")


def test_file_errors_name_the_file(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("loop: {rate_hz: [1, 2\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml: not valid YAML at line"):
        load_config(bad)


def test_cli_bad_config_is_one_line_exit_2_no_traceback(tmp_path):
    bad = tmp_path / "c.yaml"
    bad.write_text("mpc:\n  horizon: 0\n")
    proc = subprocess.run([sys.executable, "-m", "rodservo.cli", "run", "--config", str(bad), "--no-status"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    lines = [x for x in proc.stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and "c.yaml: mpc.horizon: 0" in lines[0] and ">= 1" in lines[0]


def test_cli_bad_override_is_one_line_exit_2():
    proc = subprocess.run([sys.executable, "-m", "rodservo.cli", "run", "--set", "loop.rate_hz=fast"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "loop.rate_hz: 'fast'" in proc.stderr


# ---------------------------------------------------------------------------- caps and overrides
from rodservo.config.caps import CapsConfig  # noqa: E402
from rodservo.config.fields import describe  # noqa: E402
from rodservo.config.schema import overrides_in_force  # noqa: E402


def test_shipped_configs_are_within_the_caps_and_override_nothing():
    for name in ("sim.yaml", "dual_ur5.yaml"):
        assert overrides_in_force(load_config(ROOT / "config" / name)) == []


def test_a_raised_cap_lets_the_value_through_and_is_listed():
    data = {"caps": {"linear_speed": 0.1, "frame_age_s": 0.2},
            "robot": {"arms": [{"name": "left", "saturation": [0.08, 0.08, 0.1]}, {"name": "right"}]}}
    with pytest.raises(ConfigError, match=r"caps\.linear_speed = 0\.05 m/s.*at most 0\.25"):
        config_from_mapping({"robot": data["robot"]}, "x.yaml")
    cfg = config_from_mapping(data, "x.yaml")
    assert overrides_in_force(cfg) == ["caps.linear_speed = 0.1 m/s (default 0.05 m/s, ceiling 0.25 m/s)"]
    # a cap lowered below its default is no override (it only refuses more)
    assert overrides_in_force(config_from_mapping({"caps": {"run_time_s": 600.0}}, "x.yaml")) == []


@pytest.mark.parametrize("key", [f.name for f in __import__("dataclasses").fields(CapsConfig)])
def test_no_cap_can_be_switched_off(key):
    with pytest.raises(ConfigError, match=rf"caps\.{key}: .*<= "):
        config_from_mapping({"caps": {key: 1.0e+300}}, "x.yaml")
    with pytest.raises(ConfigError, match=rf"caps\.{key}: .*> 0"):
        config_from_mapping({"caps": {key: 0}}, "x.yaml")


# keys of sections other helpers own (perception) or of camera driver blocks beside their drivers
_NOT_OURS = ("perception.", "camera.sim.", "camera.opencv.")
_CAPPED = {"loop.max_seconds", "loop.hold_timeout_s", "camera.max_frame_age_s", "robot.arms[].saturation",
           "robot.arms[].acceleration"}


def test_every_number_has_both_bounds_or_a_cap():
    loose = [k for k, tp, _, _ in describe(Config)
             if ("number" in tp or "integer" in tp) and not k.startswith(_NOT_OURS) and k not in _CAPPED
             and not ("<=" in tp and (">=" in tp or ">" in tp))]
    assert loose == []


@pytest.mark.parametrize("text,match", [
    ("loop:\n  rate_hz: 30\nloop:\n  max_seconds: 10\n", "duplicate key 'loop' (first at line 1)"),
    ("a: &x [1, *x]\n", "a: unknown key"),  # a self-referencing alias: refused without walking it
    ("loop: " + "{a: " * 33 + "1" + "}" * 33 + "\n", "nested more than 32 levels deep"),
    ("mpc:\n  q: [" + ", ".join(["0.1"] * 20001) + "]\n", "more than 20000 values"),
])
def test_yaml_bounds(tmp_path, text, match):
    p = tmp_path / "c.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match.replace("(", r"\(").replace(")", r"\)")):
        load_config(p)


def test_anchors_and_merge_keys_still_load(tmp_path):
    """Aliases are bounded, not banned: a lab file may share one arm's limits with the other."""
    p = tmp_path / "c.yaml"
    p.write_text("robot:\n  arms:\n    - &arm {name: left, host: 10.0.0.1, saturation: [0.02, 0.02, 0.2]}\n"
                 "    - {<<: *arm, name: right, host: 10.0.0.2, base_pose: [0.55, 0, 3.14159]}\n")
    cfg = load_config(p)
    assert [a.name for a in cfg.robot.arms] == ["left", "right"]
    assert cfg.robot.arms[1].saturation == [0.02, 0.02, 0.2]  # merged; the explicit keys are no duplicates


def test_gripper_distance_and_watchdog_cross_checks():
    with pytest.raises(ConfigError, match=r"gripper_distance: max 0\.5 m is not below rod\.length = 0\.5 m"):
        config_from_mapping({"robot": {"gripper_distance": [0.25, 0.5]}}, "x.yaml")
    cfg = config_from_mapping({"robot": {"gripper_distance": [0.25, 0.9]}, "rod": {"length": 1.0}}, "x.yaml")
    assert cfg.robot.gripper_distance == [0.25, 0.9]  # a longer rod allows it
    with pytest.raises(ConfigError, match=r"watchdog_hz: 120 Hz is above rtde_frequency"):
        config_from_mapping({"robot": {"ur5": {"watchdog_hz": 120, "rtde_frequency": 100, "keepalive_s": 0.001}}})
    assert config_from_mapping({"robot": {"ur5": {"watchdog_hz": 4}}}).robot.ur5.watchdog_hz == 4.0


def test_same_host_for_both_arms_is_refused_only_for_the_network_driver():
    arms = [{"name": "left", "host": "10.0.0.1"}, {"name": "right", "host": "10.0.0.1", "base_pose": [0.55, 0, 3.14]}]
    assert config_from_mapping({"robot": {"driver": "sim", "arms": arms}}).robot.driver == "sim"
    with pytest.raises(ConfigError, match="both name the controller '10.0.0.1'"):
        config_from_mapping({"robot": {"driver": "ur5", "arms": arms}})


# ---------------------------------------------------------------------------- paths in a config file

def _lab_folder(tmp_path):
    """A lab folder with a config that names a model, a target and a replay recording by relative paths."""
    lab = tmp_path / "lab"
    (lab / "models").mkdir(parents=True)
    (lab / "models" / "m.pt").write_bytes(b"x")
    (lab / "shapes").mkdir()
    (lab / "shapes" / "t.json").write_text("[]")
    (lab / "trained.yaml").write_text("features: {model: models/m.pt}\n"
                                      "target: {mode: file, file: shapes/t.json}\n"
                                      "camera: {replay: {path: video/run.mp4}}\n")
    return lab


def test_relative_paths_in_a_config_file_resolve_against_its_folder(tmp_path, monkeypatch):
    lab = _lab_folder(tmp_path)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    cfg = load_config(lab / "trained.yaml")
    assert cfg.features.model == str(lab / "models" / "m.pt")
    assert cfg.target.file == str(lab / "shapes" / "t.json")
    assert cfg.camera.replay.path == str(lab / "video" / "run.mp4")  # driver blocks too
    cfg.check_files()  # both files it reads are there (the replay video is not in use: camera.driver sim)
    monkeypatch.chdir(lab)  # from the config's own folder, the paths stay as written
    cfg = load_config("trained.yaml")
    assert cfg.features.model == "models/m.pt" and cfg.target.file == "shapes/t.json"
    absolute = tmp_path / "abs.pt"
    (lab / "abs.yaml").write_text(f"features: {{model: {absolute}}}\n")
    assert load_config(lab / "abs.yaml").features.model == str(absolute)  # absolute: left alone


def test_a_missing_file_names_the_key_and_the_path_tried(tmp_path, monkeypatch):
    lab = _lab_folder(tmp_path)
    (lab / "models" / "m.pt").unlink()
    monkeypatch.chdir(tmp_path)
    cfg = load_config(lab / "trained.yaml")
    with pytest.raises(ConfigError) as exc:
        cfg.check_files()
    msg = str(exc.value)
    assert msg.startswith(f"features.model: {lab / 'models' / 'm.pt'}: file not found")
    assert "relative to that file's folder" in msg
    cfg.features.model = None
    (lab / "shapes" / "t.json").unlink()
    with pytest.raises(ConfigError, match=r"^target\.file: .*shapes/t\.json: file not found"):
        cfg.check_files()


def test_run_from_another_folder_finds_the_configs_model_and_a_missing_one_is_one_line(tmp_path):
    """Through the CLI: a config in another folder; the model next to it is found, and a missing one
    is refused in one line naming the key and the path tried, before anything runs (no run folder)."""
    lab = tmp_path / "lab"
    (lab / "models").mkdir(parents=True)
    (lab / "trained.yaml").write_text("features: {kind: pca, model: models/m.pt}\n")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    p = subprocess.run([sys.executable, "-m", "rodservo.cli", "run", "--config", str(lab / "trained.yaml"),
                        "--driver", "sim", "--no-status"], capture_output=True, text=True, timeout=120, cwd=elsewhere)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.strip() == (f"rodservo: features.model: {lab / 'models' / 'm.pt'}: file not found (a relative "
                                f"path in a config file is relative to that file's folder; on the command line, to "
                                f"the current folder)")
    assert not (elsewhere / "runs").exists()


def test_a_config_path_with_a_folder_that_is_not_there_gets_the_packaged_hint(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError) as exc:
        load_config("config/dual_ur5.yaml")
    msg = str(exc.value)
    assert msg.startswith("config/dual_ur5.yaml: config file not found; dual_ur5.yaml is a packaged config")
    assert "'--config dual_ur5.yaml'" in msg and "rodservo init" in msg
    with pytest.raises(ConfigError, match="not found"):
        load_config("config/nothing.yaml")  # no packaged config of that name: the plain line
