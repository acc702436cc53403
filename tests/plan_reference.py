"""An independent reference transcription for tests and bench/plan_reference.py.

Trapezoidal collocation written in plain CasADi ``Opti``: states and controls at ``n + 1``
uniformly spaced nodes in normalised time, controls piecewise linear between them (so a rate
limit ``|u_{k+1} - u_k| <= r dt`` holds exactly on the whole interval), the cost by the
trapezoidal rule. It shares only the physics (:class:`starship_mj.planning.PlanModel`) with the
project's LGR transcription, not its mesh, scaling, derivatives or bounds code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from starship_mj.physics import MASS, casadi_ops, extended_state
from starship_mj.planning import PlanModel
from starship_mj.scenario import Scenario


@dataclass(frozen=True)
class Reference:
    t_final_s: float
    cost: float
    propellant_kg: float
    status: str


def solve_reference(
    scenario: Scenario, model: PlanModel, n: int, guess: tuple[np.ndarray, np.ndarray, float]
) -> Reference:
    """Trapezoidal solve with ``n`` intervals from ``guess = (time_s, state, control)`` samples."""
    opti = ca.Opti()
    n_st = model.layout.size
    x_scale = np.array([1000.0, 1000.0, 100.0, 100.0, 1.0, 1.0, 1e5][:n_st])
    xs = opti.variable(n_st, n + 1)
    us = opti.variable(2, n + 1)
    tf = opti.variable()
    x = xs * ca.repmat(ca.DM(x_scale), 1, n + 1)
    u = us
    dt = tf / n
    ops = casadi_ops()

    def f(k: int) -> ca.MX:
        return ca.vertcat(*model.rhs([x[i, k] for i in range(n_st)], [u[0, k], u[1, k]], ops))

    fk = [f(k) for k in range(n + 1)]
    for k in range(n):
        opti.subject_to((x[:, k + 1] - x[:, k] - 0.5 * dt * (fk[k] + fk[k + 1])) / x_scale == 0)
    v, c = scenario.vehicle, scenario.cost
    x0 = np.array(extended_state(scenario.initial_state(), model.params))
    xf = np.array(scenario.final_state())
    opti.subject_to(x[:, 0] == x0)
    opti.subject_to(x[:6, n] == xf)
    opti.subject_to(x[0, :] >= 0)
    g = math.radians(v.gimbal_max_deg)
    opti.subject_to(opti.bounded(v.throttle_min, u[0, :], v.throttle_max))
    opti.subject_to(opti.bounded(-g, u[1, :], g))
    for k, r in enumerate((model.throttle_rate_max_per_s, model.gimbal_rate_max_rad_s)):
        if r > 0:
            du = u[k, 1:] - u[k, :-1]
            opti.subject_to(opti.bounded(-r * dt, du, r * dt))
    if model.has_mass and model.dry_mass_kg > 0:
        opti.subject_to(x[MASS, n] >= model.dry_mass_kg)
    opti.subject_to(opti.bounded(0.1, tf, 1000.0))
    run = c.throttle_weight * u[0, :] ** 2 + c.gimbal_weight * u[1, :] ** 2
    cost = 0.5 * dt * (ca.sum2(run) - 0.5 * (run[0] + run[n]))
    opti.minimize(cost)
    t_g, x_g, u_g, tf_g = guess[0], guess[1], guess[2], guess[0][-1]
    s = np.linspace(0.0, 1.0, n + 1) * tf_g
    opti.set_initial(
        xs, np.array([np.interp(s, t_g, x_g[:, i]) for i in range(n_st)]) / x_scale[:, None]
    )
    opti.set_initial(us, np.array([np.interp(s, t_g[:-1], u_g[:, k]) for k in range(2)]))
    opti.set_initial(tf, tf_g)
    opti.solver(
        "ipopt",
        {"expand": True, "print_time": False},
        {"print_level": 0, "sb": "yes", "tol": 1e-9, "max_iter": 3000},
    )
    sol = opti.solve()
    xv = np.asarray(sol.value(x))
    prop = float(xv[MASS, 0] - xv[MASS, -1]) if model.has_mass else 0.0
    return Reference(float(sol.value(tf)), float(sol.value(cost)), prop, "optimal")
