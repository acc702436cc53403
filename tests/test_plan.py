"""The plan knows the world: mass state, control-rate limits, steady wind, elastic diagnosis.

Each extension is checked against an independent transcription (``tests/plan_reference.py``:
trapezoidal collocation in plain CasADi Opti, piecewise-linear controls) and against closed
forms where there are some (the Bernstein rate bound, the sign of the wind's effect).
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from plan_reference import solve_reference

import optimize
from optimize.audit import audit
from optimize.elastic import agree, diagnose
from optimize.solution import control_rates
from optimize.solve import RATE_LIMITED_REFINE_PASSES
from optimize.transcription import bernstein_derivative_matrix
from starship_mj.cli import main
from starship_mj.defaults import DEFAULT_SOLVER
from starship_mj.physics import BASE_LAYOUT, MASS, MASS_LAYOUT, params_key
from starship_mj.planning import plan_model
from starship_mj.scenario import Actuators, Plan, Propellant, Scenario, Wind
from starship_mj.trajectory import lgr_points
from starship_mj.verify import verify_solution

# Issue targets: t_f and cost within 0.3 % of the reference (0.5 % with a binding rate limit),
# propellant within 0.5 %.
TF_COST_REL_TOL = 3e-3
RATE_TF_COST_REL_TOL = 5e-3
PROPELLANT_REL_TOL = 5e-3
# Trapezoidal intervals of the reference (its error is ~1e-4 relative here, bench/plan_reference.py).
REFERENCE_INTERVALS = 200
# Issue targets on the mass-varying plan at 100 nodes.
HAMILTONIAN_TARGET = 1e-4
VERIFY_POSITION_TARGET_M = 1e-3
# Transversality of the free final mass: lambda_m(t_f) = 0; the last collocation point sits
# one LGR spacing before t_f, where the measured value is 0.2 % of the start's.
MASS_COSTATE_END_FRACTION = 0.05
# The rate limit binds when the plan reaches it to within the IPOPT tolerance's effect (~1e-6).
BINDING_REL_TOL = 1e-3
# A continuity constraint holds to IPOPT's constraint tolerance (1e-8 scaled): ~1e-14 measured.
JUMP_TOL = 1e-9
# Float round-off of the 6x6 Bernstein/Lagrange solves.
ROUNDOFF_TOL = 1e-9
# Still air vs the 8 m/s wind: hundreds of metres apart; the factor only says "not the same".
WIND_EFFECT_FACTOR = 100
# The elastic solve of a feasible start: no mesh refinement and slacks at ~1e-8: 5e-6 measured.
ELASTIC_COST_REL_TOL = 1e-4
# A slack equals the violation it measures up to IPOPT's tolerance.
SLACK_REL_TOL = 1e-6
# MuJoCo integrates the same mass flow under the same throttle (RK4, 1 ms): ~1e-11 measured.
FLOWN_PROPELLANT_REL_TOL = 1e-6
# The measured rate of the control polynomials is sampled (optimize.solution): relative error.
RATE_SAMPLING_REL_TOL = 1e-5
# Realistic-preset values (docs/world.md).
ISP_S = 330.0
GIMBAL_RATE_DEG_S = 15.0
THROTTLE_RATE_PER_S = 1.0
WIND_M_S = 8.0

SEED = Scenario()
MASS_CASE = dataclasses.replace(SEED, propellant=Propellant(isp_s=ISP_S))
RATE_CASE = dataclasses.replace(
    SEED,
    actuators=Actuators(
        gimbal_rate_max_deg_s=GIMBAL_RATE_DEG_S, throttle_rate_max_per_s=THROTTLE_RATE_PER_S
    ),
)
WIND_CASE = dataclasses.replace(SEED, wind=Wind(speed_m_s=WIND_M_S))
ALL_CASE = dataclasses.replace(MASS_CASE, actuators=RATE_CASE.actuators, wind=WIND_CASE.wind)


def _solve_matching_reference(name: str, scenario: Scenario, rel: float) -> optimize.Solution:
    """LGR solve of ``scenario``, its t_f and cost checked against the trapezoidal reference
    (and its propellant when it burns any)."""
    sol = optimize.solve(scenario)
    tr = sol.trajectory
    ref = solve_reference(
        scenario, sol.plan, REFERENCE_INTERVALS, (tr.time_s, tr.state, tr.control)
    )
    print(f"{name}: t_f {sol.t_final_s:.6f} vs {ref.t_final_s:.6f}, cost {sol.cost:.7f} vs "
          f"{ref.cost:.7f}, propellant {sol.propellant_used_kg:.2f} vs {ref.propellant_kg:.2f}")  # fmt: skip
    assert sol.t_final_s == pytest.approx(ref.t_final_s, rel=rel)
    assert sol.cost == pytest.approx(ref.cost, rel=rel)
    if sol.plan.has_mass:
        assert sol.propellant_used_kg == pytest.approx(ref.propellant_kg, rel=PROPELLANT_REL_TOL)
    return sol


def test_seed_plan_is_the_first_stage() -> None:
    model = plan_model(SEED)
    assert model.layout == BASE_LAYOUT
    assert model.wind is None and not model.rate_limited and not model.has_mass


def test_plan_flags_switch_each_extension_off() -> None:
    blind = dataclasses.replace(
        ALL_CASE, plan=Plan(knows_wind=False, knows_propellant=False, knows_rate_limits=False)
    )
    a, b = plan_model(blind), plan_model(SEED)
    assert params_key(a.params) == params_key(b.params)
    assert dataclasses.replace(a, params=b.params) == b
    full = plan_model(ALL_CASE)
    assert full.layout == MASS_LAYOUT and full.wind is not None and full.rate_limited
    assert full.wind.turbulence == "none" and full.wind.gust_m_s == 0.0


def test_bernstein_coefficients_bound_the_rate_between_nodes() -> None:
    """Closed form: the Bernstein coefficients of p' enclose p' on [-1, 1] and match its ends."""
    rng = np.random.default_rng(3)
    for d in (2, 3, 4, 6):
        tau = lgr_points(d)
        mat = bernstein_derivative_matrix(d)
        for _ in range(20):
            coeffs = rng.normal(size=d)  # a random degree d-1 polynomial
            poly = np.polynomial.Polynomial(coeffs)
            bern = mat @ poly(tau)
            probe = np.linspace(-1.0, 1.0, 401)
            slope = poly.deriv()(probe)
            top, bottom = bern.max() + ROUNDOFF_TOL, bern.min() - ROUNDOFF_TOL
            assert np.all(slope <= top) and np.all(slope >= bottom)
            assert bern[0] == pytest.approx(slope[0], abs=ROUNDOFF_TOL)
            assert bern[-1] == pytest.approx(slope[-1], abs=ROUNDOFF_TOL)


def test_mass_plan_matches_reference_and_audits() -> None:
    sol = _solve_matching_reference("mass", MASS_CASE, TF_COST_REL_TOL)
    assert sol.summary()["propellant_used_kg"] == sol.propellant_used_kg > 0
    assert audit(sol).hamiltonian_max_abs <= HAMILTONIAN_TARGET
    # Free final mass: its costate ends at zero (transversality), relative to its start.
    lam_m = sol.costate[:, MASS]
    assert abs(lam_m[-1]) < MASS_COSTATE_END_FRACTION * abs(lam_m[0])
    doc, _ = verify_solution(sol.trajectory, sol.params, ("consistent",))
    assert doc["max_position_error_m"] <= VERIFY_POSITION_TARGET_M
    assert "mass" in doc["final_state_error"]


def test_all_extensions_verify_in_the_planned_wind() -> None:
    sol = optimize.solve(ALL_CASE)
    plan = sol.plan
    doc, _ = verify_solution(sol.trajectory, plan.params, ("consistent",), plan.wind_at)
    assert doc["max_position_error_m"] <= VERIFY_POSITION_TARGET_M
    still, _ = verify_solution(sol.trajectory, plan.params, ("consistent",))
    # The wind matters: re-propagated in still air, the plan misses by far more than the target.
    assert still["max_position_error_m"] > WIND_EFFECT_FACTOR * VERIFY_POSITION_TARGET_M


def test_rate_limited_plan_matches_reference() -> None:
    sol = _solve_matching_reference("rate", RATE_CASE, RATE_TF_COST_REL_TOL)
    rate, jump = control_rates(sol.trajectory)
    limit = math.radians(GIMBAL_RATE_DEG_S)
    assert rate[1] <= limit * (1 + RATE_SAMPLING_REL_TOL)
    assert rate[1] >= limit * (1 - BINDING_REL_TOL)  # binding (the seed's plan reaches ~27 deg/s)
    assert rate[0] <= THROTTLE_RATE_PER_S * (1 + RATE_SAMPLING_REL_TOL)
    assert np.all(jump < JUMP_TOL)  # continuous controls: no infinite rate at segment boundaries
    assert sol.summary()["max_gimbal_rate_deg_s"] == pytest.approx(math.degrees(rate[1]))
    # The loose first solve and one refinement pass (a second one chased the switch detector's
    # bias and moved t_f away from the reference: docs/optimize.md, "Solve time of the plan").
    assert sol.attempts == 1 + RATE_LIMITED_REFINE_PASSES


def test_seed_reports_its_unlimited_gimbal_rate() -> None:
    summary = optimize.solve(SEED).summary()
    assert summary["solver"] == DEFAULT_SOLVER and summary["propellant_used_kg"] == 0.0
    assert summary["max_gimbal_rate_deg_s"] > GIMBAL_RATE_DEG_S  # the limit above binds


def test_steady_wind_matches_reference_and_sign() -> None:
    """SPEC sign check: a +north steady wind lowers the seed's cost, a -north one raises it."""
    seed = optimize.solve(SEED)
    tail = _solve_matching_reference("wind", WIND_CASE, TF_COST_REL_TOL)
    head = optimize.solve(dataclasses.replace(SEED, wind=Wind(speed_m_s=-WIND_M_S)))
    assert tail.cost < seed.cost < head.cost
    blind = dataclasses.replace(WIND_CASE, plan=Plan(knows_wind=False))
    assert optimize.solve(blind).cost == seed.cost  # the same problem, bit for bit


def _infeasible() -> Scenario:
    return dataclasses.replace(SEED, initial=dataclasses.replace(SEED.initial, altitude_m=150.0))


def test_elastic_names_what_cannot_be_met() -> None:
    diag = diagnose(_infeasible())
    assert diag.status == "infeasible"
    assert diag.violations["final.v_up"]["unit"] == "m/s"
    assert diag.violations["final.v_up"]["amount"] > 1.0
    # Its trajectory does miss the final state by the amounts reported.
    final_v_up = diag.trajectory.state[-1, 2] - SEED.final.v_up_m_s
    amount = diag.violations["final.v_up"]["amount"]
    assert abs(final_v_up) == pytest.approx(amount, rel=SLACK_REL_TOL)
    feasible = diagnose(SEED)
    assert feasible.status == "feasible" and feasible.violations == {}
    assert feasible.cost == pytest.approx(optimize.solve(SEED).cost, rel=ELASTIC_COST_REL_TOL)


def test_elastic_stops_once_two_starts_agree() -> None:
    # The same start three times reaches the same least-violation point: with stop_when_agreed
    # the second one ends the diagnosis, without it all three run.
    low = dataclasses.replace(_infeasible(), solver=dataclasses.replace(SEED.solver, nodes=20))
    every = diagnose(low, starts=(1.0, 1.0, 1.0))
    agreed = diagnose(low, starts=(1.0, 1.0, 1.0), stop_when_agreed=True)
    assert len(every.starts) == 3 and len(agreed.starts) == 2
    assert agree(every, agreed) and agreed.violations == every.violations
    # A start that violates the same requirements by other amounts does not agree.
    doubled = {k: dict(v, amount=2.0 * v["amount"]) for k, v in agreed.violations.items()}
    assert not agree(dataclasses.replace(agreed, violations=doubled), agreed)


def test_cli_elastic_writes_diagnosis_not_solution(tmp_path) -> None:
    scen = tmp_path / "low.toml"
    scen.write_text("[initial]\naltitude_m = 150.0\n")
    out = tmp_path / "out"
    args = ["solve", "--scenario", str(scen), "--nodes", "40", "--out", str(out), "--elastic"]
    assert main(args) == 3
    assert not (out / "solution.json").exists()
    doc = json.loads((out / "diagnosis.json").read_text())
    assert doc["status"] == "infeasible" and "final.v_up" in doc["violations"]
    assert (out / "diagnosis.npz").exists() and (out / "diagnosis.png").exists()
    # A later solution in the same folder makes the diagnosis stale: it goes.
    assert main(["solve", "--nodes", "40", "--out", str(out), "--no-plots"]) == 0
    assert not any((out / name).exists() for name in ("diagnosis.json", "diagnosis.npz"))


def test_cli_solver_flag(tmp_path, capsys) -> None:
    args = ["solve", "--solver", "fatrop", "--nodes", "40", "--no-plots"]
    assert main([*args, "--out", str(tmp_path / "f")]) == 0
    assert json.loads((tmp_path / "f" / "solution.json").read_text())["solver"] == "fatrop"
    assert "FATROP" in capsys.readouterr().out


def test_mass_planned_folder_flies_open_loop_in_its_world(tmp_path) -> None:
    """Downstream takes the longer state: the plan that knows its burn lands open loop in
    MuJoCo in a world that burns the same propellant."""
    scen = tmp_path / "mass.toml"
    scen.write_text(f"[propellant]\nisp_s = {ISP_S}\n")
    out = tmp_path / "mass"
    assert main(["solve", "--scenario", str(scen), "--out", str(out), "--no-plots"]) == 0
    assert main(["verify", str(out), "--no-plot", "--tolerance", "1e-3"]) == 0
    assert main(["replay", str(out), "--mode", "open-loop"]) == 0
    doc = json.loads((out / "replay_open-loop.json").read_text())
    assert doc["landed"] is True
    planned = json.loads((out / "solution.json").read_text())["propellant_used_kg"]
    assert doc["propellant_used_kg"] == pytest.approx(planned, rel=FLOWN_PROPELLANT_REL_TOL)
