"""The optimizer: convergence, boundary conditions, bounds, mesh convergence, path constraints,
infeasibility, warm starts and the ``starship-mj solve`` command."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest

import optimize
from optimize.audit import audit
from optimize.transcription import lgr_weights, make_mesh
from starship_mj.cli import main
from starship_mj.errors import SolveError
from starship_mj.results import load_solution
from starship_mj.scenario import Scenario, default_scenario, scenario_from_dict, scenario_to_dict

# Regression values of the default problem (100 nodes), recorded from this code (docs/optimize.md):
# they catch any change of the physics, the table or the transcription, and validate nothing. In
# particular the seed's "approximately 8.85 seconds" (its section VII) is no check: our aero table
# is our own (SPEC erratum 4) and its moment level was calibrated to give that figure
# (docs/aero.md). The transcription's validation is tests/test_transcription_closed_form.py: an
# analytic optimum at several node counts.
# The default solver is our interior point (riccati); IPOPT's pipeline has its own values: the
# two refined meshes follow each solver's loose first solve, so their t_f differ by 4.6e-7 while
# on one mesh they agree to ~1.4e-8 (tests/test_riccati_ipm.py, docs/optimize.md).
REGRESSION_T_FINAL_S = 8.846522327
REGRESSION_COST = 1.489312078
IPOPT_REGRESSION_T_FINAL_S = 8.846526389
IPOPT_REGRESSION_COST = 1.489312086
# Both stop at tol 1e-8 (scaled); 1e-7 relative leaves room for platform round-off while a
# change of the node count (100 -> 200 moves t_f by ~1e-6) still fails.
REGRESSION_REL_TOL = 1e-7
# Boundary conditions are variable bounds: met to round-off after unscaling (1e-6 m or m/s is
# far above it and far below any physical meaning).
BOUNDARY_TOL = 1e-6
# IPOPT ends within its bound_relax_factor (1e-8, relative) of a bound.
BOUND_TOL = 1e-7
# 100 vs 200 nodes on a switch-aligned mesh differ by ~1e-6 (t_f) and ~1e-8 (cost) relative;
# these leave two orders for IPOPT's tolerance and platform round-off.
MESH_TF_REL_TOL = 1e-4
MESH_COST_REL_TOL = 1e-6
# Path constraints are met to IPOPT's tol (1e-8) on constraints scaled by 1/512 m: ~5e-6 m.
PATH_TOL_M = 1e-5
# lambda_r_up/north constant: IPOPT's barrier terms of inactive bounds perturb them ~1e-8.
LAMBDA_R_REL_TOL = 1e-6
# The infeasible case must fail "within a bounded time (seconds, not minutes)": a behaviour bound
# far above the ~7 CPU s it takes (cold guesses, elastic guess, homotopy, all within
# [solver] max_cpu_s = 5 CPU s plus one run's overshoot), not a speed target. CPU seconds: the
# limit bounds CPU time, so a loaded machine does not change the verdict or this bound.
INFEASIBLE_MAX_CPU_S = 20.0
# The audit's Hamiltonian target at 100 nodes (docs/optimize.md, "Pontryagin audit").
HAMILTONIAN_TARGET = 1e-4
# dH/du + mu = 0 holds to IPOPT's dual infeasibility tolerance (scaled), ~1e-8 in practice.
STATIONARITY_TOL = 1e-6
# lambda' = -dH/dx to within 1 % of the scale of dH/dx away from control switches (the LGR
# costate estimate converges with the mesh: ~4e-3 at 100 nodes, ~2e-5 at 800).
COSTATE_RESIDUAL_REL_TOL = 1e-2
# The seed's frozen-coefficient adjoints are off by O(1) on this solution; 0.1 is "visibly wrong".
SEED_ADJOINT_VISIBLE = 0.1


def scenario_with(**sections: dict) -> Scenario:
    """The default scenario with some keys replaced, e.g. ``initial={"altitude_m": 60.0}``."""
    d = scenario_to_dict(default_scenario())
    d["final"]["altitude_m"] = None
    del d["final"]["altitude_m"]
    for section, values in sections.items():
        d[section].update(values)
    return scenario_from_dict(d)


@pytest.fixture(scope="module")
def solution(seed_solution) -> optimize.Solution:
    return seed_solution  # the default problem, solved once per session (conftest.py)


def test_lgr_weights_integrate_polynomials_exactly() -> None:
    # n LGR points integrate degree 2n - 2 exactly.
    from starship_mj.trajectory import lgr_points

    for n in (2, 4, 6):
        tau, w = lgr_points(n), lgr_weights(n)
        for k in range(2 * n - 1):
            exact = (1 - (-1) ** (k + 1)) / (k + 1)
            assert np.dot(w, tau**k) == pytest.approx(exact, abs=1e-13)


def test_mesh_has_requested_total_points() -> None:
    for n, d in ((100, 6), (50, 4), (17, 5), (10, 100)):
        mesh = make_mesh(n, d)
        assert mesh.n_nodes == n
        assert mesh.s[0] == 0.0 and mesh.s[-1] == 1.0
        assert np.all(np.diff(mesh.s) > 0)
        assert mesh.quad_weights.sum() == pytest.approx(1.0, abs=1e-14)


def test_default_converges_to_its_regression_values(solution: optimize.Solution) -> None:
    assert solution.status == "optimal"
    assert solution.nodes == 100
    assert solution.t_final_s == pytest.approx(REGRESSION_T_FINAL_S, rel=REGRESSION_REL_TOL)
    assert solution.cost == pytest.approx(REGRESSION_COST, rel=REGRESSION_REL_TOL)
    assert solution.iterations > 0 and solution.solver == "riccati"


def test_ipopt_converges_to_its_regression_values() -> None:
    ipopt = optimize.solve(default_scenario(), solver="ipopt")
    assert ipopt.status == "optimal" and ipopt.solver == "ipopt"
    assert ipopt.t_final_s == pytest.approx(IPOPT_REGRESSION_T_FINAL_S, rel=REGRESSION_REL_TOL)
    assert ipopt.cost == pytest.approx(IPOPT_REGRESSION_COST, rel=REGRESSION_REL_TOL)


def test_boundary_conditions_and_bounds(solution: optimize.Solution) -> None:
    s = default_scenario()
    x = solution.trajectory.state
    np.testing.assert_allclose(x[0], s.initial_state(), atol=BOUNDARY_TOL)
    np.testing.assert_allclose(x[-1], s.final_state(), atol=BOUNDARY_TOL)
    u = solution.trajectory.control
    g = math.radians(s.vehicle.gimbal_max_deg)
    assert np.all(u[:, 0] >= s.vehicle.throttle_min - BOUND_TOL)
    assert np.all(u[:, 0] <= s.vehicle.throttle_max + BOUND_TOL)
    assert np.all(np.abs(u[:, 1]) <= g + BOUND_TOL)
    assert np.all(x[:, 0] >= -BOUND_TOL)  # the CM never goes underground


def test_interpolant_matches_nodes(solution: optimize.Solution) -> None:
    tr = solution.trajectory
    np.testing.assert_allclose(solution.state_at(tr.time_s), tr.state, atol=1e-9)
    np.testing.assert_allclose(solution.control_at(tr.collocation_time_s), tr.control, atol=1e-9)
    np.testing.assert_allclose(
        solution.costate_at(tr.collocation_time_s), solution.costate, atol=1e-9
    )


def test_mesh_convergence(solution: optimize.Solution) -> None:
    fine = optimize.solve(default_scenario(), nodes=200)
    assert fine.status == "optimal"
    assert fine.t_final_s == pytest.approx(solution.t_final_s, rel=MESH_TF_REL_TOL)
    assert fine.cost == pytest.approx(solution.cost, rel=MESH_COST_REL_TOL)


def test_audit_meets_targets(solution: optimize.Solution) -> None:
    rep = audit(solution)
    assert rep.hamiltonian_max_abs <= HAMILTONIAN_TARGET
    assert rep.hamiltonian_ok
    lam = np.abs(solution.costate).max(axis=0)
    # Constant up to the barrier multipliers of r_up >= 0 (~1e-11, i.e. ~1e-8 relative).
    assert rep.lambda_r_up_max_dev <= LAMBDA_R_REL_TOL * lam[0]
    assert rep.lambda_r_north_max_dev <= LAMBDA_R_REL_TOL * lam[1]
    # Stationarity dH/du + mu = 0 holds to IPOPT's dual tolerance.
    assert max(rep.stationarity_max_abs.values()) <= STATIONARITY_TOL
    assert rep.kkt_sign_violations == 0
    # lambda' = -dH/dx to within 1 % of the scale of dH/dx away from control switches.
    assert max(rep.costate_residual_relative_interior.values()) <= COSTATE_RESIDUAL_REL_TOL
    # The seed's frozen-coefficient adjoints are visibly wrong on this solution.
    assert max(rep.seed_adjoint_discrepancy_relative.values()) > SEED_ADJOINT_VISIBLE


@pytest.mark.parametrize(
    "sections",
    [
        {"initial": {"north_m": 50.0, "v_north_m_s": 10.0}},
        {"initial": {"altitude_m": 700.0, "v_up_m_s": -100.0, "pitch_deg": -80.0}},
        {"initial": {"altitude_m": 300.0, "v_up_m_s": 0.0, "pitch_deg": 0.0}},
    ],
    ids=["north-offset", "higher-steeper", "hover-start"],
)
def test_other_scenarios_converge(sections: dict) -> None:
    s = scenario_with(**sections)
    sol = optimize.solve(s)
    assert sol.status == "optimal"
    np.testing.assert_allclose(sol.trajectory.state[-1], s.final_state(), atol=BOUNDARY_TOL)


def test_path_constraints_hold_at_every_node() -> None:
    # Slower and lower than the seed: unconstrained, the tilted hull dips ~7 m into the ground.
    s = scenario_with(
        initial={"altitude_m": 400.0, "v_up_m_s": -60.0},
        constraints={"ground_clearance": True, "glide_slope_deg": 45.0},
    )
    sol = optimize.solve(s)
    assert sol.status == "optimal"
    x = sol.trajectory.state
    phi = x[:, 4]
    # Independent of physics.hull_corner_heights (which the constraint uses): the corners by hand.
    lcm, length, half_d = 20.0, 50.0, 4.5
    corners = [
        x[:, 0] + a * np.cos(phi) - b * np.sin(phi)
        for a in (-lcm, length - lcm)
        for b in (-half_d, half_d)
    ]
    assert np.min(corners) >= -PATH_TOL_M
    slope = math.tan(math.radians(45.0))
    assert np.all(x[:, 0] - slope * np.abs(x[:, 1] - s.final.north_m) >= -PATH_TOL_M)
    free = optimize.solve(scenario_with(initial={"altitude_m": 400.0, "v_up_m_s": -60.0}))
    xf = free.trajectory.state
    assert np.min(xf[:, 0] - lcm * np.cos(xf[:, 4]) - half_d * np.abs(np.sin(xf[:, 4]))) < -1.0


def _infeasible() -> Scenario:
    # 60 m up at -123 m/s: stopping takes ~280 m at full thrust.
    return scenario_with(
        initial={"altitude_m": 60.0}, solver={"max_iterations": 300, "max_cpu_s": 5.0}
    )


def test_infeasible_fails_cleanly() -> None:
    t0 = time.process_time()
    with pytest.raises(SolveError, match="IPOPT did not converge: "):
        optimize.solve(_infeasible())
    assert time.process_time() - t0 < INFEASIBLE_MAX_CPU_S
    # Returned instead of raised: the fallbacks' outcome was seen above, the cold guesses suffice.
    sol = optimize.solve(_infeasible(), raise_on_failure=False, homotopy=False, elastic_guess=False)
    assert sol.status != "optimal" and not sol.success


def test_warm_start_from_neighbour(solution: optimize.Solution) -> None:
    s = scenario_with(initial={"altitude_m": 553.0, "north_m": 2.0})
    warm = optimize.solve(s, warm_start=solution)
    cold = optimize.solve(s)
    assert warm.status == "optimal"
    assert warm.iterations < cold.iterations
    assert warm.t_final_s == pytest.approx(cold.t_final_s, rel=MESH_TF_REL_TOL)
    assert warm.cost == pytest.approx(cold.cost, rel=MESH_COST_REL_TOL)


def test_cli_writes_solution(tmp_path) -> None:
    out = tmp_path / "sol"
    assert main(["solve", "--nodes", "60", "--out", str(out)]) == 0
    doc = json.loads((out / "solution.json").read_text())
    for key in (
        "status",
        "t_final_s",
        "cost",
        "nodes",
        "iterations",
        "solve_time_s",
        "hamiltonian_max_abs",
        "scenario",
        "build_time_s",
        "audit",
        "solver_settings",
    ):
        assert key in doc
    assert doc["status"] == "optimal" and doc["nodes"] == 60
    assert doc["scenario"]["solver"]["nodes"] == 60
    loaded = load_solution(out)
    assert loaded.arrays["costate"].shape == (60, 6)
    assert loaded.arrays["hamiltonian"].shape == (60,)
    assert loaded.arrays["control_bound_multipliers"].shape == (60, 2)
    for name in ("states_controls.png", "costates.png", "hamiltonian.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_infeasible_exits_3_without_success_file(tmp_path, capsys) -> None:
    scen = tmp_path / "bad.toml"
    # Few iterations: any failure to converge is exit 3; how long the fallbacks take is
    # test_infeasible_fails_cleanly's concern.
    scen.write_text(
        "[initial]\naltitude_m = 60.0\n[solver]\nmax_iterations = 30\nmax_cpu_s = 5.0\n"
    )
    out = tmp_path / "sol"
    out.mkdir()
    (out / "solution.json").write_text('{"status": "optimal"}')  # stale success from before
    _manifest(out, {"solution.json": "solve"})
    assert main(["solve", "--scenario", str(scen), "--out", str(out), "--no-plots"]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "IPOPT did not converge" in err[0]
    assert not (out / "solution.json").exists()


def test_warm_start_across_node_counts(solution: optimize.Solution) -> None:
    # The 100-node optimum resampled onto 200 nodes, segment boundaries on its switch times.
    fine = optimize.solve(default_scenario(), nodes=200, warm_start=solution)
    assert fine.status == "optimal" and fine.nodes == 200 and fine.refined
    assert fine.iterations < solution.iterations
    assert fine.hamiltonian_max_abs <= HAMILTONIAN_TARGET
    assert fine.t_final_s == pytest.approx(solution.t_final_s, rel=MESH_TF_REL_TOL)


def test_cli_copies_a_user_aero_table_into_the_solution_folder(tmp_path) -> None:
    from starship_mj import aero
    from starship_mj.results import AERO_TABLE_COPY, load_solution

    table = tmp_path / "mine.csv"
    aero.write_table(aero.cylinder_table(cm_level=0.45), table)
    scenario = tmp_path / "s.toml"
    scenario.write_text('[aero]\ntable = "mine.csv"\n')
    out = tmp_path / "sol"
    assert main(["solve", "--scenario", str(scenario), "--out", str(out), "--no-plots"]) == 0
    table.unlink()  # the folder must stand alone
    folder = load_solution(out)
    assert folder.summary["scenario"]["aero"]["table"] == AERO_TABLE_COPY
    assert folder.scenario.aero_table_path() == out / AERO_TABLE_COPY


def test_cli_resolve_removes_outputs_of_the_earlier_solution(tmp_path) -> None:
    out = tmp_path / "sol"
    out.mkdir()
    (out / "verify.json").write_text("{}")
    (out / "replay_tracking.json").write_text("{}")
    (out / "notes.txt").write_text("mine")
    (out / "replay_mine.json").write_text("{}")  # matches a stage's name pattern, not ours
    _manifest(out, {"verify.json": "verify", "replay_tracking.json": "replay-tracking"})
    assert main(["solve", "--out", str(out), "--no-plots"]) == 0
    assert not (out / "verify.json").exists() and not (out / "replay_tracking.json").exists()
    # Only files the manifest lists are touched.
    assert (out / "notes.txt").exists() and (out / "replay_mine.json").exists()


def _manifest(folder, files: dict[str, str]) -> None:
    """A starship-mj folder manifest listing ``files`` (name -> stage), as earlier runs leave."""
    import json

    from starship_mj.outputs import MANIFEST

    doc = {"tool": "starship-mj", "schema_version": 1, "files": files}
    (folder / MANIFEST).write_text(json.dumps(doc))
