"""The terminal law's push filter (``starship_mj/sim/tracking.py``, ``docs/tracking.md``,
"The push at touchdown")."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from starship_mj import codegen
from starship_mj.scenario import resolve_scenario_arg
from starship_mj.sim import fly, native
from starship_mj.sim.replay import nominal_params, tracking_gains
from starship_mj.sim.tracking import (
    PUSH_PRIOR_SIGMA_M_S2,
    PUSH_START,
    PUSH_VELOCITY_SIGMA_M_S,
    PUSH_WALK_PSD,
    PushState,
    TerminalDescent,
    push_update,
)
from starship_mj.world.build import build_world

DT_S = 0.02
# Round-off of a few hundred filter steps in floats.
ROUND_OFF = 1e-12
# A constant push read through white velocity noise of the filter's own sigma: after 2 s the
# posterior 1-sigma is ~0.08 m/s^2; about four of them.
NOISY_PUSH_TOLERANCE_M_S2 = 0.3


def _flown(push_m_s2: float, accel, steps: int, noise_m_s: float = 0.0, seed: int = 0):
    """The push filter run on a velocity driven by the model's ``accel(k)`` plus the push."""
    rng = np.random.default_rng(seed)
    state, v = PUSH_START, 0.3
    for k in range(steps):
        if k > 0:
            v += DT_S * (0.5 * (accel(k - 1) + accel(k)) + push_m_s2)
        state = push_update(state, v + noise_m_s * rng.standard_normal(), accel(k), DT_S)
    return state


def test_the_first_instant_starts_the_filter_on_the_measurement_with_the_prior():
    state = push_update(PUSH_START, 1.25, -0.5, DT_S)
    assert state == PushState(
        1.0, 1.25, 0.0, PUSH_VELOCITY_SIGMA_M_S**2, 0.0, PUSH_PRIOR_SIGMA_M_S2**2, -0.5
    )


def test_without_measurement_news_the_filter_predicts_the_model_and_the_walk():
    """A measurement equal to the prediction leaves the push; the covariance is the closed
    form of ``F P F' + Q`` then the Kalman update."""
    start = PushState(1.0, 2.0, 0.4, 0.01, 0.002, 0.09, -1.0)
    accel = -0.6
    predicted = 2.0 + DT_S * (0.5 * (-1.0 + accel) + 0.4)
    state = push_update(start, predicted, accel, DT_S)
    assert state.push_m_s2 == pytest.approx(0.4, abs=ROUND_OFF)
    assert state.v_north_m_s == pytest.approx(predicted, abs=ROUND_OFF)
    p = np.array([[0.01, 0.002], [0.002, 0.09]])
    f = np.array([[1.0, DT_S], [0.0, 1.0]])
    p = f @ p @ f.T + np.diag([0.0, PUSH_WALK_PSD * DT_S])
    k = p[:, 0] / (p[0, 0] + PUSH_VELOCITY_SIGMA_M_S**2)
    p = p - np.outer(k, p[0, :])
    assert (state.p_vv, state.p_vd, state.p_dd) == pytest.approx(
        (p[0, 0], p[0, 1], p[1, 1]), abs=ROUND_OFF
    )


def test_the_filter_learns_a_constant_push_beside_the_models_acceleration():
    """Exact measurements: the push of a velocity that the model's (changing) acceleration
    does not explain; with white noise of the filter's sigma, within a few posterior sigmas."""
    accel = lambda k: -3.0 * math.cos(0.05 * k)  # noqa: E731 (the braking tilt fading)
    exact = _flown(0.45, accel, 200)
    assert exact.push_m_s2 == pytest.approx(0.45, abs=0.01)
    for seed in range(3):
        noisy = _flown(0.45, accel, 100, PUSH_VELOCITY_SIGMA_M_S, seed)
        assert abs(noisy.push_m_s2 - 0.45) < NOISY_PUSH_TOLERANCE_M_S2
        assert math.sqrt(noisy.p_dd) < PUSH_PRIOR_SIGMA_M_S2 / 2  # it learnt, the prior did not
    assert _flown(0.0, accel, 200).push_m_s2 == pytest.approx(0.0, abs=ROUND_OFF)


@pytest.fixture(scope="module")
def realistic():
    import optimize

    solution = optimize.solve(resolve_scenario_arg("realistic"))
    assert solution.success, solution.status
    ref, scenario = solution.trajectory.base(), solution.scenario
    return ref, scenario, tracking_gains(ref, scenario, nominal_params(scenario))


def test_the_push_filter_is_on_where_the_filter_estimates_a_bias_behind_known_actuators(
    realistic, seed_solution
):
    assert realistic[2].push_observer
    seed = seed_solution
    assert not tracking_gains(
        seed.trajectory, seed.scenario, nominal_params(seed.scenario)
    ).push_observer


def test_the_traced_terminal_law_carries_the_push_filter_bit_for_bit(realistic):
    """The lines ``sm_terminal_world`` is made of, run as Python, give the float law's every
    bit, the filter's next state included, over a descent of 60 instants."""
    ref, scenario, gains = realistic
    law = TerminalDescent(gains)
    law.memory = law_memory = _memory(gains)
    names, lines = native.terminal_behind_actuators_lines(law)
    n_push = len(PushState._fields)
    outs = native.terminal_outputs(gains)
    traced = codegen.compile_function("terminal", names, lines, "(" + ", ".join(outs) + ")")
    law.mass_kg = 95_000.0
    x = [30.0, 2.0, -14.0, 1.5, math.radians(-4.0), 0.02]
    rng = np.random.default_rng(3)
    aug_n = len(names) - 9 - 2 * gains.actuator_aware.rate_window - 2 - n_push
    for k in range(60):
        t = 8.0 + k * gains.control_period_s
        aug = law_memory.channel_augmentation(t, 1)
        window = list(law_memory.rate_window(t, 1)) if gains.actuator_aware.rate_window else []
        flown = list(law_memory.flown.value(t))
        inputs = [*x, 12.0 - 0.2 * k, law.mass_kg, 0.0, *aug[:aug_n], *window, *flown, *law.push]
        got = traced(*inputs)
        expected = law.command(tuple(x), 12.0 - 0.2 * k, t)
        assert got[:2] == expected
        assert got[2] == law.mass_kg
        assert PushState(*got[3:]) == law.push
        x[3] += rng.normal(0.0, 0.05)
        x[2] += 0.2
    assert law.push.started == 1.0 and law.push.push_m_s2 != 0.0


def _memory(gains):
    from starship_mj.sim.actuator_aware import ActuatorMemory

    aware = gains.actuator_aware
    return ActuatorMemory(aware.model, aware.plant, aware.initial_command)


def test_a_stronger_wind_than_the_plans_leaves_less_drift_with_the_push_filter(realistic):
    """The realistic plan (8 m/s) flown in a steady 14 m/s with turbulence: the law that
    cancels the push it reads touches down with less sideways speed than the same law
    without it (which is drifting downwind at over 1 m/s)."""
    ref, scenario, gains = realistic
    run = dataclasses.replace(
        scenario, wind=dataclasses.replace(scenario.wind, speed_m_s=scenario.wind.speed_m_s + 6.0)
    )
    world = build_world(run, ref.time_s, ref.state)
    speeds = {}
    for on in (True, False):
        design = dataclasses.replace(gains, push_observer=on)
        result = fly(ref, scenario, "tracking", world=world, gains=design, record=False)
        speeds[on] = result.touchdown_state.v_north_m_s
    assert speeds[False] > 1.0  # downwind, as the campaigns' failures
    assert abs(speeds[True]) < 0.5 * speeds[False]
