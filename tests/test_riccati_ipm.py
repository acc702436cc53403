"""Our interior point on the stages (solver="riccati") cross-checked against IPOPT on one mesh.

The same stage-ordered NLP as FATROP's (optimize/stages.py), solved by optimize/ipm.py with
Riccati steps (optimize/riccati.py): on one mesh its optimum, mapped back, is IPOPT's to the
solvers' tolerance (t_f is the flattest direction), and so are the costates and audit figures.
"""

from __future__ import annotations

import dataclasses
import types

import pytest
from test_fatrop import (
    CASES,
    NODES,
    SAME_MESH_COST_REL_TOL,
    SAME_MESH_TF_REL_TOL,
    assert_same_mesh_optimum,
)
from test_plan import SEED

import optimize
from optimize import ipm, riccati_nlp, stages
from optimize.audit import audit
from optimize.replan import Replanner
from optimize.solve import boundary_and_scaling
from starship_mj.physics import scenario_params
from starship_mj.planning import plan_model

# The refined meshes differ (each follows its own loose first solve): measured 3.1e-6 apart on
# the seed, as FATROP's 1.4e-6.
REFINED_TF_REL_TOL = 1e-5
# A warm re-plan stops at the same tolerance from another start: 1.3e-6 apart (measured).
REPLAN_TF_REL_TOL = 1e-5


@pytest.mark.parametrize("name", list(CASES), ids=str)
def test_riccati_ipm_matches_ipopt_on_the_same_mesh(name: str) -> None:
    scenario = CASES[name]
    a = optimize.solve(scenario, nodes=NODES, refine=False)
    b = optimize.solve(scenario, nodes=NODES, refine=False, solver="riccati", fatrop_fallback=False)
    assert (a.solver, b.solver) == ("ipopt", "riccati") and b.success
    print(f"{name}: t_f {a.t_final_s:.9f} vs {b.t_final_s:.9f}, {b.iterations} iterations")
    assert_same_mesh_optimum(a, b)


def test_refined_riccati_solve_passes_the_audit() -> None:
    """The default pipeline (loose first solve, switch-aligned mesh, warm full-tolerance
    re-solve) with our solver: its refined mesh follows its own loose first solve, so t_f is
    compared at the mesh level (as FATROP's)."""
    a = optimize.solve(SEED)
    b = optimize.solve(SEED, solver="riccati", fatrop_fallback=False)
    assert b.solver == "riccati" and b.refined and b.success
    assert b.t_final_s == pytest.approx(a.t_final_s, rel=REFINED_TF_REL_TOL)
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


def test_stage_solvers_refuse_a_cost_term_they_do_not_write() -> None:
    """A re-plan's hand-over cost lives in the IPOPT graph only: refused, never dropped."""
    problem = types.SimpleNamespace(handover=object())
    with pytest.raises(ValueError, match="hand-over"):
        stages.stage_functions(None, None, None, problem)  # type: ignore[arg-type]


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
