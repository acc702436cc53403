"""The world's wind through both engines: MuJoCo (RK4 at its stages) and solve_ivp (DOP853 at its
own times) fly the same realistic wind field, steady shear + Dryden realisation + 1-cos gust, and
agree as closely as in still air (the issue's limits: 1 mm, 1e-3 deg)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from starship_mj.layout import PHI, R_NORTH, R_UP
from starship_mj.scenario import resolve_scenario_arg
from starship_mj.sim import fly
from starship_mj.verify import propagate
from starship_mj.world.build import build_world

# MuJoCo RK4 at 1/150 s vs DOP853 at rtol 1e-11 with the same controls and wind: the issue's
# limits. Measured: 4e-8 m in still air, 2.7e-4 m and 4e-5 deg in this wind (the spline's
# third derivative jumps at its 100 Hz knots, between RK4's stages).
AGREEMENT_POSITION_M = 1e-3
AGREEMENT_PITCH_DEG = 1e-3


@pytest.fixture(scope="module")
def reference(seed_solution):
    return seed_solution.trajectory


def test_open_loop_mujoco_and_solve_ivp_fly_the_same_realistic_wind(
    reference, seed_scenario, seed_params
):
    realistic = resolve_scenario_arg("realistic")
    wind = dataclasses.replace(realistic.wind, gust_m_s=5.0, gust_start_s=2.0, gust_length_s=1.5)
    world = build_world(
        dataclasses.replace(seed_scenario, wind=wind), reference.time_s, reference.state
    )
    flight = fly(reference, seed_scenario, "open-loop", world=world)
    calm = fly(reference, seed_scenario, "open-loop")
    t_end = reference.t_final_s
    if flight.touchdown_time_s is not None:
        t_end = min(t_end, flight.touchdown_time_s)
    t = flight.time_s[flight.time_s <= t_end + 1e-12]
    ivp = propagate(reference, seed_params, t_end=float(t[-1]), wind=world.wind.value)(t)
    mj = flight.states[: t.size]
    position = np.hypot(mj[:, R_UP] - ivp[:, R_UP], mj[:, R_NORTH] - ivp[:, R_NORTH])
    assert t[-1] > 0.6 * reference.t_final_s
    assert np.max(position) <= AGREEMENT_POSITION_M
    assert np.degrees(np.max(np.abs(mj[:, PHI] - ivp[:, PHI]))) <= AGREEMENT_PITCH_DEG
    # The wind has an effect: the open-loop flight drifts north of the calm one.
    calm_north = np.interp(t[-1], calm.time_s, calm.states[:, R_NORTH])
    assert mj[-1, R_NORTH] > calm_north + 1.0
