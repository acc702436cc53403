"""The navigation filter's north-acceleration bias and the TVLQR's answer to it (docs/world.md,
"North-acceleration bias"; docs/tracking.md, "The estimated lateral push")."""

from __future__ import annotations

import dataclasses

import numpy as np

from starship_mj.layout import N_STATES, V_NORTH
from starship_mj.physics import params_from_scenario
from starship_mj.planning import plan_model
from starship_mj.scenario import default_scenario, resolve_scenario_arg
from starship_mj.sim.actuator_aware import riccati_gains, zoh
from starship_mj.sim.tracking import split_bias_gain, with_north_bias
from starship_mj.world.build import NORTH_BIAS, north_bias
from starship_mj.world.ekf import (
    NORTH_BIAS_STATE,
    navigation_filter,
    planned_navigation_rhs,
    rk4_map,
)
from starship_mj.world.sensors import SensorModel, SensorSuite

# The same CasADi expression plus one term: equal to round-off.
ROUND_OFF = 1e-12
# The Riccati recursion of the plant block does not see the uncontrollable bias state; the two
# recursions differ only by round-off of the larger matrix products.
GAIN_ROUND_OFF = 1e-8
# 100 predictions, each adding the round-off of F P F' + Q to the bias's variance.
VARIANCE_ROUND_OFF = 1e-10
# Fraction of a constant push still unlearnt after 5 s (observed ~0.1-0.2 over five noise seeds).
BIAS_LEARNT = 0.3


def test_the_bias_enters_v_north_alone_and_is_a_random_walk():
    realistic = resolve_scenario_arg("realistic")
    planned = plan_model(realistic)
    f = planned_navigation_rhs(planned.params, planned.wind)
    fb = planned_navigation_rhs(planned.params, planned.wind, north_bias=True)
    assert fb.size1_in(0) == N_STATES + 1 and NORTH_BIAS_STATE == N_STATES
    rng = np.random.default_rng(3)
    for b in (-0.7, 0.0, 1.3):
        x = np.array([300.0, 5.0, -60.0, 3.0, -0.8, 0.1]) + rng.normal(size=6)
        u = [0.6, 0.05, 170_000.0]
        want = np.asarray(f(x, u)).ravel()
        want[V_NORTH] += b
        got = np.asarray(fb([*x, b], u)).ravel()
        np.testing.assert_allclose(got[:N_STATES], want, rtol=ROUND_OFF, atol=ROUND_OFF)
        assert got[N_STATES] == 0.0


def test_the_filter_learns_a_constant_push_the_model_does_not_know():
    # Truth: the seed dynamics plus a constant 0.8 m/s^2 toward north; the filter starts at 0.
    params = params_from_scenario(default_scenario())
    model = SensorModel.from_section(resolve_scenario_arg("realistic").sensors)
    model = dataclasses.replace(model, gyro_bias_rad_s=0.0)
    fb = planned_navigation_rhs(params, None, north_bias=True)
    truth = rk4_map(fb, model.period_s)
    x0 = np.array(default_scenario().initial_state())
    sigma0 = model.sigma
    ekf = navigation_filter(fb, model, x0, sigma0, north_bias=NORTH_BIAS)
    plain = navigation_filter(planned_navigation_rhs(params, None), model, x0, sigma0)
    b_true = 0.8
    x, u = np.array([*x0, b_true]), np.array([0.6, 0.0])
    sensors = SensorSuite(model, 4)
    for k in range(1, 251):  # 5 s
        x = np.asarray(truth(x, u)[0]).reshape(-1)
        z = sensors.measure(k, x[:N_STATES]).z
        ekf.step(u, z)
        plain.step(u, z)
    # The filter's white acceleration noise on v_north hides a push for ~2 s (its own sigma of
    # the bias settles near 0.67 m/s^2): after 5 s the estimate has most of it.
    estimate = ekf.x[NORTH_BIAS_STATE]
    assert abs(estimate - b_true) < BIAS_LEARNT * b_true, estimate
    assert abs(estimate - b_true) < 3 * ekf.sigma[NORTH_BIAS_STATE]
    assert plain.x.shape == (N_STATES,)  # the same sensors without the state


def _double_integrator(n: int, period: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A lateral double integrator on the plant layout (r_north, v_north), the rest inert."""
    a = np.zeros((n, N_STATES, N_STATES))
    a[:, 1, V_NORTH] = 1.0  # r_north' = v_north
    b = np.zeros((n, N_STATES, 2))
    b[:, V_NORTH, 1] = 1.0  # the gimbal channel pushes v_north
    b[:, 2, 0] = 1.0  # the throttle pushes v_up
    q = np.diag([1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    return a, b, q


def test_the_bias_gain_answers_a_constant_push_and_leaves_the_state_gains():
    period, n = 0.02, 200
    a, b, q = _double_integrator(n, period)
    r = np.eye(2)
    ad, bd = zoh(a, b, period)
    plain = riccati_gains(ad, bd, q, r, 10.0 * q)
    a_b, b_b, q_b = with_north_bias(a, b, q, True)
    ad_b, bd_b = zoh(a_b, b_b, period)
    k_x, k_b = split_bias_gain(riccati_gains(ad_b, bd_b, q_b, r, 10.0 * q_b), True)
    assert k_b is not None and k_b.shape == (n, 2)
    np.testing.assert_allclose(k_x, plain, rtol=GAIN_ROUND_OFF, atol=GAIN_ROUND_OFF)

    # Flown against a constant push, the law with the bias gain costs less than without it
    # (it is the optimum of the same quadratic cost with the push known).
    def cost(use_bias: bool) -> float:
        z, total, push = np.zeros(N_STATES + 1), 0.0, 0.5
        z[N_STATES] = push
        for i in range(n):
            u = -plain[i] @ z[:N_STATES] - (k_b[i] * push if use_bias else 0.0)
            total += z[:N_STATES] @ q @ z[:N_STATES] + u @ r @ u
            z = ad_b[i] @ z + bd_b[i] @ u
        return total + 10.0 * z[:N_STATES] @ q @ z[:N_STATES]

    # The optimal cost-to-go of the augmented problem, z0' P_0 z0 (the Riccati recursion's own
    # value function, written out here): the law with the bias gain achieves it, without it
    # the same push costs more.
    p = 10.0 * q_b
    for i in range(n - 1, -1, -1):
        k = np.linalg.solve(r + bd_b[i].T @ p @ bd_b[i], bd_b[i].T @ p @ ad_b[i])
        p = q_b + ad_b[i].T @ p @ (ad_b[i] - bd_b[i] @ k)
    z0 = np.zeros(N_STATES + 1)
    z0[N_STATES] = 0.5
    optimum = z0 @ p @ z0
    assert abs(cost(True) - optimum) < GAIN_ROUND_OFF * optimum
    assert cost(False) > 1.5 * optimum


def test_the_bias_is_estimated_only_where_the_wind_is_uncertain():
    seed = default_scenario()
    realistic = resolve_scenario_arg("realistic")
    assert north_bias(seed) is None
    assert north_bias(realistic) == NORTH_BIAS
    # An EKF in a certain world (no wind dispersion, no turbulence) flies without it.
    certain = dataclasses.replace(
        realistic,
        wind=dataclasses.replace(realistic.wind, turbulence="none"),
        dispersions=dataclasses.replace(realistic.dispersions, wind_speed_m_s=0.0),
    )
    assert north_bias(certain) is None
    # A discrete gust is no uncertainty of the wind for it: a 2 s gust is gone before the filter
    # has learnt it, and the bias then costs landings (docs/world.md, bench/north_bias_gust.py).
    gust = dataclasses.replace(certain.wind, gust_m_s=8.0, gust_start_s=2.0)
    assert north_bias(dataclasses.replace(certain, wind=gust)) is None
    # Without the EKF there is no filter to carry it.
    raw = dataclasses.replace(
        realistic, sensors=dataclasses.replace(realistic.sensors, filter="none")
    )
    assert north_bias(raw) is None


def test_the_bias_variance_grows_by_the_walk_density_times_time():
    """Unobserved, a random walk's variance is ``prior^2 + q t`` (q in (m/s^2)^2/s, t in s): the
    filter's prediction alone grows the bias's variance exactly so (its row of the RK4 map's
    Jacobian is the identity's)."""
    params = params_from_scenario(default_scenario())
    model = SensorModel.from_section(resolve_scenario_arg("realistic").sensors)
    fb = planned_navigation_rhs(params, None, north_bias=True)
    x0 = np.array(default_scenario().initial_state())
    ekf = navigation_filter(fb, model, x0, model.sigma, north_bias=NORTH_BIAS)
    steps = 100
    for _ in range(steps):
        ekf.predict([0.6, 0.0])
    elapsed_s = steps * model.period_s
    want = NORTH_BIAS.prior_sigma_m_s2**2 + NORTH_BIAS.walk_psd_m2_s5 * elapsed_s
    got = ekf.P[NORTH_BIAS_STATE, NORTH_BIAS_STATE]
    assert abs(got - want) < VARIANCE_ROUND_OFF * want, (got, want)
