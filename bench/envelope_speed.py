"""Envelope speed and coverage: altitude x vertical-speed grids, solved by continuation, flown tracked.

Solves the seed once, then sweeps a 7 x 7 and a 21 x 21 grid over the same box (altitude
300..800 m, vertical speed -160..-80 m/s; the seed's 550 m, -123 m/s inside) on a local pool of
``--workers`` processes, flying the tracking mode at every feasible point. Prints, per grid: wall
and CPU time, how the CPU time splits between feasible and failed points, the verdicts, whether the
seed's start is inside and the low-fast corner outside, and the tracking landed share of the
feasible points with the outcome of every point that did not land.

    python bench/envelope_speed.py [--workers 2] [--sizes 7,21] [--modes tracking] [--json FILE]
                                   [--check-infeasible] [--from-json FILE]

Targets (docs/envelope.md): 21 x 21 <= 60 s and 7 x 7 <= 20 s on 2 cores; seed inside, low-fast corner
outside; tracking lands >= 90 % of the feasible points of a moderate grid.
"""

from __future__ import annotations

import argparse
import json
import os
from collections import Counter
from typing import Any

from optimize import solve
from starship_mj.envelope import (
    envelope_document,
    parse_axis,
    points_without_plan,
    run_envelope,
    with_plan_clearance,
)
from starship_mj.scenario import default_scenario

TARGET_S = {7: 20.0, 21: 60.0}
TARGET_LANDED = 0.90
BOX = ("altitude_m", 300.0, 800.0, "v_up_m_s", -160.0, -80.0)


def sweep(n: int, workers: int, modes: tuple[str, ...], clearance: bool) -> dict[str, Any]:
    scenario = default_scenario()
    if clearance:  # as `starship-mj envelope --clearance on` (its default)
        scenario = with_plan_clearance(scenario)
    base = solve(scenario)
    kx, x0, x1, ky, y0, y1 = BOX
    x = parse_axis(f"{kx}={x0}:{x1}:{n}", "--x")
    y = parse_axis(f"{ky}={y0}:{y1}:{n}", "--y")
    result = run_envelope(base, x, y, modes, workers=workers, progress=False)
    return envelope_document(result)


def report(n: int, doc: dict[str, Any], modes: tuple[str, ...]) -> None:
    ex, counts = doc["execution"], doc["counts"]
    xs, ys = doc["x"]["values"], doc["y"]["values"]
    flat = [
        (i, j, doc["verdict"][j][i], doc["solve_cpu_s"][j][i])
        for j in range(len(ys))
        for i in range(len(xs))
    ]
    solve_ok = sum(s for *_, v, s in flat if v == "feasible")
    solve_bad = sum(s for *_, v, s in flat if v != "feasible")
    warm_its = sorted(
        int(rung.rsplit("(", 1)[1].split()[0])
        for row in doc["ladder"]
        for ladder in row
        for rung in ladder[:1]
        if rung.startswith("warm") and "Solve_Succeeded" in rung
    )
    target = TARGET_S.get(n)
    verdict = (
        "" if target is None else (" <= " if ex["wall_s"] <= target else " > ") + f"{target:g} s"
    )
    print(
        f"\n{n} x {n}: wall {ex['wall_s']:.1f} s{verdict}, CPU {ex['cpu_s']:.1f} s ({ex['executor']})"
    )
    print(
        f"  solver CPU inside the tasks: feasible points {solve_ok:.1f} s, "
        f"points without a plan {solve_bad:.1f} s; verdicts {counts['verdicts']}; "
        f"repaired {counts['repaired']} in {doc['continuation']['repair_passes']} pass(es)"
    )
    if warm_its:
        print(
            f"  converged warm steps: {len(warm_its)}, iterations median "
            f"{warm_its[len(warm_its) // 2]}, max {warm_its[-1]}"
        )
    print_rungs(doc)
    for pt in points_without_plan(doc):
        i = doc["x"]["values"].index(pt["x"])
        j = doc["y"]["values"].index(pt["y"])
        print(
            f"  no plan at {doc['x']['key']}={pt['x']:g}, {doc['y']['key']}={pt['y']:g}: "
            f"{pt['verdict']} ({doc['solve_cpu_s'][j][i]:.2f} CPU s): {ladder_line(doc, i, j)}"
        )
    for j, row in enumerate(doc["ladder"]):
        for i, ladder in enumerate(row):
            if doc["feasible"][j][i] and any("(confirmed)" in r for r in ladder):
                print(
                    f"  plan after a confirmed violation at {doc['x']['key']}={xs[i]:g}, "
                    f"{doc['y']['key']}={ys[j]:g}, from {doc['initial_guess'][j][i]}: "
                    f"{ladder_line(doc, i, j)}"
                )
    ladders = [lad for row in doc["ladder"] for lad in row]
    print(
        "  rungs reached: elastic at "
        f"{sum(any(r.startswith('elastic') for r in lad) for lad in ladders)} points, cold "
        f"guesses at {sum(any(r.startswith('cold') for r in lad) for lad in ladders)}"
    )
    seed = doc["seed_start"]
    i0, j0 = doc["seed_index"]["column"], doc["seed_index"]["row"]
    print(
        f"  seed's start ({seed}) at grid ({xs[i0]:g}, {ys[j0]:g}): "
        f"{'inside' if doc['feasible'][j0][i0] else 'OUTSIDE'}; low-fast corner "
        f"({xs[0]:g} m, {ys[0]:g} m/s): {'outside' if not doc['feasible'][0][0] else 'INSIDE'}"
    )
    for mode in modes:
        n_ok = counts["feasible"]
        landed = counts["landed"][mode]
        share = landed / n_ok if n_ok else float("nan")
        print(
            f"  {mode}: landed {landed}/{n_ok} feasible = {share:.1%} "
            f"({'>=' if share >= TARGET_LANDED else '<'} {TARGET_LANDED:.0%})"
        )
        misses: Counter[str] = Counter()
        for j, row in enumerate(doc["outcome"][mode]):
            for i, outcome in enumerate(row):
                if doc["feasible"][j][i] and outcome != "landed":
                    misses[outcome] += 1
                    print(
                        f"    not landed at {doc['x']['key']}={xs[i]:g}, {doc['y']['key']}={ys[j]:g}: "
                        f"{outcome} (t_f {doc['t_final_s'][j][i]:.2f} s, peak throttle "
                        f"{doc['peak_throttle'][j][i]:.2f}, peak gimbal {doc['peak_gimbal_deg'][j][i]:.1f} deg, "
                        f"plan's lowest CM {doc['min_altitude_m'][j][i]:.2f} m)"
                    )
        if misses:
            print(f"    outcomes of the misses: {dict(misses)}")


def ladder_line(doc: dict[str, Any], i: int, j: int) -> str:
    """A point's ladder, each rung with its CPU seconds."""
    rungs = zip(doc["ladder"][j][i], doc["rung_cpu_s"][j][i], strict=True)
    return " -> ".join(f"{rung} [{cpu:.2f} CPU s]" for rung, cpu in rungs)


def print_rungs(doc: dict[str, Any]) -> None:
    """CPU seconds per rung kind (warm, elastic, cold), split by the point's verdict."""
    total: dict[tuple[str, str], list[float]] = {}
    for j, row in enumerate(doc["ladder"]):
        for i, ladder in enumerate(row):
            for rung, cpu in zip(ladder, doc["rung_cpu_s"][j][i], strict=True):
                key = (doc["verdict"][j][i], rung.split()[0])
                total.setdefault(key, []).append(cpu)
    for (verdict, rung), cpus in sorted(total.items()):
        print(
            f"  rung {rung:<8} at {verdict:<10} points: {len(cpus):4d} runs, CPU {sum(cpus):7.2f} s "
            f"(median {sorted(cpus)[len(cpus) // 2]:.2f}, max {max(cpus):.2f})"
        )


def check_infeasible(doc: dict[str, Any], clearance: bool, workers: int) -> None:
    """Run what the ladder skipped at every point it called infeasible: the full cold
    ``optimize.solve`` (the Hermite guesses, the elastic guess, the altitude homotopy), in a pool
    of ``workers`` processes. A plan that converges and stays above the ground there would be a
    false "infeasible"."""
    import concurrent.futures as cf

    points = [
        (i, j)
        for j, row in enumerate(doc["verdict"])
        for i, verdict in enumerate(row)
        if verdict == "infeasible"
    ]
    jobs = [(doc["x"], doc["y"], i, j, clearance) for i, j in points]
    with cf.ProcessPoolExecutor(workers) as pool:
        got = list(pool.map(_full_cold_solve, jobs))
    false = [g for g in got if g["converged"]]
    cpu = sorted(g["cpu_s"] for g in got)
    print(
        f"  check: the full cold solve at the {len(points)} infeasible points converged at "
        f"{len(false)} (CPU {sum(cpu):.1f} s, median {cpu[len(cpu) // 2] if cpu else 0:.2f} s)"
        + "".join(
            f"\n    FALSE INFEASIBLE at {g['x']:g}, {g['y']:g} (from {g['guess']})" for g in false
        )
    )


def _full_cold_solve(job: tuple[dict[str, Any], dict[str, Any], int, int, bool]) -> dict[str, Any]:
    """The default cold ``solve`` at one grid point (a worker of :func:`check_infeasible`)."""
    import time

    from optimize.solve import plan_above_ground
    from starship_mj.envelope import Axis, point_scenario

    xd, yd, i, j, clearance = job
    base = default_scenario()
    if clearance:
        base = with_plan_clearance(base)
    x, y = Axis(xd["key"], tuple(xd["values"])), Axis(yd["key"], tuple(yd["values"]))
    c0 = time.process_time()
    sol = solve(point_scenario(base, x, y, i, j), raise_on_failure=False)
    return {
        "x": x.values[i],
        "y": y.values[j],
        "converged": bool(sol.success and plan_above_ground(sol.trajectory)),
        "guess": sol.initial_guess,
        "cpu_s": time.process_time() - c0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--sizes", default="7,21", help="grid sizes, comma-separated")
    ap.add_argument("--modes", default="tracking")
    ap.add_argument(
        "--clearance",
        choices=("on", "off"),
        default="on",
        help="as envelope --clearance: on (default) plans with the outline above the ground and "
        "the approach shape, off with the seed's constraints",
    )
    ap.add_argument("--json", help="write the documents here (size -> envelope.json document)")
    ap.add_argument(
        "--check-infeasible",
        action="store_true",
        help="afterwards, solve every infeasible point with the full cold solve the ladder skipped",
    )
    ap.add_argument(
        "--from-json",
        help="report (and check) the documents of an earlier --json instead of sweeping again",
    )
    args = ap.parse_args()
    modes = tuple(m for m in args.modes.split(",") if m)
    print(
        f"machine: {os.cpu_count()} CPU(s), load average {os.getloadavg()[0]:.2f} before the "
        f"benchmark; {args.workers} worker(s); modes {modes}; "
        f"clearance {args.clearance}"
    )
    earlier: dict[str, Any] = {}
    if args.from_json:
        with open(args.from_json, encoding="utf-8") as f:
            earlier = json.load(f)
    docs = {}
    for n in (int(s) for s in args.sizes.split(",")):
        if args.from_json:
            docs[n] = earlier[str(n)]
        else:
            docs[n] = sweep(n, args.workers, modes, args.clearance == "on")
        report(n, docs[n], modes)
        if args.json:  # written after every grid, before the (long) check
            with open(args.json, "w", encoding="utf-8") as f:
                json.dump({str(k): v for k, v in docs.items()}, f)
        if args.check_infeasible:
            check_infeasible(docs[n], args.clearance == "on", args.workers)
    print(f"\nload average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
