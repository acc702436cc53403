"""The landing problem's data shared by :mod:`optimize.solve` and :mod:`optimize.elastic`.

Final-time and path guesses, boundary states and scaling, the NLP's fixed parameters, and the
IPOPT settings every solve starts from. Neither solver is imported here, so the elastic
diagnosis can serve as a fallback of :func:`optimize.solve` (``docs/envelope.md``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.interpolate import CubicHermiteSpline

from optimize.transcription import Mesh, Scaling, scaling_for
from starship_mj.physics import (
    G0_M_S2,
    MASS,
    OMEGA,
    PHI,
    R_NORTH,
    R_UP,
    V_NORTH,
    V_UP,
    VehicleParams,
    extended_state,
)
from starship_mj.planning import PlanModel
from starship_mj.scenario import Scenario

# IPOPT settings common to every solve; tolerance and limits come from [solver].
BASE_IPOPT_OPTIONS: dict[str, Any] = {
    "linear_solver": "mumps",
    "sb": "yes",
    "print_timing_statistics": "no",
    "mu_strategy": "adaptive",
    # MUMPS fill-reducing ordering: QAMD. The automatic choice (7) factors the KKT matrix of the
    # plan with mass, rate limits and wind ~1.3x slower and the plain problem no faster
    # (docs/optimize.md, "Solve time of the plan").
    "mumps_pivot_order": 6,
}
# The (up, north) components of the state's position and velocity.
_POSITION = [R_UP, R_NORTH]
_VELOCITY = [V_UP, V_NORTH]


def time_guess_s(scenario: Scenario) -> float:
    """A final-time guess: constant deceleration over the distance, or a fall-and-brake time."""
    x0 = np.array(scenario.initial_state())
    xf = np.array(scenario.final_state())
    dist = float(np.hypot(*(x0[_POSITION] - xf[_POSITION])))
    speeds = float(np.hypot(*x0[_VELOCITY]) + np.hypot(*xf[_VELOCITY]))
    g = scenario.environment.gravity_m_s2
    candidates = [math.sqrt(4.0 * dist / g)]
    if speeds > 1e-6:
        candidates.append(2.0 * dist / speeds)
    return max(1.0, min(candidates))


def initial_guess(
    scenario: Scenario, p: VehicleParams, mesh: Mesh, t_final_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """States (N+1, n_states) and controls (N, 2) of a kinematically consistent guess.

    Each of position and pitch is the cubic Hermite polynomial matching both boundary values and
    rates over ``t_final_s``; velocities and pitch rate are its derivatives. The throttle supplies
    the acceleration the guess needs (clipped to the bounds); the gimbal is zero. A mass state
    burns that throttle (trapezoidal integral of the mass flow).
    """
    x0 = np.array(scenario.initial_state())
    xf = np.array(scenario.final_state())
    t = mesh.s * t_final_s
    pos, rate = [R_UP, R_NORTH, PHI], [V_UP, V_NORTH, OMEGA]  # positions/pitch and their rates
    hermite = CubicHermiteSpline(
        [0.0, t_final_s], np.stack([x0[pos], xf[pos]]), np.stack([x0[rate], xf[rate]])
    )
    x = np.empty((len(t), p.layout.size))
    x[:, pos] = hermite(t)
    x[:, rate] = hermite(t, 1)
    acc = hermite(t, 2)[:, :2]  # (up, north): the first two of pos
    v = scenario.vehicle
    need = np.hypot(acc[:, 0] + p.gravity_m_s2, acc[:, 1]) * p.mass_kg / p.max_thrust_n
    u = np.column_stack(
        [np.clip(need[:-1], v.throttle_min, v.throttle_max), np.zeros(mesh.n_nodes)]
    )
    if p.isp_s > 0:
        flow = p.max_thrust_n * np.append(u[:, 0], u[-1, 0]) / (p.isp_s * G0_M_S2)
        burnt = np.concatenate([[0.0], np.cumsum(0.5 * (flow[1:] + flow[:-1]) * np.diff(t))])
        x[:, MASS] = p.mass_kg - burnt
    return x, u


def boundary_and_scaling(
    scenario: Scenario, p: VehicleParams
) -> tuple[np.ndarray, np.ndarray, Scaling]:
    """Initial and final states in ``p.layout`` (a final mass is not imposed: the initial one
    fills its slot) and the NLP's scaling from the problem's size."""
    x0 = np.array(extended_state(scenario.initial_state(), p))
    xf = np.array(extended_state(scenario.final_state(), p))
    dist = float(np.hypot(*(x0[_POSITION] - xf[_POSITION])))
    speed = max(
        float(np.hypot(*x0[_VELOCITY])),
        float(np.hypot(*xf[_VELOCITY])),
        math.sqrt(p.gravity_m_s2 * dist),
    )
    scaling = scaling_for(
        dist, speed, math.radians(scenario.vehicle.gimbal_max_deg), p.layout, p.mass_kg
    )
    return x0, xf, scaling


def problem_parameters(scenario: Scenario, model: PlanModel) -> list[float]:
    """Values of :data:`optimize.transcription.PARAM_NAMES` for a scenario and its plan."""
    return [
        scenario.cost.throttle_weight,
        scenario.cost.gimbal_weight,
        scenario.final.north_m,
        math.tan(math.radians(scenario.constraints.glide_slope_deg)),
        model.throttle_rate_max_per_s,
        model.gimbal_rate_max_rad_s,
        scenario.constraints.approach_accel_m_s2,
        scenario.cost.pad_distance_weight_per_m2,
    ]
