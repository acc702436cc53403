"""What else might make the 100-node seed solve faster: IPOPT options, and SQP on the stages.

Three tables, from one run (the machine may be loaded: CPU times, medians, ratios):

0. **Where the seed solve goes**, for IPOPT and FATROP, each on CasADi's virtual machine and
   with every function compiled to C (``--profile``; :func:`optimize.compiled.compiled_nlpsol`):
   per solver run of ``optimize.solve`` (the presolve, then the refined solve), its iterations,
   CPU, the NLP function evaluations' CPU (the solver's ``t_proc_nlp_*``) and the rest (the
   solver and its linear algebra: IPOPT + MUMPS, or FATROP's Riccati recursion), in all and per
   iteration; then what ``solve`` spends outside the runs (guesses, refinement, extraction of
   costates and Hamiltonian).
1. **IPOPT options** that should keep the answer: each variant of ``BASE_IPOPT_OPTIONS``
   solves the seed (``optimize.solve``: presolve + refined solve, NLP cached), round robin;
   printed: CPU median, iterations, and ``t_f`` / cost against the seed's pins (relative).
2. **SQP** (CasADi ``sqpmethod``, exact Hessian, its line search) on the stage-ordered NLP of
   :func:`optimize.stages.stage_nlp` on the seed's refined mesh, with the QP solvers ``qrqp``
   (sparse active set) and ``hpipm`` (Riccati interior point; ``N``, ``nx``, ``nu``, ``ng`` from
   the stage layout), each with a convexification of the indefinite Lagrangian Hessian
   (``regularize``, ``eigen-clip``): started from IPOPT's optimum (primal only), then re-solved
   warm (its own primal and dual values) from a start moved 3 m up and 2 m north, the MPC's
   case. Beside them IPOPT's warm re-solve of that start on the same mesh
   (:class:`optimize.replan.Replanner`, what the MPC runs), and before them that re-plan from
   three moved starts under variants of ``WARM_IPOPT_OPTIONS``.

    python bench/solve_options.py [--rounds 4] [--sqp-max-iter 50] [--skip-sqp]
        [--profile ipopt "ipopt, all C" fatrop "fatrop, all C"] [--only-profile]

docs/optimize.md, "Solve time against the targets", quotes a run of this script.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402
from solve_scaling import neighbour  # noqa: E402

import optimize  # noqa: E402
from optimize import problem as problem_module  # noqa: E402
from optimize import stages, transcription  # noqa: E402
from optimize.replan import Replanner  # noqa: E402
from optimize.solve import (  # noqa: E402
    WARM_IPOPT_OPTIONS,
    _variable_bounds,
    boundary_and_scaling,
    problem_parameters,
    solution_mesh_lengths,
)
from optimize.transcription import Layout, NLPProblem, build_nlp, mesh_with_lengths  # noqa: E402
from starship_mj.physics import scenario_params  # noqa: E402
from starship_mj.planning import plan_model  # noqa: E402
from starship_mj.scenario import Scenario, default_scenario  # noqa: E402

# The seed's pins (tests/test_optimize.py): what an option must not move beyond 1e-7 relative.
SEED_T_FINAL_S = 8.846498434162504
SEED_COST = 1.4893120811112717
VARIANTS: dict[str, dict[str, Any]] = {
    "today": {},
    "MUMPS without scaling": {"mumps_permuting_scaling": 0, "mumps_scaling": 0},
    "no NLP scaling": {"nlp_scaling_method": "none"},
    "mu_oracle probing": {"mu_oracle": "probing"},
    "mu_oracle loqo": {"mu_oracle": "loqo"},
    "MUMPS ordering auto": {"mumps_pivot_order": 7},
    "MUMPS ordering AMF": {"mumps_pivot_order": 2},
    "MUMPS ordering AMD": {"mumps_pivot_order": 0},
    "monotone mu": {"mu_strategy": "monotone"},
    "SPRAL": {"linear_solver": "spral"},
}


# The solver runs profiled in table 0: (solver, every function compiled to C).
PROFILED = {
    "ipopt": ("ipopt", False),
    "ipopt, all C": ("ipopt", True),
    "fatrop": ("fatrop", False),
    "fatrop, all C": ("fatrop", True),
}


def profile_rows(scenario: Scenario, rounds: int, kinds: list[str]) -> None:
    """Table 0: per solver run of the seed solve, where its CPU goes, in all and per iteration."""
    print(
        f"{'seed solve':24s} {'iter':>5s} {'CPU ms':>7s} {'solver':>7s} {'f evals':>8s} "
        f"{'solver-f':>9s} {'extract':>8s} {'f/iter':>7s} {'rest/iter':>9s}"
    )
    for kind in kinds:
        solver, in_c = PROFILED[kind]
        transcription.COMPILED = in_c and solver == "ipopt"
        stages.STAGE_COMPILED = in_c and solver == "fatrop"
        try:
            per_round, totals = _profiled(scenario, rounds, solver)
        finally:
            transcription.COMPILED = stages.STAGE_COMPILED = False
        for k, first in enumerate(per_round[0]):
            cpu, solver_s, ev = (statistics.median(r[k][i] for r in per_round) for i in (1, 2, 3))
            name = f"{kind}: {'presolve' if k == 0 else f'refined {k}'}"
            it = max(first[0], 1)
            print(
                f"{name:24s} {first[0]:5d} {cpu * 1e3:7.1f} {solver_s * 1e3:7.1f} "
                f"{ev * 1e3:8.1f} {(solver_s - ev) * 1e3:9.1f} {(cpu - solver_s) * 1e3:8.1f} "
                f"{ev / it * 1e3:7.2f} {(solver_s - ev) / it * 1e3:9.2f}"
            )
        inside = statistics.median(sum(x[1] for x in r) for r in per_round)
        total = statistics.median(totals)
        print(
            f"{kind}: solve() in all {total * 1e3:.1f} ms CPU, outside the runs "
            f"{(total - inside) * 1e3:.1f} ms"
        )


def _profiled(scenario: Scenario, rounds: int, solver: str) -> tuple[list, list]:
    """Per round, (iterations, CPU s, solver's t_proc_total s, its function evaluations s) of
    each run of ``optimize.solve``; and each round's whole CPU (NLPs built first)."""
    solve_module = sys.modules["optimize.solve"]
    runs: list[tuple[int, float, float, float]] = []
    run = solve_module._Runs.run

    def timed(self: Any, nlp: Any, *args: Any) -> Any:
        c0 = time.process_time()
        out = run(self, nlp, *args)
        stats = nlp.solver.stats()
        evals = sum(v for k, v in stats.items() if k.startswith("t_proc_nlp_"))
        cpu = time.process_time() - c0
        runs.append((out.iterations, cpu, float(stats["t_proc_total"]), evals))
        return out

    optimize.solve(scenario, solver=solver)  # built (and compiled, the first time)
    totals, per_round = [], []
    solve_module._Runs.run = timed
    try:
        for _ in range(rounds):
            runs.clear()
            c0 = time.process_time()
            optimize.solve(scenario, solver=solver)
            totals.append(time.process_time() - c0)
            per_round.append(list(runs))
    finally:
        solve_module._Runs.run = run
    return per_round, totals


def option_rows(scenario: Scenario, rounds: int) -> None:
    base = dict(problem_module.BASE_IPOPT_OPTIONS)
    cpu: dict[str, list[float]] = {name: [] for name in VARIANTS}
    last: dict[str, optimize.Solution] = {}
    try:
        for k in range(rounds + 1):
            for name, extra in VARIANTS.items():
                problem_module.BASE_IPOPT_OPTIONS.clear()
                problem_module.BASE_IPOPT_OPTIONS.update(base, **extra)
                c0 = time.process_time()
                last[name] = optimize.solve(scenario, raise_on_failure=False)
                if k:  # round 0 builds each variant's NLP
                    cpu[name].append(time.process_time() - c0)
    finally:
        problem_module.BASE_IPOPT_OPTIONS.clear()
        problem_module.BASE_IPOPT_OPTIONS.update(base)
    ref = statistics.median(cpu["today"])
    print(
        f"{'IPOPT variant':24s} {'CPU ms':>7s} {'ratio':>6s} {'iter':>5s} {'d t_f':>8s} {'d cost':>8s}"
    )
    for name, sol in last.items():
        ms = statistics.median(cpu[name])
        dt = abs(sol.t_final_s / SEED_T_FINAL_S - 1.0)
        dc = abs(sol.cost / SEED_COST - 1.0)
        flag = "" if sol.success else f"  {sol.return_status}"
        print(
            f"{name:24s} {ms * 1e3:7.1f} {ms / ref:6.2f} {sol.iterations:5d} {dt:8.1e} "
            f"{dc:8.1e}{flag}"
        )


def warm_option_rows(scenario: Scenario, plan: optimize.Solution) -> None:
    """The MPC's warm re-plan (:class:`Replanner`) from three moved starts under variants of
    ``WARM_IPOPT_OPTIONS`` (initial barrier parameter, bound pushes): iterations and CPU."""
    base = dict(WARM_IPOPT_OPTIONS)
    moves = ((3.0, 2.0), (10.0, -5.0), (-5.0, 8.0))  # (up, north) m
    print(
        "warm re-plan variant        "
        + "  ".join(f"{dz:+.0f} m up {dn:+.0f} m N" for dz, dn in moves)
    )
    try:
        for mu, push in ((1e-4, 1e-6), (1e-6, 1e-6), (1e-8, 1e-6), (1e-4, 1e-9), (1e-6, 1e-9)):
            WARM_IPOPT_OPTIONS.update(
                mu_init=mu,
                warm_start_bound_push=push,
                warm_start_slack_bound_push=push,
                warm_start_mult_bound_push=push,
            )
            replanner = Replanner(scenario, plan, scenario_params(scenario), _scaling(scenario))
            cells = []
            for dz, dn in moves:
                start = boundary_and_scaling(neighbour(scenario, dz, dn), replanner.model.params)[0]
                replanner.solve(start[:6], plan)
                c0 = time.process_time()
                r = replanner.solve(start[:6], plan)
                ms = (time.process_time() - c0) * 1e3
                cells.append(f"{r.iterations:2d} it {ms:5.1f} ms{'' if r.success else ' FAIL'}")
            print(f"mu_init {mu:.0e}, pushes {push:.0e}  " + "  ".join(f"{c:16s}" for c in cells))
    finally:
        WARM_IPOPT_OPTIONS.clear()
        WARM_IPOPT_OPTIONS.update(base)


def _stage_problem(scenario: Scenario, plan: optimize.Solution) -> dict[str, Any]:
    """The stage NLP on the plan's mesh, its maps, parameters and the bounds of two starts."""
    model = plan_model(scenario, scenario_params(scenario))
    mesh = mesh_with_lengths(plan.trajectory.segment_sizes, solution_mesh_lengths(plan))
    x0, xf, scaling = boundary_and_scaling(scenario, model.params)
    problem = NLPProblem.of(scenario)
    layout = Layout(mesh.n_nodes, problem.n_path, model.layout.size)
    nlp, maps = stages.stage_nlp(model, mesh, scaling, layout, problem)
    ipopt_nlp = build_nlp(
        model, mesh, scaling, problem, ipopt_options={"print_level": 0, "sb": "yes"}
    )

    def bounds(s: Scenario) -> tuple[np.ndarray, np.ndarray]:
        a, b, _ = boundary_and_scaling(s, model.params)
        return maps.bounds(*_variable_bounds(ipopt_nlp, s, a, b))

    par = np.concatenate([problem_parameters(scenario, model), mesh.segment_lengths])
    sizes = [int(d) for d in mesh.segment_sizes]
    n_x = model.layout.size + 1 + sum(problem.limits(model))
    nu = [2 * d + model.layout.size * (d - 1) for d in sizes]
    ng_rows = _path_rows_per_stage(sizes, model.layout.size, problem, model)
    assert n_x * len(sizes) + sum(ng_rows) == maps.lbg.size
    return {
        "nlp": nlp,
        "maps": maps,
        "par": par,
        "x_plan": maps.to_stages @ plan.nlp_vectors["w"],
        "bounds": bounds,
        "hpipm": {"N": len(sizes), "nx": [n_x] * (len(sizes) + 1), "nu": [*nu, 0], "ng": ng_rows},
        "t_index": model.layout.size,
        "time_scale_s": scaling.time_s,
    }


def _path_rows_per_stage(sizes: list[int], n_st: int, problem: NLPProblem, model: Any) -> list[int]:
    """Path rows of each stage (optimize/stages.py's order): interior integral rows, control
    continuity, the points' path rows, the Bernstein rate rows; then the end point's path."""
    n_r = sum(problem.limits(model))
    rows = [n_st * (d - 1) + n_r + problem.n_path * d + 2 * n_r * (d - 1) for d in sizes]
    return [*rows, problem.n_path]


def sqp_rows(scenario: Scenario, plan: optimize.Solution, max_iter: int) -> None:
    sp = _stage_problem(scenario, plan)
    near = neighbour(scenario)
    lb1, ub1 = sp["bounds"](scenario)
    lb2, ub2 = sp["bounds"](near)
    maps = sp["maps"]
    g_bounds = {"lbg": maps.lbg, "ubg": maps.ubg}
    replanner = Replanner(scenario, plan, scenario_params(scenario), _scaling(scenario))
    start = boundary_and_scaling(near, replanner.model.params)[0][:6]
    replanner.solve(start, plan)
    c0 = time.process_time()
    re = replanner.solve(start, plan)
    ip_ms = (time.process_time() - c0) * 1e3
    print(
        f"IPOPT warm re-solve of the moved start, same mesh (Replanner): {ip_ms:.1f} ms CPU, "
        f"{re.iterations} iterations, t_f {re.t_final_s:.9f} s"
    )
    qp_opts = {
        "qrqp": {"print_iter": False, "print_header": False, "print_info": False},
        "hpipm": {**sp["hpipm"], "hpipm": {"mode": "robust", "iter_max": 100}},
    }
    print(f"{'SQP':26s} {'start':10s} {'CPU ms':>8s} {'iter':>5s} {'status':28s} {'t_f s':>12s}")
    for qp, qopt in qp_opts.items():
        for conv in ("regularize", "eigen-clip"):
            opts = {
                "qpsol": qp,
                "qpsol_options": {**qopt, "error_on_fail": False},
                "convexify_strategy": conv,
                "max_iter": max_iter,
                "tol_pr": 1e-8,
                "tol_du": 1e-8,
                "print_header": False,
                "print_iteration": False,
                "print_status": False,
                "print_time": False,
            }
            label = f"{qp} + {conv}"
            try:
                solver = ca.nlpsol("sqp", "sqpmethod", sp["nlp"], opts)
            except RuntimeError as exc:
                print(f"{label:26s} does not build: {str(exc).splitlines()[-1][:80]}")
                continue
            x0: dict[str, Any] = {"x0": sp["x_plan"]}
            for start_label, (lb, ub) in (("optimum", (lb1, ub1)), ("moved", (lb2, ub2))):
                c0 = time.process_time()
                try:
                    r = solver(p=sp["par"], lbx=lb, ubx=ub, **g_bounds, **x0)
                    stats = solver.stats()
                    status = str(stats.get("return_status"))
                    iters = int(stats.get("iter_count", -1))
                except RuntimeError as exc:  # CasADi 3.8.2: a failed QP leaves no status
                    r, status, iters = None, f"error: {str(exc).splitlines()[-1][:20]}", -1
                ms = (time.process_time() - c0) * 1e3
                tf = float(r["x"][sp["t_index"]]) * sp["time_scale_s"] if r is not None else np.nan
                print(f"{label:26s} {start_label:10s} {ms:8.1f} {iters:5d} {status:28s} {tf:12.9f}")
                if r is None:
                    break
                x0 = {"x0": r["x"], "lam_g0": r["lam_g"], "lam_x0": r["lam_x"]}


def _scaling(scenario: Scenario) -> Any:
    return boundary_and_scaling(scenario, plan_model(scenario, scenario_params(scenario)).params)[2]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--sqp-max-iter", type=int, default=50)
    ap.add_argument("--skip-sqp", action="store_true")
    ap.add_argument(
        "--profile",
        nargs="+",
        choices=tuple(PROFILED),
        default=["ipopt", "ipopt, all C", "fatrop"],
        help="solver runs of table 0 ('fatrop, all C' compiles ~3 min the first time)",
    )
    ap.add_argument("--only-profile", action="store_true", help="table 0 alone")
    args = ap.parse_args()
    scenario = default_scenario()
    print(f"# seed, 100 nodes, {os.cpu_count()} CPUs, load avg {os.getloadavg()[0]:.1f}")
    profile_rows(scenario, args.rounds, args.profile)
    if args.only_profile:
        return 0
    option_rows(scenario, args.rounds)
    plan = optimize.solve(scenario)
    warm_option_rows(scenario, plan)
    if not args.skip_sqp:
        sqp_rows(scenario, plan, args.sqp_max_iter)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
