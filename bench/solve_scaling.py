"""How build and solve time grow with the node count, per NLP solver, against the targets.

For each solver (``--solver ipopt fatrop riccati``) and N: the median wall and CPU time of building the
NLPs a first solve needs (cache cleared each time; CPU: the builders' process time) and of the
solve(s) of ``optimize.solve`` (cached NLP), iterations,
the solver's CPU time, and solve time per node; then build + solve at 1000 nodes, the ratio to
the seed's DIDO figure (50.5 s at 100 nodes, seed section VII), and a warm-started re-solve from
a neighbouring solution (through ``optimize.solve``, and for IPOPT also through the MPC's
``optimize.replan.Replanner``). Last, the speed targets (docs/optimize.md, "Solve time") beside the
figures of this run, the 100-node solve also against a plain SX + IPOPT transcription
(bench/peers.py) timed in the same run.

    python bench/solve_scaling.py [--nodes 50 100 ...] [--repeats 5]
        [--solver ipopt fatrop riccati ipopt-compiled fatrop-compiled riccati-compiled
                  riccati-pyloop riccati-c
                  riccati-monotone]

``*-compiled``: every function the solver evaluates compiled to C
(:func:`optimize.compiled.compiled_nlpsol`; for ``riccati`` the stage functions,
``riccati_nlp.STAGE_FUNCTIONS_IN_C``); the first solve of each size is printed with its
compile (FATROP's takes minutes per size: docs/optimize.md, "Compiled solvers"). ``riccati`` is
our own interior point on the stages (docs/optimize.md, "A solver of our own"); a row whose
solve fell back to IPOPT says so. Its variants: ``riccati`` as configured
(``riccati_nlp.IPM_LOOP``, ``IPM_EVALUATOR``: the iteration in C, evaluations through Python
callbacks), ``riccati-pyloop`` the Python iteration (the reference, ``optimize/ipm.py``),
``riccati-c`` the iteration in C evaluating the compiled stage functions from C. With any of
them, a last table splits the one-mesh solve's CPU per iteration into loop, KKT and
evaluations, variant by variant and per node count (``--split-nodes``, default 100 1000 1600;
also per node: flat where the cost is linear in the mesh; with the C loop also its KKT
factorisations and re-solves per iteration), in the same run, and another the default 100-node
pipeline (``riccati`` rows): the loose and the refined solve's iterations, the solver's CPU
inside the C, the Python around the C call (``optimize/ipm.py``, ``optimize/ipm_c.py``), the
stage maps and run plumbing around that, and the rest of ``optimize.solve`` (guess, refinement,
extraction: outside the solve CPU).

What is timed: the "solve" columns (and the per-node growth target) are the solver runs of
``optimize.solve`` (``Solution.solve_cpu_s``: each run's call into the solver and the reading
of its result); "call" is the whole ``optimize.solve`` call with the NLP built, which adds the
pipeline's work between the runs (switch times, the refined mesh, the warm start's
interpolation and maps). The 1000-node cold figure is the whole call after clearing the
caches: build (transcription, stage maps and blocks, CasADi functions) included.

Wall times on a shared machine are noisy: the CPU column (the solver's process time) is steadier.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from peers import plain_sx_ipopt  # noqa: E402

import optimize  # noqa: E402
from optimize import riccati_nlp, stages, transcription  # noqa: E402
from optimize.replan import Replanner  # noqa: E402
from optimize.solve import boundary_and_scaling  # noqa: E402
from starship_mj.physics import scenario_params  # noqa: E402
from starship_mj.planning import plan_model  # noqa: E402
from starship_mj.scenario import default_scenario, scenario_from_dict, scenario_to_dict  # noqa: E402

SEED_DIDO_S = 50.5  # seed section VII: "on average ~50.5 seconds", 100 nodes
_solve_module = sys.modules["optimize.solve"]


# Targets (docs/optimize.md, "Solve time").
TARGETS = {
    "solve_100_s": 0.010,
    "solve_100_vs_plain": 0.3,
    "warm_100_s": 0.005,
    "build_100_s": 0.030,
    "cold_1000_s": 0.2,
    "per_node_growth": 1.3,
}


def _clear() -> None:
    transcription.clear_cache()
    stages.clear_cache()
    riccati_nlp.clear_cache()
    _solve_module._SEEN.clear()


def _cold_build(scenario, n: int, degree: int, solver: str) -> tuple[float, float]:
    """Wall and CPU seconds of building every NLP a first solve needs (cache cleared)."""
    _clear()
    cpu = [0.0]
    names = ("build_nlp", "build_fatrop_nlp", "build_riccati_nlp")
    builders = {name: getattr(_solve_module, name) for name in names}

    def timed(builder):
        def run(*args, **kwargs):
            c0 = time.process_time()
            try:
                return builder(*args, **kwargs)
            finally:
                cpu[0] += time.process_time() - c0

        return run

    try:
        for name, builder in builders.items():
            setattr(_solve_module, name, timed(builder))
        sol = optimize.solve(scenario, nodes=n, degree=degree, solver=solver)
    finally:
        for name, builder in builders.items():
            setattr(_solve_module, name, builder)
    return sol.build_time_s, cpu[0]


def measure(scenario, n: int, degree: int, repeats: int, solver: str = "ipopt") -> dict:
    builds = [_cold_build(scenario, n, degree, solver) for _ in range(max(1, repeats // 2))]
    walls, cpus, iters, calls = [], [], [], []
    for _ in range(repeats):
        c0 = time.process_time()
        sol = optimize.solve(scenario, nodes=n, degree=degree, solver=solver)
        calls.append(time.process_time() - c0)
        if sol.solver != solver:
            print(f"# {n} nodes: {solver} fell back to {sol.solver}")
        walls.append(sol.solve_time_s)
        cpus.append(sol.solve_cpu_s)
        iters.append(sol.iterations)
    solve = statistics.median(walls)
    return {
        "nodes": n,
        "build_s": statistics.median(b[0] for b in builds),
        "build_cpu_s": statistics.median(b[1] for b in builds),
        "solve_s": solve,
        "solve_cpu_s": statistics.median(cpus),
        # The whole call (built NLP cached): the solver runs plus the pipeline's work between
        # and around them (refinement, warm-start maps, interpolation, the solution).
        "call_cpu_s": statistics.median(calls),
        "iterations": int(statistics.median(iters)),
        "solve_per_node_ms": solve / n * 1e3,
        "t_final_s": sol.t_final_s,
        "cost": sol.cost,
        "hamiltonian_max_abs": sol.hamiltonian_max_abs,
    }


def neighbour(scenario, dz: float = 3.0, dn: float = 2.0):
    d = scenario_to_dict(scenario)
    d["initial"]["altitude_m"] += dz
    d["initial"]["north_m"] += dn
    return scenario_from_dict(d)


def scaling_rows(scenario, nodes: list[int], degree: int, repeats: int, solver: str) -> list:
    print(
        f"{'nodes':>6} {'build ms':>9} {'b. cpu':>7} {'solve ms':>9} {'cpu ms':>8} {'call':>8} "
        f"{'iter':>5} "
        f"{'ms/node':>8} {'t_f s':>9} {'cost':>10} {'max|H|':>8}"
    )
    rows = []
    for n in nodes:
        r = measure(scenario, n, degree, repeats, solver)
        rows.append(r)
        print(
            f"{n:6d} {r['build_s'] * 1e3:9.1f} {r['build_cpu_s'] * 1e3:7.1f} "
            f"{r['solve_s'] * 1e3:9.1f} "
            f"{r['solve_cpu_s'] * 1e3:8.1f} {r['call_cpu_s'] * 1e3:8.1f} {r['iterations']:5d} "
            f"{r['solve_per_node_ms']:8.3f} "
            f"{r['t_final_s']:9.5f} {r['cost']:10.7f} {r['hamiltonian_max_abs']:8.1e}",
            flush=True,
        )
    return rows


def warm_resolve(scenario, degree: int, repeats: int, solver: str) -> dict:
    base = optimize.solve(scenario, nodes=100, degree=degree, solver=solver)
    near = neighbour(scenario)
    optimize.solve(near, nodes=100, degree=degree, warm_start=base, solver=solver)  # build
    warm_t, warm_c, warm_it, cold_t, cold_it = [], [], [], [], []
    for _ in range(repeats):
        w = optimize.solve(near, nodes=100, degree=degree, warm_start=base, solver=solver)
        c = optimize.solve(near, nodes=100, degree=degree, solver=solver)
        warm_t.append(w.solve_time_s)
        warm_c.append(w.solve_cpu_s)
        warm_it.append(w.iterations)
        cold_t.append(c.solve_time_s)
        cold_it.append(c.iterations)
    return {
        "solve_s": statistics.median(warm_t),
        "solve_cpu_s": statistics.median(warm_c),
        "iterations": int(statistics.median(warm_it)),
        "cold_solve_s": statistics.median(cold_t),
        "cold_iterations": int(statistics.median(cold_it)),
        "t_final_warm_s": w.t_final_s,
        "t_final_cold_s": c.t_final_s,
    }


def replan_resolve(scenario, degree: int, repeats: int, solver: str = "ipopt") -> dict:
    """The MPC's warm re-solve of the same moved start: the solver alone on the plan's own mesh
    and built solver (:class:`optimize.replan.Replanner`), CPU of the whole call."""
    base = optimize.solve(scenario, nodes=100, degree=degree)
    params = scenario_params(scenario)
    scaling = boundary_and_scaling(scenario, plan_model(scenario, params).params)[2]
    replanner = Replanner(scenario, base, params, scaling, solver=solver)
    start = boundary_and_scaling(neighbour(scenario), replanner.model.params)[0][:6]
    replanner.solve(start, base)
    cpus, iters = [], []
    for _ in range(repeats):
        c0 = time.process_time()
        r = replanner.solve(start, base)
        cpus.append(time.process_time() - c0)
        iters.append(r.iterations)
    return {"solve_cpu_s": statistics.median(cpus), "iterations": int(statistics.median(iters))}


# The riccati variants: (IPM_LOOP, IPM_EVALUATOR) of each (module docstring).
RICCATI_VARIANTS = {
    "riccati": (riccati_nlp.IPM_LOOP, riccati_nlp.IPM_EVALUATOR),
    "riccati-compiled": (riccati_nlp.IPM_LOOP, riccati_nlp.IPM_EVALUATOR),
    "riccati-pyloop": ("python", "python"),
    "riccati-c": ("c", "c"),
    "riccati-monotone": (riccati_nlp.IPM_LOOP, riccati_nlp.IPM_EVALUATOR),
}
# The barrier updates (cold, warm) of the riccati rows: riccati-monotone's, the others'.
MONOTONE = ("monotone", "monotone")
DEFAULT_STRATEGIES = (riccati_nlp.MU_STRATEGY, riccati_nlp.WARM_MU_STRATEGY)


def configure(name: str) -> str:
    """Set the module switches of solver row ``name``; the solver it runs."""
    transcription.COMPILED = name == "ipopt-compiled"
    stages.STAGE_COMPILED = name == "fatrop-compiled"
    riccati_nlp.STAGE_FUNCTIONS_IN_C = name == "riccati-compiled"
    default = RICCATI_VARIANTS["riccati"]
    riccati_nlp.IPM_LOOP, riccati_nlp.IPM_EVALUATOR = RICCATI_VARIANTS.get(name, default)
    strategies = MONOTONE if name == "riccati-monotone" else DEFAULT_STRATEGIES
    riccati_nlp.MU_STRATEGY, riccati_nlp.WARM_MU_STRATEGY = strategies
    return "riccati" if name in RICCATI_VARIANTS else name.removesuffix("-compiled")


def one_solver(scenario, args, name: str) -> dict:
    """The rows of one solver; ``*-compiled``: every function the solver evaluates compiled to
    C (builds then load the libraries cached on disk; the first solve of each size, which
    compiles when the cache has no library of that graph yet, is printed)."""
    solver = configure(name)
    if name.endswith("-compiled") or name == "riccati-c":
        for n in args.nodes:
            _clear()
            t0 = time.perf_counter()
            optimize.solve(scenario, nodes=n, degree=args.degree, solver=solver)
            print(
                f"# {name}, {n} nodes: first solve incl. any C compile "
                f"{time.perf_counter() - t0:.2f} s"
            )
    print(
        f"# {name}: {transcription.SYMBOLICS if solver == 'ipopt' else 'sx stage'} "
        f"graph, LGR segments of {args.degree}, {os.cpu_count()} CPUs, "
        f"load avg {os.getloadavg()[0]:.1f}"
    )
    rows = scaling_rows(scenario, args.nodes, args.degree, args.repeats, solver)
    out: dict = {"rows": rows}
    by_n = {r["nodes"]: r for r in rows}
    if 100 in by_n:
        total = by_n[100]["build_s"] + by_n[100]["solve_s"]
        out["seed_ratio_100"] = SEED_DIDO_S / total
        print(
            f"100 nodes build + solve {total * 1e3:.0f} ms: {SEED_DIDO_S / total:.0f}x faster "
            f"than the seed's DIDO ({SEED_DIDO_S} s)"
        )
    if 100 in by_n and 1600 in by_n:
        # On CPU time: wall time on a shared machine carries the load of the moment.
        per_node = {n: by_n[n]["solve_cpu_s"] / n for n in (100, 1600)}
        growth = per_node[1600] / per_node[100]
        out["per_node_growth_100_to_1600"] = growth
        call = {n: by_n[n]["call_cpu_s"] / n for n in (100, 1600)}
        out["per_node_call_growth_100_to_1600"] = call[1600] / call[100]
        print(
            f"solve CPU time per node, 1600 vs 100 nodes: x{growth:.2f} (the target's figure; "
            f"the whole call, the pipeline's Python between the runs included: "
            f"x{call[1600] / call[100]:.2f})"
        )
    if not args.skip_1000:
        _clear()
        t0, c0 = time.perf_counter(), time.process_time()
        sol = optimize.solve(scenario, nodes=1000, degree=args.degree, solver=solver)
        out["build_plus_solve_1000_s"] = time.perf_counter() - t0
        out["build_plus_solve_1000_cpu_s"] = time.process_time() - c0
        print(
            f"1000 nodes, cold build + solve: {out['build_plus_solve_1000_s']:.2f} s, CPU "
            f"{out['build_plus_solve_1000_cpu_s']:.2f} s (build {sol.build_time_s:.2f} s, "
            f"solve {sol.solve_time_s:.2f} s)"
        )
    ws = out["warm_start_100"] = warm_resolve(scenario, args.degree, args.repeats, solver)
    print(
        f"warm re-solve (start +3 m up, +2 m north), 100 nodes: {ws['solve_s'] * 1e3:.1f} ms, "
        f"CPU {ws['solve_cpu_s'] * 1e3:.1f} ms, {ws['iterations']} iterations (cold: "
        f"{ws['cold_solve_s'] * 1e3:.1f} ms, {ws['cold_iterations']} iterations)"
    )
    if solver in ("ipopt", "riccati"):  # the Replanner builds with transcription.COMPILED
        rp = out["replan_100"] = replan_resolve(scenario, args.degree, args.repeats, solver)
        print(
            f"warm re-plan of that start (Replanner, the MPC's call), 100 nodes: CPU "
            f"{rp['solve_cpu_s'] * 1e3:.1f} ms, {rp['iterations']} iterations"
        )
    return out


def iteration_split(
    scenario, names: list[str], degree: int, repeats: int, nodes: tuple[int, ...] = (100,)
) -> dict:
    """Per riccati variant and node count, the one-mesh solve (no refinement): the solver's
    CPU per iteration split into the loop (the rest), the KKT solves and the evaluations
    (medians of ``repeats`` solves, from ``RiccatiSolver.stats``), all in this run; then the
    same per node (us per node and iteration: flat where the cost is linear in the mesh)."""
    from optimize import ipm

    original = ipm.RiccatiSolver.__call__
    stats: list[dict] = []

    def recording(self, **kw):
        out = original(self, **kw)
        stats.append(self.stats())
        return out

    print(f"# per iteration, one mesh (median of {repeats}; CPU ms; then us per node)")
    print(
        f"{'variant':16s} {'nodes':>5} {'solve':>7} {'iter':>5} {'/iter':>7} {'loop':>7} "
        f"{'KKT':>7} {'eval':>7} | {'loop/n':>7} {'KKT/n':>7} {'eval/n':>7} | {'fact/it':>7} "
        f"{'reuse/it':>8}"
    )
    out: dict = {}
    ipm.RiccatiSolver.__call__ = recording
    try:
        for name in names:
            configure(name)
            for n in nodes:
                solve = functools.partial(
                    optimize.solve, scenario, nodes=n, degree=degree, refine=False
                )
                solve(solver="riccati")
                rows = []
                for _ in range(repeats):
                    stats.clear()
                    solve(solver="riccati")
                    rows.append(stats[-1])
                med = {
                    k: statistics.median(r[k] for r in rows)
                    for k in ("t_proc_total", "kkt_s", "eval_s")
                }
                it = rows[-1]["iter_count"]
                loop = med["t_proc_total"] - med["kkt_s"] - med["eval_s"]
                key = name if n == 100 else f"{name}@{n}"
                counts = {k: rows[-1].get(k) for k in ("kkt_factorizations", "kkt_resolves")}
                out[key] = {**med, **counts, "iterations": it, "loop_s": loop}
                out[key]["where"] = rows[-1]["loop"]
                fact, reuse = (f"{c / it:.2f}" if c is not None else "-" for c in counts.values())
                parts = (loop, med["kkt_s"], med["eval_s"])
                per = [v / it * 1e3 for v in (med["t_proc_total"], *parts)]
                per_node = [v / it / n * 1e6 for v in parts]
                print(
                    f"{name:16s} {n:5d} {med['t_proc_total'] * 1e3:7.2f} {it:5d} "
                    + " ".join(f"{v:7.3f}" for v in per)
                    + " | "
                    + " ".join(f"{v:7.3f}" for v in per_node)
                    + f" | {fact:>7} {reuse:>8}"
                )
    finally:
        ipm.RiccatiSolver.__call__ = original
        configure("ipopt")
    return out


def pipeline_split(scenario, degree: int, repeats: int) -> dict:
    """The default 100-node pipeline (loose first solve + refined solve, riccati as configured):
    medians over ``repeats`` of each solve's iterations and of where its CPU goes, in ms: inside
    the C (``RiccatiSolver.stats``' ``t_proc_total``), the Python around the C call
    (``RiccatiSolver.__call__`` less that), the rest of the solve CPU (stage maps, run plumbing),
    and ``optimize.solve``'s CPU outside the solve CPU (guess, refinement, extraction)."""
    from optimize import ipm

    original = ipm.RiccatiSolver.__call__
    calls: list[tuple[float, dict]] = []

    def recording(self, **kw):
        cpu0 = time.process_time()
        out = original(self, **kw)
        calls.append((time.process_time() - cpu0, self.stats()))
        return out

    rows = []
    ipm.RiccatiSolver.__call__ = recording
    try:
        optimize.solve(scenario, nodes=100, degree=degree, solver="riccati")
        for _ in range(repeats):
            calls.clear()
            cpu0 = time.process_time()
            sol = optimize.solve(scenario, nodes=100, degree=degree, solver="riccati")
            whole = time.process_time() - cpu0
            in_c = sum(st["t_proc_total"] for _, st in calls)
            around = sum(cpu for cpu, _ in calls)
            rows.append(
                {
                    "iterations": [st["iter_count"] for _, st in calls],
                    "in_c_s": in_c,
                    "python_around_c_s": around - in_c,
                    "maps_and_plumbing_s": sol.solve_cpu_s - around,
                    "outside_solve_cpu_s": whole - sol.solve_cpu_s,
                    "solve_cpu_s": sol.solve_cpu_s,
                }
            )
    finally:
        ipm.RiccatiSolver.__call__ = original
    keys = [k for k in rows[0] if k != "iterations"]
    med = {k: statistics.median(r[k] for r in rows) for k in keys}
    its = " + ".join(str(i) for i in rows[-1]["iterations"])
    print(f"# the 100-node pipeline, riccati (median of {repeats}; CPU ms; iterations {its})")
    print(" ".join(f"{k.removesuffix('_s'):>20s}" for k in keys))
    print(" ".join(f"{med[k] * 1e3:20.2f}" for k in keys))
    return {**med, "iterations": rows[-1]["iterations"]}


def plain_100(scenario, degree: int, repeats: int) -> dict:
    build, run = plain_sx_ipopt(scenario, 100, degree)
    samples = [run() for _ in range(repeats)]
    return {
        "build_s": build,
        "solve_s": statistics.median(r[0] for r in samples),
        "solve_cpu_s": statistics.median(r[1] for r in samples),
    }


def print_targets(results: dict, plain: dict) -> None:
    print(
        f"# targets (plain SX + IPOPT, 100 nodes, this run: solve {plain['solve_s'] * 1e3:.1f} ms,"
        f" CPU {plain['solve_cpu_s'] * 1e3:.1f} ms, build {plain['build_s'] * 1e3:.0f} ms)"
    )
    for solver, out in results.items():
        r100 = next((r for r in out["rows"] if r["nodes"] == 100), None)
        lines = []
        if r100 is not None:
            lines += [
                ("100-node solve CPU", r100["solve_cpu_s"], TARGETS["solve_100_s"], "s"),
                (
                    "  vs plain SX+IPOPT (CPU)",
                    r100["solve_cpu_s"] / plain["solve_cpu_s"],
                    TARGETS["solve_100_vs_plain"],
                    "x",
                ),
                ("100-node build CPU", r100["build_cpu_s"], TARGETS["build_100_s"], "s"),
                ("100-node build (wall)", r100["build_s"], TARGETS["build_100_s"], "s"),
            ]
        lines.append(
            ("warm re-solve CPU", out["warm_start_100"]["solve_cpu_s"], TARGETS["warm_100_s"], "s")
        )
        if "replan_100" in out:
            lines.append(
                ("warm re-plan CPU", out["replan_100"]["solve_cpu_s"], TARGETS["warm_100_s"], "s")
            )
        if "build_plus_solve_1000_s" in out:
            lines.append(
                (
                    "1000 nodes cold CPU",
                    out["build_plus_solve_1000_cpu_s"],
                    TARGETS["cold_1000_s"],
                    "s",
                )
            )
        if "per_node_growth_100_to_1600" in out:
            lines.append(
                (
                    "per-node CPU 1600/100",
                    out["per_node_growth_100_to_1600"],
                    TARGETS["per_node_growth"],
                    "x",
                )
            )
        for label, value, target, unit in lines:
            shown = f"{value * 1e3:9.1f} ms" if unit == "s" else f"{value:9.2f} x "
            goal = f"{target * 1e3:g} ms" if unit == "s" else f"{target:g} x"
            verdict = "met" if value <= target else "NOT met"
            print(f"{solver:14s} {label:26s} {shown}  target <= {goal:8s} {verdict}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", type=int, nargs="+", default=[50, 100, 200, 400, 800, 1600])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--degree", type=int, default=transcription.DEFAULT_DEGREE)
    ap.add_argument("--symbolics", choices=("mx", "sx", "mx-expand"), default=None)
    ap.add_argument(
        "--solver",
        nargs="+",
        choices=(
            "ipopt",
            "fatrop",
            "riccati",
            "ipopt-compiled",
            "fatrop-compiled",
            "riccati-compiled",
            "riccati-pyloop",
            "riccati-c",
            "riccati-monotone",
        ),
        default=["ipopt"],
    )
    ap.add_argument("--skip-1000", action="store_true", help="leave out the cold 1000-node solve")
    ap.add_argument(
        "--split-nodes",
        type=int,
        nargs="+",
        default=[100, 1000, 1600],
        help="node counts of the per-iteration split table (riccati variants)",
    )
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args()
    if args.symbolics:
        transcription.SYMBOLICS = args.symbolics
    scenario = default_scenario()
    for solver in ("ipopt", "fatrop", "riccati"):  # load plugins and libraries once, untimed
        optimize.solve(scenario, nodes=20, solver=solver)
    results = {solver: one_solver(scenario, args, solver) for solver in args.solver}
    configure("ipopt")  # the module defaults again
    riccati_rows = [name for name in args.solver if name in RICCATI_VARIANTS]
    split = (
        iteration_split(scenario, riccati_rows, args.degree, args.repeats, args.split_nodes)
        if riccati_rows
        else {}
    )
    pipeline = pipeline_split(scenario, args.degree, args.repeats) if riccati_rows else {}
    plain = plain_100(scenario, args.degree, args.repeats)
    print_targets(results, plain)
    out: dict = {
        "solvers": results,
        "plain_sx_ipopt_100": plain,
        "riccati_iteration_split_100": split,
        "riccati_pipeline_split_100": pipeline,
        "degree": args.degree,
        "symbolics": transcription.SYMBOLICS,
        "targets": TARGETS,
        "machine": {
            "cpus": os.cpu_count(),
            "load_avg_1min": os.getloadavg()[0],
            "python": platform.python_version(),
        },
    }
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
