"""The tracking layer's discretisation and Riccati design against closed forms and scipy.

In the python-control way (``tests/statefbk_test.py``, ``test_LQR_integrator``: ``S = sqrt(QR)``,
``K = S / R``): the zero-order hold against the double integrator's exact ``Ad, Bd`` and
:func:`scipy.signal.cont2discrete`; the backward Riccati recursion that designs the time-varying
gains against :func:`scipy.linalg.solve_discrete_are`, the scalar DARE's closed-form root, and the
continuous double-integrator LQR gain in the limit of a short control period.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
from scipy.signal import cont2discrete

from starship_mj.sim.tracking import _zoh, riccati_gains

# Matrix exponential and closed forms: exact formulas, compared to round-off.
ROUND_OFF = 1e-12
# A time-invariant recursion contracts geometrically; after dozens of closed-loop time constants
# (the slowest example's is 6 s) the gain equals the DARE's to round-off (observed 1.5e-13).
STATIONARY_REL_TOL = 1e-10
# The discrete LQR with Q T, R T tends to the continuous one as O(T): observed 6.9e-3 relative
# at T = 4 ms and 1.7e-3 at 1 ms, as first order predicts; 2.5e-3 bounds the 1 ms figure.
SHORT_PERIOD_REL_TOL = 2.5e-3


def test_zoh_of_the_double_integrator_is_its_closed_form() -> None:
    a = np.array([[0.0, 1.0], [0.0, 0.0]])
    b = np.array([[0.0], [1.0]])
    for period in (0.02, 0.5, 3.0):
        ad, bd = _zoh(a, b, period)
        np.testing.assert_allclose(ad, [[1.0, period], [0.0, 1.0]], rtol=0, atol=ROUND_OFF)
        np.testing.assert_allclose(bd, [[period**2 / 2], [period]], rtol=ROUND_OFF)


def test_zoh_equals_scipy_cont2discrete_batched() -> None:
    rng = np.random.default_rng(3)
    a = rng.normal(size=(5, 6, 6))
    a[0] *= 40.0  # a stiff one: ||A T|| >> 1
    b = rng.normal(size=(5, 6, 2))
    period = 0.02
    ad, bd = _zoh(a, b, period)
    assert ad.shape == (5, 6, 6) and bd.shape == (5, 6, 2)
    for i in range(5):
        ref_a, ref_b, *_ = cont2discrete((a[i], b[i], np.eye(6), np.zeros((6, 2))), period, "zoh")
        scale = max(1.0, float(np.max(np.abs(ref_a))))
        np.testing.assert_allclose(ad[i], ref_a, rtol=0, atol=ROUND_OFF * scale)
        np.testing.assert_allclose(bd[i], ref_b, rtol=0, atol=ROUND_OFF * scale)


def test_zoh_of_a_rotation_is_the_rotation() -> None:
    # x'' = -w^2 x: Ad is a rotation by w T (in scaled coordinates); Bd from its integral.
    w, period = 3.0, 0.7
    ad, bd = _zoh(np.array([[0.0, 1.0], [-(w**2), 0.0]]), np.array([[0.0], [1.0]]), period)
    c, s = math.cos(w * period), math.sin(w * period)
    np.testing.assert_allclose(ad, [[c, s / w], [-w * s, c]], atol=ROUND_OFF)
    np.testing.assert_allclose(bd[:, 0], [(1 - c) / w**2, s / w], atol=ROUND_OFF)


def _stationary(ad: np.ndarray, bd: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
    return np.broadcast_to(ad, (steps, *ad.shape)), np.broadcast_to(bd, (steps, *bd.shape))


def test_riccati_recursion_converges_to_the_dare() -> None:
    # The time-invariant double integrator at the tracking layer's 50 Hz, with the design's
    # Bryson-style weights: far from the horizon the gain is the infinite-horizon LQR gain.
    ad, bd = _zoh(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]]), 0.02)
    q = np.diag([1.0 / 2.0**2, 1.0])
    r = np.array([[1.0 / 0.1**2]])
    gains = riccati_gains(*_stationary(ad, bd, 20000), q, r, 10.0 * q)  # 400 s, 66 time constants
    p = scipy.linalg.solve_discrete_are(ad, bd, q, r)
    k_dare = np.linalg.solve(r + bd.T @ p @ bd, bd.T @ p @ ad)
    np.testing.assert_allclose(gains[0], k_dare, rtol=STATIONARY_REL_TOL)
    # ...and near the horizon it is not (the terminal weight shows): the check can fail.
    assert not np.allclose(gains[-1], k_dare, rtol=1e-3)


def test_scalar_riccati_recursion_meets_the_closed_form_root() -> None:
    # x+ = a x + b u, cost q x^2 + r u^2: p solves b^2 p^2 + (r (1 - a^2) - q b^2) p - q r = 0.
    for a, b, q, r in ((1.2, 0.5, 1.0, 2.0), (0.9, 1.0, 0.1, 1.0), (1.0, 0.02, 1.0, 1e-4)):
        c = r * (1 - a**2) - q * b**2
        p = (-c + math.sqrt(c**2 + 4 * b**2 * q * r)) / (2 * b**2)
        k = a * b * p / (r + b**2 * p)
        gains = riccati_gains(
            *_stationary(np.array([[a]]), np.array([[b]]), 3000),
            np.array([[q]]),
            np.array([[r]]),
            np.array([[0.0]]),
        )
        assert gains[0, 0, 0] == pytest.approx(k, rel=STATIONARY_REL_TOL)


def test_short_period_limit_is_the_continuous_double_integrator_lqr() -> None:
    # Continuous x'' = u, J = integral(q1 x^2 + q2 v^2 + r u^2): K = [sqrt(q1/r),
    # sqrt(q2/r + 2 sqrt(q1/r))] (the CARE in closed form). The discrete design with weights
    # Q T, R T (the cost integral's rectangle rule) tends to it as the period T -> 0.
    q1, q2, r = 4.0, 1.0, 0.25
    k_cont = np.array([math.sqrt(q1 / r), math.sqrt(q2 / r + 2 * math.sqrt(q1 / r))])
    errors = []
    for period in (4e-3, 1e-3):
        ad, bd = _zoh(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]]), period)
        steps = int(round(12.0 / period))  # 12 s: dozens of closed-loop time constants
        gains = riccati_gains(
            *_stationary(ad, bd, steps),
            np.diag([q1, q2]) * period,
            np.array([[r * period]]),
            np.zeros((2, 2)),
        )
        errors.append(float(np.max(np.abs(gains[0, 0] / k_cont - 1.0))))
    assert errors[-1] < SHORT_PERIOD_REL_TOL
    # First order in T: four times shorter, about four times closer.
    assert errors[0] / errors[1] == pytest.approx(4.0, rel=0.25)


def test_short_period_limit_is_python_controls_integrator_lqr() -> None:
    # python-control tests/statefbk_test.py, test_LQR_integrator: x' = u, Q = 1, R = 2 give
    # S = sqrt(Q R) and K = S / R (the scalar CARE root). Observed 3.5e-4 relative at T = 1 ms.
    q, r = 1.0, 2.0
    k_cont = math.sqrt(q * r) / r
    period = 1e-3
    ad, bd = _zoh(np.array([[0.0]]), np.array([[1.0]]), period)
    steps = int(round(20.0 / period))  # 20 s: 14 closed-loop time constants (1 / K = 1.4 s)
    gains = riccati_gains(
        *_stationary(ad, bd, steps), np.array([[q * period]]), np.array([[r * period]]), ad * 0
    )
    assert gains[0, 0, 0] == pytest.approx(k_cont, rel=SHORT_PERIOD_REL_TOL)
