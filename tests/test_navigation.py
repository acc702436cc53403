"""Sensors and the EKF: determinism, the Kalman closed form, consistency on the seed dynamics."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
import scipy.linalg
from scipy.stats import chi2

from starship_mj.physics import casadi_rhs_function, params_from_scenario
from starship_mj.scenario import Sensors, default_scenario
from starship_mj.world.ekf import (
    ExtendedKalmanFilter,
    navigation_filter,
    navigation_measurement,
    rk4_map,
    white_acceleration_noise,
    with_gyro_bias,
)
from starship_mj.world.sensors import NOISE_BLOCK, SensorModel, SensorSuite

# Two evaluations of the same linear-algebra closed form.
ALGEBRA = 1e-9
REALISTIC = Sensors(
    altitude_m=0.5, north_m=1.0, velocity_m_s=0.1, pitch_deg=0.2, pitch_rate_deg_s=0.1,
    gyro_bias_deg_s=0.05, filter="ekf",
)  # fmt: skip


def test_sensor_noise_is_deterministic_per_seed_and_sample():
    model = SensorModel.from_section(REALISTIC)
    x = np.array([100.0, 5.0, -20.0, 1.0, -0.3, 0.01])
    a, b, c = SensorSuite(model, 3), SensorSuite(model, 3), SensorSuite(model, 4)
    # Asked in a different order, the same sample has the same noise.
    late = a.measure(NOISE_BLOCK + 7, x, 80.0)
    for k in range(10):
        np.testing.assert_array_equal(a.measure(k, x, 80.0).z, b.measure(k, x, 80.0).z)
    np.testing.assert_array_equal(b.measure(NOISE_BLOCK + 7, x, 80.0).z, late.z)
    assert late.leg_height_m == b.measure(NOISE_BLOCK + 7, x, 80.0).leg_height_m
    assert np.all(a.measure(3, x).z != c.measure(3, x).z)
    assert a.sample_index(0.06) == 3 and a.measure(3, x).time_s == pytest.approx(0.06)


def test_sensor_statistics_match_the_sigmas_and_the_bias():
    model = SensorModel.from_section(REALISTIC)
    suite = SensorSuite(model, 0)
    x = np.array([100.0, 5.0, -20.0, 1.0, -0.3, 0.01])
    n = 4000
    samples = [suite.measure(k, x, 80.0) for k in range(n)]
    err = np.array([m.z for m in samples]) - x
    legs = np.array([m.leg_height_m for m in samples]) - 80.0
    sigma = np.array(model.sigma)
    # 4000 draws: sample sigma within 5 % (about 4.5 standard errors), mean within 4 sigma/sqrt(n).
    np.testing.assert_allclose(np.std(err, axis=0), sigma, rtol=0.05)
    bias = np.zeros(6)
    bias[5] = math.radians(0.05)
    assert np.all(np.abs(np.mean(err, axis=0) - bias) < 4 * sigma / math.sqrt(n))
    assert np.std(legs) == pytest.approx(0.5, rel=0.05)
    # The leg-height noise is its own draw, not the altitude channel's.
    assert abs(np.corrcoef(legs, err[:, 0])[0, 1]) < 0.1
    perfect = SensorSuite(SensorModel.from_section(Sensors()), 0)
    assert perfect.model.perfect
    np.testing.assert_array_equal(perfect.measure(5, x, 80.0).z, x)


def _linear_system() -> tuple[np.ndarray, np.ndarray, np.ndarray, ca.Function, ca.Function]:
    a = np.array([[0.0, 1.0], [-2.0, -0.5]])
    b = np.array([[0.0], [1.0]])
    c = np.array([[1.0, 0.0]])
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    f = ca.Function("f", [x, u], [ca.mtimes(ca.DM(a), x) + ca.mtimes(ca.DM(b), u)])
    h = ca.Function("h", [x], [ca.mtimes(ca.DM(c), x)])
    return a, b, c, f, h


def test_rk4_discretisation_of_a_linear_system_is_the_taylor_polynomial():
    a, b, _, f, _ = _linear_system()
    dt = 0.05
    _, F = rk4_map(f, dt)(np.zeros(2), np.zeros(1))
    ad = a * dt
    taylor = np.eye(2) + ad + ad @ ad / 2 + ad @ ad @ ad / 6 + ad @ ad @ ad @ ad / 24
    np.testing.assert_allclose(np.asarray(F), taylor, atol=ALGEBRA)
    # ... which is exp(A dt) to fifth order in dt.
    np.testing.assert_allclose(taylor, scipy.linalg.expm(ad), atol=(np.abs(ad).max()) ** 5)


def test_ekf_on_a_linear_system_is_the_kalman_filter():
    a, b, c, f, h = _linear_system()
    dt = 0.05
    ad = a * dt
    F = np.eye(2) + ad + ad @ ad / 2 + ad @ ad @ ad / 6 + ad @ ad @ ad @ ad / 24
    # RK4 of x' = A x + B u with u constant: x+ = F x + G u, G = (sum_k A^k dt^(k+1)/(k+1)!) B.
    G = (np.eye(2) * dt + ad * dt / 2 + ad @ ad * dt / 6 + ad @ ad @ ad * dt / 24) @ b
    Q = np.diag([1e-4, 4e-3])
    R = np.array([[0.04]])
    ekf = ExtendedKalmanFilter(f, dt, Q, R, [1.0, 0.0], np.eye(2), measurement=h)
    rng = np.random.default_rng(1)
    x_ref, p_ref = np.array([1.0, 0.0]), np.eye(2)
    for k in range(600):
        u = np.array([math.sin(0.05 * k)])
        z = rng.normal(0.0, 0.2, size=1) + math.cos(0.03 * k)
        ekf.step(u, z)
        # The textbook Kalman filter, written out.
        x_ref = F @ x_ref + G @ u
        p_ref = F @ p_ref @ F.T + Q
        K = p_ref @ c.T @ np.linalg.inv(c @ p_ref @ c.T + R)
        x_ref = x_ref + K @ (z - c @ x_ref)
        p_ref = (np.eye(2) - K @ c) @ p_ref
        np.testing.assert_allclose(ekf.x, x_ref, atol=ALGEBRA)
    np.testing.assert_allclose(ekf.P, p_ref, atol=ALGEBRA)
    # Converged to the steady state of the discrete algebraic Riccati equation.
    p_prior = scipy.linalg.solve_discrete_are(F.T, c.T, Q, R)
    k_ss = p_prior @ c.T @ np.linalg.inv(c @ p_prior @ c.T + R)
    np.testing.assert_allclose(ekf.gain, k_ss, atol=ALGEBRA)
    np.testing.assert_allclose(ekf.P, (np.eye(2) - k_ss @ c) @ p_prior, atol=ALGEBRA)


def test_ekf_on_the_seed_dynamics_is_consistent_with_its_sigma():
    """Average NEES over Monte Carlo runs lies within its chi-square bounds (Bar-Shalom)."""
    params = params_from_scenario(default_scenario())
    rhs = with_gyro_bias(casadi_rhs_function(params))
    model = SensorModel.from_section(REALISTIC)
    dt = model.period_s
    Q = white_acceleration_noise(dt, (0.5, 0.5, 1e-4), bias_psd=1e-10)
    R = model.covariance()
    bias_sigma = math.radians(0.05)
    p0 = np.diag([2.0, 2.0, 0.5, 0.5, math.radians(1.0), math.radians(0.5), bias_sigma]) ** 2
    x_nominal = np.array([*default_scenario().initial_state(), 0.0])
    truth_step = rk4_map(rhs, dt)
    runs, steps, n = 20, 100, 7
    nees = np.zeros((runs, steps))
    u = np.array([0.6, 0.02])
    for r in range(runs):
        rng = np.random.default_rng(100 + r)
        x_true = x_nominal + rng.multivariate_normal(np.zeros(n), p0)
        sensors = SensorSuite(
            SensorModel(model.rate_hz, model.sigma, float(x_true[-1]), model.leg_height_sigma_m),
            seed=r,
        )
        ekf = ExtendedKalmanFilter(
            rhs, dt, Q, R, x_nominal, p0, measurement=navigation_measurement(n, gyro_bias=True)
        )
        for k in range(steps):
            x_true = np.asarray(truth_step(x_true, u)[0]).reshape(-1)
            x_true = x_true + rng.multivariate_normal(np.zeros(n), Q)
            ekf.step(u, sensors.measure(k + 1, x_true[:6]).z)
            e = x_true - ekf.x
            nees[r, k] = e @ np.linalg.solve(ekf.P, e)
    mean_nees = nees.mean(axis=0)
    lo, hi = chi2.ppf([0.025, 0.975], runs * n) / runs
    inside = np.mean((mean_nees > lo) & (mean_nees < hi))
    # 95 % two-sided bounds: a consistent filter has ~95 % of the steps inside; an overconfident
    # or pessimistic one drifts out of them for good.
    assert inside > 0.85, (inside, mean_nees.min(), mean_nees.max())
    assert lo < nees.mean() < hi
    assert np.all(np.isfinite(ekf.sigma)) and ekf.sigma.shape == (n,)


def test_navigation_filter_estimates_a_gyro_bias():
    params = params_from_scenario(default_scenario())
    rhs = casadi_rhs_function(params)
    model = SensorModel.from_section(REALISTIC)  # true bias 0.05 deg/s
    x0 = np.array(default_scenario().initial_state())
    sigma0 = (2.0, 2.0, 0.5, 0.5, math.radians(1.0), math.radians(0.5))
    ekf = navigation_filter(rhs, model, x0, sigma0, (0.5, 0.5, 1e-6), math.radians(0.2))
    plain = navigation_filter(rhs, model, x0, sigma0, (0.5, 0.5, 1e-6))
    assert ekf.x.shape == (7,) and plain.x.shape == (6,)
    truth = rk4_map(rhs, model.period_s)
    sensors = SensorSuite(model, 9)
    x, u = x0.copy(), np.array([0.6, 0.0])
    for k in range(1, 251):  # 5 s
        x = np.asarray(truth(x, u)[0]).reshape(-1)
        z = sensors.measure(k, x).z
        ekf.step(u, z)
        plain.step(u, z)
    bias = math.radians(0.05)
    assert abs(ekf.x[6] - bias) < 3 * ekf.sigma[6] and ekf.sigma[6] < 0.5 * bias
    # The pitch estimate is consistent with its sigma while the bias is being learnt.
    assert abs(ekf.x[4] - x[4]) < 3 * ekf.sigma[4]


def test_nonlinear_measurement_update_uses_its_jacobian():
    # A range-like measurement z = x0^2 + x1: the update is the EKF formula with H = (2 x0, 1).
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    f = ca.Function("f", [x, u], [ca.vertcat(x[1], u[0])])
    h = ca.Function("h", [x], [x[0] ** 2 + x[1]])
    p0 = np.array([[0.3, 0.05], [0.05, 0.2]])
    R = np.array([[0.1]])
    ekf = ExtendedKalmanFilter(f, 0.1, np.zeros((2, 2)), R, [1.5, -0.5], p0, measurement=h)
    ekf.update([2.0])
    H = np.array([[3.0, 1.0]])
    K = p0 @ H.T / (H @ p0 @ H.T + R)
    np.testing.assert_allclose(ekf.x, np.array([1.5, -0.5]) + K[:, 0] * (2.0 - 1.75), atol=ALGEBRA)
    J = np.eye(2) - K @ H
    np.testing.assert_allclose(ekf.P, J @ p0 @ J.T + K @ R @ K.T, atol=ALGEBRA)


def test_perfect_channels_of_an_exact_start_do_not_break_the_update():
    """Only the altitude is noisy; the other channels are perfect and the start state is exact.

    The first update's innovation covariance is then singular in the perfect channels (zero prior
    and zero noise). The filter must not fail: it keeps the exact channels exact and corrects the
    altitude by the scalar Kalman closed form ``K = P0 / (P0 + R)``.
    """
    sensors = Sensors(altitude_m=0.5, filter="ekf")
    model = SensorModel.from_section(sensors)
    p = params_from_scenario(default_scenario())
    x0 = [550.0, 0.0, -123.0, 0.0, -math.pi / 2, 0.0]
    ekf = navigation_filter(casadi_rhs_function(p, with_wind=False), model, x0, model.sigma)
    z = np.array(x0)
    z[0] += 0.3  # an altitude reading 0.3 m high
    ekf.update(z)
    # Prior sigma = sensor sigma (0.5 m), so the estimate moves half way: 0.3 / 2.
    assert ekf.x[0] == pytest.approx(x0[0] + 0.15, abs=ALGEBRA)
    np.testing.assert_allclose(ekf.x[1:], x0[1:], atol=ALGEBRA)
    assert np.all(np.isfinite(ekf.P))
    ekf.predict([0.6, 0.0])
    ekf.update(z)  # after a prediction the covariance is regular again
    assert np.all(np.isfinite(ekf.x))


# The fused CasADi step and the NumPy reference perform the same algebra in another order (a QR
# solve against LAPACK's LU): they agree to round-off, amplified at most by S's conditioning.
FUSED_ROUND_OFF = 1e-12


def _fused_and_reference(monkeypatch, make):
    fused = make()
    monkeypatch.setattr(ExtendedKalmanFilter, "fused", False)
    reference = make()
    monkeypatch.undo()
    assert fused.fused and not reference.fused
    return fused, reference


def _assert_close(a, b):
    scale = np.maximum(np.abs(b), 1e-300).max()
    assert np.max(np.abs(a - b)) <= FUSED_ROUND_OFF * scale


def test_the_fused_step_is_the_reference_filter_to_round_off(monkeypatch):
    """The seed dynamics with a gyro-bias state and realistic noise, 200 steps: every estimate,
    covariance, gain and sigma of the fused filter against the NumPy reference."""
    model = SensorModel.from_section(REALISTIC)
    p = params_from_scenario(default_scenario())
    x0 = [550.0, 0.0, -123.0, 0.0, -math.pi / 2, 0.0]
    rhs = casadi_rhs_function(p)

    def make():
        return navigation_filter(rhs, model, x0, model.sigma, gyro_bias_sigma_rad_s=3e-4)

    fused, reference = _fused_and_reference(monkeypatch, make)
    suite = SensorSuite(model, 11)
    truth = np.array(x0)
    for k in range(200):
        z = suite.measure(k, truth).z
        u = [0.4 + 0.002 * k, 0.01 * math.sin(0.1 * k)]
        for ekf in (fused, reference):
            if k:
                ekf.predict(u)
            ekf.update(z)
        truth = truth + model.period_s * np.array([truth[2], truth[3], -9.8, 0.0, 0.0, 0.0])
        for name in ("x", "P", "gain", "sigma"):
            _assert_close(getattr(fused, name), getattr(reference, name))


def test_a_pending_prediction_is_applied_when_the_estimate_is_read():
    _, _, _, f, h = _linear_system()
    ekf = ExtendedKalmanFilter(f, 0.1, 0.01 * np.eye(2), np.eye(1), [1.0, 0.0], np.eye(2), h)
    x_d, F = (np.asarray(v) for v in rk4_map(f, 0.1)([1.0, 0.0], [0.5]))
    ekf.predict([0.5])
    np.testing.assert_allclose(ekf.x, x_d.reshape(-1), atol=ALGEBRA)
    np.testing.assert_allclose(ekf.P, F @ F.T + 0.01 * np.eye(2), atol=ALGEBRA)
    np.testing.assert_allclose(
        ekf.sigma, np.sqrt(np.diag(F @ F.T + 0.01 * np.eye(2))), atol=ALGEBRA
    )
    ekf.update([1.2])  # the update after a read starts from the applied prediction
    assert np.all(np.isfinite(ekf.x)) and ekf.gain is not None


def test_the_planned_filter_model_is_the_plans_physics() -> None:
    # The filter's dynamics in the world the plan knows (mass as a known input, the steady shear
    # traced at the state's altitude) against the plan's own rhs (planning.PlanModel), which
    # the optimizer flies: the same physics, so equal to round-off.
    import dataclasses

    from starship_mj.planning import plan_model
    from starship_mj.scenario import resolve_scenario_arg
    from starship_mj.world.ekf import planned_navigation_rhs

    realistic = resolve_scenario_arg("realistic")
    planned = plan_model(realistic)
    assert planned.has_mass and planned.wind is not None
    f = planned_navigation_rhs(planned.params, planned.wind)
    rng = np.random.default_rng(5)
    for _ in range(5):
        x = np.array([300.0, 5.0, -60.0, 3.0, -0.8, 0.1]) + rng.normal(size=6)
        m = 175_000.0 + 1000.0 * rng.normal()
        u = np.array([0.6, 0.05]) + 0.05 * rng.normal(size=2)
        got = np.asarray(f(x, [*u, m])).ravel()
        want = np.asarray(planned.rhs([*x, m], u), dtype=float)[:6]
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    calm = dataclasses.replace(planned.params, isp_s=0.0)
    f0 = planned_navigation_rhs(calm, None)
    assert f0.size1_in(1) == 2  # constant mass: the controls only
