"""Solver robustness: cold solves from random starts drawn inside the feasible region.

The feasible region is defined two honest ways, half the starts each:

* **grid cells** -- a continuation-solved envelope (altitude 250..850 m x vertical speed
  -170..-60 m/s, the other keys at the seed's values, ``--grid`` points per axis); a start is
  drawn uniformly inside a cell whose four corners all have a plan (the region between solved
  neighbours, where a plan exists unless the envelope has holes finer than a cell);
* **on a plan** -- a state of a solved plan (the plans of randomly chosen feasible grid points) at
  a random time in [0, 0.8 t_f]: feasible by construction, since the rest of that plan lands it.
  These vary all six states (mid-flip pitch and pitch rate, drift north).

Every start is solved cold (``optimize.solve``: its Hermite guesses and fallbacks, as a user's
``solve`` would) in a pool of ``--workers`` processes. Prints the converged fraction and lists
every failure with its start and IPOPT's status.

    python bench/solver_robustness.py [--starts 500] [--seed 0] [--workers 2] [--grid 11]
        [--solver ipopt|fatrop|riccati]

``--solver``: the solver of the cold solves (the region and the plans are IPOPT's); FATROP and
our interior point (``riccati``) then run without their IPOPT fallback, so the count is theirs.

Target (docs/envelope.md, "Solver robustness"): >= 99.5 % of 500 starts converge.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import dataclasses
import functools
import math
import os
import time
from typing import Any

import numpy as np

from optimize import riccati_nlp, solve
from optimize.solve import TUNNELS, plan_above_ground
from starship_mj.envelope import (
    envelope_document,
    parse_axis,
    point_scenario,
    points_without_plan,
    run_envelope,
)
from starship_mj.errors import ScenarioError
from starship_mj.layout import OMEGA, PHI, R_NORTH, R_UP, V_NORTH, V_UP
from starship_mj.scenario import Scenario, default_scenario, scenario_from_dict, scenario_to_dict

TARGET = 0.995
# On-plan starts are taken before this fraction of the plan's t_f (the last seconds are a
# vertical descent a few metres above the pad: a trivial, not a hard, start).
PLAN_TIME_FRACTION = 0.8


def with_start(base: Scenario, state: np.ndarray) -> Scenario:
    """``base`` starting from a seed-ordered state (SI, rad)."""
    initial = dataclasses.replace(
        base.initial,
        altitude_m=float(state[R_UP]),
        north_m=float(state[R_NORTH]),
        v_up_m_s=float(state[V_UP]),
        v_north_m_s=float(state[V_NORTH]),
        pitch_deg=math.degrees(float(state[PHI])),
        pitch_rate_deg_s=math.degrees(float(state[OMEGA])),
    )
    return dataclasses.replace(base, initial=initial)


def cold_solve(
    doc: dict[str, Any], solver: str = "ipopt", mu_strategy: str | None = None
) -> tuple[bool, str, int, float, float | None, str]:
    """Worker: one cold solve; (converged to a plan that stays above the ground, the solver's
    status, iterations, CPU s, t_f, the guess it converged from); ``mu_strategy``: our
    interior point's barrier updates, ``cold`` or ``cold/warm`` (default
    :data:`optimize.riccati_nlp.MU_STRATEGY` and ``WARM_MU_STRATEGY``)."""
    if mu_strategy is not None:
        cold, _, warm = mu_strategy.partition("/")
        if (riccati_nlp.MU_STRATEGY, riccati_nlp.WARM_MU_STRATEGY) != (cold, warm or cold):
            riccati_nlp.MU_STRATEGY, riccati_nlp.WARM_MU_STRATEGY = cold, warm or cold
            riccati_nlp.clear_cache()
    scenario = scenario_from_dict(doc)
    c0 = time.process_time()
    sol = solve(scenario, raise_on_failure=False, solver=solver, fatrop_fallback=False)
    dt = time.process_time() - c0
    ok = sol.success and plan_above_ground(sol.trajectory)
    status = sol.return_status if ok or not sol.success else TUNNELS
    return (ok, status, sol.iterations, dt, sol.t_final_s if ok else None, sol.initial_guess)


def cell_starts(env: dict[str, Any], rng: np.random.Generator, n: int) -> list[dict[str, float]]:
    xs, ys = env["x"]["values"], env["y"]["values"]
    ok = env["feasible"]
    cells = [
        (i, j)
        for j in range(len(ys) - 1)
        for i in range(len(xs) - 1)
        if ok[j][i] and ok[j][i + 1] and ok[j + 1][i] and ok[j + 1][i + 1]
    ]
    out = []
    for k in rng.integers(0, len(cells), n):
        i, j = cells[int(k)]
        out.append(
            {
                env["x"]["key"]: float(rng.uniform(xs[i], xs[i + 1])),
                env["y"]["key"]: float(rng.uniform(ys[j], ys[j + 1])),
            }
        )
    print(f"grid cells: {len(cells)} of {(len(xs) - 1) * (len(ys) - 1)} have four solved corners")
    return out


def plan_starts(
    env: dict[str, Any], base: Scenario, base_sol: Any, rng: np.random.Generator, n: int
) -> list[np.ndarray]:
    """States on plans of random feasible grid points (each plan solved warm from the seed)."""
    from starship_mj.envelope import Axis

    x = Axis(env["x"]["key"], tuple(env["x"]["values"]))
    y = Axis(env["y"]["key"], tuple(env["y"]["values"]))
    points = [
        (i, j) for j in range(len(y.values)) for i in range(len(x.values)) if env["feasible"][j][i]
    ]
    plans = []
    for k in rng.choice(len(points), size=min(25, len(points)), replace=False):
        sol = solve(
            point_scenario(base, x, y, *points[int(k)]), warm_start=base_sol, raise_on_failure=False
        )
        if sol.success:
            plans.append(sol.trajectory)
    out: list[np.ndarray] = []
    while len(out) < n:
        traj = plans[int(rng.integers(0, len(plans)))]
        t = rng.uniform(0.0, PLAN_TIME_FRACTION * traj.t_final_s)
        out.append(np.array(traj.state_at(np.array([t]))[0]))
    print(f"plans: {len(plans)} solved plans as sources")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--starts", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--grid", type=int, default=11)
    ap.add_argument("--solver", choices=("ipopt", "fatrop", "riccati"), default="ipopt")
    ap.add_argument(
        "--mu-strategy",
        choices=("monotone", "adaptive", "adaptive/monotone", "monotone/adaptive"),
        default=None,
        help="riccati's barrier updates, cold[/warm] (default: optimize.riccati_nlp's)",
    )
    args = ap.parse_args()
    print(
        f"machine: {os.cpu_count()} CPU(s), load average {os.getloadavg()[0]:.2f} before; "
        f"cold solves by {args.solver}"
        + (f", mu_strategy {args.mu_strategy}" if args.mu_strategy else "")
    )
    base = default_scenario()
    base_sol = solve(base)
    x = parse_axis(f"altitude_m=250:850:{args.grid}", "--x")
    y = parse_axis(f"v_up_m_s=-170:-60:{args.grid}", "--y")
    t0 = time.perf_counter()
    env = envelope_document(run_envelope(base_sol, x, y, (), workers=args.workers, progress=False))
    print(
        f"region envelope {args.grid} x {args.grid}: {env['counts']['verdicts']} in "
        f"{time.perf_counter() - t0:.1f} s"
    )
    for pt in points_without_plan(env):
        print(
            f"  region point without a plan: altitude {pt['x']:g} m, v_up {pt['y']:g} m/s: "
            f"{pt['verdict']} ({pt['status']})"
        )
    rng = np.random.default_rng(args.seed)
    n_cell = args.starts // 2
    scenarios: list[tuple[str, Scenario]] = []
    for values in cell_starts(env, rng, n_cell):
        s = dataclasses.replace(base, initial=dataclasses.replace(base.initial, **values))
        scenarios.append(("cell", s))
    skipped = 0
    for state in plan_starts(env, base, base_sol, rng, 4 * (args.starts - n_cell)):
        if len(scenarios) == args.starts:
            break
        try:
            s = with_start(base, state)
            scenario_from_dict(scenario_to_dict(s))  # a valid start (hull above the ground)
        except ScenarioError:
            skipped += 1
            continue
        scenarios.append(("plan", s))
    print(f"starts: {len(scenarios)} ({n_cell} in cells; on plans, {skipped} invalid skipped)")

    t0 = time.perf_counter()
    with cf.ProcessPoolExecutor(args.workers) as pool:
        docs = [scenario_to_dict(s) for _, s in scenarios]
        results = list(
            pool.map(
                functools.partial(cold_solve, solver=args.solver, mu_strategy=args.mu_strategy),
                docs,
            )
        )
    wall = time.perf_counter() - t0
    ok = [r[0] for r in results]
    frac = sum(ok) / len(ok)
    its = np.array([r[2] for r in results])
    print(
        f"\nconverged: {sum(ok)}/{len(ok)} = {frac:.2%} ({'>=' if frac >= TARGET else '<'} "
        f"{TARGET:.1%}); iterations median {np.median(its):.0f}, p95 {np.percentile(its, 95):.0f}, "
        f"max {its.max()}; {wall:.1f} s on {args.workers} worker(s)"
    )
    for kind in ("cell", "plan"):
        sel = [r for (k, _), r in zip(scenarios, results, strict=True) if k == kind]
        print(f"  {kind}: {sum(r[0] for r in sel)}/{len(sel)}")
    guesses: dict[str, int] = {}
    for r in results:
        if r[0]:
            label = r[5].split(" t_f=")[0].split(" from ")[0]
            guesses[label] = guesses.get(label, 0) + 1
    cpu = np.array([r[3] for r in results])
    print(
        f"  converged from: {guesses}; CPU s per solve median {np.median(cpu):.2f}, "
        f"p95 {np.percentile(cpu, 95):.2f}, max {cpu.max():.2f}"
    )
    for (kind, s), r in zip(scenarios, results, strict=True):
        if not r[0]:
            i = s.initial
            print(
                f"  FAILED ({kind}): altitude {i.altitude_m:.1f} m, north {i.north_m:.1f} m, "
                f"v_up {i.v_up_m_s:.1f}, v_north {i.v_north_m_s:.1f} m/s, pitch {i.pitch_deg:.1f} deg, "
                f"rate {i.pitch_rate_deg_s:.1f} deg/s: {r[1]} after {r[2]} iterations"
            )
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
