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


# The quick tier (`python -m pytest -m "not slow"`): the unit layer. These modules run the system end to end
# (commands in subprocesses, real-time loops, fake UR controllers through the real ur_rtde wheel, training),
# so every test in them is marked slow here; a slow test elsewhere carries @pytest.mark.slow itself.
SLOW_MODULES = {
    "test_arm_ownership", "test_arms_review", "test_bad_input", "test_cli_exits", "test_cli_inputs", "test_cli_run",
    "test_clone_layout", "test_collect", "test_collect_arms", "test_command_matrix", "test_dae", "test_fake_ur",
    "test_fault_matrix_perception", "test_first_day", "test_from_sim", "test_hil_fake", "test_hil_ur5", "test_home",
    "test_loop_sim", "test_sequence", "test_ur5_driver",
    # a run, a bench or a viewer process per test (or per module, in a fixture)
    "test_driver_replay", "test_experiment", "test_plot", "test_viz",
    # collections on the fake arms and trainings (test_collect_stops), a run per test (test_j0_why), a plug-in
    # package installed into a temporary folder and run (test_plugins)
    "test_collect_stops", "test_j0_why", "test_plugins",
    "test_bench_control",  # the control bench, whole and in parts
}
# single slow tests in modules of the unit layer (a command in a subprocess, a bench, a copy of the package)
SLOW_TESTS = {
    "test_centerline.py::test_bench_centerline_smoke",
    "test_jacobian_prior.py::test_train_command_stores_a_prior_and_prior_only_keeps_the_weights",
    "test_layering.py::test_a_planted_arrow_up_and_a_planted_cycle_fail_in_a_copy_of_the_package",
    "test_limits.py::test_whatever_the_limiter_emits_every_driver_accepts",
    "test_mujoco.py::test_an_engine_that_cannot_keep_up_with_a_real_clock_is_an_arm_fault",  # a real clock
    "test_mujoco.py::test_plasticity_keeps_a_bend_that_an_elastic_cable_gives_back",  # seconds of simulated cable
    "test_occlusion.py::test_bench_occlusion_runs_and_prints_a_table",
    "test_photo_sets.py::test_the_bench_scores_several_sets_and_holds_each_fold_apart",
    "test_real_frames.py::test_the_bench_refuses_a_bad_label_line_in_one_line",
    "test_segmentation.py::test_bench_segmentation_runs_and_prints_a_table",
    "test_segmentation.py::test_hard_frames_are_never_judged_valid_and_wrong",
    "test_viz_clutter.py::test_the_clutter_reaches_the_viewers_log_as_boxes_and_a_count",
    "test_webcam.py::test_runs_on_the_real_clock",  # a real clock: frames as they fall due
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        module = item.module.__name__.rsplit(".", 1)[-1]
        if module in SLOW_MODULES or f"{module}.py::{item.originalname}" in SLOW_TESTS:
            item.add_marker(pytest.mark.slow)


@pytest.fixture(autouse=True)
def _fresh_signal_state():
    """Each test starts as a new command would (rodservo.signals.early_signals clears the same state): a stop
    signal an earlier in-process test delivered and recorded must not be pending in the next one."""
    from rodservo import signals

    signals.reset()
    yield
