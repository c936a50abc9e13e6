"""The MPC command is the exact minimiser of the paper's cost (17); saturation keeps direction."""
import numpy as np
import pytest

from rodservo.controller.control.mpc import MPCController, mpc_cost, paper_coefficients, saturate


def _numeric_minimiser(J, e, H, alpha, rho, Q, h=1e-3):
    """Minimise (17) numerically: the cost is quadratic in u, so its gradient and Hessian taken by
    central differences of `mpc_cost` (not from the closed form) give the minimiser in one Newton step."""
    q = J.shape[1]
    f = lambda v: mpc_cost(v, J, e, H, alpha, rho, Q)  # noqa: E731
    eye = np.eye(q) * h
    g = np.array([(f(eye[i]) - f(-eye[i])) / (2 * h) for i in range(q)])
    Hm = np.array([[(f(eye[i] + eye[j]) - f(eye[i] - eye[j]) - f(-eye[i] + eye[j]) + f(-eye[i] - eye[j])) / (4 * h * h)
                    for j in range(q)] for i in range(q)])
    return np.linalg.solve(Hm, -g)


@pytest.mark.parametrize("p,q", [(4, 6), (6, 6), (8, 6), (2, 2)])
def test_closed_form_matches_numerical_minimisation_of_17(p, q):
    rng = np.random.default_rng(p + q)
    H, alpha, rho = 6, 0.85, 0.4
    Q = np.diag(rng.uniform(0.05, 0.5, q))
    mpc = MPCController(H, alpha, rho, np.diag(Q), n_axes=q)
    for _ in range(3):
        J = rng.normal(size=(p, q))
        e = rng.normal(size=p)
        u = mpc.command(J, e)
        u_num = _numeric_minimiser(J, e, H, alpha, rho, Q)
        np.testing.assert_allclose(u, u_num, rtol=1e-4, atol=1e-6)
        # and no perturbation lowers the cost
        c0 = mpc_cost(u, J, e, H, alpha, rho, Q)
        for _ in range(20):
            assert mpc_cost(u + 1e-3 * rng.normal(size=q), J, e, H, alpha, rho, Q) >= c0


def test_alpha_one_is_allowed_exactly_but_not_by_the_paper_form():
    mpc = MPCController(10, 1.0, 0.3, 0.1, n_axes=3)
    assert np.all(np.isfinite(mpc.command(np.eye(3), np.ones(3))))
    with pytest.raises(ValueError):
        paper_coefficients(10, 1.0, 0.3)


def test_paper_form_differs_from_the_minimiser_when_p_differs_from_q():
    rng = np.random.default_rng(0)
    J, e = rng.normal(size=(4, 6)), rng.normal(size=4)
    exact = MPCController(10, 0.9, 0.3, 50.0, n_axes=6).command(J, e)
    paper = MPCController(10, 0.9, 0.3, 50.0, n_axes=6, coefficients="paper").command(J, e)
    Q = 50.0 * np.eye(6)
    assert mpc_cost(exact, J, e, 10, 0.9, 0.3, Q) <= mpc_cost(paper, J, e, 10, 0.9, 0.3, Q)
    assert np.linalg.norm(exact - paper) > 0.005 * np.linalg.norm(exact)  # measured: 1-5 % on random cases


def test_saturation_scales_whole_vector_and_keeps_direction():
    lim = np.array([0.01, 0.01, 0.1, 0.01, 0.01, 0.1])
    c = np.array([0.03, -0.005, 0.05, 0.0, 0.002, -0.4])
    out, scale = saturate(c, lim)
    assert np.all(np.abs(out) <= lim + 1e-15)
    assert scale == pytest.approx(0.25)  # wz of arm 2 was 4x over
    np.testing.assert_allclose(out / np.linalg.norm(out), c / np.linalg.norm(c))
    inside = lim * 0.5
    out, scale = saturate(inside, lim)
    assert scale == 1.0 and np.array_equal(out, inside)
