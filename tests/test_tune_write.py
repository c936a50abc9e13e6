"""`rodservo snapshot --tune --write` (issue #30, item 2): the proposed settings go into the config
file that `rodservo init` wrote, in its perception: section, keeping its comments and other keys
(pasting the printed block at the end gave "duplicate key 'perception'"); the text editing of
`rodservo.config.edit`; the bad uses answered with one line and exit 2, in the process a user runs."""
from __future__ import annotations

import subprocess
import sys

import pytest

from rodservo.config import load_config
from rodservo.config.edit import merge_section
from rodservo.controller.perception.tuning import yaml_text, yaml_value
from rodservo.errors import ConfigError

TEXT = """# a lab's config
loop:
  rate_hz: 30.0   # the loop
perception:
  source: image
  rod_contrast: 0.2   # tuned by hand once
  n_points: 50

features:
  kind: pca
"""


def test_keys_in_the_section_are_replaced_in_place_others_added_comments_kept():
    new, changes = merge_section(TEXT, "perception", {"rod_contrast": "0.391", "rod_channel": "green",
                                                      "expected_end_distance_px": "[30.5, 29]"})
    assert "  rod_contrast: 0.391   # tuned by hand once\n" in new
    assert "# a lab's config\n" in new and "  rate_hz: 30.0   # the loop\n" in new
    lines = new.splitlines()
    i, j = lines.index("perception:"), lines.index("features:")
    assert "  rod_channel: green" in lines[i:j] and "  expected_end_distance_px: [30.5, 29]" in lines[i:j]
    assert new.count("perception:") == 1 and new.count("rod_contrast") == 1
    assert ("rod_contrast", "0.2", "0.391") in changes and ("rod_channel", None, "green") in changes
    again, ch2 = merge_section(new, "perception", {"rod_contrast": "0.4", "rod_channel": "green"})
    assert again.count("rod_contrast") == 1 and "rod_contrast: 0.4   #" in again
    assert ("rod_channel", "green", "green") in ch2


def test_a_missing_section_is_added_and_an_inline_empty_one_opened():
    new, _ = merge_section("loop:\n  rate_hz: 30.0\n", "perception", {"rod_channel": "min"})
    assert new.endswith("perception:\n  rod_channel: min\n")
    new, _ = merge_section("perception: {}  # none yet\nloop: {}\n", "perception", {"rod_channel": "min"})
    assert new.startswith("perception:  # none yet\n  rod_channel: min\nloop: {}\n")
    with pytest.raises(ConfigError, match="inline"):
        merge_section("perception: {rod_channel: min}\n", "perception", {"rod_channel": "red"})
    with pytest.raises(ConfigError, match="nested block"):
        merge_section("perception:\n  rod_colour_ratio:\n    - 1.0\n    - 0.5\n", "perception",
                      {"rod_colour_ratio": "[1.0, 0.5, 0.3]"})


def test_yaml_values_load_back_as_written():
    import yaml

    s = {"rod_channel": "blue/red", "rod_contrast": 2.065, "rod_threshold_ratio": None, "background_kernel_px": 21,
         "expected_end_distance_px": [30.4, 29.7], "rod_chroma_box": [0.559, 1.476, 0.676, 1.421],
         "marker_hsv_low": [0, 96, 10]}
    data = yaml.safe_load(yaml_text(s))["perception"]
    assert data == s
    assert yaml_value(None) == "null" and yaml_value([1, 2.5]) == "[1, 2.5]"


def _run(*args, cwd, timeout=300):
    return subprocess.run([sys.executable, "-m", "rodservo.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd)


@pytest.mark.slow
def test_snapshot_tune_write_merges_into_the_config_from_init(tmp_path):
    assert _run("init", cwd=tmp_path).returncode == 0
    cfg = tmp_path / "dual_ur5.yaml"
    before = cfg.read_text()
    p = _run("snapshot", "--config", "dual_ur5.yaml", "--driver", "sim", "--tune", "--write", "--out", "tune.png",
             cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert "wrote" in p.stdout and "perception: section" in p.stdout
    after = cfg.read_text()
    comments = [line for line in before.splitlines() if line.lstrip().startswith("#")]
    assert all(c in after.splitlines() for c in comments)  # every comment kept
    assert after.count("\nperception:") == 1 and "  rod_channel:" in after and "expected_end_distance_px:" in after
    c = load_config(cfg)
    assert c.perception.expected_length_px and c.perception.expected_end_distance_px is not None
    # twice: the values replaced, nothing repeated
    p = _run("snapshot", "--config", "dual_ur5.yaml", "--driver", "sim", "--tune", "--write", "--out", "tune.png",
             cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert cfg.read_text().count("rod_channel:") == 1
    load_config(cfg)


def test_write_without_a_config_file_or_tune_is_refused_in_one_line(tmp_path):
    for args, what in ((["--tune", "--write"], "--config"), (["--write", "--config", "dual_ur5.yaml"], "--tune"),
                       (["--tune", "--write", "--config", "dual_ur5.yaml"], "packaged")):
        p = _run("snapshot", "--driver", "sim", "--out", "t.png", *args, cwd=tmp_path, timeout=120)
        assert p.returncode == 2, (args, p.stdout, p.stderr)
        assert p.stderr.count("\n") == 1 and what in p.stderr and "Traceback" not in p.stderr, p.stderr
        assert not (tmp_path / "t.png").exists()
