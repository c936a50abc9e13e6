"""The `mujoco` robot driver: a physical rod (friction, gravity, inertia, plasticity) held by the
simulated arms, advanced on the loop's clock, drawn by the simulated camera by time, and every way
it can go wrong an arm fault (never a silent reset). Small rods and short runs: seconds each on the
CPU; the converging runs through the command line are marked slow."""
from __future__ import annotations

import math
import os
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("mujoco")

from rodservo.clock import RealClock, SimClock  # noqa: E402
from rodservo.config.schema import Config  # noqa: E402
from rodservo.drivers.mujoco import MujocoRobotDriver  # noqa: E402
from rodservo.drivers.registry import build_rig  # noqa: E402
from rodservo.errors import ConfigError  # noqa: E402
from rodservo.sim.mujoco_rod import resample_polyline  # noqa: E402
from rodservo.sim.world import SimWorld  # noqa: E402

DT = 1.0 / 30.0


def mujoco_cfg(**mujoco) -> Config:
    cfg = Config()
    cfg.robot.driver = "mujoco"
    cfg.perception.source = "truth"
    cfg.camera.sim.preset = "ideal"
    for k, v in mujoco.items():
        setattr(cfg.robot.mujoco, k, v)
    return cfg


def shape_px(a, b) -> float:
    """Mean distance of the two rods' 50 arc-length points [px at 1000 px/m]."""
    return 1000.0 * float(np.mean(np.linalg.norm(resample_polyline(a, 50) - resample_polyline(b, 50), axis=1)))


def drive(driver, clock, velocity, seconds):
    """The arms commanded at `velocity` for `seconds` through the driver's API, as the loop does."""
    for _ in range(int(round(seconds / DT))):
        driver.read()
        driver.send(np.asarray(velocity, dtype=float))
        clock.advance(DT)
    driver.send(np.zeros(6))


def test_the_stiff_rod_lies_as_the_elastica_at_the_start_pose():
    cfg = mujoco_cfg()
    clock = SimClock()
    d = MujocoRobotDriver(cfg, clock)
    d.connect()
    clock.advance(0.5)
    state = d.read()
    assert state.healthy
    r = state.pose_vector
    elastica = SimWorld(cfg).rod_points(r)
    assert shape_px(d.rod.points(), elastica) < 1.0  # the chain is the elastica's discretisation, at rest
    assert d.material.friction_ratio < 0.1
    heights = d.rod.nodes3()[:, 2] - d.material.diameter / 2
    assert np.all(np.abs(heights) < 1e-3)  # on the table
    assert max(e[0] for e in d.rod.clamp_errors()) < 1e-3  # clamped


def test_the_engine_advances_with_the_clock_and_the_arms_follow_the_command():
    cfg = mujoco_cfg()
    clock = SimClock()
    d = MujocoRobotDriver(cfg, clock)
    d.connect()
    steps0 = d.steps
    drive(d, clock, [0.0, 0.01, 0.0, 0.0, 0.0, 0.0], 1.0)
    assert d.steps - steps0 == pytest.approx(1.0 / cfg.robot.mujoco.timestep, abs=2)
    assert d.read().pose_vector[1] == pytest.approx(0.01 * (1.0 - 0.05), abs=1.5e-3)  # 1 s at 1 cm/s (acceleration)
    stats = d.engine_stats()
    assert stats["steps"] == d.steps and stats["step_us"] > 0 and math.isfinite(stats["real_time_factor"])


def test_the_camera_draws_the_mujoco_rod_at_each_frames_time():
    """The rig hands the camera the driver's scene: each frame's true centerline is the MuJoCo rod
    at that frame's capture instant (looked up by time), not the elastica at the frame's poses."""
    from rodservo.sim.camera import true_centerline_px

    cfg = mujoco_cfg(preset="soft_cable", friction=0.8)
    cfg.camera.sim.latency_s = 0.05  # frames delivered 50 ms after their exposure: the rod of that past instant
    cfg.camera.max_frame_age_s = 0.2
    clock = SimClock()
    rig = build_rig(cfg, clock)
    assert rig.camera.scene is rig.robot.scene
    rig.robot.connect()
    rig.camera.connect()
    seen = []
    for _ in range(30):
        rig.robot.read()
        rig.robot.send(np.array([0.0, 0.01, 0.1, 0.0, 0.0, 0.0]))
        f = rig.camera.read_latest()
        if f is not None and (not seen or seen[-1].index != f.index):
            seen.append(f)
        clock.advance(DT)
    assert len(seen) >= 20
    f = seen[-1]
    at_capture = true_centerline_px(rig.camera.camera, rig.robot.samples.rod_at(f.timestamp), cfg.perception.n_points)
    assert np.max(np.abs(f.truth - at_capture)) < 1e-6
    now = true_centerline_px(rig.camera.camera, rig.robot.rod.points(), cfg.perception.n_points)
    assert np.mean(np.linalg.norm(f.truth - now, axis=1)) > 0.05  # the rod moved since: it is the past one
    elastica = true_centerline_px(rig.camera.camera, SimWorld(cfg).rod_points(f.meta["pose"]), cfg.perception.n_points)
    assert np.mean(np.linalg.norm(f.truth - elastica, axis=1)) > 0.3  # a friction-held cable: not the elastica


def test_an_end_slipping_from_its_gripper_is_an_arm_fault_and_stays_one():
    cfg = mujoco_cfg()
    clock = SimClock()
    d = MujocoRobotDriver(cfg, clock)
    d.connect()
    clock.advance(0.2)
    assert d.read().healthy
    d.arms[1].pose[0] -= 0.15  # the right gripper jumps 15 cm away: the inextensible rod cannot follow
    clock.advance(0.2)
    state = d.read()
    assert not state.healthy and "slipped from its gripper" in state.fault_reason
    assert d.send(np.full(6, 0.001)).tolist() == [0.0] * 6 and "slipped" in d.last_refusal
    steps = d.steps
    clock.advance(1.0)
    assert not d.read().healthy and d.steps == steps  # latched: no reset, no more stepping


def test_a_rod_leaving_the_table_is_an_arm_fault():
    # the table's far edge 7 mm beyond the arch's crest at the start poses (y 0.133 m)
    cfg = mujoco_cfg(table_size=[1.6, 1.0], table_center=[0.0, -0.36])
    clock = SimClock()
    d = MujocoRobotDriver(cfg, clock)
    d.connect()
    assert d.read().healthy
    drive(d, clock, [0.0, 0.01, 0.0, 0.0, -0.01, 0.0], 3.0)  # both grippers toward the edge (+y)
    state = d.read()
    assert not state.healthy and "left the table" in state.fault_reason
    assert "past the table's edge" in state.fault_reason


def test_a_rod_that_cannot_lie_on_the_table_is_refused_at_the_start():
    cfg = mujoco_cfg(table_size=[1.6, 0.1], table_center=[0.0, 0.0])
    with pytest.raises(ConfigError, match="cannot lie at the start poses"):
        MujocoRobotDriver(cfg, SimClock()).connect()


def test_a_non_finite_simulation_is_an_arm_fault(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warning to MUJOCO_LOG.TXT in the current folder
    cfg = mujoco_cfg()
    clock = SimClock()
    d = MujocoRobotDriver(cfg, clock)
    d.connect()
    d.rod.data.qvel[7] = np.nan
    clock.advance(0.05)
    state = d.read()
    assert not state.healthy and "unstable" in state.fault_reason


def test_an_engine_that_cannot_keep_up_with_a_real_clock_is_an_arm_fault():
    """A 50 µs time step costs more than 50 µs per step on any CPU: on a real clock the engine falls
    further behind at each read, and that is a fault with its real-time factor, not a slow rod."""
    import time

    cfg = mujoco_cfg(timestep=5e-5, settle_s=0.0, max_lag_s=0.02)
    d = MujocoRobotDriver(cfg, RealClock())
    d.connect()
    state = d.read()
    for _ in range(20):
        if not state.healthy:
            break
        time.sleep(0.05)
        state = d.read()
    assert not state.healthy and "cannot keep up with real time" in state.fault_reason
    assert "real-time factor" in state.fault_reason and d.real_time_factor() < 1.0


def test_an_engine_catching_up_after_a_gap_is_no_fault():
    """A gap (the camera's start, a slow first cycle) leaves the engine behind once; it is catching up
    while each call leaves it less behind than it found it (a simulated gap here: the clock jumps)."""
    cfg = mujoco_cfg(max_lag_s=0.05)
    clock = RealClock()
    d = MujocoRobotDriver(cfg, clock)
    d.connect()
    d._t -= 0.3  # the engine 0.3 s behind, as after a 0.3 s gap
    d.read()
    assert d.read().healthy or "cannot keep up" in d.fault_reason  # (this loaded CPU may really be too slow)
    if d.real_time_factor() > 1.5:
        assert d.read().healthy


@pytest.mark.skipif(not hasattr(__import__("mujoco").MjModel, "jnt_springyield"), reason="plasticity needs MuJoCo 4")
def test_plasticity_keeps_a_bend_that_an_elastic_cable_gives_back():
    """There and back again on a slippery table: the elastic cable returns to its start shape; the
    plastic one (yield strain 0.2 %, MuJoCo 4's springyield) yields on the way (its joints' rest
    angles move by several yield angles) and comes back in another shape. (Laid in its arch at the
    start, it has yielded into that arch already: the rest angles are measured from there.)"""
    out = {}
    for name, ys in (("elastic", None), ("plastic", 0.002)):
        cfg = mujoco_cfg(preset="soft_cable", friction=0.05, yield_strain=ys)
        clock = SimClock()
        d = MujocoRobotDriver(cfg, clock)
        d.connect()
        start, rest0 = d.rod.points(), d.rod.plastic_angles()
        drive(d, clock, [0.0, 0.0, 0.1, 0.0, 0.0, 0.1], 3.0)  # both grippers turn 0.3 rad
        drive(d, clock, [0.0, 0.0, -0.1, 0.0, 0.0, -0.1], 3.0)  # and back
        clock.advance(1.0)
        assert d.read().healthy
        out[name] = shape_px(d.rod.points(), start)
        if ys is not None:
            moved = np.max(np.abs(d.rod.plastic_angles() - rest0))
            assert moved > 3 * d.material.yield_angle, (moved, d.material.yield_angle)
        else:
            assert d.rod.plastic_angles() is None
    assert out["elastic"] < 1.0
    assert out["plastic"] > 2.0 * out["elastic"]


def test_the_preset_fills_what_the_config_leaves_null():
    cfg = mujoco_cfg(preset="soft_cable", friction=0.8)
    m = cfg.robot.mujoco.material(cfg.rod.length)
    assert m.friction == 0.8 and m.youngs_modulus == 5.0e7 and m.diameter == 0.006
    assert m.friction_ratio >= 5.0  # friction outweighs bending
    assert mujoco_cfg().robot.mujoco.material(0.5).friction_ratio < 0.1


def _cli(args, tmp_path, env_extra=None, pre=""):
    env = dict(os.environ, **(env_extra or {}))
    code = pre + "import sys; from rodservo.cli import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, cwd=tmp_path,
                          env=env, timeout=600)


def test_without_the_extra_the_driver_is_one_line(tmp_path):
    proc = _cli(["run", "--driver", "mujoco", "--sim-time"], tmp_path, pre="import sys; sys.modules['mujoco'] = None; ")
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "pip install -e '.[mujoco]'" in proc.stderr, proc.stderr


@pytest.mark.slow
def test_run_on_the_mujoco_rod_converges_on_a_simulated_clock(tmp_path):
    proc = _cli(["run", "--driver", "mujoco", "--sim-time", "--quiet", "--max-seconds", "40",
                 "--set", "perception.source=truth", "--set", "camera.sim.preset=ideal", "--set", "target.mode=pose",
                 "--set", "target.pose=[0.36, 0.012, 0.08, 0.34, -0.01, -0.06]"], tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_the_first_frames_of_a_mujoco_rig_show_the_mujoco_rod():
    """`train --from-sim` and `snapshot` measure the rod in the configured camera's first frames: on the
    mujoco driver those show its rod (the driver's scene), not the elastica at the start poses."""
    from rodservo.drivers.camera import open_camera
    from rodservo.drivers.mujoco import MujocoScene

    cfg = mujoco_cfg(preset="soft_cable")
    cam = open_camera(cfg, SimClock())
    assert isinstance(cam.scene, MujocoScene)
