"""The fast path (traced physics in the MuJoCo force callback) carries wind, saturation and extra
states, and equals the float path: bit for bit for the wrench, to RK4-vs-DOP853 agreement for whole
flights (MuJoCo vs solve_ivp, both sides named)."""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import pytest
from flight_tolerances import AGREEMENT_MASS_KG, AGREEMENT_PITCH_DEG, AGREEMENT_POSITION_M, ISP_S

from starship_mj.codegen import compile_function, trace
from starship_mj.geometry import VehicleGeometry
from starship_mj.physics import (
    FLOAT_OPS,
    MASS,
    MASS_LAYOUT,
    extended_state,
    rhs,
    shifted_cm_wrench,
)
from starship_mj.sim import fly
from starship_mj.sim.callback import float_wrench, force_callback
from starship_mj.sim.model import load_model, state_to_qpos_qvel
from starship_mj.verify import propagate

# mj_forward's qacc vs physics.rhs: the same formula; MuJoCo divides by its own (initial) mass
# after the callback scaled by m0 / m: a few ulps (~1e-15 relative).
ACCELERATION_RTOL = 1e-12


def shear_and_gust(t: float, r_up: float) -> tuple[float, float]:
    """A power-law shear toward +north plus a vertical gust that varies in time (m/s)."""
    h = max(r_up, 1.0)
    return 2.0 * math.sin(0.7 * t), 8.0 * (h / 10.0) ** (1.0 / 7.0)


@pytest.fixture(scope="module")
def reference(seed_solution):
    return seed_solution.trajectory


def _random_cases(rng, n):
    for _ in range(n):
        x = tuple(float(v) for v in rng.normal(size=6) * [100, 100, 60, 60, 3, 1])
        u = (float(rng.uniform(0.15, 1.0)), float(rng.uniform(-0.21, 0.21)))
        w = (float(rng.normal() * 5), float(rng.normal() * 15))
        yield x, u, w


@pytest.mark.parametrize("offset", [0.0, 0.83])
def test_traced_wrench_with_wind_is_bit_identical_to_the_float_path(seed_params, offset):
    traced = float_wrench(seed_params, offset, wind=True)
    still = float_wrench(seed_params, offset)
    for x, u, w in _random_cases(np.random.default_rng(3), 200):
        expected = shifted_cm_wrench(x, u, seed_params, offset, FLOAT_OPS, wind_m_s=w)
        assert traced(x[2], x[3], x[4], *u, *w) == expected
        # Still air through the wind-taking function is the still-air function, bit for bit.
        assert traced(x[2], x[3], x[4], *u, 0.0, 0.0) == still(x[2], x[3], x[4], *u)


def test_traced_saturations_and_switches_equal_the_float_backend():
    def law(a, b, ops):
        clipped = ops.fmin(ops.fmax(a, -1.0), 2.0)
        switched = ops.where(a > b, ops.exp(b), ops.log(1.0 + b * b))
        return clipped, switched, a**3.0

    traced = compile_function("law", ("a", "b"), trace(law, ("a", "b"), ("c", "s", "p")), "c, s, p")
    rng = np.random.default_rng(4)
    for a, b in rng.normal(size=(200, 2)) * 3:
        assert traced(float(a), float(b)) == law(float(a), float(b), FLOAT_OPS)


def test_mj_forward_accelerations_equal_the_rhs_with_wind_and_mass(seed_params):
    p = dataclasses.replace(seed_params, isp_s=ISP_S)
    model = load_model(VehicleGeometry(), p)  # the seed vehicle
    data = mujoco.MjData(model)
    rng = np.random.default_rng(8)
    u = [0.0, 0.0]
    with force_callback(model, data, p, lambda t, x: (u[0], u[1]), wind=shear_and_gust) as sim:
        assert sim.extra is not None and sim.extra.names == MASS_LAYOUT.names[6:]
        for x6, u_case, _ in _random_cases(rng, 25):
            x6 = (abs(x6[0]) + 20.0, *x6[1:])
            mass = p.mass_kg * float(rng.uniform(0.7, 1.0))
            u[:] = u_case
            sim.extra.z[0] = mass
            data.qpos[:], data.qvel[:] = state_to_qpos_qvel(x6)
            data.time = float(rng.uniform(0.0, 10.0))
            sim.forward()
            x = (*x6, mass)
            xdot = rhs(x, u_case, p, wind_m_s=shear_and_gust(data.time, x6[0]), t=data.time)
            np.testing.assert_allclose(
                data.qacc, [xdot[3], xdot[2], xdot[5]], rtol=ACCELERATION_RTOL, atol=1e-12
            )


@pytest.mark.parametrize(
    ("isp_s", "wind"), [(0.0, shear_and_gust), (ISP_S, None), (ISP_S, shear_and_gust)]
)
def test_open_loop_flight_matches_solve_ivp_with_wind_and_mass(
    reference, seed_scenario, seed_params, isp_s, wind
):
    """MuJoCo (RK4, traced callback, extra states beside it) vs solve_ivp (DOP853, physics.rhs
    on floats), the same controls and the same wind function, up to the first contact."""
    flown = dataclasses.replace(seed_params, isp_s=isp_s)
    flight = fly(reference, seed_scenario, "open-loop", flown_params=flown, wind=wind)
    t_end = reference.t_final_s  # where the plan (and the solve_ivp control) ends
    if flight.touchdown_time_s is not None:
        t_end = min(t_end, flight.touchdown_time_s)
    sel = flight.time_s <= t_end + 1e-12
    t = flight.time_s[sel]
    x0 = extended_state(reference.state[0], flown)
    ivp = propagate(reference, flown, x0=x0, t_end=float(t[-1]), wind=wind)(t)
    mj = flight.states[sel]
    position = np.hypot(mj[:, 0] - ivp[:, 0], mj[:, 1] - ivp[:, 1])
    assert t[-1] > 0.6 * reference.t_final_s
    assert np.max(position) <= AGREEMENT_POSITION_M
    assert np.degrees(np.max(np.abs(mj[:, 4] - ivp[:, 4]))) <= AGREEMENT_PITCH_DEG
    if isp_s:
        assert flight.mass_kg is not None
        mass = flight.mass_kg[sel]
        assert np.max(np.abs(mass - ivp[:, MASS])) <= AGREEMENT_MASS_KG
        assert mass[-1] < flown.mass_kg  # propellant was burned
    else:  # constant mass, recorded all the same
        assert flight.mass_kg is not None
        assert np.all(flight.mass_kg == flown.mass_kg)


def test_wind_changes_the_flight(reference, seed_scenario):
    calm = fly(reference, seed_scenario, "open-loop")
    windy = fly(reference, seed_scenario, "open-loop", wind=shear_and_gust)
    assert windy.touchdown_state is not None and calm.touchdown_state is not None
    # +north air pushes a belly-first vehicle north: the miss grows that way.
    assert windy.touchdown_state.north_m > calm.touchdown_state.north_m + 1.0


def test_trace_keeps_only_what_the_outputs_need():
    def fn(a, b, ops):
        _unused = ops.exp(a) * b  # noqa: F841 -- traced, then dropped
        return (ops.sqrt(a) + b,)

    lines = trace(fn, ("a", "b"), ("out",))
    assert not any("exp" in line for line in lines)
    assert compile_function("f", ("a", "b"), lines, "out")(4.0, 1.0) == 3.0
