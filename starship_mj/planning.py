"""What the plan knows of the world: its vehicle, its steady wind and its actuator rate limits.

The scenario's ``[plan]`` flags (SPEC section 4, ``docs/optimize.md``) choose which of the world's
deterministic, forecast parts the optimizer models: the propellant burn (``[propellant] isp_s``:
the mass becomes a 7th state), the steady wind shear of ``[wind]`` (never its turbulence or gusts)
and the ``[actuators]`` rate limits (never their lags or latency). :func:`plan_model` resolves them
once; the optimizer, its audit and ``verify`` all read the same :class:`PlanModel`, so the plan is
re-propagated in exactly the world it was solved in. The seed scenario's model is the first
stage's: constant mass, still air, no rate limit.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from starship_mj.physics import (
    CALM_WIND_M_S,
    FLOAT_OPS,
    NUMPY_OPS,
    R_UP,
    Ops,
    StateLayout,
    Vector,
    VehicleParams,
    params_from_scenario,
    rhs,
)
from starship_mj.scenario import Scenario, Wind
from starship_mj.world.wind import steady_wind_north_m_s


@dataclass(frozen=True)
class PlanModel:
    """The physics the optimizer plans with.

    Attributes
    ----------
    params : VehicleParams
        The planned vehicle; ``isp_s > 0`` when the plan burns propellant (mass state).
    wind : Wind or None
        The steady profile the plan flies in (turbulence and gust switched off), None in still air.
    gimbal_rate_max_rad_s, throttle_rate_max_per_s : float
        Rate limits on the controls (rad/s, fraction of max thrust per second); 0 = unlimited.
    dry_mass_kg : float
        Lower bound of the mass state (kg); 0 = none (only used with a mass state).
    """

    params: VehicleParams
    wind: Wind | None = None
    gimbal_rate_max_rad_s: float = 0.0
    throttle_rate_max_per_s: float = 0.0
    dry_mass_kg: float = 0.0

    @property
    def layout(self) -> StateLayout:
        """The planned state layout (the mass appended when it is a state)."""
        return self.params.layout

    @property
    def has_mass(self) -> bool:
        """Whether the mass is a state of the plan."""
        return self.params.isp_s > 0

    @property
    def rate_limited(self) -> bool:
        """Whether any control rate is limited."""
        return self.gimbal_rate_max_rad_s > 0 or self.throttle_rate_max_per_s > 0

    def wind_value(self, r_up_m: Any, ops: Ops = FLOAT_OPS) -> Any:
        """Air velocity ``(w_up, w_north)`` (m/s) at CM altitude ``r_up_m``: traceable by CasADi."""
        if self.wind is None:
            return CALM_WIND_M_S
        return 0.0, steady_wind_north_m_s(r_up_m, self.wind, ops)

    def wind_at(self, t_s: float, r_up_m: float) -> tuple[float, float]:
        """:meth:`wind_value` in the ``verify.propagate`` signature ``wind(t, r_up)`` (floats)."""
        w_up, w_north = self.wind_value(r_up_m)
        return float(w_up), float(w_north)

    def rhs(self, x: Vector, u: Vector, ops: Ops = FLOAT_OPS) -> tuple[Any, ...]:
        """The planned state derivative: :func:`starship_mj.physics.rhs` in the planned wind."""
        return rhs(x, u, self.params, ops, wind_m_s=self.wind_value(x[R_UP], ops))

    def rhs_array(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Vectorised :meth:`rhs`: x (n, n_states), u (n, 2) -> (n, n_states)."""
        x = np.asarray(x, dtype=float)
        out = self.rhs(x.T, np.asarray(u, dtype=float).T, NUMPY_OPS)
        return np.stack([np.broadcast_to(np.asarray(c, float), x.shape[:-1]) for c in out], -1)


def plan_model(scenario: Scenario, params: VehicleParams | None = None) -> PlanModel:
    """The :class:`PlanModel` of a scenario's ``[plan]`` flags.

    ``params`` (default: the scenario's, loading its aero table) is the rigid vehicle; its
    ``isp_s`` is set from ``[propellant]`` when the plan knows the propellant, else 0.
    """
    base = params if params is not None else params_from_scenario(scenario)
    plan, world = scenario.plan, scenario
    isp_s = world.propellant.isp_s if plan.knows_propellant else 0.0
    p = dataclasses.replace(base, isp_s=float(isp_s))
    wind = None
    if plan.knows_wind and world.wind.speed_m_s != 0.0:
        # The forecast part only: the same shear, no turbulence, no gust.
        wind = dataclasses.replace(world.wind, turbulence="none", gust_m_s=0.0)
    act = world.actuators
    limits = act.gimbal_rate_max_deg_s, act.throttle_rate_max_per_s
    gimbal_rate, throttle_rate = limits if plan.knows_rate_limits else (0.0, 0.0)
    if plan.rate_limit_fraction != 1.0:  # margin for the feedback (docs/world.md)
        gimbal_rate *= plan.rate_limit_fraction
        throttle_rate *= plan.rate_limit_fraction
    return PlanModel(
        params=p,
        wind=wind,
        gimbal_rate_max_rad_s=math.radians(gimbal_rate),
        throttle_rate_max_per_s=float(throttle_rate),
        dry_mass_kg=float(world.propellant.dry_mass_kg) if p.isp_s > 0 else 0.0,
    )
