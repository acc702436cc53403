"""``solve(scenario) -> Solution``: bounds, initial guess, IPOPT call, costates from multipliers."""

from __future__ import annotations

import dataclasses
import functools
import math
import time
import weakref
from typing import Any

import numpy as np

from optimize.problem import (
    BASE_IPOPT_OPTIONS,
    boundary_and_scaling,
    initial_guess,
    problem_parameters,
    time_guess_s,
)
from optimize.refine import aligned_lengths, switch_times
from optimize.riccati_nlp import build_riccati_nlp, riccati_options, warm_duals
from optimize.solution import Solution
from optimize.stages import build_fatrop_nlp
from optimize.transcription import (
    DEFAULT_DEGREE,
    T_FINAL_MAX_S,
    T_FINAL_MIN_S,
    BuiltNLP,
    Mesh,
    NLPProblem,
    Scaling,
    build_nlp,
    make_mesh,
    mesh_with_lengths,
    plan_running_cost,
)
from starship_mj import cbuild, interrupts
from starship_mj.defaults import DEFAULT_SOLVER, SOLVERS
from starship_mj.errors import EnvironmentFailure, ScenarioError, SolveError
from starship_mj.physics import (
    BASE_SLICE,
    MASS,
    R_NORTH,
    R_UP,
    VehicleParams,
    scenario_params,
)
from starship_mj.planning import PlanModel, plan_model
from starship_mj.scenario import Scenario
from starship_mj.trajectory import Trajectory

# Warm start from a neighbouring solution: start close to the boundary with its multipliers.
WARM_IPOPT_OPTIONS: dict[str, Any] = {
    "warm_start_init_point": "yes",
    "warm_start_bound_push": 1e-6,
    "warm_start_slack_bound_push": 1e-6,
    "warm_start_mult_bound_push": 1e-6,
    "mu_init": 1e-4,
}
# If the first guess fails, retry with the guessed final time scaled by these factors.
RETRY_TIME_FACTORS = (1.6, 0.7)
# Mesh refinement (optimize.refine): at most this many re-solves, stopping once no segment
# boundary moves by more than REFINE_SHIFT_TOL (fraction of t_f).
MAX_REFINE_PASSES = 2
# With a rate-limited control, one pass: the switch detector's unclipped control ignores the rate
# multipliers, so a second pass chases that bias instead of a switch (measured at 100 nodes: it
# moves boundaries by > REFINE_SHIFT_TOL again, costs 6 more iterations and brings t_f no closer
# to the trapezoidal reference; docs/optimize.md, "Solve time of the plan").
RATE_LIMITED_REFINE_PASSES = 1
# With refinement on, the first (uniform-mesh) solve only has to locate the switches: it stops at
# this tolerance; the refined solve(s) converge to [solver] tolerance. At 1e-5 the switches were
# located loosely enough that IPOPT's and riccati's refined meshes differed and so did their t_f
# (3.4e-6 on the seed); at 1e-6 the two pipelines agree to <= 5.4e-7 in t_f on the five
# cross-check cases for 0-4 more iterations (docs/optimize.md, "Which solver is the default").
PRESOLVE_TOL = 1e-6
REFINE_SHIFT_TOL = 1e-3
# Last fallback of a failed cold solve (_altitude_homotopy): the same start this many times
# higher, walked back down to the real altitude in this many warm-started steps.
HOMOTOPY_ALTITUDE_FACTOR = 2.0
HOMOTOPY_STEPS = 4
# _elastic_rescue: iteration limit of each of its least-violation starts (they converge in
# 15-230 iterations on the seed's boxes, docs/envelope.md).
ELASTIC_RESCUE_MAX_ITERATIONS = 300
# plan_above_ground: a converged plan whose interpolated CM goes more than this below the ground
# between its collocation points is no plan (m), checked at this many instants over [0, t_f].
TUNNEL_TOL_M = 1.0
TUNNEL_SAMPLES = 2001
# The return status of such a plan.
TUNNELS = "Plan_Tunnels_Below_Ground"
# IPOPT statuses after which another initial guess cannot help (limits, user errors).
NO_RETRY_STATUSES = ("Maximum_CpuTime_Exceeded", "Invalid_Option", "Invalid_Number_Detected")
# FATROP's initial barrier parameter from a warm start. Its barrier update is monotone only, so
# a start near the optimum pays for every decade above the final one: measured on the seed's
# refined solve and four moved warm starts, 1e-7 takes 24 / 10, 9, 10, 15 iterations against
# IPOPT's 1e-4's 28 / 14, 12, 10, 16 (docs/optimize.md, "Solver choice").
FATROP_WARM_MU_INIT = 1e-7


def ipopt_options(scenario: Scenario, verbose: bool = False, warm: bool = False) -> dict[str, Any]:
    """IPOPT options for a scenario (``[solver]`` tolerance, iteration and CPU limits)."""
    s = scenario.solver
    opts = dict(BASE_IPOPT_OPTIONS)
    opts.update(
        tol=float(s.tolerance),
        max_iter=int(s.max_iterations),
        max_cpu_time=float(s.max_cpu_s),
        print_level=5 if verbose else 0,
    )
    if warm:
        opts.update(WARM_IPOPT_OPTIONS)
    return opts


def fatrop_options(ipopt: dict[str, Any]) -> dict[str, Any]:
    """FATROP's options from the IPOPT ones: the same tolerance, iteration limit and verbosity;
    a warm start starts at :data:`FATROP_WARM_MU_INIT` with IPOPT's bound push (FATROP has no
    warm-start switch nor a CPU-time limit; [solver] max_cpu_s still bounds the retries)."""
    opts: dict[str, Any] = {
        "tol": float(ipopt["tol"]),
        "max_iter": int(ipopt["max_iter"]),
        "print_level": 5 if ipopt.get("print_level", 0) else 0,
    }
    if ipopt.get("warm_start_init_point") == "yes":
        opts.update(mu_init=FATROP_WARM_MU_INIT, bound_push=float(ipopt["warm_start_bound_push"]))
    return opts


def _resample(previous: Solution, mesh: Mesh) -> tuple[np.ndarray, np.ndarray, float]:
    tf = previous.t_final_s
    t = mesh.s * tf
    return previous.state_at(t), previous.control_at(t[:-1]), tf


def solve(
    scenario: Scenario,
    *,
    nodes: int | None = None,
    degree: int = DEFAULT_DEGREE,
    warm_start: Solution | None = None,
    refine: bool = True,
    verbose: bool = False,
    raise_on_failure: bool = True,
    params: VehicleParams | None = None,
    scaling: Scaling | None = None,
    solver: str = DEFAULT_SOLVER,
    cold_fallback: bool = True,
    warm_max_iterations: int | None = None,
    homotopy: bool = True,
    guess: Trajectory | None = None,
    elastic_guess: bool = True,
    fatrop_fallback: bool = True,
    hermite_guesses: int | None = None,
    ipopt_extra: dict[str, Any] | None = None,
) -> Solution:
    """Solve the optimal landing of ``scenario`` by LGR-segment collocation and IPOPT.

    Parameters
    ----------
    scenario : Scenario
    nodes : int, optional
        Total collocation points N (default ``scenario.solver.nodes``).
    degree : int
        Collocation points per segment (``>= nodes``: one global LGR polynomial).
    warm_start : Solution, optional
        A neighbouring solution: its primal and dual values start IPOPT (warm-start options) on
        its own (already refined) mesh; resampled through its interpolant if the mesh differs.
    refine : bool
        After a cold solve, move segment boundaries onto the control switch times
        (:mod:`optimize.refine`) and re-solve from the first solution (same points, same built
        solver). Not done after a successful warm start, whose mesh is already refined.
    verbose : bool
        Print IPOPT's iteration lines.
    raise_on_failure : bool
        Raise :class:`SolveError` (one line with IPOPT's status) unless the solve is optimal; with
        False the non-optimal :class:`Solution` is returned.
    params : VehicleParams, optional
        Rigid-vehicle physics to use instead of the scenario's (e.g. a pre-loaded aero model);
        the ``[plan]`` flags then add what the plan knows (:func:`starship_mj.planning.plan_model`).
    solver : str
        The NLP solver, one of :data:`SOLVERS`: ``"riccati"`` (the default: our own interior
        point on the stages, in C), ``"ipopt"`` (its cross-check and fallback), ``"fatrop"``;
        see ``docs/optimize.md``.
    scaling : Scaling, optional
        Variable scaling instead of the one derived from the start and end states. A series of
        re-plans from moving starts passes one scaling: the built solver (cached by its
        scaling) and the warm start's multipliers are then reused.
    cold_fallback : bool
        When the warm start fails, try the cold initial guesses too (and refine their solution):
        a failed continuation step is not a proof of infeasibility.
    warm_max_iterations : int, optional
        Iteration limit of the warm-start run alone (default ``[solver] max_iterations``): a
        continuation step from a close neighbour converges in tens of iterations, and one that
        does not is better restarted from the cold guesses (which keep the full limit).
    homotopy : bool
        When the cold guesses were tried and every one failed, solve an easier start (the same one
        :data:`HOMOTOPY_ALTITUDE_FACTOR` times higher) and walk it back down to the real start
        in :data:`HOMOTOPY_STEPS` warm-started solves (:func:`_altitude_homotopy`).
    guess : Trajectory, optional
        A trajectory of this problem's states and controls (e.g. the least-violation one of
        :func:`optimize.elastic.diagnose`), tried as the first cold initial guess (primal values
        only, resampled onto the mesh). With ``cold_fallback`` False and no warm start, the
        Hermite guesses are not tried after it.
    elastic_guess : bool
        When the cold guesses were tried and every one failed, before the homotopy: the
        least-violation problem (:func:`optimize.elastic.diagnose`) from the same Hermite paths;
        where it finds a trajectory with no violation that stays above the ground between the
        collocation points (:func:`plan_above_ground`), solve again from it
        (:func:`_elastic_rescue`).

    fatrop_fallback : bool
        With ``solver="fatrop"`` or ``"riccati"``: when it fails (warm start, cold guesses,
        refinement), solve
        again with IPOPT and all of IPOPT's fallbacks (:func:`_ipopt_fallback`); FATROP then
        skips the altitude homotopy. Without it FATROP runs the homotopy itself.
    hermite_guesses : int, optional
        How many of the cold Hermite guesses to try, in their order (final time times 1, then
        :data:`RETRY_TIME_FACTORS`); default all of them.
    ipopt_extra : dict, optional
        IPOPT options added to every IPOPT run of this call (its fallbacks' own solves
        excepted), over the ``[solver]`` ones: e.g. the envelope's options that let a cold guess
        fail sooner where a violation is confirmed (``docs/envelope.md``). Default none: the
        results do not change.

    Returns
    -------
    Solution
        ``iterations`` and ``solve_time_s`` add up every solver run of this call; ``solver``
        says which solver produced it.
    """
    scenario, model, n, solver, settings = _checked_call(
        scenario, params, solver, nodes, degree, warm_start, hermite_guesses, fatrop_fallback
    )
    p = model.params
    mesh = make_mesh(n, degree)
    x0, xf, derived = boundary_and_scaling(scenario, p)
    scaling = derived if scaling is None else scaling
    warm = warm_start is not None
    problem = NLPProblem.of(scenario)
    builder = functools.partial(_built, model, mesh, scaling, problem, scenario, verbose)
    first_tol = None if (warm or not refine) else PRESOLVE_TOL
    first = (warm, first_tol, warm_max_iterations if warm else None)  # the first NLP's options
    solver, built, nlp, unbuilt = _first_nlp(
        builder, solver, ipopt_extra or {}, fatrop_fallback, first
    )
    settings = {**settings, **unbuilt}
    build_time = nlp.build_time_s if _fresh(nlp) else 0.0
    lbx, ubx = _variable_bounds(nlp, scenario, x0, xf)
    fixed_par = problem_parameters(scenario, model)
    bounds = {"lbx": lbx, "ubx": ubx, "lbg": nlp.lbg, "ubg": nlp.ubg}

    runs = _Runs()
    solution: Solution | None = None
    n_guesses = 0
    if warm_start is not None:
        wmesh, args = _warm_args(nlp, warm_start, mesh)
        solution = runs.run(nlp, wmesh, bounds, fixed_par, args, scenario, degree, "warm start")
        n_guesses += 1
    tried_cold = solution is None or (
        cold_fallback and _may_retry(solution, scenario.solver.max_cpu_s - runs.cpu_s)
    )
    if tried_cold:
        # No warm start, or it failed: the cold initial guesses, on a cold-started solver (the
        # warm options' small barrier parameter suits a start near the optimum only).
        cold = nlp if not warm else built(False, None if not refine else PRESOLVE_TOL)
        if warm:
            build_time += cold.build_time_s if _fresh(cold) else 0.0
        attempts = [] if guess is None else [("given trajectory", _guess_args(cold, guess, mesh))]
        if guess is None or cold_fallback or warm:
            attempts += _cold_guesses(cold, scenario, p, mesh)[:hermite_guesses]
        n_guesses += len(attempts)
        for label, args in attempts:
            solution = runs.run(cold, mesh, bounds, fixed_par, args, scenario, degree, label)
            if not _may_retry(solution, scenario.solver.max_cpu_s - runs.cpu_s):
                break
    assert solution is not None
    if refine and solution.initial_guess != "warm start" and solution.success:
        solution = _refine(solution, runs, built, bounds, fixed_par, scenario, degree, mesh)
        build_time += runs.build_time_s
    solution = dataclasses.replace(
        solution,
        iterations=runs.iterations,
        solve_time_s=runs.time_s,
        solve_cpu_s=runs.cpu_s,
        build_time_s=build_time,
        attempts=runs.count,
        solver_settings={**solution.solver_settings, **settings},
    )
    # The fallbacks' own solves never fall back to IPOPT one by one (the whole call does below).
    options = {
        "nodes": n,
        "degree": degree,
        "params": params,
        "solver": solver,
        "fatrop_fallback": False,
    }
    # With the IPOPT fallback to come, FATROP skips the elastic guess and the homotopy: IPOPT runs
    # its own, from the cold guesses up, and is the more robust of the two on hard starts
    # (docs/optimize.md).
    fatrop_first = solver in ("fatrop", "riccati") and fatrop_fallback
    for fallback, wanted in ((_elastic_rescue, elastic_guess), (_altitude_homotopy, homotopy)):
        # [solver] max_cpu_s bounds these too: each gets what the call has left.
        left_s = scenario.solver.max_cpu_s - solution.solve_cpu_s
        if wanted and not fatrop_first and tried_cold and _may_retry(solution, left_s):
            solution = fallback(solution, scenario, left_s, **options)
    if fatrop_first and not solution.success:
        solution = _ipopt_fallback(
            solution,
            scenario,
            nodes=n,
            degree=degree,
            warm_start=warm_start,
            refine=refine,
            verbose=verbose,
            params=params,
            scaling=scaling,
            cold_fallback=cold_fallback,
            warm_max_iterations=warm_max_iterations,
            homotopy=homotopy,
            guess=guess,
            elastic_guess=elastic_guess,
            hermite_guesses=hermite_guesses,
            ipopt_extra=ipopt_extra,
        )
    if raise_on_failure and not solution.success:
        raise SolveError(
            f"{solution.solver.upper()} did not converge: {solution.return_status} after {runs.iterations} iterations "
            f"in {runs.time_s:.2f} s ({runs.count} run(s) from {n_guesses} initial guess(es); "
            f"{n} nodes)"
        )
    return solution


def _first_nlp(
    builder: Any, solver: str, extra: dict[str, Any], fallback: bool, first: tuple[Any, ...]
) -> tuple[str, Any, BuiltNLP, dict[str, str]]:
    """:func:`solve`'s solver, its NLP builder (``builder`` with the solver and ``extra``) and
    first NLP (``first``: its arguments), and the settings that say why: IPOPT's, before any
    solve, where riccati's C cannot be built here (:func:`_riccati_unavailable`)."""
    built = functools.partial(builder, solver, extra)
    nlp = built(*first)
    unbuilt = _riccati_unavailable(solver, fallback, nlp)
    if unbuilt is None:
        return solver, built, nlp, {}
    built = functools.partial(builder, "ipopt", extra)
    return "ipopt", built, built(*first), {"fallback_from": f"riccati: {unbuilt}"}


def _riccati_unavailable(solver: str, fallback: bool, nlp: BuiltNLP | None = None) -> str | None:
    """Why our interior point cannot run here, when IPOPT may take over (``fallback``), else
    None (docs/optimize.md, "Which solver is the default"). It exists only in C: there is no C
    compiler, or (given its first built ``nlp``) the libraries its solves load cannot be built,
    as the flights fall back to their Python path: a compiler that fails or is killed, a compile
    cache that cannot be written or is full. An interrupt during a compile is no such reason: it
    goes on as an interrupt (a BaseException)."""
    if solver != "riccati" or not fallback:
        return None
    try:
        cbuild.compiler()  # through the module: what a test or a probe patches is seen
        if nlp is not None:
            nlp.solver.load_libraries()
    except (EnvironmentFailure, OSError) as exc:  # the build's (cbuild), or a library's load
        return str(exc)
    return None


def _built(
    model: PlanModel,
    mesh: Mesh,
    scaling: Scaling,
    problem: NLPProblem,
    scenario: Scenario,
    verbose: bool,
    solver: str,
    ipopt_extra: dict[str, Any],
    warm_options: bool,
    tol: float | None = None,
    max_iter: int | None = None,
) -> BuiltNLP:
    """:func:`solve`'s built NLP (cached by its structure and options): the scenario's IPOPT
    options (``warm_options``: a warm start's), ``ipopt_extra`` over them, then a looser ``tol``
    and a smaller ``max_iter`` where given; FATROP's from those where ``solver`` is fatrop."""
    opts = ipopt_options(scenario, verbose=verbose, warm=warm_options)
    opts.update(ipopt_extra)
    if tol is not None:
        opts["tol"] = max(tol, opts["tol"])
    if max_iter is not None:
        opts["max_iter"] = min(int(max_iter), opts["max_iter"])
    if solver == "fatrop":
        fopts = fatrop_options(opts)
        return build_fatrop_nlp(model, mesh, scaling, problem, fatrop_options=fopts)
    if solver == "riccati":
        return build_riccati_nlp(model, mesh, scaling, problem, options=riccati_options(opts))
    return build_nlp(model, mesh, scaling, problem, ipopt_options=opts)


def _checked_call(
    scenario: Scenario,
    params: VehicleParams | None,
    solver: str,
    nodes: int | None,
    degree: int,
    warm_start: Solution | None,
    hermite_guesses: int | None,
    fallback: bool,
) -> tuple[Scenario, PlanModel, int, str, dict[str, str]]:
    """:func:`solve`'s arguments checked before any work: ``(scenario as solved, its planned
    model, nodes, solver, settings to record)``; the scenario records the node count actually
    solved. Our interior point exists only in C: without a compiler, and with the IPOPT
    ``fallback``, the solver is IPOPT and the settings say why (as after a failed run)."""
    if solver not in SOLVERS:
        raise SolveError(f"solver must be one of {SOLVERS}, got {solver!r}")
    # scenario_params: the aero table is read and fitted once per content, not per solve.
    model = plan_model(scenario, params if params is not None else scenario_params(scenario))
    if warm_start is not None:
        _check_warm_layout(warm_start, model.layout.names)
    n = int(nodes if nodes is not None else scenario.solver.nodes)
    if n < 4:
        raise SolveError(f"nodes must be >= 4, got {n}")
    if degree < 1:
        raise SolveError(f"degree must be >= 1, got {degree}")
    if hermite_guesses is not None and hermite_guesses < 1:
        raise SolveError(f"hermite_guesses must be >= 1, got {hermite_guesses}")
    if n != scenario.solver.nodes:  # the recorded scenario says what was solved
        scenario = dataclasses.replace(
            scenario, solver=dataclasses.replace(scenario.solver, nodes=n)
        )
    unavailable = _riccati_unavailable(solver, fallback)
    if unavailable is None:
        return scenario, model, n, solver, {}
    return scenario, model, n, "ipopt", {"fallback_from": f"riccati: {unavailable}"}


def _check_warm_layout(warm_start: Solution, names: tuple[str, ...]) -> None:
    """Refuse, in one line, a warm start whose states are not this problem's (e.g. a plan without
    the mass state warm-starting one with it): its vectors cannot be mapped onto the NLP."""
    n_warm = int(warm_start.trajectory.state.shape[1])
    # A solution read back from its folder has no model: its state count still tells.
    known = warm_start.model is not None
    warm_names = tuple(warm_start.model.layout.names) if warm_start.model is not None else ()
    if n_warm != len(names) or (known and warm_names != tuple(names)):
        has = ", ".join(warm_names) if known else f"{n_warm} states"
        raise ScenarioError(
            f"warm_start has the states ({has}), this problem ({', '.join(names)}): "
            "warm-start from a solution of the same planned model"
        )


def _ipopt_fallback(failed: Solution, scenario: Scenario, **options: Any) -> Solution:
    """FATROP (or the Riccati interior point) failed: the same solve with IPOPT (whatever
    solved before still solves).

    The result records ``solver: ipopt`` and, in its settings, what the first solver ended
    with; the iterations and times add up both solvers' runs.
    """
    retry = solve(scenario, raise_on_failure=False, solver="ipopt", **options)
    settings = dict(retry.solver_settings, fallback_from=f"{failed.solver}: {failed.return_status}")
    return dataclasses.replace(_summed(retry, [failed, retry]), solver_settings=settings)


def _elastic_rescue(
    failed: Solution, scenario: Scenario, left_s: float, **options: Any
) -> Solution:
    """The least-violation trajectory as a last guess of a cold solve that failed.

    The elastic problem always has a solution, so its interior-point iterations do not end in
    a restoration failure as the landing problem's may from the same Hermite path. A trajectory
    it finds with no violation is a landing (to its tolerance); the landing problem is solved
    again from it. Returns ``failed`` (its iterations and times plus the rescue's) otherwise.
    """
    from optimize.elastic import diagnose

    cpu0 = time.process_time()
    found = diagnose(
        _with_cpu_limit(scenario, left_s),
        nodes=options["nodes"],
        degree=options["degree"],
        params=options["params"],
        starts=(1.0, *RETRY_TIME_FACTORS),
        max_iterations=ELASTIC_RESCUE_MAX_ITERATIONS,
        accept=plan_above_ground,
    )
    spent = dataclasses.replace(
        failed,
        iterations=failed.iterations + found.iterations,
        solve_time_s=failed.solve_time_s + found.solve_time_s,
        solve_cpu_s=failed.solve_cpu_s + time.process_time() - cpu0,
    )
    if found.status != "feasible":
        return spent
    if left_s - spent.solve_cpu_s + failed.solve_cpu_s <= 0:
        return spent
    again = solve(
        _with_cpu_limit(scenario, left_s - spent.solve_cpu_s + failed.solve_cpu_s),
        guess=found.trajectory,
        raise_on_failure=False,
        cold_fallback=False,
        homotopy=False,
        elastic_guess=False,
        **options,
    )
    if not plan_above_ground(again.trajectory):
        again = dataclasses.replace(again, status="tunnels", return_status=TUNNELS)
    best = again if again.success else spent
    # The solution records the scenario asked for (its own [solver] limits).
    best = dataclasses.replace(best, scenario=scenario, initial_guess="elastic guess")
    return _summed(best, [spent, again])


def plan_above_ground(trajectory: Trajectory) -> bool:
    """Whether a plan's CM stays above the ground *between* its collocation points as well.

    The transcription bounds the CM at the points only; with few points over a long ``t_f`` a
    converged plan can tunnel through the ground between them (a 150 m start at 200 m/s down
    "lands" so in 376 s on 40 points). Checked on :data:`TUNNEL_SAMPLES` instants of the
    plan's own interpolant, to :data:`TUNNEL_TOL_M`.
    """
    t = np.linspace(0.0, trajectory.t_final_s, TUNNEL_SAMPLES)
    return bool(np.min(trajectory.state_at(t)[:, R_UP]) >= -TUNNEL_TOL_M)


def _altitude_homotopy(
    failed: Solution, scenario: Scenario, left_s: float, **options: Any
) -> Solution:
    """Continuation in the start's altitude: the last fallback of a cold solve that failed.

    Low starts are the hard ones for the Hermite guesses (the optimum may dive to the ground
    first, far from any guess), while the same start higher up solves from them. So: solve the
    start :data:`HOMOTOPY_ALTITUDE_FACTOR` times higher, then the altitudes in between, each warm
    from the previous, ending at the real start (whose solution is then the optimum of the real
    problem, to the same tolerance). Returns ``failed`` if any step fails or the steps use up
    ``left_s`` CPU seconds; iterations and times add up every step.
    """
    h0 = scenario.initial.altitude_m
    spent = [failed]
    last: Solution | None = None
    for k in range(HOMOTOPY_STEPS, -1, -1):
        h = h0 * (1.0 + (HOMOTOPY_ALTITUDE_FACTOR - 1.0) * k / HOMOTOPY_STEPS)
        budget_s = left_s - sum(r.solve_cpu_s for r in spent[1:])
        if budget_s <= 0:
            return _summed(failed, spent)
        step = dataclasses.replace(
            _with_cpu_limit(scenario, budget_s),
            initial=dataclasses.replace(scenario.initial, altitude_m=h),
        )
        # A failing step ends the walk (its own cold guesses would start from nowhere better).
        last = solve(
            step,
            warm_start=last,
            raise_on_failure=False,
            cold_fallback=False,
            homotopy=False,
            elastic_guess=False,
            **options,
        )
        spent.append(last)
        if not last.success:
            return _summed(failed, spent)
    assert last is not None
    return _summed(
        dataclasses.replace(
            last,
            scenario=scenario,  # the scenario asked for (its own [solver] limits)
            initial_guess=f"altitude homotopy from {HOMOTOPY_ALTITUDE_FACTOR * h0:.4g} m",
        ),
        spent,
    )


def _summed(solution: Solution, runs: list[Solution]) -> Solution:
    """``solution`` with the iterations, times and attempts of all ``runs`` added up."""
    return dataclasses.replace(
        solution,
        iterations=sum(r.iterations for r in runs),
        solve_time_s=sum(r.solve_time_s for r in runs),
        solve_cpu_s=sum(r.solve_cpu_s for r in runs),
        build_time_s=sum(r.build_time_s for r in runs),
        attempts=sum(r.attempts for r in runs),
    )


def _cold_guesses(
    nlp: BuiltNLP, scenario: Scenario, p: VehicleParams, mesh: Mesh
) -> list[tuple[str, dict[str, Any]]]:
    """The cold initial guesses, in order: Hermite paths over the guessed t_f times each factor."""
    t_guess = time_guess_s(scenario)
    out = []
    for factor in (1.0, *RETRY_TIME_FACTORS):
        xg, ug = initial_guess(scenario, p, mesh, t_guess * factor)
        w0 = _scaled_vector(nlp, xg, ug, t_guess * factor)
        out.append((f"hermite t_f={t_guess * factor:.3g} s", {"x0": w0}))
    return out


def _guess_args(nlp: BuiltNLP, guess: Trajectory, mesh: Mesh) -> dict[str, Any]:
    """A given trajectory as the scaled start vector (its interpolant resampled onto ``mesh``)."""
    if guess.state.shape[1] != nlp.layout.n_states:
        raise SolveError(
            f"guess has {guess.state.shape[1]} states, the problem {nlp.layout.n_states}"
        )
    tf = guess.t_final_s
    t = mesh.s * tf
    return {"x0": _scaled_vector(nlp, guess.state_at(t), guess.control_at(t[:-1]), tf)}


def _may_retry(solution: Solution, left_s: float) -> bool:
    """Whether another initial guess may help: not converged, not a hard stop, time left.

    [solver] max_cpu_s bounds the whole call, not each run, in *CPU* seconds of this process
    (as IPOPT's own ``max_cpu_time``): a loaded machine stretches the wall time, never a
    verdict. ``left_s``: what the call has left of it.
    """
    return not solution.success and solution.return_status not in NO_RETRY_STATUSES and left_s > 0


def _with_cpu_limit(scenario: Scenario, cpu_s: float) -> Scenario:
    """``scenario`` with ``[solver] max_cpu_s`` = ``cpu_s`` (a fallback's share of the call)."""
    return dataclasses.replace(
        scenario, solver=dataclasses.replace(scenario.solver, max_cpu_s=cpu_s)
    )


def _refine(
    first: Solution,
    runs: _Runs,
    built: Any,
    bounds: dict[str, np.ndarray],
    fixed_par: list[float],
    scenario: Scenario,
    degree: int,
    mesh: Mesh,
) -> Solution:
    """Switch-aligned re-solves from the loose first solve, ending at [solver] tolerance.

    Each pass (at most :data:`MAX_REFINE_PASSES`, :data:`RATE_LIMITED_REFINE_PASSES` when a
    control's rate is limited) moves the segment boundaries onto the switch times of the previous solution and
    re-solves warm (same built solver, new segment-length parameters). If the boundaries no
    longer move, one warm pass on the same mesh still brings the loose first solve to full
    tolerance. A failed warm pass falls back to a cold full-tolerance solve on the first mesh.
    """
    solution, converged = first, False
    passes = RATE_LIMITED_REFINE_PASSES if first.plan.rate_limited else MAX_REFINE_PASSES
    for _ in range(passes):
        lengths = aligned_lengths(mesh.segment_sizes, switch_times(solution) / solution.t_final_s)
        current = solution_mesh_lengths(solution)
        moved = np.max(np.abs(np.cumsum(lengths) - np.cumsum(current))) > REFINE_SHIFT_TOL
        if not moved:
            if converged:
                break
            lengths = current
        new_mesh = mesh_with_lengths(mesh.segment_sizes, lengths)
        wnlp = built(True)
        runs.build_time_s += wnlp.build_time_s if _fresh(wnlp) else 0.0
        args = _warm_args(wnlp, solution, new_mesh)[1]
        label = first.initial_guess
        attempt = runs.run(wnlp, new_mesh, bounds, fixed_par, args, scenario, degree, label)
        if not attempt.success:
            break
        solution = attempt
        converged = True
        if not moved:
            break
    if converged:
        return solution
    cnlp = built(False)
    runs.build_time_s += cnlp.build_time_s if _fresh(cnlp) else 0.0
    first_mesh = mesh_with_lengths(mesh.segment_sizes, solution_mesh_lengths(first))
    args = {"x0": first.nlp_vectors["w"]}
    return runs.run(cnlp, first_mesh, bounds, fixed_par, args, scenario, degree, "fallback")


def solution_mesh_lengths(sol: Solution) -> np.ndarray:
    """Segment lengths in normalised time of a solution's mesh."""
    return np.diff(sol.trajectory.segment_bounds_s) / sol.t_final_s


class _Runs:
    """Runs IPOPT and adds up iterations and time over the runs of one solve() call."""

    def __init__(self) -> None:
        self.iterations = 0
        self.time_s = 0.0
        self.cpu_s = 0.0
        self.count = 0
        self.build_time_s = 0.0

    def run(
        self,
        nlp: BuiltNLP,
        mesh: Mesh,
        bounds: dict[str, np.ndarray],
        fixed_par: list[float],
        args: dict[str, Any],
        scenario: Scenario,
        degree: int,
        label: str,
    ) -> Solution:
        par = np.concatenate([fixed_par, mesh.segment_lengths])
        t0, cpu0 = time.perf_counter(), time.process_time()
        raised = False
        if nlp.stages is not None:  # FATROP: primal start only (it takes no dual warm start)
            try:
                result = nlp.stages.call(nlp.solver, par, bounds, args["x0"], warm_duals(nlp, args))
            except RuntimeError:  # FATROP raises on a numerical breakdown: a failed run
                result, raised = nlp.stages.unsolved(args["x0"], nlp.lbg.size), True
        else:
            result = nlp.solver(p=par, **bounds, **args)
        # CasADi swallows an interrupt raised while IPOPT runs (the run ends as
        # NonIpopt_Exception_Thrown): re-raise it here, so it is never retried as a failure.
        interrupts.check()
        elapsed = time.perf_counter() - t0
        # Process CPU time: what [solver] max_cpu_s bounds (_may_retry), whatever the load.
        self.cpu_s += time.process_time() - cpu0
        stats = {} if raised else nlp.solver.stats()
        iters = int(stats.get("iter_count", 0))
        self.iterations += iters
        self.time_s += elapsed
        self.count += 1
        return_status = str(stats.get("return_status", "unknown"))
        if nlp.solver_name == "fatrop":  # FATROP reports a return flag; 0 is converged
            flag = "exception" if raised else return_status
            return_status = "Solve_Succeeded" if stats.get("success") else f"FATROP_flag_{flag}"
        status = "optimal" if return_status == "Solve_Succeeded" else return_status
        solution = _extract(
            nlp,
            mesh,
            scenario,
            degree,
            result,
            par,
            status=status,
            return_status=return_status,
            iterations=iters,
            build_time_s=0.0,
            solve_time_s=elapsed,
            guess=label,
            attempts=1,
        )
        return dataclasses.replace(solution, refined=not _is_uniform(mesh))


# The ids of the built NLPs alive and already used. BuiltNLP compares by value (an unhashable
# dataclass), hence ids; each one leaves the set when its NLP is collected, so a new NLP built
# later at a recycled address counts as fresh, and the set never outgrows the NLP caches.
_SEEN: set[int] = set()


def _fresh(nlp: BuiltNLP) -> bool:
    """True the first time a built NLP is used (its build time belongs to this solve)."""
    key = id(nlp)
    if key in _SEEN:
        return False
    _SEEN.add(key)
    weakref.finalize(nlp, _SEEN.discard, key)
    return True


def _variable_bounds(
    nlp: BuiltNLP, scenario: Scenario, x0: np.ndarray, xf: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    lay, sc, n = nlp.layout, nlp.scaling, nlp.layout.n_nodes
    xs = np.array(sc.state)
    xl = np.full((n + 1, lay.n_states), -np.inf)
    xu = np.full((n + 1, lay.n_states), np.inf)
    # The CM never goes below the ground (always on; [constraints] ground_clearance adds the
    # whole hull). Without it a too-fast start "lands" by diving underground and back.
    xl[:, R_UP] = 0.0
    xl[0] = xu[0] = x0 / xs
    xl[-1, BASE_SLICE] = xu[-1, BASE_SLICE] = xf[BASE_SLICE] / xs[BASE_SLICE]
    if nlp.model.has_mass:
        # Burnt, never refilled: between the dry mass (or empty) and the initial mass; the
        # final mass is free (its costate ends at 0 unless the dry mass binds).
        xl[1:, MASS] = nlp.model.dry_mass_kg / xs[MASS]
        xu[1:, MASS] = x0[MASS] / xs[MASS]
    v = scenario.vehicle
    g = math.radians(v.gimbal_max_deg)
    ul = np.tile([v.throttle_min / sc.control[0], -g / sc.control[1]], (n, 1))
    uu = np.tile([v.throttle_max / sc.control[0], g / sc.control[1]], (n, 1))
    tl, tu = T_FINAL_MIN_S / sc.time_s, T_FINAL_MAX_S / sc.time_s
    return lay.join(xl, ul, tl), lay.join(xu, uu, tu)


def _scaled_vector(nlp: BuiltNLP, x: np.ndarray, u: np.ndarray, tf: float) -> np.ndarray:
    sc = nlp.scaling
    return nlp.layout.join(x / np.array(sc.state), u / np.array(sc.control), tf / sc.time_s)


def _warm_args(nlp: BuiltNLP, prev: Solution, mesh: Mesh) -> tuple[Mesh, dict[str, Any]]:
    """Start values from a previous solution, and the mesh to run on.

    Same point counts and scaling: the previous mesh and all its primal/dual values. Otherwise
    the previous interpolant resampled onto ``mesh`` (primal only).
    """
    vec = prev.nlp_vectors
    same = (
        np.array_equal(prev.trajectory.segment_sizes, mesh.segment_sizes)
        and tuple(vec["scaling_state"]) == nlp.scaling.state
        and tuple(vec["scaling_control"]) == nlp.scaling.control
        and float(vec["scaling_time"][0]) == nlp.scaling.time_s
        and vec["lam_g"].size == nlp.lbg.size
    )
    if same and np.allclose(mesh.segment_lengths, solution_mesh_lengths(prev), atol=1e-12):
        return mesh, {"x0": vec["w"], "lam_g0": vec["lam_g"], "lam_x0": vec["lam_x"]}
    if same and _is_uniform(mesh):
        prev_mesh = mesh_with_lengths(mesh.segment_sizes, solution_mesh_lengths(prev))
        return prev_mesh, {"x0": vec["w"], "lam_g0": vec["lam_g"], "lam_x0": vec["lam_x"]}
    if not same and _is_uniform(mesh) and prev.success:
        # Another node count: put the new segment boundaries on the previous switch times.
        switches = switch_times(prev) / prev.t_final_s
        mesh = mesh_with_lengths(mesh.segment_sizes, aligned_lengths(mesh.segment_sizes, switches))
    x, u, tf = _resample(prev, mesh)
    args: dict[str, Any] = {"x0": _scaled_vector(nlp, x, u, tf)}
    if same:  # same structure: the multipliers are a fair start on a nearby mesh
        args.update(lam_g0=vec["lam_g"], lam_x0=vec["lam_x"])
    return mesh, args


def _is_uniform(mesh: Mesh) -> bool:
    sizes = mesh.segment_sizes
    return bool(np.allclose(mesh.segment_lengths, sizes / sizes.sum(), atol=1e-12))


def _extract(
    nlp: BuiltNLP,
    mesh: Mesh,
    scenario: Scenario,
    degree: int,
    result: dict[str, Any],
    par: np.ndarray,
    **info: Any,
) -> Solution:
    lay, sc = nlp.layout, nlp.scaling
    n = lay.n_nodes
    w = np.asarray(result["x"]).ravel()
    lam_g = np.asarray(result["lam_g"]).ravel()
    lam_x = np.asarray(result["lam_x"]).ravel()
    xs_, us_, tfs = lay.split(w)
    xs = np.array(sc.state)
    us = np.array(sc.control)
    x = xs_ * xs
    u = us_ * us
    tf = tfs * sc.time_s
    # Covector mapping (docs/optimize.md): Lagrangian term lam . (D X - h/2 f) / scale gives
    # lambda_i = -lam_i / (scale * w_i) with w_i the LGR weight on [-1, 1) of point i.
    lam_def = lam_g[: lay.n_defects].reshape(n, lay.n_states)
    costate = -lam_def / (xs[None, :] * mesh.lgr_weights[:, None])
    _, lam_u, _ = lay.split(lam_x)
    mu = lam_u / (us[None, :] * (tf * mesh.quad_weights)[:, None])
    f = nlp.model.rhs_array(x[:-1], u)
    running = 0.5 * plan_running_cost(x[:-1, R_NORTH], u[:, 0], u[:, 1], par, nlp.pad_cost)
    ham = running + np.sum(costate * f, axis=1)
    t = mesh.s * tf
    if not np.all(np.diff(t) > 0):  # a failed solve can end at a degenerate t_f
        t = mesh.s * max(tf, T_FINAL_MIN_S)
    traj = Trajectory(time_s=t, state=x, control=u, segment_sizes=mesh.segment_sizes.copy())
    settings = {
        "transcription": "LGR segments",
        "degree": degree,
        "scaling": {"state": list(sc.state), "control": list(sc.control), "time_s": sc.time_s},
        nlp.solver_name: {k: v for k, v in nlp.options.items()},
        "ground_clearance": nlp.ground_clearance,
        "glide_slope": nlp.glide_slope,
        "approach": nlp.approach,
        "pad_cost": nlp.pad_cost,
        "rate_limited": {"throttle": nlp.rate_limited[0], "gimbal": nlp.rate_limited[1]},
    }
    return Solution(
        status=info["status"],
        return_status=info["return_status"],
        iterations=info["iterations"],
        build_time_s=info["build_time_s"],
        solve_time_s=info["solve_time_s"],
        trajectory=traj,
        cost=float(np.asarray(result["f"]).ravel()[0]),
        costate=costate,
        hamiltonian=ham,
        control_bound_multipliers=mu,
        scenario=scenario,
        params=nlp.model.params,
        model=nlp.model,
        degree=degree,
        solver_settings=settings,
        nlp_vectors={
            "w": w,
            "lam_g": lam_g,
            "lam_x": lam_x,
            "scaling_state": np.array(sc.state),
            "scaling_control": np.array(sc.control),
            "scaling_time": np.array([sc.time_s]),
        },
        initial_guess=info["guess"],
        attempts=info["attempts"],
        solver=nlp.solver_name,
    )
