"""`rodservo train --set KEY=VALUE`, as on every other command: the override reaches the config the
command uses (the packaged sim.yaml with --from-sim), and a bad one is one line and exit 2."""
import subprocess
import sys

import pytest

from rodservo.models import load_feature_map


def _cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "rodservo.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.slow
def test_train_from_sim_takes_set_like_every_command(tmp_path):
    out = tmp_path / "rod55.pt"
    # a deliberately coarse model (100 shapes, 1 epoch): written, then refused by the verdict (exit 1)
    p = _cli("train", "--from-sim", "--rod-length-px", "452", "--samples", "100", "--epochs", "1", "--hidden", "32,16",
             "--no-progress", "--set", "rod.length=0.55", "--set", "robot.gripper_distance=[0.24, 0.5]",
             "--out", str(out))
    assert p.returncode == 1 and "Traceback" not in p.stderr, p.stderr[-2000:]
    assert load_feature_map(out).meta["from_sim"]["rod_length_m"] == 0.55  # the override was used


@pytest.mark.parametrize("argv, says", [
    (["--set", "rod.length"], "--set: 'rod.length' is not allowed; expected KEY=VALUE"),
    (["--set", "rod.nope=1"], "rod.nope"),
    (["--set", "rod.length=-1"], "rod.length"),
])
def test_a_bad_set_on_train_is_one_line_and_exit_2(tmp_path, argv, says):
    p = _cli("train", "--from-sim", "--rod-length-px", "452", *argv, "--out", str(tmp_path / "m.pt"), timeout=120)
    lines = [x for x in p.stderr.splitlines() if x.strip()]
    assert p.returncode == 2 and len(lines) == 1 and says in lines[0], p.stderr
    assert not (tmp_path / "m.pt").exists()
