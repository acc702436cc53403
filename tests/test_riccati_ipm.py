"""Our interior point on the stages (solver="riccati") cross-checked against IPOPT on one mesh.

The same stage-ordered NLP as FATROP's (optimize/stages.py), solved by optimize/ipm.py with
Riccati steps (optimize/riccati.py): on one mesh its optimum, mapped back, is IPOPT's to the
solvers' tolerance (t_f is the flattest direction), and so are the costates and audit figures.
"""

from __future__ import annotations

import dataclasses
import types

import numpy as np
import pytest
import scipy.sparse as sps
from test_fatrop import CASES, NODES, assert_same_mesh_optimum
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
# The multiplier maps are sums of at most a segment's copies of one value: rounding only.
MAP_ATOL = 1e-12


@pytest.mark.parametrize("name", list(CASES), ids=str)
def test_riccati_ipm_matches_ipopt_on_the_same_mesh(name: str) -> None:
    scenario = CASES[name]
    a = optimize.solve(scenario, nodes=NODES, refine=False, solver="ipopt")
    b = optimize.solve(scenario, nodes=NODES, refine=False, solver="riccati", fatrop_fallback=False)
    assert (a.solver, b.solver) == ("ipopt", "riccati") and b.success
    print(f"{name}: t_f {a.t_final_s:.9f} vs {b.t_final_s:.9f}, {b.iterations} iterations")
    assert_same_mesh_optimum(a, b)


def test_refined_riccati_solve_passes_the_audit() -> None:
    """The default pipeline (loose first solve, switch-aligned mesh, warm full-tolerance
    re-solve) with our solver: its refined mesh follows its own loose first solve, so t_f is
    compared at the mesh level (as FATROP's)."""
    a = optimize.solve(SEED, solver="ipopt")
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
    ref = optimize.solve(SEED, solver="ipopt", nodes=40)
    riccati_nlp.clear_cache()
    assert sol.solver == "ipopt" and sol.success
    assert sol.solver_settings["fallback_from"] == "riccati: Maximum_Iterations_Exceeded"
    assert sol.t_final_s == ref.t_final_s and sol.cost == ref.cost


@pytest.mark.parametrize("name", list(CASES), ids=str)
def test_adaptive_barrier_reaches_the_same_optimum(monkeypatch, name: str) -> None:
    """IPOPT's adaptive barrier (quality-function oracle, obj-constr-filter globalisation) on
    the five cases' meshes: IPOPT's optimum, in no more iterations than the monotone update
    (measured 15 / 15 / 17 / 13 / 18 against 22 / 49 / 39 / 15 / 22)."""
    scenario = CASES[name]
    monkeypatch.setattr(riccati_nlp, "MU_STRATEGY", "monotone")
    riccati_nlp.clear_cache()
    mono = optimize.solve(
        scenario, nodes=NODES, refine=False, solver="riccati", fatrop_fallback=False
    )
    monkeypatch.setattr(riccati_nlp, "MU_STRATEGY", "adaptive")
    riccati_nlp.clear_cache()
    a = optimize.solve(scenario, nodes=NODES, refine=False, solver="ipopt")
    b = optimize.solve(scenario, nodes=NODES, refine=False, solver="riccati", fatrop_fallback=False)
    riccati_nlp.clear_cache()
    assert b.solver == "riccati" and b.success
    assert b.solver_settings["riccati"]["mu_strategy"] == "adaptive"
    print(f"{name}: {b.iterations} iterations (monotone {mono.iterations})")
    assert b.iterations <= mono.iterations
    assert_same_mesh_optimum(a, b)


def test_bound_duals_map_back_onto_the_ipopt_multipliers() -> None:
    """IPOPT's multipliers taken to the stage layout (bounds, inequality rows) and mapped back
    as the stage solver's result is: the same bound multipliers and inequality rows."""
    scenario = CASES["mass+rate+wind"]
    sol = optimize.solve(scenario, nodes=NODES, refine=False, solver="ipopt")
    riccati_nlp.clear_cache()
    optimize.solve(scenario, nodes=NODES, refine=False, solver="riccati", fatrop_fallback=False)
    (nlp,) = riccati_nlp._CACHE._items.values()  # the one solver this solve built
    maps = nlp.stages
    lam_g, lam_x = sol.nlp_vectors["lam_g"], sol.nlp_vectors["lam_x"]
    duals = maps.bound_duals(lam_g, lam_x)
    assert np.allclose(maps.to_stages.T @ duals["lam_x0"], lam_x, rtol=0.0, atol=MAP_ATOL)
    ineq = maps.ubg > 0.0
    assert not np.any(duals["lam_g0"][~ineq])
    rows = np.flatnonzero(abs(maps.g_from_stages[:, ineq]).sum(axis=1))
    assert rows.size == int(ineq.sum()) and np.any(lam_g[rows] != 0.0)
    back = maps.g_from_stages @ duals["lam_g0"]
    assert np.allclose(back[rows], lam_g[rows], rtol=0.0, atol=MAP_ATOL)


def test_stage_solvers_refuse_a_cost_term_they_do_not_write() -> None:
    """A re-plan's hand-over cost lives in the IPOPT graph only: refused, never dropped."""
    problem = types.SimpleNamespace(handover=object())
    with pytest.raises(ValueError, match="hand-over"):
        stages.stage_functions(None, None, None, problem)  # type: ignore[arg-type]


@pytest.mark.parametrize("strategy", ["monotone", "adaptive"])
def test_a_warm_start_with_the_duals_takes_fewer_iterations(monkeypatch, strategy: str) -> None:
    """The MPC's re-plans from two moved starts (3 m up and 2 m north; 10 m up and 3 m south),
    warm-started from the plan's primal only and from its primal and multipliers: the same
    optima, in fewer iterations with the multipliers (measured, the two starts together:
    monotone 12 against 19, adaptive 12 against 15)."""
    base = optimize.solve(SEED)
    params = scenario_params(SEED)
    scaling = boundary_and_scaling(SEED, plan_model(SEED, params).params)[2]
    monkeypatch.setattr(riccati_nlp, "MU_STRATEGY", strategy)
    monkeypatch.setattr(riccati_nlp, "WARM_MU_STRATEGY", strategy)
    riccati_nlp.clear_cache()
    iterations, t_f = {False: 0, True: 0}, {}
    for duals in (False, True):
        monkeypatch.setattr(riccati_nlp, "DUAL_WARM_START", duals)
        replanner = Replanner(SEED, base, params, scaling, solver="riccati")
        for up_m, north_m in ((3.0, 2.0), (10.0, -3.0)):
            moved = dataclasses.replace(
                SEED.initial,
                altitude_m=SEED.initial.altitude_m + up_m,
                north_m=SEED.initial.north_m + north_m,
            )
            start = boundary_and_scaling(
                dataclasses.replace(SEED, initial=moved), replanner.model.params
            )[0][:6]
            plan = replanner.solve(start, base)
            assert plan.success
            iterations[duals] += plan.iterations
            t_f[duals, up_m] = plan.t_final_s
    riccati_nlp.clear_cache()
    print(f"{strategy}: {iterations[True]} iterations, primal only {iterations[False]}")
    assert iterations[True] < iterations[False]
    for up_m in (3.0, 10.0):
        assert t_f[True, up_m] == pytest.approx(t_f[False, up_m], rel=REPLAN_TF_REL_TOL)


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


def test_selection_maps_by_index_are_the_sparse_products_to_the_bit() -> None:
    """StageMaps' copies by index (stages.times, StageMaps._lam_x) give the sparse products'
    bits, -0.0 and NaN included; any other matrix or input takes the sparse product."""
    cols = np.array([2, 0, 2, 1, 3, 2])  # IPOPT variable 2 copied into three stage entries
    copy = sps.csr_matrix((np.ones(cols.size), (np.arange(cols.size), cols)), shape=(6, 4))
    picks = stages.selection(copy)
    assert picks is not None and np.array_equal(picks, cols)
    x = np.array([-0.0, 1.5, np.nan, -3.25e-300])
    assert stages.times(copy, picks, x).tobytes() == (copy @ x).tobytes()
    lam = np.array([1.0, -0.0, 1e16, -2.5, 7.0, -1e16])  # in stage order 0.0, else 1.0
    maps = stages.StageMaps(
        to_stages=copy,
        bound_of=cols,
        from_stages=copy.T.tocsr(),
        g_from_stages=copy,
        n_stages=1,
        lbg=np.zeros(6),
        ubg=np.zeros(6),
    )
    assert maps.picks[1] is None  # from_stages sums: not a selection
    assert maps._lam_x(lam).tobytes() == (copy.T @ lam).tobytes()
    scaled = sps.csr_matrix((np.full(cols.size, 2.0), (np.arange(cols.size), cols)), shape=(6, 4))
    assert stages.selection(scaled) is None
    column = x.reshape(-1, 1)  # not a plain vector: the sparse product, its shape
    assert stages.times(copy, picks, column).shape == (copy @ column).shape
