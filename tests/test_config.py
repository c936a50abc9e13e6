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
