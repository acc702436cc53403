"""Our interior point on the stages (solver="riccati") cross-checked against IPOPT on one mesh.

The same stage-ordered NLP as FATROP's (optimize/stages.py), solved by optimize/ipm.py with
Riccati steps (optimize/riccati.py): on one mesh its optimum, mapped back, is IPOPT's to the
solvers' tolerance (t_f is the flattest direction), and so are the costates and audit figures.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_fatrop import CASES, NODES
from test_plan import SEED

import optimize
from optimize import ipm, riccati_nlp
from optimize.audit import audit
from optimize.replan import Replanner
from optimize.solve import boundary_and_scaling
from starship_mj.physics import scenario_params
from starship_mj.planning import plan_model

# Both stop at tol 1e-8 (IPOPT's scaled KKT error); on one mesh the five cases' t_f differ by
# <= 6e-7 relative (measured), 1e-6 is the cross-check the solver choice promises.
SAME_MESH_TF_REL_TOL = 1e-6
# The cost is flat at the optimum: measured <= 6e-8 relative.
SAME_MESH_COST_REL_TOL = 1e-6
# Costates from mapped multipliers, as FATROP's cross-check: 1e-4 of max |lambda|.
COSTATE_REL_TOL = 1e-4
# max |H| of both: the same discretisation error.
HAMILTONIAN_REL_TOL = 0.05
# A warm re-plan stops at the same tolerance from another start: 1.3e-6 apart (measured).
REPLAN_TF_REL_TOL = 1e-5


@pytest.mark.parametrize("name", list(CASES), ids=str)
def test_riccati_ipm_matches_ipopt_on_the_same_mesh(name: str) -> None:
    scenario = CASES[name]
    a = optimize.solve(scenario, nodes=NODES, refine=False)
    b = optimize.solve(scenario, nodes=NODES, refine=False, solver="riccati", fatrop_fallback=False)
    assert (a.solver, b.solver) == ("ipopt", "riccati") and b.success
    print(f"{name}: t_f {a.t_final_s:.9f} vs {b.t_final_s:.9f}, {b.iterations} iterations")
    assert b.t_final_s == pytest.approx(a.t_final_s, rel=SAME_MESH_TF_REL_TOL)
    assert b.cost == pytest.approx(a.cost, rel=SAME_MESH_COST_REL_TOL)
    scale = np.abs(a.costate).max()
    assert np.abs(b.costate - a.costate).max() <= COSTATE_REL_TOL * scale
    ra, rb = audit(a), audit(b)
    assert rb.kkt_sign_violations == ra.kkt_sign_violations == 0
    assert rb.hamiltonian_max_abs == pytest.approx(ra.hamiltonian_max_abs, rel=HAMILTONIAN_REL_TOL)
    assert rb.hamiltonian_ok == ra.hamiltonian_ok


def test_refined_riccati_solve_passes_the_audit() -> None:
    """The default pipeline (loose first solve, switch-aligned mesh, warm full-tolerance
    re-solve) with our solver: its refined mesh follows its own loose first solve, so t_f is
    compared at the mesh level (as FATROP's)."""
    a = optimize.solve(SEED)
    b = optimize.solve(SEED, solver="riccati", fatrop_fallback=False)
    assert b.solver == "riccati" and b.refined and b.success
    assert b.t_final_s == pytest.approx(a.t_final_s, rel=1e-5)
    assert audit(b).hamiltonian_ok and audit(b).kkt_sign_violations == 0


def test_ipopt_takes_over_when_the_riccati_ipm_fails(monkeypatch) -> None:
    """Two iterations are not enough: every run fails, and IPOPT then solves as alone."""
    monkeypatch.setattr(
        riccati_nlp, "IPMOptions", lambda **kw: ipm.IPMOptions(**{**kw, "max_iter": 2})
    )
    riccati_nlp.clear_cache()
    sol = optimize.solve(SEED, nodes=40, solver="riccati")
    ref = optimize.solve(SEED, nodes=40)
    riccati_nlp.clear_cache()
    assert sol.solver == "ipopt" and sol.success
    assert sol.solver_settings["fallback_from"] == "riccati: Maximum_Iterations_Exceeded"
    assert sol.t_final_s == ref.t_final_s and sol.cost == ref.cost


def test_adaptive_barrier_reaches_the_same_optimum(monkeypatch) -> None:
    """The adaptive barrier (probing, with the KKT-error globalisation) on the seed's mesh."""
    monkeypatch.setattr(
        riccati_nlp,
        "IPMOptions",
        lambda **kw: ipm.IPMOptions(**{**kw, "mu_strategy": "adaptive"}),
    )
    riccati_nlp.clear_cache()
    a = optimize.solve(SEED, nodes=NODES, refine=False)
    b = optimize.solve(SEED, nodes=NODES, refine=False, solver="riccati", fatrop_fallback=False)
    riccati_nlp.clear_cache()
    assert b.solver == "riccati" and b.success
    assert b.solver_settings["riccati"]["mu_strategy"] == "adaptive"
    assert b.t_final_s == pytest.approx(a.t_final_s, rel=SAME_MESH_TF_REL_TOL)
    assert b.cost == pytest.approx(a.cost, rel=SAME_MESH_COST_REL_TOL)


def test_replanner_on_the_riccati_ipm_matches_ipopts_replan() -> None:
    """The MPC's warm re-plan (Replanner) from a start moved 3 m up and 2 m north."""
    base = optimize.solve(SEED)
    params = scenario_params(SEED)
    scaling = boundary_and_scaling(SEED, plan_model(SEED, params).params)[2]
    moved = dataclasses.replace(
        SEED,
        initial=dataclasses.replace(
            SEED.initial, altitude_m=SEED.initial.altitude_m + 3, north_m=SEED.initial.north_m + 2
        ),
    )
    plans = {}
    for solver in ("ipopt", "riccati"):
        replanner = Replanner(SEED, base, params, scaling, solver=solver)
        start = boundary_and_scaling(moved, replanner.model.params)[0][:6]
        plans[solver] = replanner.solve(start, base)
    assert plans["ipopt"].success and plans["riccati"].success
    assert plans["riccati"].t_final_s == pytest.approx(
        plans["ipopt"].t_final_s, rel=REPLAN_TF_REL_TOL
    )
    with pytest.raises(ValueError, match="ipopt or riccati"):
        Replanner(SEED, base, params, scaling, solver="fatrop")
