"""Tests of the elastic-rod simulator (rodservo.sim.rod): closed form, accuracy, branch
continuity, snap-through, constraints, errors."""
from __future__ import annotations

import math

import numpy as np
import pytest

from rodservo.errors import RodUnreachable
from rodservo.sim.rod import (
    REACH_MARGIN,
    ElasticRod,
    RodShape,
    clamped_elastica_force,
    clamped_elastica_midheight,
    clamped_elastica_modulus,
    elliptic_ke,
)

L = 0.5


def midheight(shape: RodShape) -> float:
    return float(shape.point_at(shape.length / 2)[1])


# ---------------------------------------------------------------------------------------------
# closed form
# ---------------------------------------------------------------------------------------------

def test_elliptic_integrals_known_values():
    k, e = elliptic_ke(0.0)
    assert k == pytest.approx(math.pi / 2, abs=1e-15) and e == pytest.approx(math.pi / 2, abs=1e-15)
    k, e = elliptic_ke(1 / math.sqrt(2))
    assert k == pytest.approx(1.854074677301372, abs=1e-14)
    assert e == pytest.approx(1.350643881047675, abs=1e-14)
    # Legendre's relation E K' + E' K - K K' = pi/2 at k = 0.6 (k' = 0.8)
    k1, e1 = elliptic_ke(0.6)
    k2, e2 = elliptic_ke(0.8)
    assert e1 * k2 + e2 * k1 - k1 * k2 == pytest.approx(math.pi / 2, abs=1e-13)


def test_closed_form_limits_and_inverse():
    assert clamped_elastica_midheight(1.0) == 0.0
    # small-amplitude limit: w = h/2 (1 - cos(2 pi x / L)) gives h/L = (2/pi) sqrt(1 - d/L)
    eps = 1e-6
    assert clamped_elastica_midheight(1 - eps) == pytest.approx(2 / math.pi * math.sqrt(eps), rel=1e-5)
    # buckling load of the clamped-clamped column: P L^2 / EI -> 4 pi^2
    assert clamped_elastica_force(1 - 1e-9) == pytest.approx(4 * math.pi ** 2, rel=1e-7)
    # k solves d/L = 2E/K - 1, vectorised
    r = np.array([0.2, 0.5, 0.9])
    k = clamped_elastica_modulus(r)
    kk, ee = elliptic_ke(k)
    np.testing.assert_allclose(2 * ee / kk - 1, r, atol=1e-13)
    with pytest.raises(ValueError):
        clamped_elastica_midheight(1.2)


# ---------------------------------------------------------------------------------------------
# 1. accuracy against the closed form
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("d_over_L", [0.2, 0.35, 0.5, 0.65, 0.8, 0.95])
def test_clamped_midheight_matches_closed_form(d_over_L):
    rod = ElasticRod(length=L, n_segments=100)
    shape = rod.solve((0.0, 0.0, 0.0), (d_over_L * L, 0.0, 0.0))
    assert shape.stable
    err = abs(midheight(shape) - clamped_elastica_midheight(d_over_L) * L)
    assert err < 5e-4 * L                       # 0.05 % of L
    # end force: compression P = EI (4 K(k) / L)^2 along the chord, no transverse force
    p = clamped_elastica_force(d_over_L) / L ** 2
    assert -shape.force[0] == pytest.approx(p, rel=2e-3)
    assert abs(shape.force[1]) < 1e-6 * p


def test_second_order_convergence():
    errs = []
    for n in (20, 40, 80):
        shape = ElasticRod(L, n).solve((0, 0, 0), (0.4 * L, 0, 0))
        errs.append(abs(midheight(shape) / L - clamped_elastica_midheight(0.4)))
    assert 3.6 < errs[0] / errs[1] < 4.4 and 3.6 < errs[1] / errs[2] < 4.4


# ---------------------------------------------------------------------------------------------
# 2. branch continuity, mirror, constraints
# ---------------------------------------------------------------------------------------------

def test_small_steps_keep_the_branch():
    rod = ElasticRod(L, 100, buckle="up")
    t = np.linspace(0, 1, 150)
    for k, tk in enumerate(t):
        start = (0.01 * math.sin(2 * math.pi * tk), 0.005 * tk, 0.3 * math.sin(math.pi * tk))
        end = (0.4 - 0.05 * tk, 0.02 * math.sin(3 * tk), -0.25 * math.sin(2 * math.pi * tk))
        shape = rod.solve(start, end)
        assert shape.stable
        # the buckle stays on the +y side of the chord: midpoint above the chord
        mid = shape.point_at(L / 2)
        chord = np.subtract(end[:2], start[:2])
        side = chord[0] * (mid[1] - start[1]) - chord[1] * (mid[0] - start[0])
        assert side > 0.0
        if k > 0:
            assert shape.method == "newton"
            assert shape.iterations <= 4


def test_buckle_down_is_the_mirror_image():
    up = ElasticRod(L, 100, buckle="up").solve((0, 0, 0.1), (0.35, 0, -0.1))
    down = ElasticRod(L, 100, buckle="down").solve((0, 0, -0.1), (0.35, 0, 0.1))
    assert midheight(up) > 0.05
    np.testing.assert_allclose(down.points[:, 0], up.points[:, 0], atol=1e-9)
    np.testing.assert_allclose(down.points[:, 1], -up.points[:, 1], atol=1e-9)
    assert down.energy == pytest.approx(up.energy, rel=1e-9)


def test_reset_changes_the_buckle_side():
    rod = ElasticRod(L, 100, buckle="up")
    assert midheight(rod.solve((0, 0, 0), (0.4, 0, 0))) > 0
    rod.reset(buckle="down")
    assert rod.last_shape is None and rod.buckle == "down"
    assert midheight(rod.solve((0, 0, 0), (0.4, 0, 0))) < 0


def test_inextensible_and_end_poses_met():
    rod = ElasticRod(L, 100)
    start, end = (0.1, -0.2, 0.3), (0.45, -0.1, -0.5)
    shape = rod.solve(start, end)
    seg = np.linalg.norm(np.diff(shape.points, axis=0), axis=1)
    np.testing.assert_allclose(seg, L / 100, rtol=0, atol=1e-15)
    assert shape.points.shape == (101, 2) and shape.angles.shape == (100,)
    np.testing.assert_array_equal(shape.points[0], start[:2])
    np.testing.assert_allclose(shape.points[-1], end[:2], atol=1e-8 * L)
    # clamped tangents: the end segments deviate from phi by half a segment of curvature
    ds = L / 100
    kap = np.abs(shape.curvature).max()
    assert abs(shape.angles[0] - start[2]) <= kap * ds
    assert abs(shape.angles[-1] - end[2]) <= kap * ds
    # second-order extrapolation of the segment angles to the ends gives phi closely
    assert abs(1.5 * shape.angles[0] - 0.5 * shape.angles[1] - start[2]) < 5e-3
    assert abs(1.5 * shape.angles[-1] - 0.5 * shape.angles[-2] - end[2]) < 5e-3
    assert shape.start == start and shape.end == end
    # the result is read-only
    with pytest.raises(ValueError):
        shape.points[0, 0] = 1.0


@pytest.mark.parametrize("start,end", [
    ((0.0, 0.0, 0.35), (0.4, 0.0, -0.35)),       # arch
    ((0.0, 0.0, 0.35), (0.4, 0.0, 0.35)),        # S shape
    ((0.0, 0.0, -0.3), (0.3, 0.1, 0.8)),
    ((0.2, 0.1, 2.0), (-0.1, 0.2, -2.5)),        # strongly bent, chord backwards
    ((0.0, 0.0, 0.2), (0.49, 0.0, -0.1)),        # almost straight, in tension
])
def test_asymmetric_end_angles_converge_to_a_stable_minimum(start, end):
    rod = ElasticRod(L, 100)
    shape = rod.solve(start, end)
    assert shape.stable
    np.testing.assert_allclose(shape.points[-1], end[:2], atol=1e-8 * L)
    # independent check of the minimum: feasible perturbations raise the energy
    rng = np.random.default_rng(0)
    s = (np.arange(100) + 0.5) / 100
    for _ in range(5):
        c = rng.standard_normal(4)
        pert = 1e-3 * (c[0] * np.sin(np.pi * s) + c[1] * np.sin(2 * np.pi * s)
                       + c[2] * np.sin(3 * np.pi * s) + c[3] * np.sin(4 * np.pi * s))
        th, ok = rod._project(shape.angles + pert, end[0] - start[0], end[1] - start[1])
        assert ok
        assert rod._energy(th, shape.start[2], shape.end[2]) > shape.energy


def test_tension_force_points_outward():
    shape = ElasticRod(L, 100).solve((0, 0, 0.3), (0.499, 0, -0.3))
    assert shape.stable and shape.force[0] > 0          # the end gripper pulls


def test_rigid_motion_invariance_and_angle_unwrapping():
    base = ElasticRod(L, 100).solve((0, 0, 0.2), (0.38, 0, -0.1))
    a, t = 0.7, np.array([0.3, -0.2])
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    p1 = rot @ np.array([0.38, 0.0]) + t
    moved = ElasticRod(L, 100).solve((*t, 0.2 + a + 2 * math.pi), (*p1, -0.1 + a - 2 * math.pi))
    np.testing.assert_allclose(moved.points, base.points @ rot.T + t, atol=1e-9)
    assert moved.energy == pytest.approx(base.energy, rel=1e-9)


def test_large_jump_uses_substeps_and_cached_pose():
    rod = ElasticRod(L, 100)
    rod.solve((0, 0, 0), (0.4, 0, 0))
    shape = rod.solve((0, 0, 0.6), (0.3, 0.05, -0.6))
    assert shape.method == "substeps" and shape.stable and midheight(shape) > 0
    again = rod.solve((0, 0, 0.6), (0.3, 0.05, -0.6))
    assert again.method == "cached" and again.iterations == 0
    np.testing.assert_array_equal(again.points, shape.points)


def test_snap_through_when_the_branch_ends():
    """Turning both clamps into a valley: the arch snaps to the other side, to a stable shape
    of lower energy; before the snap the shape stays up."""
    rod = ElasticRod(L, 100, buckle="up")
    snapped_at = None
    energy_before = None
    for a in np.arange(0.0, 1.3, 0.02):
        shape = rod.solve((0, 0, -a), (0.4, 0, a))
        assert shape.stable
        if snapped_at is None:
            if midheight(shape) < 0:
                snapped_at = a
                assert shape.method == "descent"
                assert shape.energy < energy_before
            else:
                energy_before = shape.energy
    assert snapped_at is not None and 0.5 < snapped_at < 1.2
    # it stays down when the clamps turn back a little (hysteresis)
    shape = rod.solve((0, 0, -(snapped_at - 0.1)), (0.4, 0, snapped_at - 0.1))
    assert shape.stable and midheight(shape) < 0


# ---------------------------------------------------------------------------------------------
# errors
# ---------------------------------------------------------------------------------------------

def test_unreachable_poses_raise():
    rod = ElasticRod(L, 100)
    good = rod.solve((0, 0, 0), (0.4, 0, 0))
    for d in (L, L * (1 - REACH_MARGIN), 1.3 * L):
        with pytest.raises(RodUnreachable, match="apart"):
            rod.solve((0, 0, 0), (d, 0, 0))
    with pytest.raises(RodUnreachable):
        rod.solve((0, 0, 0), (0.3, 0.4, 0))       # 0.5 m apart diagonally
    assert rod.last_shape is good                 # state kept
    assert rod.solve((0, 0, 0), (0.4, 0, 0)).method == "cached"
    assert rod.reachable((0, 0, 0), (0.499, 0, 0)) and not rod.reachable((0, 0, 0), (0.5, 0, 0))
    # just inside the margin still solves (a taut rod)
    taut = rod.solve((0, 0, 0), (L * (1 - 2 * REACH_MARGIN), 0, 0))
    assert taut.stable


@pytest.mark.parametrize("start,end", [
    ((0, 0, float("nan")), (0.4, 0, 0)),
    ((0, float("inf"), 0), (0.4, 0, 0)),
    ((0, 0, 0), (0.4, 0)),
    ((0, 0, 0), "abc"),
])
def test_bad_input_raises_value_error(start, end):
    with pytest.raises(ValueError):
        ElasticRod(L, 100).solve(start, end)


def test_constructor_validation():
    with pytest.raises(ValueError):
        ElasticRod(length=-1.0)
    with pytest.raises(ValueError):
        ElasticRod(length=0.5, n_segments=2)
    with pytest.raises(ValueError):
        ElasticRod(length=0.5, buckle="sideways")


def test_resample_and_point_at():
    shape = ElasticRod(L, 100).solve((0, 0, 0), (0.4, 0, 0))
    pts = shape.resample(50)
    assert pts.shape == (50, 2)
    np.testing.assert_allclose(pts[0], shape.points[0])
    np.testing.assert_allclose(pts[-1], shape.points[-1])
    np.testing.assert_allclose(shape.point_at(L / 2), shape.points[50])
