"""Secant condition and guards of the four Jacobian estimators (paper eq. 10-13)."""
import numpy as np
import pytest

from rodservo.controller.control.estimators import (
    DEFAULT_SR1_MIN_COS,
    ESTIMATORS,
    SR1_FALLBACK,
    JacobianEstimator,
    bfgs_update,
    dfp_update,
    initial_jacobian,
    r1_update,
    sr1_update,
)

UPDATES = {"r1": r1_update, "sr1": sr1_update, "dfp": dfp_update, "bfgs": bfgs_update}


@pytest.mark.parametrize("kind", ESTIMATORS)
@pytest.mark.parametrize("p,q", [(4, 6), (6, 6), (8, 6), (2, 3)])
def test_secant_condition_holds_for_non_square_jacobians(kind, p, q):
    rng = np.random.default_rng(p * 10 + q)
    for _ in range(20):
        J = rng.normal(size=(p, q))
        u = rng.normal(size=q)
        y = J @ u + 0.3 * rng.normal(size=p)  # near the current model, as in servoing
        Jn, reason = UPDATES[kind](J, u, y)
        assert Jn is not None, reason
        assert Jn.shape == (p, q)
        np.testing.assert_allclose(Jn @ u, y, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("kind", ESTIMATORS)
def test_exact_jacobian_is_a_fixed_point(kind):
    rng = np.random.default_rng(1)
    J = rng.normal(size=(6, 6))
    u = rng.normal(size=6)
    Jn, _ = UPDATES[kind](J, u, J @ u)
    np.testing.assert_allclose(Jn, J, atol=1e-10)


@pytest.mark.parametrize("kind", ESTIMATORS)
def test_degenerate_updates_are_skipped(kind):
    J = np.eye(4, 6)
    est = JacobianEstimator(kind, J, min_step=0.1)
    res = est.update(np.full(6, 1e-3), np.ones(4))
    assert not res.applied and res.reason == "small step"
    res = est.update(np.array([np.nan, 0, 0, 0, 0, 1.0]), np.ones(4))
    assert not res.applied and res.reason == "non-finite"
    np.testing.assert_array_equal(est.J, J)
    if kind in ("dfp", "bfgs"):
        # u in the null space of J: J u = 0, every quasi-Newton denominator vanishes
        u = np.array([0, 0, 0, 0, 1.0, 1.0])
        res = est.update(u, np.ones(4))
        assert not res.applied and res.reason == "degenerate denominator"
    if kind == "sr1":
        # the same step: SR1 falls back to R1, which can teach J the direction it was blind to
        u = np.array([0, 0, 0, 0, 1.0, 1.0])
        res = est.update(u, np.ones(4))
        assert res.applied and res.form == "r1" and est.fallbacks == 1
        np.testing.assert_allclose(est.J @ u, np.ones(4), atol=1e-12)
        # plain SR1 (min_cos 0) refuses it, as before
        plain = JacobianEstimator("sr1", J, min_step=0.1, sr1_min_cos=0.0)
        res = plain.update(u, np.ones(4))
        assert not res.applied and res.reason == "degenerate denominator"


def test_ill_conditioned_update_is_refused():
    J = np.eye(3)
    est = JacobianEstimator("r1", J, max_condition=100.0)
    # y that nearly cancels a column: J_new would be close to singular
    u = np.array([1.0, 0, 0])
    res = est.update(u, np.array([1e-4, 0, 0]))
    assert not res.applied and res.reason == "ill-conditioned"
    assert est.skipped["ill-conditioned"] == 1
    # a J_0 already above the bound is not frozen: updates that lower its condition are applied
    est = JacobianEstimator("r1", np.diag([1.0, 1.0, 1e-3]), max_condition=100.0)
    assert est.update(np.array([0, 0, 1.0]), np.array([0, 0, 0.1])).applied
    assert est.condition == pytest.approx(10.0)
    assert not est.update(np.array([0, 0, 1.0]), np.array([0, 0, 1e-4])).applied


@pytest.mark.parametrize("kind", ["dfp", "bfgs"])
def test_disagreeing_step_is_skipped_for_dfp_and_bfgs(kind):
    J = np.eye(3)
    u = np.array([1.0, 0, 0])
    est = JacobianEstimator(kind, J, min_agreement=0.5)
    # measured change at 60° from the predicted J u (cos 0.5 - a hair): refused, J untouched
    y = np.array([np.cos(np.radians(60.5)), np.sin(np.radians(60.5)), 0.0])
    res = est.update(u, y)
    assert not res.applied and res.reason == "disagreeing step"
    np.testing.assert_array_equal(est.J, J)
    # at 59.5° it is applied and satisfies the secant condition
    y = np.array([np.cos(np.radians(59.5)), np.sin(np.radians(59.5)), 0.0])
    assert est.update(u, y).applied
    np.testing.assert_allclose(est.J @ u, y, atol=1e-12)
    # the guard is off by default, and R1 never uses it (it can correct any J)
    y80 = np.array([np.cos(np.radians(80)), np.sin(np.radians(80)), 0.0])
    assert JacobianEstimator(kind, J).update(u, y80).applied
    r1 = JacobianEstimator("r1", J, min_agreement=0.9)
    assert r1.update(u, np.array([0.3, 1.0, 0.0])).applied


def test_initial_jacobian_is_least_squares_fit():
    rng = np.random.default_rng(3)
    J = rng.normal(size=(4, 6))
    U = np.vstack([np.eye(6) * 0.3, -np.eye(6) * 0.3])
    Y = U @ J.T + 1e-3 * rng.normal(size=(12, 4))
    J0 = initial_jacobian(U, Y)
    np.testing.assert_allclose(J0, J, atol=1e-2)
    with pytest.raises(ValueError, match="non-collinear"):
        initial_jacobian(np.ones((6, 6)), np.ones((6, 4)))


def test_broyden_r1_learns_a_linear_map():
    """R1 updates along varied directions converge to the true Jacobian.

    (The consistent SR1/DFP/BFGS forms only left-multiply J by a p×p factor; they satisfy the
    secant condition but need not converge to J on random directions — measured by
    `rodservo experiment jacobian`, not asserted here.)
    """
    rng = np.random.default_rng(7)
    J_true = rng.normal(size=(6, 6))
    est = JacobianEstimator("r1", J_true + 0.3 * rng.normal(size=(6, 6)))
    err0 = np.linalg.norm(est.J - J_true)
    for _ in range(200):
        u = rng.normal(size=6)
        est.update(u, J_true @ u)
    assert np.linalg.norm(est.J - J_true) < 0.2 * err0


def _sr1_case(cos_target: float):
    """J = I (3×3), u = e1 and a y whose residual r = y − Ju gives cos∠(Jᵀr, u) = cos_target."""
    J = np.eye(3)
    u = np.array([1.0, 0.0, 0.0])
    r = 0.1 * np.array([cos_target, np.sqrt(1 - cos_target ** 2), 0.0])
    return J, u, J @ u + r


def test_sr1_falls_back_to_r1_when_its_step_would_be_amplified():
    """SR1's change is R1's minimal change divided by |cos∠(Jᵀr, u)|: below `min_cos` the step is R1's."""
    for cos in (0.05, 0.2, 0.5, 0.9):
        J, u, y = _sr1_case(cos)
        Jr1, _ = r1_update(J, u, y)
        Jsr1, reason = sr1_update(J, u, y, min_cos=0.0)
        assert reason == ""
        # the amplification: ‖ΔJ_SR1‖ = ‖ΔJ_R1‖ / cos
        assert np.linalg.norm(Jsr1 - J) == pytest.approx(np.linalg.norm(Jr1 - J) / cos, rel=1e-9)
        Jn, reason = sr1_update(J, u, y, min_cos=0.3)
        if cos < 0.3:
            assert reason == SR1_FALLBACK
            np.testing.assert_allclose(Jn, Jr1, atol=1e-15)
        else:
            assert reason == ""
            np.testing.assert_allclose(Jn, Jsr1, atol=1e-15)
        np.testing.assert_allclose(Jn @ u, y, atol=1e-12)  # the secant condition either way


def test_estimator_reports_the_form_applied_and_counts_fallbacks():
    J, u, y = _sr1_case(0.1)
    est = JacobianEstimator("sr1", J)
    assert est.sr1_min_cos == DEFAULT_SR1_MIN_COS
    res = est.update(u, y)
    assert res.applied and res.form == "r1" and res.reason == "" and est.fallbacks == 1 and est.updates == 1
    J, u, y = _sr1_case(0.8)
    res = est.update(u, y)
    assert res.applied and res.form == "sr1" and est.fallbacks == 1 and est.updates == 2
    for kind in ("r1", "dfp", "bfgs"):
        assert JacobianEstimator(kind, np.eye(3)).update(u, y).form == kind


def test_sr1_guard_is_read_from_the_config_when_it_has_the_key():
    from dataclasses import dataclass

    @dataclass
    class EC:
        min_step: float = 0.0
        eps: float = 1e-9
        max_condition: float = 1e6
        min_agreement: float = 0.0
        sr1_min_cos: float = 0.7

    assert JacobianEstimator.from_config("sr1", np.eye(3), EC()).sr1_min_cos == 0.7
    from rodservo.config.schema import Config

    ec = Config().estimator
    assert ec.sr1_min_cos == DEFAULT_SR1_MIN_COS  # the config's default is the module's
    assert JacobianEstimator.from_config("sr1", np.eye(3), ec).sr1_min_cos == DEFAULT_SR1_MIN_COS


def test_sr1_with_its_guard_tracks_a_noisy_map_without_blowing_up():
    """Near a good J the measured y is mostly noise, r ⟂ J u is common and plain SR1 makes huge changes;
    with the fallback the estimate stays near the true map (what the image control benchmark showed)."""
    rng = np.random.default_rng(11)
    J_true = rng.normal(size=(6, 6))
    errs = {}
    for min_cos in (0.0, DEFAULT_SR1_MIN_COS):
        est = JacobianEstimator("sr1", J_true + 0.05 * rng.normal(size=(6, 6)), max_condition=1e6,
                                sr1_min_cos=min_cos)
        worst = 0.0
        for _ in range(300):
            u = rng.normal(size=6) * 0.5
            est.update(u, J_true @ u + 0.02 * rng.normal(size=6))
            worst = max(worst, np.linalg.norm(est.J - J_true) / np.linalg.norm(J_true))
        errs[min_cos] = worst
    assert errs[DEFAULT_SR1_MIN_COS] < 0.2
    assert errs[0.0] > 3 * errs[DEFAULT_SR1_MIN_COS]
