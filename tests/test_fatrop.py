"""FATROP on the stage-ordered transcription, cross-checked against IPOPT on the same mesh.

Both solvers solve the same NLP (optimize/stages.py writes the collocation equations in their
integral form, ``A`` times IPOPT's differential form), so on one mesh their optima agree to the
solvers' tolerance, and the multipliers mapped back give the same costates and audit figures.
"""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest
from test_clearance import scenario_with
from test_plan import ALL_CASE, SEED

import optimize
from optimize import stages, transcription
from optimize.audit import audit
from optimize.solve import boundary_and_scaling
from optimize.transcription import NLPProblem, build_nlp, make_mesh
from starship_mj.planning import plan_model

# Both stop at tol 1e-8 (scaled KKT error); t_f is the flattest direction of the problem: on
# one mesh the two optima differ by <= 6e-7 relative in t_f (measured on 7 cases), 1e-6 is the
# cross-check the solver choice promises (docs/optimize.md, "FATROP").
SAME_MESH_TF_REL_TOL = 1e-6
# The cost is flat at the optimum: measured <= 6e-8 relative.
SAME_MESH_COST_REL_TOL = 1e-6
# Costates from mapped multipliers: measured <= 1e-5 of max |lambda| on the same mesh.
COSTATE_REL_TOL = 1e-4
# max |H| of both solutions: the same discretisation error, measured within 1 %.
HAMILTONIAN_REL_TOL = 0.05
NODES = 100
GROUND_AND_GLIDE = dataclasses.replace(
    SEED,
    constraints=dataclasses.replace(SEED.constraints, ground_clearance=True, glide_slope_deg=10.0),
)
HIGHER = dataclasses.replace(
    SEED,
    initial=dataclasses.replace(
        SEED.initial, altitude_m=1.3 * SEED.initial.altitude_m, north_m=SEED.initial.north_m + 20
    ),
)


def test_stage_maps_invert_and_fatrop_detects_one_stage_per_segment() -> None:
    stages.clear_cache()
    sol = optimize.solve(ALL_CASE, solver="fatrop", nodes=NODES, refine=False)
    (nlp,) = stages._CACHE._items.values()  # the one solver this solve built
    maps = nlp.stages
    n_w = nlp.layout.n_w
    assert np.array_equal((maps.from_stages @ maps.to_stages).toarray(), np.eye(n_w))
    stats = nlp.solver.stats()
    assert stats["N"] == len(make_mesh(NODES).segment_sizes) == maps.n_stages
    # Stage state: 7 states, t_f, the two rate-limited controls' end values.
    assert stats["nx"][0] == plan_model(ALL_CASE).layout.size + 1 + 2
    assert sol.solver == "fatrop" and sol.success


CASES = {
    "seed": SEED,
    "mass+rate+wind": ALL_CASE,
    "ground+glide": GROUND_AND_GLIDE,
    "higher start": HIGHER,
    "approach+pad cost": scenario_with(
        constraints={"ground_clearance": True, "approach_accel_m_s2": 1.0},
        cost={"pad_distance_weight_per_m2": 1e-3},
    ),
}


@pytest.mark.parametrize("name", list(CASES), ids=str)
def test_fatrop_matches_ipopt_on_the_same_mesh(name: str) -> None:
    scenario = CASES[name]
    a = optimize.solve(scenario, nodes=NODES, refine=False, solver="ipopt")
    b = optimize.solve(scenario, nodes=NODES, refine=False, solver="fatrop")
    assert (a.solver, b.solver) == ("ipopt", "fatrop") and b.success
    print(f"{name}: t_f {a.t_final_s:.9f} vs {b.t_final_s:.9f}, cost {a.cost:.9f} vs {b.cost:.9f}")
    assert_same_mesh_optimum(a, b)


def assert_same_mesh_optimum(a: optimize.Solution, b: optimize.Solution) -> None:
    """``b`` (a stage solver's) is IPOPT's ``a`` on the same mesh: t_f, cost, costates, and
    the audit's figures."""
    assert b.t_final_s == pytest.approx(a.t_final_s, rel=SAME_MESH_TF_REL_TOL)
    assert b.cost == pytest.approx(a.cost, rel=SAME_MESH_COST_REL_TOL)
    scale = np.abs(a.costate).max()
    assert np.abs(b.costate - a.costate).max() <= COSTATE_REL_TOL * scale
    ra, rb = audit(a), audit(b)
    assert rb.kkt_sign_violations == ra.kkt_sign_violations == 0
    assert rb.hamiltonian_max_abs == pytest.approx(ra.hamiltonian_max_abs, rel=HAMILTONIAN_REL_TOL)
    assert rb.hamiltonian_ok == ra.hamiltonian_ok


def test_refined_fatrop_solve_passes_the_audit() -> None:
    """The default pipeline (loose first solve, switch-aligned mesh, full-tolerance re-solve)
    with FATROP: its mesh follows its own first solve, so t_f is compared at the mesh level."""
    a = optimize.solve(SEED, solver="ipopt")
    b = optimize.solve(SEED, solver="fatrop")
    assert b.solver == "fatrop" and b.refined
    # The refined meshes differ (each follows its own loose first solve): 100 vs 200 nodes move
    # t_f by ~1e-6, and the two refined optima are measured 1.4e-6 apart.
    assert b.t_final_s == pytest.approx(a.t_final_s, rel=1e-5)
    assert audit(b).hamiltonian_ok and audit(b).kkt_sign_violations == 0


def test_ipopt_takes_over_when_fatrop_fails(monkeypatch) -> None:
    def breaks(self, *args, **kwargs):
        raise RuntimeError("simulated FATROP breakdown")

    monkeypatch.setattr(stages.StageMaps, "call", breaks)
    sol = optimize.solve(SEED, nodes=40, solver="fatrop")
    ref = optimize.solve(SEED, solver="ipopt", nodes=40)
    assert sol.solver == "ipopt" and sol.success
    assert sol.solver_settings["fallback_from"].startswith("fatrop: FATROP_flag")
    assert sol.t_final_s == ref.t_final_s and sol.cost == ref.cost
    assert sol.iterations == ref.iterations  # the failed runs took none


def test_stage_bounds_follow_the_ipopt_bounds() -> None:
    model = plan_model(ALL_CASE)
    x0, xf, scaling = boundary_and_scaling(ALL_CASE, model.params)
    nlp = stages.build_fatrop_nlp(
        model,
        make_mesh(20),
        scaling,
        hull_length_m=ALL_CASE.vehicle.length_m,
        hull_diameter_m=ALL_CASE.vehicle.diameter_m,
        ground_clearance=False,
        glide_slope=False,
        fatrop_options={"print_level": 0},
    )
    lbx = np.arange(nlp.layout.n_w, dtype=float)
    lo, hi = nlp.stages.bounds(lbx, lbx + 1.0)
    maps = nlp.stages
    copies = maps.bound_of >= 0
    assert np.array_equal(lo[copies], maps.bound_of[copies])
    assert np.array_equal(hi[copies], maps.bound_of[copies] + 1.0)
    # t_f's copies after stage 0's (t_f itself) keep its lower bound alone.
    assert maps.lower_of is not None
    low = maps.lower_of >= 0
    assert np.all(maps.lower_of[low] == nlp.layout.n_w - 1) and not np.any(low & copies)
    assert np.all(lo[low] == nlp.layout.n_w - 1) and np.all(np.isinf(hi[low]))
    # Free: the carried end values (2 per stage).
    free = ~copies & ~low
    assert np.all(np.isinf(lo[free])) and np.all(np.isinf(hi[free]))
    n_seg = maps.n_stages
    assert int(low.sum()) == n_seg and int(free.sum()) == 2 * (n_seg + 1)


# Compiled C evaluates the same operations in the same order as CasADi's virtual machine (no
# fast-math): only round-off may differ, and IPOPT's path then stays the same to well within this.
COMPILED_REL_TOL = 1e-10


def test_compiled_derivatives_give_the_same_solve(tmp_path, monkeypatch) -> None:
    import shutil

    from optimize import compiled, transcription

    if shutil.which("cc") is None and shutil.which("gcc") is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv(compiled.CACHE_ENV, str(tmp_path))
    ref = optimize.solve(SEED, solver="ipopt", nodes=20)
    monkeypatch.setattr(transcription, "COMPILED", True)
    sol = optimize.solve(SEED, solver="ipopt", nodes=20)
    assert sol.t_final_s == pytest.approx(ref.t_final_s, rel=COMPILED_REL_TOL)
    assert sol.cost == pytest.approx(ref.cost, rel=COMPILED_REL_TOL)
    assert sol.iterations == ref.iterations
    libraries = sorted(p.name for p in compiled.cache_dir().glob("*.so"))
    # One library, named by its content's hash, holds every function of the graph: the presolve
    # and the refined solve (other options, same graph) share it.
    assert len(libraries) == 1
    in_c = [built for key, built in transcription._CACHE.items() if key[1]]  # (symbolics, C, ..)
    assert len(in_c) == 2  # the presolve's and the refined solve's
    for built in in_c:
        evaluated = built.solver.get_function()
        assert {"nlp_f", "nlp_g", "nlp_grad_f", "nlp_jac_g", "nlp_hess_l"} <= set(evaluated)
        kinds = {built.solver.get_function(name).class_name() for name in evaluated}
        assert kinds == {"External"}  # nothing left on the virtual machine
    transcription.clear_cache()
    optimize.solve(
        SEED, solver="ipopt", nodes=20
    )  # rebuilt: the same content loads the cached libraries
    assert sorted(p.name for p in compiled.cache_dir().glob("*.so")) == libraries


def test_a_missing_or_failing_compiler_is_the_environments_failure(tmp_path, monkeypatch) -> None:
    """No C compiler, or one that fails, is exit 6 (EnvironmentFailure), never a solver's
    "did not converge" (exit 3)."""
    import casadi as ca

    from optimize import compiled
    from starship_mj import cbuild
    from starship_mj.errors import EnvironmentFailure

    x = ca.SX.sym("x")
    f = ca.Function("square", [x], [x * x])
    monkeypatch.setenv(compiled.CACHE_ENV, str(tmp_path))
    monkeypatch.setattr(cbuild.shutil, "which", lambda _name: None)
    with pytest.raises(EnvironmentFailure, match="needs a C compiler"):
        compiled.compiled(f)
    monkeypatch.undo()
    monkeypatch.setenv(compiled.CACHE_ENV, str(tmp_path))
    monkeypatch.setenv("CC", "false")  # a "compiler" that always fails
    monkeypatch.setattr(
        cbuild.shutil, "which", lambda name: "/bin/false" if name == "false" else None
    )
    with pytest.raises(EnvironmentFailure, match="failed \\(exit 1\\)"):
        compiled.compiled(f)
    assert not list(tmp_path.iterdir())  # no library, no half-written file


def test_both_builders_take_one_problem_or_its_fields() -> None:
    # One NLPProblem for both builders; the keyword form (optimize/replan.py's) is the same
    # problem, so it finds the same cached solver; giving both is refused.
    model = plan_model(GROUND_AND_GLIDE)
    _, _, scaling = boundary_and_scaling(GROUND_AND_GLIDE, model.params)
    mesh = make_mesh(12)
    problem = NLPProblem.of(GROUND_AND_GLIDE)
    fields = {f.name: getattr(problem, f.name) for f in dataclasses.fields(problem)}
    assert problem.ground_clearance and problem.glide_slope and problem.n_path == 6
    opts = {"print_level": 0, "sb": "yes"}
    a = build_nlp(model, mesh, scaling, problem, ipopt_options=opts)
    assert build_nlp(model, mesh, scaling, ipopt_options=opts, **fields) is a
    f = stages.build_fatrop_nlp(model, mesh, scaling, problem, fatrop_options={"print_level": 0})
    assert f.layout == a.layout and np.array_equal(f.ubg, a.ubg)
    with pytest.raises(TypeError, match="not both"):
        build_nlp(model, mesh, scaling, problem, ipopt_options=opts, glide_slope=False)


def test_option_sets_share_one_graph() -> None:
    # A presolve's loose tolerance and the refined solve's warm options are two IPOPT solvers
    # of one graph: the second build traces nothing.
    model = plan_model(SEED)
    _, _, scaling = boundary_and_scaling(SEED, model.params)
    mesh, problem = make_mesh(12), NLPProblem.of(SEED)
    transcription.clear_cache()
    loose = build_nlp(model, mesh, scaling, problem, ipopt_options={"print_level": 0, "tol": 1e-4})
    tight = build_nlp(model, mesh, scaling, problem, ipopt_options={"print_level": 0, "tol": 1e-9})
    assert loose is not tight and len(transcription._GRAPHS) == 1
    assert loose.lbg is tight.lbg and loose.layout == tight.layout


def test_compiled_replanner_gives_the_same_replan(tmp_path, monkeypatch) -> None:
    # The MPC's re-plan with every IPOPT function in C is the virtual machine's re-plan: the same
    # iterations and the same plan to COMPILED_REL_TOL.
    import shutil

    from optimize import compiled
    from optimize.replan import Replanner
    from starship_mj.physics import scenario_params

    if shutil.which("cc") is None and shutil.which("gcc") is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv(compiled.CACHE_ENV, str(tmp_path))
    plan = optimize.solve(SEED, nodes=20)
    params = scenario_params(SEED)
    _, _, scaling = boundary_and_scaling(SEED, plan_model(SEED, params).params)
    start = np.asarray(plan.trajectory.state[0, :6], dtype=float) + [3.0, 2.0, 0, 0, 0, 0]
    ref = Replanner(SEED, plan, params, scaling).solve(start, plan)
    replanner = Replanner(SEED, plan, params, scaling, compiled=True)
    kinds = {
        replanner.nlp.solver.get_function(n).class_name()
        for n in replanner.nlp.solver.get_function()
    }
    assert kinds == {"External"}
    out = replanner.solve(start, plan)
    assert out.success and ref.success and out.iterations == ref.iterations
    assert out.t_final_s == pytest.approx(ref.t_final_s, rel=COMPILED_REL_TOL)
    scale = np.max(np.abs(ref.trajectory.state), axis=0)
    assert np.max(np.abs(out.trajectory.state - ref.trajectory.state) / scale) < COMPILED_REL_TOL


@pytest.mark.slow  # the stage graph's C takes ~15 s to compile even at 8 nodes
def test_compiled_fatrop_gives_the_same_solve(tmp_path, monkeypatch) -> None:
    import shutil

    from optimize import compiled

    if shutil.which("cc") is None and shutil.which("gcc") is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv(compiled.CACHE_ENV, str(tmp_path))
    ref = optimize.solve(SEED, nodes=8, solver="fatrop", fatrop_fallback=False)
    monkeypatch.setattr(stages, "STAGE_COMPILED", True)
    sol = optimize.solve(SEED, nodes=8, solver="fatrop", fatrop_fallback=False)
    assert sol.solver == "fatrop" and sol.iterations == ref.iterations
    assert sol.t_final_s == pytest.approx(ref.t_final_s, rel=COMPILED_REL_TOL)
    assert sol.cost == pytest.approx(ref.cost, rel=COMPILED_REL_TOL)
    built = [b for key, b in stages._CACHE._items.items() if key[1]]  # (symbolics, C, ...)
    assert built
    for nlp in built:
        names = nlp.solver.get_function()
        assert {nlp.solver.get_function(n).class_name() for n in names} == {"External"}


# The stage rows are the IPOPT rows mapped: the integral form is A times the differential one,
# equal to rounding (measured <= 1e-14 of the largest row).
MAPPED_ROWS_REL_TOL = 1e-10
MAP_CASES = {
    # mixed segment sizes (5 and 4 points), both controls rate-limited, the mass state
    "mass+rate+wind, 37 nodes": (ALL_CASE, 37, 4, None),
    # segments of 3, the outline's corners and the cone, the throttle's rate alone
    "ground+glide, 30 nodes": (GROUND_AND_GLIDE, 30, 3, (True, False)),
    # the approach shape (time to go from the segment starts), the gimbal's rate alone
    "approach, 23 nodes": (CASES["approach+pad cost"], 23, 5, (False, True)),
}


@pytest.mark.parametrize("name", list(MAP_CASES), ids=str)
def test_the_stage_rows_are_the_ipopt_rows_through_the_maps(name: str) -> None:
    """At any IPOPT-layout point ``w`` (a solution, perturbed) on a non-uniform mesh, the
    stage-ordered rows at ``to_stages @ w`` are ``g_from_stages' @`` IPOPT's rows at ``w``
    (the copies' own rows, t_f and the carried end values, are then zero), and ``from_stages``
    reads ``w`` back: every entry of the three maps is exercised."""
    from optimize.problem import problem_parameters

    scenario, nodes, degree, limits = MAP_CASES[name]
    sol = optimize.solve(scenario, nodes=nodes, degree=degree, refine=False, solver="ipopt")
    model = plan_model(scenario)
    problem = dataclasses.replace(NLPProblem.of(scenario), rate_limited=limits)
    scaling = boundary_and_scaling(scenario, model.params)[2]
    sizes = make_mesh(nodes, degree).segment_sizes
    lengths = sizes * (1.0 + 0.3 * np.sin(np.arange(sizes.size)))
    mesh = transcription.mesh_with_lengths(sizes, lengths)
    par = np.concatenate([problem_parameters(scenario, model), mesh.segment_lengths])
    rng = np.random.default_rng(3)
    w = sol.nlp_vectors["w"] * (1.0 + 0.01 * rng.standard_normal(sol.nlp_vectors["w"].size))

    ip = transcription._graph(model, mesh, scaling, problem)
    g_ipopt = ca.Function("g", [ip.nlp["x"], ip.nlp["p"]], [ip.nlp["g"]])
    st, maps = stages.stage_nlp(model, mesh, scaling, ip.layout, problem)
    assert st is not None
    g_stages = ca.Function("g", [st["x"], st["p"]], [st["g"]])
    rows_ip = np.asarray(g_ipopt(w, par)).ravel()
    rows_st = np.asarray(g_stages(maps.to_stages @ w, par)).ravel()
    assert rows_ip.size == maps.g_from_stages.shape[0] and rows_st.size == maps.lbg.size
    scale = np.abs(rows_st).max()
    assert np.abs(rows_st - maps.g_from_stages.T @ rows_ip).max() <= MAPPED_ROWS_REL_TOL * scale
    assert np.array_equal(maps.from_stages @ (maps.to_stages @ w), w)
    # Bounds: a stage variable with a bound takes its IPOPT variable's; each IPOPT variable's
    # upper bound applies once (t_f's on stage 0's copy), t_f's lower one on every copy.
    has = maps.bound_of >= 0
    assert np.array_equal((maps.to_stages @ w)[has], w[maps.bound_of[has]])
    assert np.array_equal(np.bincount(maps.bound_of[has]), np.ones(w.size, dtype=int))
    assert maps.bound_of[model.layout.size] == w.size - 1  # stage 0's copy of t_f
    assert maps.lower_of is not None
    low = maps.lower_of >= 0
    assert np.all((maps.to_stages @ w)[low] == w[-1]) and int(low.sum()) == sizes.size
    assert np.array_equal(maps.ubg == 0.0, (maps.lbg == 0.0) & (maps.ubg == 0.0))
