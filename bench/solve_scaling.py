"""How build and solve time grow with the node count (issue 3, item 7).

For each N: the median wall time of building the NLP (cache cleared each time) and of the IPOPT
solve(s) of ``optimize.solve`` (cached NLP), IPOPT iterations, IPOPT CPU time, and solve time per
node; then build + solve at 1000 nodes, the ratio to the seed's DIDO figure (50.5 s at 100
nodes, seed section VII), and a warm-started re-solve from a neighbouring solution.

    python bench/solve_scaling.py [--nodes 50 100 ...] [--repeats 5] [--degree 6] [--json F]

Wall times on a shared machine are noisy: the CPU column (IPOPT's process time) is steadier.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import optimize  # noqa: E402
from optimize import transcription  # noqa: E402
from starship_mj.scenario import default_scenario, scenario_from_dict, scenario_to_dict  # noqa: E402

SEED_DIDO_S = 50.5  # seed section VII: "on average ~50.5 seconds", 100 nodes
_solve_module = sys.modules["optimize.solve"]


def _cold_build(scenario, n: int, degree: int) -> float:
    transcription.clear_cache()
    _solve_module._SEEN.clear()
    sol = optimize.solve(scenario, nodes=n, degree=degree)
    return sol.build_time_s


def measure(scenario, n: int, degree: int, repeats: int) -> dict:
    builds = [_cold_build(scenario, n, degree) for _ in range(max(1, repeats // 2))]
    walls, cpus, iters = [], [], []
    for _ in range(repeats):
        sol = optimize.solve(scenario, nodes=n, degree=degree)
        walls.append(sol.solve_time_s)
        cpus.append(sol.solve_cpu_s)
        iters.append(sol.iterations)
    solve = statistics.median(walls)
    return {
        "nodes": n,
        "build_s": statistics.median(builds),
        "solve_s": solve,
        "solve_cpu_s": statistics.median(cpus),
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", type=int, nargs="+", default=[50, 100, 200, 400, 800, 1600])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--degree", type=int, default=transcription.DEFAULT_DEGREE)
    ap.add_argument("--symbolics", choices=("mx", "sx", "mx-expand"), default=None)
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args()
    if args.symbolics:
        transcription.SYMBOLICS = args.symbolics
    scenario = default_scenario()
    optimize.solve(scenario, nodes=20)  # load the IPOPT plugin once, outside the timings
    print(
        f"# starship-mj solve scaling: {transcription.SYMBOLICS} graph, LGR segments of "
        f"{args.degree}, {os.cpu_count()} CPUs, load avg {os.getloadavg()[0]:.1f}"
    )
    print(
        f"{'nodes':>6} {'build ms':>9} {'solve ms':>9} {'cpu ms':>8} {'iter':>5} "
        f"{'ms/node':>8} {'t_f s':>9} {'cost':>10} {'max|H|':>8}"
    )
    rows = []
    for n in args.nodes:
        r = measure(scenario, n, args.degree, args.repeats)
        rows.append(r)
        print(
            f"{n:6d} {r['build_s'] * 1e3:9.1f} {r['solve_s'] * 1e3:9.1f} "
            f"{r['solve_cpu_s'] * 1e3:8.1f} {r['iterations']:5d} {r['solve_per_node_ms']:8.3f} "
            f"{r['t_final_s']:9.5f} {r['cost']:10.7f} {r['hamiltonian_max_abs']:8.1e}",
            flush=True,
        )
    out: dict = {"rows": rows, "degree": args.degree, "symbolics": transcription.SYMBOLICS}
    by_n = {r["nodes"]: r for r in rows}
    if 100 in by_n:
        total = by_n[100]["build_s"] + by_n[100]["solve_s"]
        out["seed_ratio_100"] = SEED_DIDO_S / total
        print(
            f"100 nodes build + solve {total * 1e3:.0f} ms: {SEED_DIDO_S / total:.0f}x faster "
            f"than the seed's DIDO ({SEED_DIDO_S} s)"
        )
    if 100 in by_n and 1600 in by_n:
        growth = by_n[1600]["solve_per_node_ms"] / by_n[100]["solve_per_node_ms"]
        out["per_node_growth_100_to_1600"] = growth
        print(f"solve time per node, 1600 vs 100 nodes: x{growth:.2f}")
    t0 = time.perf_counter()
    transcription.clear_cache()
    _solve_module._SEEN.clear()
    sol = optimize.solve(scenario, nodes=1000, degree=args.degree)
    out["build_plus_solve_1000_s"] = time.perf_counter() - t0
    print(
        f"1000 nodes, cold build + solve: {out['build_plus_solve_1000_s']:.2f} s "
        f"(build {sol.build_time_s:.2f} s, solve {sol.solve_time_s:.2f} s)"
    )
    base = optimize.solve(scenario, nodes=100, degree=args.degree)
    near = neighbour(scenario)
    optimize.solve(near, nodes=100, degree=args.degree, warm_start=base)  # build warm solver
    warm_t, warm_it, cold_t, cold_it = [], [], [], []
    for _ in range(args.repeats):
        w = optimize.solve(near, nodes=100, degree=args.degree, warm_start=base)
        c = optimize.solve(near, nodes=100, degree=args.degree)
        warm_t.append(w.solve_time_s)
        warm_it.append(w.iterations)
        cold_t.append(c.solve_time_s)
        cold_it.append(c.iterations)
    out["warm_start_100"] = {
        "solve_s": statistics.median(warm_t),
        "iterations": int(statistics.median(warm_it)),
        "cold_solve_s": statistics.median(cold_t),
        "cold_iterations": int(statistics.median(cold_it)),
        "t_final_warm_s": w.t_final_s,
        "t_final_cold_s": c.t_final_s,
    }
    ws = out["warm_start_100"]
    print(
        f"warm re-solve (start +3 m up, +2 m north), 100 nodes: {ws['solve_s'] * 1e3:.1f} ms, "
        f"{ws['iterations']} iterations (cold: {ws['cold_solve_s'] * 1e3:.1f} ms, "
        f"{ws['cold_iterations']} iterations)"
    )
    out["machine"] = {
        "cpus": os.cpu_count(),
        "load_avg_1min": os.getloadavg()[0],
        "python": platform.python_version(),
    }
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
