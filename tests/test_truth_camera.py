"""A simulated camera with ``perception.source: truth`` gives frames without images: `check` says so in its
camera row (an internal error before: found by the type checker, ``Frame.image`` may be None); `snapshot`
opens its camera to draw, whatever the source."""
from __future__ import annotations

import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow


def _cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "rodservo.cli", *args], capture_output=True, text=True, timeout=180,
                          cwd=cwd)


def test_check_with_the_fake_arms_and_a_truth_camera_says_the_frames_have_no_images(tmp_path):
    p = _cli("check", "--driver", "fake", "--camera", "sim", "--set", "perception.source=truth", cwd=tmp_path)
    assert "Traceback" not in p.stderr and "internal error" not in p.stderr, p.stderr[-2000:]
    assert p.returncode == 0, p.stderr[-2000:]
    assert "frames without images (perception.source 'truth'" in p.stdout + p.stderr


def test_snapshot_with_a_truth_config_still_draws_its_frame(tmp_path):
    p = _cli("snapshot", "--driver", "fake", "--camera", "sim", "--set", "perception.source=truth", "--out",
             str(tmp_path / "a.png"), cwd=tmp_path)
    assert "Traceback" not in p.stderr and "internal error" not in p.stderr, p.stderr[-2000:]
    assert p.returncode == 0, p.stderr[-2000:]
    assert (tmp_path / "a.png").stat().st_size > 0
