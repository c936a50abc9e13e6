"""Shared fixtures: small, fast configurations of the simulated rig."""
from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from rodservo.config.schema import Config  # noqa: E402

# the fake UR controller fixtures (fake_pair, make_pair, driver_on) for every test module, without an import
# that a test's parameter of the same name would shadow
pytest_plugins = ["ur_fixtures"]

# The suite's own lock folder (every process it starts inherits it): a test never takes, nor is refused
# by, a lock of a user's run or of another suite on this machine (rodservo.drivers.ownership). A test that
# is about the folder itself sets RODSERVO_LOCK_DIR explicitly.
_LOCKS = tempfile.TemporaryDirectory(prefix="rodservo-test-locks-")
os.environ["RODSERVO_LOCK_DIR"] = _LOCKS.name


def near_target_config(**changes) -> Config:
    """Default sim config with a close target pose, so a real-time run converges in seconds; the
    loop's logic tested at the ideal camera's speed (the simulator's true centerline). The default
    dry run (rendered webcam frames through the image pipeline) is tests/test_cli_run.py's."""
    cfg = Config()
    cfg.perception.source = "truth"
    cfg.camera.sim.preset = "ideal"
    cfg.target.mode = "pose"
    cfg.target.pose = [0.36, 0.012, 0.08, 0.34, -0.01, -0.06]
    cfg.loop.max_seconds = 40.0
    for k, v in changes.items():
        section, key = k.split("__")
        setattr(getattr(cfg, section), key, v)
    return cfg


@pytest.fixture
def near_cfg():
    return near_target_config()


@pytest.fixture
def rng():
    return np.random.default_rng(0)
