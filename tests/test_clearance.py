"""The optional plan constraints of docs/optimize.md "Path constraints": the outline (feet and hull)
above the ground, its terminal-approach shape, and the pad-distance cost. All off by default."""

from __future__ import annotations

import math

import numpy as np
import pytest

import optimize
from optimize.audit import audit
from starship_mj.errors import ScenarioError
from starship_mj.geometry import VehicleGeometry, feet_half_span_m
from starship_mj.physics import hull_corner_heights, params_from_scenario
from starship_mj.scenario import default_scenario, scenario_from_dict, scenario_to_dict

# Path constraints hold to IPOPT's tol (1e-8) on constraints scaled by 1/512 m: ~5e-6 m.
PATH_TOL_M = 1e-5
# The MJCF writes in-plane coordinates in millimetres (vehicle_spec._mm): the feet's edge moves
# by up to ~0.5 mm against the closed form.
MJCF_ROUNDING_M = 1e-3
CLOSED_FORM_TOL = 1e-12
# A start the seed's constraints bring in by diving the CM to the ground (docs/envelope.md).
DIVE_START = {"altitude_m": 380.0, "v_up_m_s": -130.0}
# lambda' = -dH/dx within 1 % of dH/dx's scale away from switches (as in tests/test_optimize.py).
COSTATE_RESIDUAL_REL_TOL = 1e-2


def scenario_with(**sections: dict):
    d = scenario_to_dict(default_scenario())
    del d["final"]["altitude_m"]
    for section, values in sections.items():
        d[section].update(values)
    return scenario_from_dict(d)


def lowest_m(x: np.ndarray, scenario) -> np.ndarray:
    """Lowest outline corner (m) at each state row of ``x``."""
    p = params_from_scenario(scenario)
    return np.array([min(hull_corner_heights(row, p)) for row in x])


def test_feet_half_span_closed_form_and_mujoco() -> None:
    # The 30-degree foot: centre 5 cos 30 out, its 0.45 m half side turned by 30 degrees.
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    assert feet_half_span_m(9.0) == pytest.approx(5.0 * c + 0.45 * (c + s), abs=CLOSED_FORM_TOL)
    from starship_mj.sim.model import load_model, vehicle_outline

    seed = default_scenario()
    outline = vehicle_outline(load_model(VehicleGeometry(), params_from_scenario(seed)))
    assert outline.pivot_m == pytest.approx(feet_half_span_m(9.0), abs=MJCF_ROUNDING_M)
    assert outline.pivot_m > seed.vehicle.diameter_m / 2  # the feet stick out of the hull


@pytest.mark.parametrize("pitch_deg", [0.0, 30.0, -45.0, 90.0, -90.0, 180.0])
def test_clearance_formula_at_attitudes(pitch_deg: float) -> None:
    """Lowest corner = r_up - max over corners of (l cos phi +- b sin phi), by hand; and the same
    as MuJoCo's collision outline (feet and hull) at these attitudes."""
    seed = default_scenario()
    p = params_from_scenario(seed)
    phi, up = math.radians(pitch_deg), 70.0
    lcm, nose, half = 20.0, 30.0, 4.5
    feet = feet_half_span_m(9.0)
    by_hand = up + min(
        -lcm * math.cos(phi) - feet * abs(math.sin(phi)),
        nose * math.cos(phi) - half * abs(math.sin(phi)),
    )
    assert min(hull_corner_heights((up, 0.0, 0.0, 0.0, phi, 0.0), p)) == pytest.approx(
        by_hand, abs=CLOSED_FORM_TOL
    )
    from starship_mj.sim.model import load_model, lowest_point_m, vehicle_outline

    outline = vehicle_outline(load_model(VehicleGeometry(), p))
    mujoco_low = lowest_point_m(up, phi, outline.hull_points)
    assert by_hand == pytest.approx(mujoco_low, abs=MJCF_ROUNDING_M)


def test_defaults_leave_the_seed_problem_alone() -> None:
    seed = default_scenario()
    assert seed.cost.pad_distance_weight_per_m2 == 0.0
    assert seed.constraints.approach_accel_m_s2 == 0.0
    assert not seed.constraints.ground_clearance
    settings = optimize.solve(seed).solver_settings
    assert not settings["ground_clearance"] and not settings["approach"]
    assert not settings["pad_cost"]


@pytest.mark.parametrize(
    "sections, key",
    [
        ({"cost": {"pad_distance_weight_per_m2": -1.0}}, "cost.pad_distance_weight_per_m2"),
        ({"constraints": {"approach_accel_m_s2": -1.0}}, "constraints.approach_accel_m_s2"),
        ({"constraints": {"approach_accel_m_s2": 1.0}}, "constraints.approach_accel_m_s2"),
    ],
)
def test_bad_keys_name_themselves(sections: dict, key: str) -> None:
    with pytest.raises(ScenarioError, match=f"^{key}: "):
        scenario_with(**sections)


@pytest.fixture(scope="module")
def dive_plans() -> dict:
    out = {}
    for name, constraints in (
        ("seed", {}),
        ("clearance", {"ground_clearance": True}),
        ("approach", {"ground_clearance": True, "approach_accel_m_s2": 1.0}),
    ):
        s = scenario_with(initial=DIVE_START, constraints=constraints)
        out[name] = (s, optimize.solve(s))
    return out


def test_a_diving_start_keeps_its_clearance(dive_plans: dict) -> None:
    s, sol = dive_plans["seed"]
    landing_height = s.vehicle.cm_to_gimbal_m
    # The seed's constraints: the CM goes down to the ground (legs 20 m underground).
    assert sol.trajectory.state[:, 0].min() < landing_height - 1.0
    assert lowest_m(sol.trajectory.state, s).min() < -1.0
    s, sol = dive_plans["clearance"]
    x = sol.trajectory.state
    assert sol.success
    assert lowest_m(x, s).min() >= -PATH_TOL_M
    assert x[:, 0].min() >= landing_height - PATH_TOL_M  # never below landing height


def test_the_approach_shape_holds_at_every_node(dive_plans: dict) -> None:
    s, sol = dive_plans["approach"]
    assert sol.success
    tr = sol.trajectory
    to_go = tr.time_s[-1] - tr.time_s
    shape = 0.5 * s.constraints.approach_accel_m_s2 * to_go**2
    assert np.all(lowest_m(tr.state, s) - shape >= -PATH_TOL_M)
    # ... and it binds somewhere: without it the plan flies lower than the shape allows.
    s0, free = dive_plans["clearance"]
    to_go0 = free.trajectory.time_s[-1] - free.trajectory.time_s
    below = (
        lowest_m(free.trajectory.state, s0) - 0.5 * s.constraints.approach_accel_m_s2 * to_go0**2
    )
    assert below.min() < -1.0


def test_pad_cost_pulls_the_plan_to_the_pad_and_passes_the_audit() -> None:
    start = {"north_m": 50.0, "v_north_m_s": 10.0}
    free = optimize.solve(scenario_with(initial=start))
    s = scenario_with(initial=start, cost={"pad_distance_weight_per_m2": 1e-3})
    sol = optimize.solve(s)
    assert sol.success and sol.solver_settings["pad_cost"]

    def distance_integral(solution: optimize.Solution) -> float:
        tr = solution.trajectory
        return float(np.trapezoid((tr.state[:, 1] - s.final.north_m) ** 2, tr.time_s))

    # Optimality: J_eff(pad) + w D(pad) <= J_eff(free) + w D(free), J_eff(free) <= J_eff(pad).
    assert distance_integral(sol) < distance_integral(free)
    # The audit's Hamiltonian carries the pad term: lambda' = -dH/dx holds, where lambda_north
    # now changes (-w dn, ~0.05 per s at the start) instead of staying constant.
    rep = audit(sol)
    assert max(rep.costate_residual_relative_interior.values()) <= COSTATE_RESIDUAL_REL_TOL
