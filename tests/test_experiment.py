"""`rodservo experiment jacobian`: a short circle, its outputs, the motion and the T1/T2 bookkeeping."""
from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from rodservo.cli import main
from rodservo.config.schema import Config
from rodservo.controller.control.estimators import ESTIMATORS
from rodservo.experiments.jacobian import CircleSpec, Track, check_trajectory, circle_reference, circle_velocity
from rodservo.session import home_pose

SHORT = ["--seconds", "4", "--period", "8", "--rot-period", "6", "--radius", "0.008", "--rot-amplitude", "0.06",
         "--ramp", "1.5", "--set", "camera.sim.preset=ideal"]


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("jac")
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(["experiment", "jacobian", *SHORT, "--out", str(out)])
    return code, out, buf.getvalue()


def test_short_circle_writes_csv_json_png_and_names_the_best(short_run):
    code, out, stdout = short_run
    assert code == 0, stdout
    for name in ("jacobian_steps.csv", "jacobian_summary.json", "jacobian_t1_t2.png", "jacobian_circle.png"):
        assert (out / name).is_file(), name
    for name in ("jacobian_t1_t2.png", "jacobian_circle.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    doc = json.loads((out / "jacobian_summary.json").read_text())
    summary = doc["summary"]
    assert summary["best"] in ESTIMATORS
    assert f"tracks best (lowest mean T2, one-step prediction): {summary['best']}" in stdout
    assert doc["steps"] >= 10
    for kind in ESTIMATORS:
        row = summary["rows"][kind]
        for crit in ("T1", "T1w", "T2"):
            assert math.isfinite(row[crit]["mean"]) and math.isfinite(row[crit]["p95"])
        t2 = np.array(doc["series"][kind]["T2"], dtype=float)
        assert t2.size == doc["steps"] and np.all(np.isfinite(t2))
        assert kind in stdout  # a row of the printed table
    # the true-Jacobian reference predicts the motion better than a J_0 that is never updated
    # (re-anchored T1w; over 4 s of an 8 mm circle the one-step T2 of both is at the noise floor)
    assert summary["rows"]["true"]["T1w"]["mean"] < summary["rows"]["j0"]["T1w"]["mean"]
    with open(out / "jacobian_steps.csv") as fh:
        rows = list(csv.DictReader(fh))
    names = {r["estimator"] for r in rows}
    assert names == set(ESTIMATORS) | {"j0", "true"}
    assert len(rows) == doc["steps"] * len(names)
    assert all(math.isfinite(float(r["T2"])) for r in rows)


def test_circle_starts_at_home_at_rest_and_excites_every_axis():
    cfg = Config()
    home = home_pose(cfg)
    spec = CircleSpec()
    assert np.allclose(circle_reference(spec, home, 0.0), home)
    assert np.allclose(circle_velocity(spec, home, 0.0), 0.0, atol=1e-6)
    # after the ramp each arm is on its circle of radius R around its start pose
    for t in (6.0, 11.0, 17.0):
        r = circle_reference(spec, home, t)
        for i in range(len(home) // 3):
            assert np.hypot(*(r[3 * i:3 * i + 2] - home[3 * i:3 * i + 2])) == pytest.approx(spec.radius)
    V = np.array([circle_velocity(spec, home, t) for t in np.linspace(6, 40, 200)])
    sv = np.linalg.svd(V / np.abs(V).max(axis=0), compute_uv=False)
    assert sv[-1] / sv[0] > 0.05  # all six directions excited, not a 2-D subspace
    check_trajectory(cfg, spec, home, 40.0)  # the defaults stay inside the limits and below saturation


def test_track_t1_accumulates_and_t1w_forgets():
    tr = Track("x", np.zeros(2), window_s=1.0)
    J = np.eye(2)
    s = np.zeros(2)
    for k in range(1, 21):  # each step's prediction misses by (0.1, 0)
        u = np.array([1.0, 0.0])
        y = u + np.array([0.1, 0.0])
        s = s + y
        tr.predict(0.25 * k, J, u, y, s)
    assert tr.t2 == pytest.approx([0.1] * 20)
    assert tr.t1[-1] == pytest.approx(2.0)  # no reset: the misses add up
    assert tr.t1w[-1] == pytest.approx(0.5)  # re-anchored 1 s (5 steps) back


@pytest.mark.parametrize("extra,match", [
    (["--radius", "0.08", "--period", "120", "--ramp", "30"], "leaves the limits"),
    (["--period", "2"], "saturation speed"),
    (["--driver", "ur5"], "simulator only"),
    (["--estimators", "r1,newton"], "--estimators"),
    (["--seconds", "0"], "--seconds"),
])
def test_bad_experiment_arguments_are_exit_2_and_one_line(tmp_path, capsys, extra, match):
    code = main(["experiment", "jacobian", "--out", str(tmp_path / "o"), *extra])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and match in err, err
    assert not (tmp_path / "o").exists()


def test_experiment_without_a_name_is_exit_2(capsys):
    assert main(["experiment"]) == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_the_circle_runs_through_the_one_loop_with_its_safety_net(monkeypatch):
    """The experiment is a policy of `rodservo.loop.Loop`: its cycles reach the loop's sinks
    (explore, then circle), and a robot fault ends it like any run (arms stopped, one line)."""
    from rodservo.config.schema import Config
    from rodservo.errors import Fault
    from rodservo.experiments.jacobian import CircleSpec, run_jacobian_experiment
    from rodservo.session import load_features
    from rodservo.sinks import Sink

    class Phases(Sink):
        def __init__(self):
            self.seen = {}

        def on_cycle(self, view):
            self.seen[view.record.phase] = self.seen.get(view.record.phase, 0) + 1
            assert view.policy == "circle"

    cfg = Config()
    cfg.camera.sim.preset = "ideal"
    feats = load_features(cfg)
    sink = Phases()
    res = run_jacobian_experiment(cfg, feats, CircleSpec(radius=0.008, period=8, rot_period=6, rot_amplitude=0.06,
                                                         ramp=1.5), 4.0, kinds=["r1"], sinks=[sink])
    assert set(sink.seen) == {"explore", "circle"} and sink.seen["circle"] >= 115
    assert res.cycles == sum(sink.seen.values()) and res.steps > 0
    cfg.estimator.starved_s = 0.5
    import rodservo.drivers.sim as simdrv

    jam = {"on": False}
    step = simdrv.SimArm.step

    class Jam(Sink):  # the simulated arms stop following once the circle has begun
        def on_cycle(self, view):
            jam["on"] = view.record.phase == "circle"

    monkeypatch.setattr(simdrv.SimArm, "step", lambda arm, dt, v: None if jam["on"] else step(arm, dt, v))
    with pytest.raises(Fault, match="arms not following"):
        run_jacobian_experiment(cfg, feats, CircleSpec(radius=0.008, period=8, rot_period=6, rot_amplitude=0.06,
                                                       ramp=1.5), 6.0, kinds=["r1"], sinks=[Jam()])
