"""The controller interface and the laws behind it: open loop, tracking, PD and the re-planning MPC.

The PD law is checked against the ONE physics' Jacobian at hover (an independent reference for
its sign and scale), the MPC against its own contract (re-plan rate, latency, failures keep the
plan, budget latency is deterministic).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from starship_mj import guidance
from starship_mj.guidance import mpc as mpc_module
from starship_mj.scenario import PD
from starship_mj.sim import fly
from starship_mj.sim.controller import SIM_MODES, OpenLoopController
from starship_mj.sim.pd import PDController, design_pd
from starship_mj.sim.replay import tracking_gains
from starship_mj.sim.tracking import hover_linearisation

# Round-off of a handful of float products and sums (the PD law vs the Jacobian prediction).
ROUND_OFF = 1e-9
# The fast re-plan passes the pitch in radians; solve() reads it back from degrees (round-off).
REPLAN_MATCH_REL = 1e-7
# Two IPOPT runs to [mpc] tolerance 1e-6 (a KKT error, scaled) from different starting points:
# their plans differ by up to 9e-5 of each state's range (measured; 3e-5 from the shifted start).
REPLAN_TOLERANCE_REL = 2e-4


def test_mode_registry_holds_the_simulator_modes_first():
    assert guidance.MODES[: len(SIM_MODES)] == SIM_MODES
    assert "mpc" in guidance.MODES


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("pd,warp", "--modes: unknown mode 'warp'"),
        (",", "--modes: no mode given"),
        ("pd,pd", "--modes: a mode is listed twice"),
    ],
)
def test_bad_modes_lists_name_the_problem(text: str, message: str):
    with pytest.raises(ValueError, match=message):
        guidance.check_modes(text)
    assert guidance.check_modes(" open-loop, mpc ") == ("open-loop", "mpc")


@pytest.mark.parametrize("mode", ["open-loop", "tracking"])
def test_a_registry_controller_flies_as_the_built_in_mode(seed_solution, seed_scenario, mode):
    """Passing the controller (what the commands do) changes nothing, bit for bit."""
    ref = seed_solution.trajectory
    x0 = ref.state[0] + np.array([0.0, 5.0, -1.0, 0.0, 0.02, 0.0])
    built_in = fly(ref, seed_scenario, mode, initial_state=x0)
    controller = guidance.make_controller(mode, ref, seed_scenario)
    injected = fly(ref, seed_scenario, mode, initial_state=x0, controller=controller)
    for name, values in built_in.arrays().items():
        assert np.array_equal(values, injected.arrays()[name]), name
    assert injected.outcome == built_in.outcome


def test_open_loop_is_the_trivial_controller():
    c = OpenLoopController()
    assert c.update(1.0, (0.0,) * 6, 3.0) == (1.0, 0.0, 0.0)
    assert not c.saturate and c.terminal_since_s is None and c.summary() == {}


def _pd_at_hover(seed_solution, seed_scenario, pd: PD) -> tuple[PDController, np.ndarray]:
    """A PD controller whose reference is hover (upright, at rest, thrust = weight)."""
    ref = seed_solution.trajectory
    gains = tracking_gains(ref, seed_scenario, seed_params_of(seed_scenario))
    scenario = dataclasses.replace(seed_scenario, pd=pd)
    design = design_pd(scenario, gains, ref)
    p = gains.nominal
    n = len(design.reference)
    hover = dataclasses.replace(
        design,
        reference=[[100.0, 0.0, 0.0, 0.0, 0.0, 0.0]] * n,
        thrust_n=[p.mass_kg * p.gravity_m_s2] * n,
        authority=[1.0] * n,
    )
    return PDController(hover), np.array([100.0, 0.0, 0.0, 0.0, 0.0, 0.0])


def seed_params_of(scenario):
    from starship_mj.sim.replay import nominal_params

    return nominal_params(scenario)


def test_pd_attitude_loop_has_its_bandwidth_on_the_physics(seed_solution, seed_scenario):
    """At hover the physics' Jacobian d(omega')/d(gimbal) turns the PD's gimbal command into
    the closed loop phi'' = -kp phi - kd omega, kp = w^2, kd = 2 z w."""
    pd = PD(attitude_bandwidth_rad_s=1.7, attitude_damping=0.9)
    controller, x = _pd_at_hover(seed_solution, seed_scenario, pd)
    _, b = hover_linearisation(seed_params_of(seed_scenario))
    b_omega = b[3, 0]  # rad/s^2 per rad of gimbal, from CasADi
    assert b_omega < 0
    for state, expected in (
        ((0.0, 0.01, 0.0), -(1.7**2) * 0.01),  # a pitch error
        ((0.0, 0.0, 0.01), -(2 * 0.9 * 1.7) * 0.01),  # a pitch-rate error
    ):
        xs = x.copy()
        xs[3], xs[4], xs[5] = state
        _, _, gimbal = controller.update(0.0, tuple(xs), 50.0)
        assert b_omega * gimbal == pytest.approx(expected, rel=ROUND_OFF)


def test_pd_lateral_loop_tilts_toward_the_reference(seed_solution, seed_scenario):
    """A vehicle south of the reference is tilted north (positive pitch) by its outer loop,
    by kp * error / g, which the attitude loop then follows."""
    pd = PD(lateral_bandwidth_rad_s=0.3, max_pitch_command_deg=20.0)
    controller, x = _pd_at_hover(seed_solution, seed_scenario, pd)
    xs = x.copy()
    xs[1] = -10.0  # 10 m south of the reference
    _, _, gimbal = controller.update(0.0, tuple(xs), 50.0)
    offset = 0.3**2 * 10.0 / seed_scenario.environment.gravity_m_s2
    _, b = hover_linearisation(seed_params_of(seed_scenario))
    # The gimbal command makes phi'' = kp_attitude * offset (toward the commanded tilt).
    kp_att = pd.attitude_bandwidth_rad_s**2
    assert b[3, 0] * gimbal == pytest.approx(kp_att * offset, rel=ROUND_OFF)


def test_pd_lands_the_nominal_and_a_perturbed_flight(seed_solution, seed_scenario):
    ref = seed_solution.trajectory
    for dx in (np.zeros(6), np.array([0.0, 5.0, -1.0, 0.5, math.radians(1.0), 0.0])):
        controller = guidance.make_controller("pd", ref, seed_scenario)
        result = fly(
            ref,
            seed_scenario,
            "pd",
            initial_state=ref.state[0] + dx,
            record=False,
            controller=controller,
        )
        assert result.landed, result.detail
        assert controller.terminal_since_s == result.terminal_phase_start_s is not None


@pytest.fixture(scope="module")
def budget_flights(seed_solution, seed_scenario):
    """Two MPC flights with the fixed-budget latency, from the same perturbed start."""
    ref = seed_solution.trajectory
    x0 = ref.state[0] + np.array([0.0, 8.0, -2.0, 0.0, math.radians(2.0), 0.0])
    out = []
    for _ in range(2):
        c = guidance.make_controller("mpc", ref, seed_scenario, latency_default="budget")
        out.append((fly(ref, seed_scenario, "mpc", initial_state=x0, controller=c), c))
    return out


def test_mpc_replans_at_its_rate_and_lands(budget_flights, seed_scenario):
    result, controller = budget_flights[0]
    assert result.landed, result.detail
    replan = result.summary()["replan"]
    assert replan["latency"] == "budget" and replan["nodes"] == seed_scenario.mpc.nodes
    # One re-plan every 1/replan_hz from t = 1/replan_hz until the terminal law takes over.
    t_terminal = result.terminal_phase_start_s
    expected = math.floor(t_terminal * seed_scenario.mpc.replan_hz + 1e-9)
    assert abs(replan["count"] - expected) <= 1
    assert replan["failures"] == 0
    assert replan["solve_ms_p50"] <= replan["solve_ms_p99"] <= replan["solve_ms_max"]


def test_mpc_plans_take_effect_after_the_budget(budget_flights, seed_scenario):
    _, controller = budget_flights[0]
    budget_s = seed_scenario.mpc.budget_ms / 1000.0
    period = 1.0 / seed_scenario.tracking.control_rate_hz
    assert controller.adopted
    for t_adopted, t_solved in controller.adopted:
        # Adopted at the first control instant at or after t_solved + budget.
        assert t_solved + budget_s - 1e-9 <= t_adopted < t_solved + budget_s + period


def test_mpc_budget_latency_is_deterministic(budget_flights):
    (a, _), (b, _) = budget_flights
    for name, values in a.arrays().items():
        assert np.array_equal(values, b.arrays()[name]), name


def test_failed_replans_keep_the_previous_plan(seed_solution, seed_scenario, monkeypatch):
    def failing_solve(*args, **kwargs):
        raise RuntimeError("solver lost")

    ref = seed_solution.trajectory
    c = guidance.make_controller("mpc", ref, seed_scenario, latency_default="budget")
    monkeypatch.setattr(c.replanner, "solve", failing_solve)
    result = fly(ref, seed_scenario, "mpc", controller=c, record=False)
    replan = result.summary()["replan"]
    assert replan["count"] > 0 and replan["failures"] == replan["count"] == replan["raised"]
    assert c.adopted == [] and c.plan.solution is c.d.plan0
    assert result.landed, result.detail  # the on-board plan, tracked, still lands


@pytest.mark.parametrize("fault", [MemoryError, OSError])
def test_a_machine_fault_in_a_replan_is_not_a_failed_replan(
    seed_solution, seed_scenario, monkeypatch, fault
):
    def out_of_memory(*args, **kwargs):
        raise fault("the machine, not the solver")

    ref = seed_solution.trajectory
    c = guidance.make_controller("mpc", ref, seed_scenario, latency_default="budget")
    monkeypatch.setattr(c.replanner, "solve", out_of_memory)
    with pytest.raises(fault, match="the machine"):
        fly(ref, seed_scenario, "mpc", controller=c, record=False)
    assert c.failures == 0


def test_mpc_plan_history_records_each_adopted_plan(budget_flights, seed_scenario):
    """What ``render --mode mpc`` draws: each adopted plan, from the state it was solved from."""
    result, controller = budget_flights[0]
    history = controller.plan_history
    assert [(r.effect_s, r.solved_at_s) for r in history] == controller.adopted
    for record in history:
        nodes = record.nodes()
        assert nodes["time_s"][0] == record.solved_at_s
        assert nodes["state"].shape == (seed_scenario.mpc.nodes + 1, 6)
        assert nodes["time_s"][-1] > record.effect_s


def test_mpc_replans_on_its_own_problem(budget_flights, seed_scenario):
    """The on-board problem carries the [mpc] plan constraints and cost; the seed's does not."""
    _, controller = budget_flights[0]
    problem = controller.d.scenario
    m = seed_scenario.mpc
    assert problem.constraints.ground_clearance == m.ground_clearance
    assert problem.constraints.approach_accel_m_s2 == m.approach_accel_m_s2
    assert problem.cost.pad_distance_weight_per_m2 == m.pad_distance_weight_per_m2
    settings = controller.d.plan0.solver_settings
    assert settings["ground_clearance"] and settings["approach"] and settings["pad_cost"]
    assert not seed_scenario.constraints.ground_clearance


def test_replanner_is_the_general_solve(seed_solution, seed_scenario):
    """One re-plan by the fast path equals optimize.solve warm-started on the same mesh."""
    from optimize import solve
    from optimize.replan import Replanner

    c = guidance.make_controller("mpc", seed_solution.trajectory, seed_scenario)
    d = c.d
    start = d.plan0.trajectory.state_at(np.array([1.0]))[0] + [2.0, 3.0, 1.0, -1.0, 0.01, 0.0]
    # The fast path with solve()'s own warm-start options (the MPC adds its barrier options:
    # test_the_mpcs_replan_options_reach_the_same_plan).
    plain = Replanner(mpc_module.bounded(d.scenario), d.plan0, d.params, d.scaling)
    fast = plain.solve(start, d.plan0)
    assert isinstance(c.replanner, Replanner) and fast.success
    up, north, v_up, v_north, phi, omega = (float(v) for v in start)
    initial = dataclasses.replace(
        d.scenario.initial, altitude_m=up, north_m=north, v_up_m_s=v_up,
        v_north_m_s=v_north, pitch_deg=math.degrees(phi), pitch_rate_deg_s=math.degrees(omega),
    )  # fmt: skip
    general = solve(
        dataclasses.replace(mpc_module.bounded(d.scenario), initial=initial),
        nodes=d.scenario.mpc.nodes,
        warm_start=d.plan0,
        refine=False,
        params=d.params,
        scaling=d.scaling,
        cold_fallback=False,
        homotopy=False,
        solver="ipopt",
    )  # fmt: skip  (the Replanner's own solver)
    assert fast.iterations == general.iterations
    assert fast.t_final_s == pytest.approx(general.t_final_s, rel=REPLAN_MATCH_REL)
    np.testing.assert_allclose(
        fast.trajectory.state, general.trajectory.state, rtol=REPLAN_MATCH_REL, atol=1e-9
    )


def _replan_start(plan, elapsed_s: float) -> np.ndarray:
    """The plan's state ``elapsed_s`` after its start, pushed off it (as a flight would be)."""
    return plan.trajectory.state_at(np.array([elapsed_s]))[0] + [2.0, 3.0, 1.0, -1.0, 0.01, 0.0]


def test_the_mpcs_replan_options_reach_the_same_plan(seed_solution, seed_scenario):
    """The MPC's barrier options and its shifted warm start change the path to the optimum, not
    the optimum: the same plan as solve()'s options from the unshifted plan, to the re-plans'
    tolerance."""
    from optimize.replan import Replanner

    c = guidance.make_controller("mpc", seed_solution.trajectory, seed_scenario)
    d = c.d
    start = _replan_start(d.plan0, 1.0)
    plain = Replanner(mpc_module.bounded(d.scenario), d.plan0, d.params, d.scaling)
    reference = plain.solve(start, d.plan0)
    for elapsed_s in (0.0, 1.0):
        own = c.replanner.solve(start, d.plan0, elapsed_s=elapsed_s)
        assert own.success and reference.success
        assert own.t_final_s == pytest.approx(reference.t_final_s, rel=REPLAN_TOLERANCE_REL)
        scale = np.abs(reference.trajectory.state).max(axis=0)
        np.testing.assert_allclose(
            own.trajectory.state / scale, reference.trajectory.state / scale,
            atol=REPLAN_TOLERANCE_REL,
        )  # fmt: skip


def test_a_shifted_warm_start_is_the_plan_from_where_the_flight_is(seed_solution, seed_scenario):
    """The warm start of a re-plan made ``elapsed`` after its plan's start: at 0 the plan's own
    primal vector (Lagrange interpolation through its nodes), later its first state is the
    plan's state at ``elapsed`` and its final time what is left."""
    c = guidance.make_controller("mpc", seed_solution.trajectory, seed_scenario)
    d, rp = c.d, c.replanner
    w = d.plan0.nlp_vectors["w"]
    np.testing.assert_allclose(rp.shifted_primal(d.plan0, 0.0), w, rtol=ROUND_OFF, atol=ROUND_OFF)
    elapsed_s = 2.0
    x, _, t_f = rp.nlp.layout.split(rp.shifted_primal(d.plan0, elapsed_s))
    expected = d.plan0.trajectory.state_at(np.array([elapsed_s]))[0]
    np.testing.assert_allclose(x[0] * rp._state_scale, expected, rtol=ROUND_OFF, atol=ROUND_OFF)
    t_left = d.plan0.trajectory.t_final_s - elapsed_s
    assert t_f * rp.nlp.scaling.time_s == pytest.approx(t_left, rel=ROUND_OFF)


def test_mpc_knows_the_mass_it_burnt(seed_solution, seed_scenario):
    """With a propellant-aware plan the controller's mass is m0 minus the flow of the commands it
    issued (clipped to the throttle range), integrated over its own update instants, and each
    re-plan starts from it."""
    from starship_mj.physics import G0_M_S2

    scenario = dataclasses.replace(
        seed_scenario,
        propellant=dataclasses.replace(seed_scenario.propellant, isp_s=330.0),
        plan=dataclasses.replace(seed_scenario.plan, knows_propellant=True),
    )
    ref = seed_solution.trajectory
    c = guidance.make_controller("mpc", ref, scenario, latency_default="budget")
    log, starts = [], []
    update, solve = c.update, c.replanner.solve

    def logged(t, x, height_m=None):
        out = update(t, x, height_m)
        log.append((t, out[1]))
        return out

    def spied(start, warm, mass_kg=None, elapsed_s=0.0):
        starts.append(mass_kg)
        return solve(start, warm, mass_kg, elapsed_s)

    c.update, c.replanner.solve = logged, spied
    fly(ref, scenario, "mpc", controller=c, record=False, time_limit_s=2.0)
    v, p = scenario.vehicle, c.d.params
    burnt = sum(
        p.max_thrust_n * min(max(thr, v.throttle_min), v.throttle_max) / (330.0 * G0_M_S2)
        * (t_next - t)
        for (t, thr), (t_next, _) in zip(log[:-1], log[1:], strict=True)
    )  # fmt: skip
    assert c.mass_kg == pytest.approx(p.mass_kg - burnt, rel=ROUND_OFF)
    assert starts and starts[0] < p.mass_kg and starts == sorted(starts, reverse=True)


def test_measured_latency_discards_a_late_replan(seed_solution, seed_scenario, monkeypatch):
    """A re-solve slower than budget_ms counts as a failure under the measured latency."""
    ref = seed_solution.trajectory
    tiny = dataclasses.replace(
        seed_scenario, mpc=dataclasses.replace(seed_scenario.mpc, budget_ms=1e-6)
    )
    c = guidance.make_controller("mpc", ref, tiny, latency_default="measured")
    result = fly(ref, tiny, "mpc", controller=c, record=False, time_limit_s=1.05)
    replan = result.summary()["replan"]
    assert replan["count"] >= 1
    assert replan["failures"] == replan["count"] == replan["over_budget"]
    assert replan["raised"] == 0  # late re-plans, not exceptions
    assert c.adopted == []


def test_report_compares_the_flown_modes(tmp_path):
    """The report's comparison table comes from montecarlo.json, one row per flown mode, and
    the MPC's re-planning figures from replay_mpc.json."""
    import json

    from starship_mj.report import build_report

    def mode_doc(fraction: float, lo: float, fails: dict[str, int]) -> dict:
        return {
            "landed_fraction": fraction,
            "landed_fraction_ci95": [lo, 1.0],
            "outcomes": {"landed": 9, **fails},
            "abs_v_up_m_s": {"p99": 0.81},
        }

    (tmp_path / "solution.json").write_text(json.dumps({"scenario": {"name": "t"}}))
    mc_doc = {
        "runs": 10,
        "pd": mode_doc(0.9, 0.6, {"hard_landing": 1}),
        "mpc": mode_doc(1.0, 0.7, {}),
    }
    (tmp_path / "montecarlo.json").write_text(json.dumps(mc_doc))
    replan = {"count": 71, "failures": 2, "solve_ms_p50": 9.5, "solve_ms_p99": 30.25,
              "solve_ms_max": 41.0, "latency": "measured"}  # fmt: skip
    (tmp_path / "replay_mpc.json").write_text(json.dumps({"replan": replan}))
    text = build_report(tmp_path)
    assert "## Guidance compared (Monte Carlo, 10 runs, same draws)" in text
    assert "| pd (campaign) | 0.9 | [0.6, 1] | hard_landing 1 | 0.81 |" in text
    assert "| mpc (campaign) | 1 | [0.7, 1] | none | 0.81 |" in text
    assert "| 71 | 2 | 9.5 | 30.25 | 41 | measured |" in text


# The thrust-to-mass estimate against the flown vehicle's: the regression integrates the model's
# accelerations with the trapezoidal rule at the control instants, MuJoCo with RK4 at 1 ms
# (observed 1e-5 for a 7 % heavier, 3 % weaker vehicle seen without sensor noise).
ETA_TOL = 1e-3


def test_mpc_measures_the_flown_thrust_to_mass_ratio(seed_solution, seed_scenario):
    """A vehicle 7 % heavier with a 3 % weaker engine: the estimate is 0.97 / 1.07 of the
    model's, and the re-plans start from the mass that gives the model's engine that ratio."""
    from starship_mj.sim.replay import nominal_params

    ref = seed_solution.trajectory
    p = nominal_params(seed_scenario)
    flown = dataclasses.replace(
        p,
        mass_kg=p.mass_kg * 1.07,
        pitch_inertia_kg_m2=p.pitch_inertia_kg_m2 * 1.07,
        max_thrust_n=p.max_thrust_n * 0.97,
    )
    c = guidance.make_controller("mpc", ref, seed_scenario, latency_default="budget")
    result = fly(ref, seed_scenario, "mpc", controller=c, flown_params=flown, record=False)
    assert c.estimate is not None
    assert c.estimate.eta == pytest.approx(0.97 / 1.07, abs=ETA_TOL)
    assert result.summary()["replan"]["thrust_to_mass_estimate"] == c.estimate.eta
    # Without a mass state the re-plans fly a vehicle of mass m0 / eta (one solver per step).
    solver = c._solver()
    eta_q = round(c.estimate.eta / mpc_module.ETA_STEP) * mpc_module.ETA_STEP
    assert solver.model.params.mass_kg == pytest.approx(p.mass_kg / eta_q, rel=ROUND_OFF)
    assert result.landed, result.detail


def test_an_aero_step_scales_the_replans_aerodynamic_acceleration(seed_solution, seed_scenario):
    """The re-planner of thrust-to-mass step ``eta`` and aerodynamic step ``aero`` flies the
    mass ``m0 / eta`` and force coefficients ``aero / eta`` times the model's: an aerodynamic
    acceleration ``aero`` times the model's (closed form); the moment column is the model's."""
    c = guidance.make_controller("mpc", seed_solution.trajectory, seed_scenario)
    nominal = c.d.params
    eta, aero = 1.04, 0.7
    params = mpc_module.replanner(c.d, eta, aero=aero).model.params
    assert params.mass_kg == pytest.approx(nominal.mass_kg / eta, rel=ROUND_OFF)
    for name in ("cos_coeffs", "sin_coeffs"):
        flown, model = getattr(params.aero, name), getattr(nominal.aero, name)
        per_mass = flown[:2] / params.mass_kg
        np.testing.assert_allclose(per_mass, aero * model[:2] / nominal.mass_kg, rtol=ROUND_OFF)
        np.testing.assert_array_equal(flown[2], model[2])


def test_the_aero_estimate_replans_on_the_aerodynamics_it_reads(seed_solution, seed_scenario):
    """A vehicle whose force coefficients are 30 % low: with ``[mpc] aero_estimate`` the
    re-plans fly the aerodynamic step the estimate reads (below 1), and the flight lands."""
    from starship_mj.sim.replay import nominal_params

    scenario = dataclasses.replace(
        seed_scenario, mpc=dataclasses.replace(seed_scenario.mpc, aero_estimate=True)
    )
    p = nominal_params(scenario)
    flown = dataclasses.replace(p, aero=p.aero.scaled(0.7, 0.7, 1.0))
    ref = seed_solution.trajectory
    c = guidance.make_controller("mpc", ref, scenario, latency_default="budget")
    result = fly(ref, scenario, "mpc", controller=c, flown_params=flown, record=False)
    assert c.estimate is not None and c.estimate.alpha < 1.0 - mpc_module.AERO_STEP
    step = round(c.estimate.alpha / mpc_module.AERO_STEP) * mpc_module.AERO_STEP
    assert any(aero == step for _, aero, _ in c._solvers)
    assert result.landed, result.detail


def test_without_the_estimate_the_mpc_replans_on_the_model(seed_solution, seed_scenario):
    scenario = dataclasses.replace(
        seed_scenario, mpc=dataclasses.replace(seed_scenario.mpc, thrust_estimate=False)
    )
    c = guidance.make_controller(
        "mpc", seed_solution.trajectory, scenario, latency_default="budget"
    )
    assert c.estimate is None and c._solver() is c.replanner
    assert c.effective_mass_kg == c.mass_kg


def test_replans_leave_a_throttle_margin_and_retry_at_full_throttle(
    seed_solution, seed_scenario, monkeypatch
):
    """The on-board plans stop ``[mpc] throttle_margin`` below full throttle; a re-plan that fails
    within the margin is made again at full throttle from the same state and adopted."""
    ref = seed_solution.trajectory
    c = guidance.make_controller("mpc", ref, seed_scenario, latency_default="budget")
    margin = seed_scenario.mpc.throttle_margin
    assert margin > 0
    full = c.d.full_throttle
    assert full is not None and full.vehicle.throttle_max == seed_scenario.vehicle.throttle_max
    assert c.d.scenario.vehicle.throttle_max == pytest.approx(
        seed_scenario.vehicle.throttle_max - margin, rel=ROUND_OFF
    )
    assert float(np.max(c.d.plan0.trajectory.control[:, 0])) <= c.d.scenario.vehicle.throttle_max
    solve = c.replanner.solve

    def infeasible(*args, **kwargs):
        return dataclasses.replace(solve(*args, **kwargs), success=False)

    monkeypatch.setattr(c.replanner, "solve", infeasible)
    result = fly(ref, seed_scenario, "mpc", controller=c, record=False)
    replan = result.summary()["replan"]
    assert replan["count"] > 0 and replan["failures"] == 0
    assert replan["full_throttle"] == replan["adopted"] == replan["count"]
    assert result.landed, result.detail


def test_the_mpc_replans_every_estimate_step_on_one_compiled_library(
    seed_solution, seed_scenario, monkeypatch
):
    """The default MPC plans and re-plans with riccati; a flight whose thrust-to-mass estimate
    walks through several steps (a re-planner each: another vehicle each) compiles nothing after
    its first plan: the steps share the stage functions' library (docs/optimize.md)."""
    from starship_mj import cbuild
    from starship_mj.sim.replay import nominal_params

    ref = seed_solution.trajectory
    p = nominal_params(seed_scenario)
    flown = dataclasses.replace(
        p, mass_kg=p.mass_kg * 1.05, pitch_inertia_kg_m2=p.pitch_inertia_kg_m2 * 1.05
    )
    c = guidance.make_controller("mpc", ref, seed_scenario, latency_default="budget")
    assert c.d.plan0.solver == "riccati" and c.replanner.nlp.solver_name == "riccati"

    def refuse(*args, **kwargs):
        raise AssertionError("a library was compiled")

    monkeypatch.setattr(cbuild, "_compile", refuse)
    result = fly(ref, seed_scenario, "mpc", controller=c, flown_params=flown, record=False)
    replan = result.summary()["replan"]
    assert replan["solver"] == "riccati" and replan["raised"] == 0 and replan["failures"] == 0
    assert len({key[:2] for key in c._solvers}) >= 2  # re-planners of other estimate steps
    assert result.landed, result.detail
