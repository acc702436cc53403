"""The LGR-segment interpolant and the trajectory comparison utility, on analytic functions."""

from __future__ import annotations

import numpy as np
import pytest

from starship_mj.compare import assert_timeseries_near_equal, compare_timeseries
from starship_mj.trajectory import (
    Trajectory,
    differentiation_matrix,
    lagrange_matrix,
    lgr_points,
)

# Two formulas of the same Lagrange basis (ours and scipy's) differ by round-off, growing with the
# node count and, for derivatives, with 1 / spacing^2 (hence the n^2 below).
SCIPY_MATCH_TOL = 1e-13


def test_lgr_points_are_radau_roots():
    pts = lgr_points(4)
    assert pts[0] == -1.0 and np.all(np.diff(pts) > 0) and pts[-1] < 1.0
    # Radau quadrature with n points integrates polynomials of degree 2n - 2 exactly.
    np.testing.assert_allclose(lgr_points(3), [-1.0, (1 - np.sqrt(6)) / 5, (1 + np.sqrt(6)) / 5])


def test_lagrange_and_differentiation_are_exact_for_polynomials():
    nodes = np.append(lgr_points(5), 1.0)
    poly = np.polynomial.Polynomial([0.3, -1.0, 2.0, 0.5, -0.7, 0.1])  # degree 5
    at = np.linspace(-1, 1, 17)
    np.testing.assert_allclose(lagrange_matrix(nodes, at) @ poly(nodes), poly(at), atol=1e-12)
    np.testing.assert_allclose(
        differentiation_matrix(nodes) @ poly(nodes), poly.deriv()(nodes), atol=1e-11
    )


def make_trajectory(fx, fu, sizes=(4, 4, 3), t_f=3.0) -> Trajectory:
    bounds = np.linspace(0, t_f, len(sizes) + 1)
    times = []
    for j, d in enumerate(sizes):
        tau = lgr_points(d)
        times.append(bounds[j] + (tau + 1) / 2 * (bounds[j + 1] - bounds[j]))
    tc = np.concatenate(times)
    t = np.append(tc, t_f)
    return Trajectory(t, fx(t), fu(tc), np.array(sizes))


def test_trajectory_reproduces_polynomials_of_its_degree():
    def fx(t):  # degree <= 3 in every column: within the state polynomials' degree
        return np.column_stack([t**3, 1 + t, t**2, np.ones_like(t), -t, t**3 - t])

    def fu(t):  # degree <= 2: within the control polynomials' degree (3 points per segment)
        return np.column_stack([0.2 + 0.1 * t**2, -0.05 * t])

    traj = make_trajectory(fx, fu)
    tt = np.linspace(0, 3, 40)
    np.testing.assert_allclose(traj.state_at(tt), fx(tt), atol=1e-11)
    np.testing.assert_allclose(traj.control_at(tt), fu(tt), atol=1e-12)
    assert traj.state_at(1.5).shape == (6,) and traj.control_at(1.5).shape == (2,)
    assert traj.segment_bounds_s.tolist() == [0.0, 1.0, 2.0, 3.0]


def test_inconsistent_trajectory_is_rejected():
    with pytest.raises(ValueError, match="inconsistent"):
        Trajectory(np.arange(5.0), np.zeros((5, 6)), np.zeros((3, 2)), np.array([4]))


def test_compare_finds_known_differences_on_different_grids():
    ta = np.linspace(0, 2, 101)
    tb = np.linspace(0, 2.5, 37)
    a = np.column_stack([np.sin(ta), np.cos(ta) + 1e-3])
    b = np.column_stack([np.sin(tb), np.cos(tb)])
    cmp = compare_timeseries((ta, a), (tb, b), names=("s", "c"), abs_tol=[1e-5, 2e-3])
    assert cmp.ok
    assert cmp.max_abs["s"] < 1e-5  # cubic spline of sin on h = 0.07: error ~ h^4/384
    assert cmp.max_abs["c"] == pytest.approx(1e-3, rel=1e-2)
    assert cmp.time_s[-1] == 2.0  # overlap only
    with pytest.raises(AssertionError, match="c worst"):
        assert_timeseries_near_equal((ta, a), (tb, b), names=("s", "c"), abs_tol=1e-4)


def test_compare_relative_tolerance_and_callables():
    t = np.linspace(1, 2, 50)
    exact = lambda tt: np.column_stack([100 * tt])  # noqa: E731
    cmp = compare_timeseries((t, 100 * t * (1 + 1e-6)), exact, names=("x",), rel_tol=2e-6)
    assert cmp.ok and cmp.max_rel["x"] == pytest.approx(1e-6, rel=1e-3)
    assert not compare_timeseries((t, 100 * t * 1.01), exact, names=("x",), rel_tol=1e-3).ok


def test_matrices_equal_scipys_barycentric_interpolator() -> None:
    # scipy's BarycentricInterpolator of the identity is the interpolation matrix; its derivative
    # at the nodes is the differentiation matrix.
    from scipy.interpolate import BarycentricInterpolator

    for n in (2, 4, 7):
        nodes = np.append(lgr_points(n), 1.0)
        at = np.linspace(-1.2, 1.2, 31)
        ref = BarycentricInterpolator(nodes, np.eye(n + 1))
        np.testing.assert_allclose(lagrange_matrix(nodes, at), ref(at), atol=SCIPY_MATCH_TOL)
        np.testing.assert_allclose(
            differentiation_matrix(nodes), ref.derivative(nodes), atol=SCIPY_MATCH_TOL * n**2
        )


def test_the_interpolant_is_each_segments_own_polynomial_to_the_bit() -> None:
    """state_at / control_at evaluate all segments' points at once: the same bits as each
    segment's own Lagrange matrix on its own times (in any order, at the boundaries and
    outside [0, t_f] too), on segments of several sizes."""
    rng = np.random.default_rng(5)
    waves = lambda t, n: np.column_stack([np.sin((k + 1) * t) for k in range(n)])  # noqa: E731
    tr = make_trajectory(lambda t: waves(t, 6), lambda t: waves(t, 2), (4, 5, 4, 3, 4, 9, 4), 5.0)
    bounds = tr.segment_bounds_s
    t = np.concatenate([rng.uniform(-0.5, 5.5, 200), bounds, tr.time_s[::3]])
    rng.shuffle(t)
    starts = np.concatenate([[0], np.cumsum(tr.segment_sizes)])
    seg = np.clip(np.searchsorted(bounds, t, side="right") - 1, 0, len(tr.segment_sizes) - 1)
    for values, end, got in ((tr.state, 1, tr.state_at(t)), (tr.control, 0, tr.control_at(t))):
        for j in range(len(tr.segment_sizes)):
            sel = seg == j
            nodes = tr.time_s[starts[j] : starts[j + 1] + end]
            alone = lagrange_matrix(nodes, t[sel]) @ values[starts[j] : starts[j + 1] + end]
            assert np.array_equal(got[sel], alone)
    assert np.array_equal(tr.state_at(t[7]), tr.state_at(t[7:8])[0])
