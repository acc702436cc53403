"""IPOPT options for the envelope's cold rung: what a failing cold guess costs, what a rescue needs.

Reads an ``envelope_speed.py --json`` document and re-runs, at chosen points, the cold rung the
envelope runs after a confirmed violation (``solve(hermite_guesses=1, elastic_guess=False,
homotopy=False)``) under each named IPOPT option variant. Two sets of points:

* the points the document calls ``infeasible`` (the cold guess is expected to fail: its CPU time
  is the cost to cut);
* the *edge*: feasible points with an infeasible 4-neighbour (the hardest feasible starts: a
  variant must solve cold every one the default solves, or it would lose rescues).

Prints, per variant: CPU seconds at the infeasible points (sum, median, max), how many edge points
converge, and every edge point whose outcome differs from the default's.

    python bench/cold_rung_options.py DOC.json [--size 21] [--variants default,expect] [--workers 2]
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import os
import time
from typing import Any

from optimize import solve
from optimize.solve import plan_above_ground
from starship_mj.envelope import Axis, point_scenario, with_plan_clearance
from starship_mj.scenario import default_scenario

# A variant key that is no IPOPT option: build the solvers compiled.
COMPILED = "_compiled"
VARIANTS: dict[str, dict[str, Any]] = {
    "default": {},
    "expect": {"expect_infeasible_problem": "yes"},
    "expect_ctol1e-2": {"expect_infeasible_problem": "yes", "expect_infeasible_problem_ctol": 1e-2},
    "resto_reduction0.5": {"required_infeasibility_reduction": 0.5},
    "max_resto_iter50": {"max_resto_iter": 50},
    "max_hess_pert1e8": {"max_hessian_perturbation": 1e8},
    "perturb_fast": {"perturb_inc_fact_first": 1e3, "perturb_inc_fact": 100.0},
    "soft_resto_0.5": {"soft_resto_pderror_reduction_factor": 0.5},
    # The solver's derivatives compiled to C (optimize.transcription.COMPILED; docs/optimize.md).
    "compiled": {COMPILED: True},
    "expect_compiled": {"expect_infeasible_problem": "yes", COMPILED: True},
}


def run_point(args: tuple[dict[str, Any], str, int, int, bool]) -> dict[str, Any]:
    """The cold rung at one point under one variant."""
    from optimize import transcription

    doc, variant, i, j, clearance = args
    options = dict(VARIANTS[variant])
    transcription.COMPILED = bool(options.pop(COMPILED, False))
    base = default_scenario()
    if clearance:
        base = with_plan_clearance(base)
    x = Axis(doc["x"]["key"], tuple(doc["x"]["values"]))
    y = Axis(doc["y"]["key"], tuple(doc["y"]["values"]))
    c0 = time.process_time()
    sol = solve(
        point_scenario(base, x, y, i, j),
        raise_on_failure=False,
        elastic_guess=False,
        homotopy=False,
        hermite_guesses=1,
        ipopt_extra=options,
    )
    cpu = time.process_time() - c0
    ok = sol.success and plan_above_ground(sol.trajectory)
    return {
        "variant": variant,
        "i": i,
        "j": j,
        "ok": ok,
        "status": sol.return_status,
        "iterations": sol.iterations,
        "cpu_s": cpu,
        "cost": float(sol.cost) if ok else None,
    }


def points(doc: dict[str, Any]) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """(infeasible points, edge points) of a document, row by row."""
    verdict = doc["verdict"]
    ny, nx = len(verdict), len(verdict[0])
    bad = [(i, j) for j in range(ny) for i in range(nx) if verdict[j][i] == "infeasible"]
    edge = [
        (i, j)
        for j in range(ny)
        for i in range(nx)
        if verdict[j][i] == "feasible"
        and any(
            0 <= a < nx and 0 <= b < ny and verdict[b][a] != "feasible"
            for a, b in ((i - 1, j), (i + 1, j), (i, j - 1), (i, j + 1))
        )
    ]
    return bad, edge


def _nearest(doc: dict[str, Any], text: str) -> tuple[int, int]:
    """The grid point (column, row) nearest an 'x:y' value pair."""
    xv, yv = (float(v) for v in text.split(":"))
    xs, ys = doc["x"]["values"], doc["y"]["values"]
    return (
        min(range(len(xs)), key=lambda i: abs(xs[i] - xv)),
        min(range(len(ys)), key=lambda j: abs(ys[j] - yv)),
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("json")
    ap.add_argument("--size", default="21")
    ap.add_argument("--variants", default="default,expect")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--only", choices=("all", "infeasible", "edge"), default="all")
    ap.add_argument(
        "--points",
        help="instead: these grid points, as 'x:y,x:y' values (e.g. earlier rescues)",
    )
    ap.add_argument("--out", help="write every run here (JSON lines)")
    args = ap.parse_args()
    with open(args.json, encoding="utf-8") as f:
        doc = json.load(f)[args.size]
    bad, edge = points(doc)
    chosen = {"all": bad + edge, "infeasible": bad, "edge": edge}[args.only]
    if args.points:
        chosen = [_nearest(doc, text) for text in args.points.split(",")]
        edge = [p for p in chosen if p not in bad]
    variants = args.variants.split(",")
    print(
        f"{len(bad)} infeasible, {len(edge)} edge points; variants {variants}; "
        f"load average {os.getloadavg()[0]:.2f}"
    )
    jobs = [(doc, v, i, j, True) for v in variants for i, j in chosen]
    runs = []
    with cf.ProcessPoolExecutor(args.workers) as pool:
        for r in pool.map(run_point, jobs):
            runs.append(r)
            if args.out:  # as they come: a long study can be read while it runs
                with open(args.out, "a", encoding="utf-8") as f:
                    f.write(json.dumps(r) + "\n")
    by = {(r["variant"], r["i"], r["j"]): r for r in runs}
    xs, ys = doc["x"]["values"], doc["y"]["values"]
    for v in variants:
        cpus = sorted(by[(v, i, j)]["cpu_s"] for i, j in bad if (v, i, j) in by)
        wrong = [by[(v, i, j)] for i, j in bad if (v, i, j) in by and by[(v, i, j)]["ok"]]
        edge_ok = [by[(v, i, j)] for i, j in edge if (v, i, j) in by and by[(v, i, j)]["ok"]]
        line = f"{v:>22}:"
        if cpus:
            line += (
                f" infeasible points CPU {sum(cpus):7.2f} s (median {cpus[len(cpus) // 2]:.2f},"
                f" max {cpus[-1]:.2f}), converged there {len(wrong)}"
            )
        ecpu = [by[(v, i, j)]["cpu_s"] for i, j in edge if (v, i, j) in by]
        if ecpu:
            slow = max((r["cpu_s"] for r in edge_ok), default=0.0)
            line += (
                f"; edge converged {len(edge_ok)}/{len(ecpu)} (CPU {sum(ecpu):.2f} s, slowest "
                f"success {slow:.2f} s)"
            )
        print(line)
        for i, j in edge:
            d, r = by.get(("default", i, j)), by.get((v, i, j))
            if v != "default" and d and r and d["ok"] != r["ok"]:
                print(
                    f"      edge {xs[i]:g}, {ys[j]:g}: default {d['status']} ({d['iterations']} it), "
                    f"{v} {r['status']} ({r['iterations']} it)"
                )


if __name__ == "__main__":
    main()
