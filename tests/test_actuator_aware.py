"""The tracking design behind the actuators against closed forms and an independent integrator.

- the augmented discrete model against ``solve_ivp`` flying the world's own actuator model
  (:class:`~starship_mj.world.actuators.FlownActuators`) into a linear plant;
- a pure input delay: the optimal gain is the ideal gain applied to the predicted state
  (the classical predictor result: ``K_aug = K [A^n, A^(n-1) B, ..., B]``);
- the lag-inverse feedforward: the flown value equals the plan's control at every delayed instant;
- a plan flown from mid-flight (the MPC's re-plans): its reference rows are the design's own;
- ideal actuators: the augmented model IS the bare zero-order hold (bit for bit), so the seed's
  design and flights are unchanged;
- a flight behind the realistic actuators tracks better with the design that knows them.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import solve_ivp

from starship_mj.scenario import Actuators, resolve_scenario_arg
from starship_mj.sim.actuator_aware import (
    ActuatorMemory,
    ActuatorPlant,
    augmented_discrete,
    command_reference,
    plan_reference,
)
from starship_mj.sim.tracking import _zoh, design_tracking, planned_mass_kg
from starship_mj.world.actuators import ActuatorChannel, ActuatorModel, FlownActuators

PERIOD_S = 0.02
# solve_ivp (DOP853, rtol 1e-12) against the matrix exponentials: both exact up to their own
# round-off and step control; observed ~1e-12 on states of size ~1.
IVP_TOL = 1e-9
# The DARE of the augmented and of the bare system, solved separately: agreement to the DARE
# solver's own accuracy (observed ~1e-13 relative).
DARE_REL_TOL = 1e-8
# Closed forms evaluated in floating point (a few dozen operations).
ROUND_OFF = 1e-12


def _plant(lags: tuple[float, float], latency_s: float) -> ActuatorPlant:
    return ActuatorPlant(lags, (math.inf, math.inf), latency_s, PERIOD_S)


def _linear_system(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(size=(3, 3)), rng.normal(size=(3, 2))


@pytest.mark.parametrize("latency_s", [0.0, 0.02, 0.03, 0.05])
def test_augmented_model_predicts_a_flight_through_the_world_actuators(latency_s) -> None:
    a, b = _linear_system(1)
    lags = (0.1, 0.05)
    model = ActuatorModel(ActuatorChannel(math.inf, lags[0]), ActuatorChannel(math.inf, lags[1]),
                          latency_s)  # fmt: skip
    plant = ActuatorPlant.from_model(model, PERIOD_S)
    ad, bd = augmented_discrete(a, b, plant)
    rng = np.random.default_rng(2)
    memory = ActuatorMemory(model, plant, (0.3, -0.1))
    x = np.array([0.5, -0.2, 0.1])
    for k in range(12):
        t = k * PERIOD_S
        z = np.concatenate([x, memory.augmentation(t)])
        c = rng.normal(size=2)
        memory.issue(t, c)
        flown = memory.flown

        def f(s, xs, flown=flown):
            return a @ xs + b @ np.array(flown.value(s))

        # Break at the instants a command takes effect inside the period (the flown value has a
        # kink there).
        breaks = sorted({t, t + PERIOD_S, *(e for e in flown._start_s if t < e < t + PERIOD_S)})
        for t0, t1 in zip(breaks[:-1], breaks[1:], strict=True):
            x = solve_ivp(f, (t0, t1), x, method="DOP853", rtol=1e-12, atol=1e-14).y[:, -1]
        z_next = np.concatenate([x, memory.augmentation(t + PERIOD_S)])
        np.testing.assert_allclose(ad @ z + bd @ c, z_next, rtol=0, atol=IVP_TOL)


@pytest.mark.parametrize("delay_steps", [1, 2, 3])
def test_a_pure_delay_gets_the_ideal_gain_on_the_predicted_state(delay_steps) -> None:
    a, b = _linear_system(4)
    a -= 2.0 * np.eye(3)  # stable, so both DAREs have solutions with zero-weight states
    plant = _plant((0.0, 0.0), delay_steps * PERIOD_S)
    ad, bd = _zoh(a, b, PERIOD_S)
    q, r = np.diag([1.0, 2.0, 0.5]), np.diag([0.3, 0.7])
    k = _dlqr(ad, bd, q, r)
    za, zb = augmented_discrete(a, b, plant)
    qz = np.zeros(za.shape)
    qz[:3, :3] = q
    k_aug = _dlqr(za, zb, qz, r)
    # x_{k+n} = A^n x_k + sum_i A^(i-1) B c_{k-i}: history slot i holds c_{k-i}.
    expected = [k @ np.linalg.matrix_power(ad, delay_steps)]
    expected += [k @ np.linalg.matrix_power(ad, i - 1) @ bd for i in range(1, delay_steps + 1)]
    np.testing.assert_allclose(k_aug, np.hstack(expected), rtol=DARE_REL_TOL, atol=1e-12)


def _dlqr(ad, bd, q, r):
    p = scipy.linalg.solve_discrete_are(ad, bd, q, r)
    return np.linalg.solve(r + bd.T @ p @ bd, bd.T @ p @ ad)


@pytest.mark.parametrize("latency_s", [0.0, 0.02, 0.03])
def test_the_lag_inverse_feedforward_flies_the_control_exactly(latency_s) -> None:
    model = ActuatorModel(ActuatorChannel(math.inf, 0.1), ActuatorChannel(math.inf, 0.05),
                          latency_s)  # fmt: skip
    plant = ActuatorPlant.from_model(model, PERIOD_S)

    def control(t):
        t = np.atleast_1d(t)
        return np.column_stack([0.5 + 0.2 * np.sin(2.0 * t), 0.1 * np.cos(3.0 * t)])

    times = np.arange(60) * PERIOD_S
    commands = command_reference(control, times, plant, t_final_s=10.0)
    flown = FlownActuators(model, control(latency_s)[0])  # at rest on the first delayed value
    for t, c in zip(times, commands, strict=True):
        flown.command(float(t), c)
    got = np.array([flown.value(float(t) + latency_s) for t in times])
    np.testing.assert_allclose(got, control(times + latency_s), rtol=0, atol=ROUND_OFF)


def test_ideal_actuators_are_the_bare_zero_order_hold_bit_for_bit() -> None:
    a, b = _linear_system(7)
    ad, bd = augmented_discrete(a, b, _plant((0.0, 0.0), 0.0))
    ad0, bd0 = _zoh(a, b, PERIOD_S)
    assert np.array_equal(ad, ad0) and np.array_equal(bd, bd0)


def test_the_seed_design_knows_no_actuators_mass_or_wind(seed_solution, seed_scenario) -> None:
    gains = design_tracking(seed_solution.trajectory, seed_scenario)
    assert gains.actuator_aware is None and gains.planned_mass_kg is None and gains.wind is None
    assert gains.bias_gain is None


def test_the_planned_mass_is_the_plans_own_mass_state() -> None:
    import optimize
    from starship_mj.planning import plan_model

    realistic = resolve_scenario_arg("realistic")
    solution = optimize.solve(realistic)
    assert solution.success
    traj = solution.trajectory
    times = np.linspace(0.0, traj.t_final_s, 50)
    mass = planned_mass_kg(traj.base(), plan_model(realistic), times)
    assert mass is not None
    planned = traj.state_at(times)[:, -1]
    # The plan's collocated mass against the trapezoidal integral of its throttle: both
    # approximate the same integral (observed 7e-9 relative).
    np.testing.assert_allclose(mass, planned, rtol=1e-6)
    # The design takes the plan as saved (with its mass state), as a campaign hands it over.
    gains = design_tracking(traj, realistic)
    assert gains.reference_state.shape[1] == 6 and gains.actuator_aware is not None
    assert gains.planned_mass_kg is not None and gains.wind is not None
    # Its EKF estimates a north-acceleration bias: the TVLQR behind the actuators has its gain.
    n = gains.sample_time_s.size
    assert gains.actuator_aware.bias_gain is not None
    assert gains.actuator_aware.bias_gain.shape == (n, 2)
    assert (
        gains.actuator_aware.gain.shape[-1]
        == gains.actuator_aware.augmentation_reference.shape[1] + 6
    )


def test_tracking_behind_realistic_actuators_follows_the_plan_closer(
    seed_solution, seed_scenario
) -> None:
    from starship_mj.sim.replay import fly

    actuators = resolve_scenario_arg("realistic").actuators
    world = dataclasses.replace(seed_scenario, actuators=actuators)
    reference = seed_solution.trajectory
    aware = design_tracking(reference, world)
    bare = dataclasses.replace(aware, actuator_aware=None)
    assert aware.actuator_aware is not None and world.actuators != Actuators()
    errors = {}
    for name, gains in (("aware", aware), ("bare", bare)):
        result = fly(reference, world, "tracking", gains=gains)
        t = result.time_s
        before = t <= 0.8 * reference.t_final_s  # the tracking phase, before the terminal law
        x = result.states[before]
        errors[name] = float(
            np.sqrt(np.mean((x[:, :2] - reference.state_at(t[before])[:, :2]) ** 2))
        )
        assert result.landed, (name, result.detail)
    # Observed 1.2e-3 m against 0.26 m RMS: the bare design acts ~0.13 s late (delay, lag and
    # half a hold period); a tenth leaves room for any change of the seed plan.
    assert errors["aware"] < 0.1 * errors["bare"], errors


def test_a_plans_reference_rows_are_the_tracking_designs_own(seed_solution, seed_scenario) -> None:
    """:func:`plan_reference` (how the MPC flies a re-plan behind the actuators) on the design's
    reference gives the design's command and augmentation references, from the first instant
    whose history lies inside the plan (before it the design holds the first control)."""
    world = dataclasses.replace(
        seed_scenario, actuators=resolve_scenario_arg("realistic").actuators
    )
    reference = seed_solution.trajectory.base()
    aware = design_tracking(reference, world).actuator_aware
    assert aware is not None and aware.plant.history >= 1
    times = np.arange(aware.command_reference.shape[0]) * aware.plant.period_s
    c_ref, aug_ref = plan_reference(reference.control_at, times, aware.plant, reference.t_final_s)
    m = aware.plant.history
    np.testing.assert_allclose(c_ref, aware.command_reference, rtol=0, atol=ROUND_OFF)
    np.testing.assert_allclose(
        aug_ref[m:], aware.augmentation_reference[m:], rtol=0, atol=ROUND_OFF
    )
