"""Actuator dynamics against closed forms and against integration of their own state equation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from starship_mj.scenario import Actuators
from starship_mj.world.actuators import (
    RATE_LIMIT_LAG_S,
    ActuatorChannel,
    ActuatorModel,
    DelayLine,
    FlownActuators,
)

EXACT = 1e-12  # two evaluations of one closed form
# solve_ivp (DOP853, rtol 1e-11) of the state equation vs the exact solution, across kinks
# that the integrator steps over with error control.
INTEGRATED = 1e-8


def test_lag_step_response_is_one_minus_exp():
    ch = ActuatorChannel(time_constant_s=0.1)
    for t in (0.0, 0.01, 0.1, 0.35, 2.0):
        assert ch.advance(0.0, 1.0, t) == pytest.approx(1.0 - math.exp(-t / 0.1), abs=EXACT)
    # Advancing in pieces is advancing at once (a semigroup).
    y = ch.advance(ch.advance(0.2, -0.7, 0.03), -0.7, 0.05)
    assert y == pytest.approx(ch.advance(0.2, -0.7, 0.08), abs=EXACT)


def test_large_step_ramps_at_the_rate_limit_then_lags():
    ch = ActuatorChannel(rate_max=1.0, time_constant_s=0.1)
    # From 0 to 0.8: slew at 1/s until within rate*tau = 0.1, i.e. for 0.7 s, then exponential.
    for t in (0.1, 0.35, 0.7):
        assert ch.advance(0.0, 0.8, t) == pytest.approx(t, abs=EXACT)
    for t in (0.75, 1.0):
        assert ch.advance(0.0, 0.8, t) == pytest.approx(0.8 - 0.1 * math.exp(-(t - 0.7) / 0.1))
    # Downward too, and a small step never reaches the rate limit.
    assert ch.advance(0.8, 0.0, 0.2) == pytest.approx(0.6, abs=EXACT)
    assert ch.advance(0.0, 0.05, 0.02) == pytest.approx(0.05 * (1 - math.exp(-0.2)), abs=EXACT)


def test_pure_rate_limit_ramps_then_settles_on_the_command():
    ch = ActuatorChannel(rate_max=math.radians(15.0))
    assert ch.lag_s == RATE_LIMIT_LAG_S
    target = math.radians(10.0)
    ramp_s = (target - ch.rate_max * RATE_LIMIT_LAG_S) / ch.rate_max
    assert ch.advance(0.0, target, 0.5 * ramp_s) == pytest.approx(0.5 * ramp_s * ch.rate_max)
    assert ch.advance(0.0, target, ramp_s + 1.0) == pytest.approx(target, abs=1e-12)


def test_ideal_channel_is_the_command():
    ch = ActuatorChannel()
    assert ch.ideal and ch.advance(0.3, 0.9, 0.0) == 0.9 and ch.derivative(0.3, 0.9) == 0.0
    model = ActuatorModel.from_section(Actuators())
    assert model.ideal
    flown = FlownActuators(model, (0.5, 0.0))
    flown.command(0.02, (0.7, -0.1))
    assert flown.value(0.02) == (0.7, -0.1) and flown.value(0.019) == (0.5, 0.0)


def test_scenario_units():
    model = ActuatorModel.from_section(
        Actuators(gimbal_rate_max_deg_s=15.0, throttle_rate_max_per_s=1.0, latency_s=0.02)
    )
    assert model.gimbal.rate_max == pytest.approx(math.radians(15.0))
    assert model.throttle.rate_max == 1.0 and model.latency_s == 0.02
    assert math.isinf(ActuatorModel.from_section(Actuators()).gimbal.rate_max)


@pytest.mark.parametrize(
    "channel",
    [ActuatorChannel(2.0, 0.05), ActuatorChannel(time_constant_s=0.2), ActuatorChannel(0.5)],
    ids=["rate+lag", "lag", "rate"],
)
def test_exact_form_equals_the_integrated_state_equation(channel: ActuatorChannel):
    sol = solve_ivp(
        lambda t, y: [channel.derivative(y[0], 1.0 if t < 0.6 else -0.3)],
        (0.0, 1.5), [0.0], method="DOP853", rtol=1e-11, atol=1e-13, dense_output=True,
        max_step=0.01,
    )  # fmt: skip
    for t in np.linspace(0.0, 1.5, 31):
        if t < 0.6:
            exact = channel.advance(0.0, 1.0, t)
        else:
            exact = channel.advance(channel.advance(0.0, 1.0, 0.6), -0.3, t - 0.6)
        assert float(sol.sol(t)[0]) == pytest.approx(exact, abs=INTEGRATED)


def test_delay_line_shifts_exactly():
    line = DelayLine(0.02, (0.0,))
    period = 0.02
    for k in range(10):
        line.push(k * period, (float(k),))
    for k in range(1, 10):
        # Issued at (k-1) period, in effect from k period (despite k*0.02 rounding) to (k+1).
        assert line.value(k * period) == (float(k - 1),)
        assert line.value(k * period + 0.5 * period) == (float(k - 1),)
    assert line.value(0.019) == (0.0,) and line.value(-1.0) == (0.0,)
    assert line.next_change_s(0.05) == pytest.approx(0.06)
    with pytest.raises(ValueError):
        line.push(0.0, (1.0,))


def test_flown_actuators_delay_and_lag_together_match_integration():
    model = ActuatorModel(ActuatorChannel(1.0, 0.1), ActuatorChannel(0.26, 0.05), latency_s=0.03)
    rng = np.random.default_rng(0)
    period = 0.02
    commands = [(0.5 + 0.4 * rng.uniform(-1, 1), 0.2 * rng.uniform(-1, 1)) for _ in range(40)]
    flown = FlownActuators(model, (0.5, 0.0))
    line = DelayLine(model.latency_s, (0.5, 0.0))
    for k, c in enumerate(commands):
        flown.command(k * period, c)
        line.push(k * period, c)

    def rhs(t: float, y: np.ndarray) -> list[float]:
        return list(model.derivative(y, line.value(t)))

    sol = solve_ivp(
        rhs, (0.0, 0.9), [0.5, 0.0], method="DOP853", rtol=1e-11, atol=1e-13,
        dense_output=True, max_step=0.002,
    )  # fmt: skip
    for t in np.linspace(0.0, 0.9, 47):
        np.testing.assert_allclose(sol.sol(t), flown.value(t), atol=INTEGRATED)
    # The flown values stay within the commands' range (the bounds carry over).
    values = np.array([flown.value(t) for t in np.linspace(0, 0.9, 400)])
    lo, hi = np.min(commands, axis=0), np.max(commands, axis=0)
    assert np.all(values >= np.minimum(lo, (0.5, 0.0)) - EXACT)
    assert np.all(values <= np.maximum(hi, (0.5, 0.0)) + EXACT)
    # Before the first delayed command takes effect, the actuators rest at their start.
    assert flown.value(0.029) == (0.5, 0.0) and flown.commanded(0.031) == commands[0]
