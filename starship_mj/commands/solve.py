"""``starship-mj solve``: optimal landing by LGR collocation + IPOPT, audited, written to DIR."""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import time
from pathlib import Path
from typing import Any

from starship_mj.defaults import DEFAULT_SOLVER, SOLVERS
from starship_mj.errors import ScenarioError, SolveError
from starship_mj.outputs import claim_output_folder, publish, read_manifest, remove_outputs
from starship_mj.scenario import resolve_scenario_arg


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--scenario",
        metavar="FILE|PRESET",
        help="scenario TOML or preset (seed, realistic; default: seed)",
    )
    parser.add_argument(
        "--nodes", type=int, metavar="N", help="total collocation points (default [solver] nodes)"
    )
    parser.add_argument(
        "--degree",
        type=int,
        default=None,
        metavar="D",
        help="collocation points per segment (default 4; >= N gives one global polynomial)",
    )
    parser.add_argument("--out", required=True, metavar="DIR", help="solution folder to write")
    parser.add_argument("--verbose", action="store_true", help="show IPOPT's iteration lines")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    parser.add_argument(
        "--solver",
        choices=SOLVERS,
        default=DEFAULT_SOLVER,
        help=f"NLP solver (default {DEFAULT_SOLVER}; riccati: our own interior point on the "
        "stages, its iteration and evaluations in C with Riccati steps; ipopt: IPOPT with MUMPS, "
        "the cross-check; fatrop: the stage-structured solver; riccati and fatrop fall back to "
        "IPOPT; docs/optimize.md)",
    )
    parser.add_argument(
        "--elastic",
        action="store_true",
        help="if the start cannot land, also solve the least-violation problem and write "
        "diagnosis.json/.npz/.png (the exit code stays 3)",
    )


# The elastic diagnosis' outputs (never beside a solution.json: a new solution removes them).
DIAGNOSIS_FILES = ("diagnosis.json", "diagnosis.npz", "diagnosis.png")


def run(args: argparse.Namespace) -> int:
    scenario = resolve_scenario_arg(args.scenario)
    if args.nodes is not None:
        if not 4 <= args.nodes <= 20000:
            raise ScenarioError(f"--nodes: must be in [4, 20000], got {args.nodes}")
        scenario = dataclasses.replace(
            scenario, solver=dataclasses.replace(scenario.solver, nodes=args.nodes)
        )
    if args.degree is not None and args.degree < 1:
        raise ScenarioError(f"--degree: must be >= 1, got {args.degree}")
    # The engines load once the arguments are known good (docs/architecture.md, "Start-up").
    import optimize
    from optimize.audit import audit
    from optimize.transcription import DEFAULT_DEGREE
    from starship_mj.physics import params_from_scenario
    from starship_mj.results import AERO_TABLE_COPY, SOLUTION_JSON, SOLUTION_NPZ, save_solution

    degree = DEFAULT_DEGREE if args.degree is None else args.degree
    params = params_from_scenario(scenario)  # a bad aero table fails here, before any work
    out = claim_output_folder(args.out)
    n = scenario.solver.nodes
    print(f"solve: scenario {scenario.name!r}, {n} nodes (LGR segments of {degree}); building NLP")
    t0 = time.perf_counter()
    try:
        sol = optimize.solve(
            scenario, degree=degree, verbose=args.verbose, params=params, solver=args.solver
        )
    except SolveError:
        # Leave no file that claims success: a stale solution from an earlier run goes away (an
        # interrupt is not a failure and leaves the folder as it was).
        remove_outputs(out)
        if args.elastic:
            _write_diagnosis(scenario, degree, params, out, plots=not args.no_plots)
        raise
    print(
        f"solve: {sol.status} in {sol.iterations} iterations; "
        f"build {sol.build_time_s * 1e3:.0f} ms, {sol.solver.upper()} "
        f"{sol.solve_time_s * 1e3:.0f} ms; "
        f"t_f = {sol.t_final_s:.4f} s, cost = {sol.cost:.6g}"
    )
    fallback = sol.solver_settings.get("fallback_from")
    if fallback:  # another solver's answer: say so (solution.json records it too)
        print(f"solve: {sol.solver.upper()} solved it after {fallback}")
    report = audit(sol)
    print(
        f"solve: audit max|H| = {report.hamiltonian_max_abs:.2e} (target "
        f"{report.hamiltonian_target:g}), KKT sign violations {report.kkt_sign_violations}"
    )
    if not report.hamiltonian_ok and sol.plan.rate_limited:
        print(
            "solve: note: with control-rate limits H = L + lambda . f need not vanish (the limits "
            "scale with t_f; docs/optimize.md), so max|H| is reported, not judged"
        )
    elif not report.hamiltonian_ok:
        print(
            "solve: warning: max|H| is above the audit's target; the mesh may be too coarse "
            "(try more --nodes)"
        )
    summary = sol.summary()
    summary["audit"] = report.to_dict()
    table = scenario.aero_table_path()
    before = set((read_manifest(out) or {"files": {}})["files"])
    # Everything derived from an earlier solution goes with it (only files the manifest lists).
    with publish(out, "solve", invalidates=("*",)) as staging:
        if table is not None:  # the folder keeps its own copy: moving it or editing the CSV is safe
            shutil.copyfile(table, staging / AERO_TABLE_COPY)
            summary["scenario"]["aero"]["table"] = AERO_TABLE_COPY
        summary["wall_time_s"] = time.perf_counter() - t0
        if not args.no_plots:
            from optimize.plots import write_plots  # matplotlib: only when plotting

            summary["plots"] = [p.name for p in write_plots(sol, staging)]
        solution_id = save_solution(staging, sol.trajectory, summary, sol.extra_arrays())
    stale = before - set((read_manifest(out) or {"files": {}})["files"])
    if stale:
        print(f"solve: removed {len(stale)} output(s) of an earlier solution in {out}")
    print(f"solve: wrote {out / SOLUTION_NPZ} and {out / SOLUTION_JSON} ({solution_id[:19]})")
    return 0


def _write_diagnosis(scenario: Any, degree: int, params: Any, out: Path, plots: bool) -> None:
    """The elastic solve's diagnosis.json/.npz (and .png) in ``out``, and one line per violation."""
    from optimize.elastic import diagnose
    from optimize.plots import plot_diagnosis
    from starship_mj.results import write_json, write_npz

    print("solve: no feasible landing; solving the least-violation (elastic) problem")
    diag = diagnose(scenario, degree=degree, params=params)
    with publish(out, "diagnose") as staging:
        write_npz(staging / DIAGNOSIS_FILES[1], **diag.arrays())
        if plots:
            plot_diagnosis(diag.trajectory, diag.violations, staging / DIAGNOSIS_FILES[2])
        write_json(staging / DIAGNOSIS_FILES[0], diag.to_dict())
    for name, v in diag.violations.items():
        print(f"solve: violated {name}: {v['amount']:.4g} {v['unit']}")
    print(f"solve: diagnosis {diag.status}; wrote {out / DIAGNOSIS_FILES[0]}")
