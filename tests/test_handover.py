"""The MPC's hand-over to the terminal law: the re-plans' hand-over cost and the deferred switch.

The cost term is checked against its closed form (NumPy and the CasADi graph's own expression),
its effect on a re-plan against the same re-plan without it, and the deferred switch against
its rule (``docs/guidance.md``, "Hand-over").
"""

from __future__ import annotations

import dataclasses
import math

import casadi as ca
import numpy as np
import pytest

from optimize.replan import Replanner
from optimize.transcription import Handover, handover_cost
from starship_mj import guidance
from starship_mj.guidance import mpc as mpc_module

# Products and sums of a handful of floats (the closed form against the term's own arithmetic).
ROUND_OFF = 1e-12
# Time-to-go (s) over which a plan's end is compared with and without the lateral term: the
# hand-over at 12 m comes 1-2 s before a landed plan's end (docs/guidance.md, "Hand-over").
END_WINDOW_S = 2.0
# How much longer the plan with the lateral term may be (measured: 11 %; a term weighted by
# time-to-go made it 51 % longer: the free final time moved the lateral motion off the end).
T_FINAL_GROWTH = 0.2

TERM = Handover(
    lateral_weight_s2_per_m2=0.3,
    sink_weight_s2_per_m2=0.7,
    height_m=8.0,
    descent_gain_1_s=1.5,
    sink_margin_m_s=2.0,
    landing_up_m=20.0,
)


def test_the_handover_cost_is_its_closed_form():
    # v_up -20 m/s at h = 10 m: 20 - 1.5 * 10 - 2 = 3 m/s beyond the profile's margin;
    # v_up -5 m/s at h = 4 m is slower than the profile (5 - 6 - 2 < 0): no sink part.
    v_up = np.array([-20.0, -5.0])
    v_north = np.array([4.0, -5.0])
    r_up = np.array([30.0, 24.0])
    expected = np.exp(-np.array([10.0, 4.0]) / 8.0) * np.array([0.3 * 16 + 0.7 * 9, 0.3 * 25])
    got = handover_cost(v_up, v_north, r_up, TERM)
    np.testing.assert_allclose(got, expected, rtol=ROUND_OFF)
    # The NLP builds it from CasADi symbols: the same numbers.
    sym = [ca.MX.sym(name, 1, 2) for name in ("v_up", "v_north", "r_up")]
    f = ca.Function("handover", sym, [handover_cost(*sym, TERM)])
    np.testing.assert_allclose(np.asarray(f(v_up, v_north, r_up)).ravel(), expected, rtol=ROUND_OFF)


def _scenario_with(seed_scenario, **mpc):
    return dataclasses.replace(seed_scenario, mpc=dataclasses.replace(seed_scenario.mpc, **mpc))


def _end_lateral_speed(plan) -> float:
    """Mean square v_north (m^2/s^2) over the plan's last END_WINDOW_S."""
    tr = plan.trajectory
    t = np.linspace(tr.t_final_s - END_WINDOW_S, tr.t_final_s, 41)
    return float(np.mean(tr.state_at(t)[:, 3] ** 2))


def test_the_lateral_handover_cost_settles_the_plans_end(seed_solution, seed_scenario):
    """From a start 40 m off the plan's north, the plan with the lateral term moves less
    sideways over its last seconds than the same re-plan without it, lands at the same final
    state, and is not lengthened to move its lateral motion away from the end."""
    scenario = _scenario_with(seed_scenario, handover_lateral_weight_s2_per_m2=0.05)
    c = guidance.make_controller("mpc", seed_solution.trajectory, scenario)
    d = c.d
    term = mpc_module.handover_term(d)
    assert term is not None and term.sink_weight_s2_per_m2 == 0.0
    start = d.plan0.trajectory.state_at(np.array([3.0]))[0] + [0.0, 40.0, 0.0, 0.0, 0.0, 0.0]
    plans = [
        Replanner(d.scenario, d.plan0, d.params, d.scaling, handover=h).solve(start, d.plan0)
        for h in (None, term)
    ]
    assert all(p.success for p in plans)
    without, with_term = (_end_lateral_speed(p) for p in plans)
    assert with_term < 0.5 * without
    np.testing.assert_allclose(plans[1].trajectory.state[-1], plans[0].trajectory.state[-1])
    assert plans[1].t_final_s < (1.0 + T_FINAL_GROWTH) * plans[0].t_final_s


def test_a_handover_cost_flies_its_own_first_plan(seed_solution, seed_scenario):
    """With a hand-over cost the flight starts on plan0 re-solved with it (the re-plans' first
    warm start), without one on plan0 itself."""
    plain = guidance.make_controller("mpc", seed_solution.trajectory, seed_scenario)
    assert plain.d.first is None and plain.plan.solution is plain.d.plan0
    scenario = _scenario_with(seed_scenario, handover_sink_weight_s2_per_m2=0.05)
    c = guidance.make_controller("mpc", seed_solution.trajectory, scenario)
    assert c.d.first is not None and c.d.first.success and c.plan.solution is c.d.first
    np.testing.assert_allclose(c.d.first.trajectory.state[0], c.d.plan0.trajectory.state[0])


@pytest.mark.parametrize(
    ("to_go_s", "height_m", "v_north_m_s", "deferred"),
    [
        (3.0, 11.0, 8.0, True),
        (3.0, 11.0, -8.0, True),
        (3.0, 11.0, 2.0, False),
        (3.0, 2.5, 8.0, False),
        (1.5, 11.0, 8.0, False),
        (3.0, 20.0, 8.0, True),
    ],
)
def test_the_switch_waits_for_the_plans_end(
    seed_solution, seed_scenario, to_go_s, height_m, v_north_m_s, deferred
):
    """``[mpc] handover_time_to_go_s = 2``: at the switch height the terminal law takes over only
    with at most 2 s of plan left, at most 3 m/s of lateral speed, or below ``handover_floor_m``
    (3 m); with 0 s, at once."""
    scenario = _scenario_with(
        seed_scenario,
        handover_time_to_go_s=2.0,
        handover_lateral_speed_m_s=3.0,
        handover_floor_m=3.0,
    )
    c = guidance.make_controller("mpc", seed_solution.trajectory, scenario)
    t = c.plan.end_s - to_go_s
    seen = c._switch_height(t, height_m, v_north_m_s)
    assert seen == (math.inf if deferred else height_m)
    at_once = _scenario_with(seed_scenario, handover_time_to_go_s=0.0)
    plain = guidance.make_controller("mpc", seed_solution.trajectory, at_once)
    assert plain._switch_height(t, height_m, v_north_m_s) == height_m


def test_the_riccati_replanner_refuses_a_handover_cost(seed_solution, seed_scenario):
    """Its stage-ordered NLP has no such term: never a re-plan that silently drops it."""
    d = guidance.make_controller("mpc", seed_solution.trajectory, seed_scenario).d
    with pytest.raises(ValueError, match="hand-over"):
        Replanner(d.scenario, d.plan0, d.params, d.scaling, handover=TERM, solver="riccati")


def test_a_handover_cost_keeps_the_mpcs_plans_on_ipopt(seed_solution, seed_scenario):
    """riccati's stage NLP has no hand-over term: with one, plan0 and every re-plan are IPOPT's
    (without one, the default solver's: tests/test_guidance.py)."""
    scenario = _scenario_with(seed_scenario, handover_lateral_weight_s2_per_m2=0.05)
    c = guidance.make_controller("mpc", seed_solution.trajectory, scenario)
    assert mpc_module.plan_solver(c.d.scenario) == "ipopt" and c.d.plan0.solver == "ipopt"
    assert mpc_module.replan_solver(c.d) == "ipopt"
    assert c.replanner.nlp.solver_name == "ipopt" and c.summary()["replan"]["solver"] == "ipopt"
