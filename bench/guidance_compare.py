"""Guidance compared: landed fractions per mode, the MPC's re-solve times and campaign speed.

Solves the default scenario (or ``--scenario PRESET|FILE``), then

1. flies ``--replan-flights`` MPC flights (the nominal one and dispersed ones, ``measured``
   latency) in this process and prints the re-solve time distribution: wall time (what the
   ``measured`` latency uses; inflated by other load on the machine) and this thread's CPU time;
2. runs one seeded campaign of ``--runs`` dispersed cases per mode (``budget`` latency for the
   MPC, as ``montecarlo`` does; every dispersion times ``--dispersion-scale``) and prints each
   mode's landed fraction with its Wilson 95 % interval, failures by outcome, the touchdown
   scatter (median and p95 of |north miss|, |v_up|, |v_north|, |pitch| over touched-down runs),
   cases/s and worker CPU seconds per case.

    python bench/guidance_compare.py [--runs 100] [--workers 2] [--modes open-loop,tracking,pd,mpc]
        [--scenario seed|realistic|FILE] [--dispersion-scale 2] [--replan-flights 5]

Targets (``docs/guidance.md``): re-solve median <= 20 ms and p99 <= 50 ms; MPC campaigns >= 2
cases/s on 2 cores; PD lands >= 90 % of the default dispersions.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from optimize import solve
from starship_mj import guidance
from starship_mj import montecarlo as mc
from starship_mj.scenario import resolve_scenario_arg
from starship_mj.sim import fly
from starship_mj.stats import wilson_interval

TARGET_SOLVE_MS_P50 = 20.0
TARGET_SOLVE_MS_P99 = 50.0
TARGET_MPC_CASES_PER_S = 2.0
TARGET_PD_LANDED = 0.90


def replan_times(reference, scenario, flights: int, seed: int) -> dict[str, np.ndarray]:  # type: ignore[no-untyped-def]
    """Pooled re-solve wall and CPU times (ms) of ``flights`` MPC flights (measured latency)."""
    draws = mc.draw_dispersions(scenario.dispersions, seed, max(flights - 1, 1))
    params = mc.params_from_scenario(scenario)
    x_nom = np.array(reference.state[0])
    wall: list[float] = []
    cpu: list[float] = []
    failures = count = 0
    for k in range(flights):
        if k == 0:
            x0, flown, cm = x_nom, params, 0.0
        else:
            x0, flown, cm = mc.dispersed_case(x_nom, params, draws[k - 1])
        c = guidance.make_controller("mpc", reference, scenario, latency_default="measured")
        fly(
            reference, scenario, "mpc", controller=c, initial_state=x0, flown_params=flown,
            cm_offset_m=cm, record=False,
        )  # fmt: skip
        wall += c.solve_ms
        cpu += c.solve_cpu_ms
        failures += c.failures
        count += len(c.solve_ms)
    return {"wall": np.array(wall), "cpu": np.array(cpu), "failures": failures, "count": count}


def scatter(touchdowns) -> str:  # type: ignore[no-untyped-def]
    """Median and p95 of the touchdown errors over the runs that touched down."""
    down = [td for td in touchdowns if td.touchdown]
    if not down:
        return "no touchdown"
    cols = {
        "|north| m": [abs(td.north_m) for td in down],
        "|v_up| m/s": [abs(td.v_up_m_s) for td in down],
        "|v_north| m/s": [abs(td.v_north_m_s) for td in down],
        "|pitch| deg": [abs(td.pitch_deg) for td in down],
    }
    return (
        ", ".join(f"{k} {np.median(v):.2f} / {np.percentile(v, 95):.2f}" for k, v in cols.items())
        + " (median / p95)"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--modes", default=",".join(guidance.MODES))
    ap.add_argument("--scenario", default=None, help="preset or scenario file (default seed)")
    ap.add_argument("--replan-flights", type=int, default=5)
    ap.add_argument("--dispersion-scale", type=float, default=1.0)
    args = ap.parse_args()
    modes = guidance.check_modes(args.modes)

    scenario = resolve_scenario_arg(args.scenario)
    sol = solve(scenario)
    reference, scenario = sol.trajectory.base(), sol.scenario
    print(
        f"machine: {os.cpu_count()} CPU(s), load average {os.getloadavg()[0]:.2f} before the "
        f"benchmark (other work shares it: wall times include its contention)"
    )
    if "mpc" in modes and args.replan_flights > 0:
        r = replan_times(reference, scenario, args.replan_flights, args.seed + 1)
        for name, v in (("wall", r["wall"]), ("thread CPU", r["cpu"])):
            print(
                f"mpc re-solve {name} (ms, {v.size} re-solves in {args.replan_flights} "
                f"flights, {scenario.mpc.nodes} nodes): median {np.median(v):.1f}, "
                f"p99 {np.percentile(v, 99):.1f}, max {v.max():.1f} "
                f"(targets {TARGET_SOLVE_MS_P50:g} / {TARGET_SOLVE_MS_P99:g})"
            )
        print(f"mpc re-solves failed or over budget (measured latency): {r['failures']}")
        print(f"load average after the re-solve timing: {os.getloadavg()[0]:.2f}")

    print(
        f"campaign: {args.runs} dispersed cases, seed {args.seed}, {args.workers} worker(s), "
        f"dispersions x{args.dispersion_scale:g}, scenario {scenario.name}"
    )
    for mode in modes:
        t0 = time.perf_counter()
        res = mc.run_campaign(
            reference, scenario, args.runs, seed=args.seed, workers=args.workers,
            progress=False, modes=(mode,), nominal=False, dispersion_scale=args.dispersion_scale,
        )  # fmt: skip
        wall = time.perf_counter() - t0
        tds = res.touchdowns[mode]
        landed = sum(td.landed for td in tds)
        lo, hi = wilson_interval(landed, len(tds))
        outcomes: dict[str, int] = {}
        for td in tds:
            outcomes[td.outcome] = outcomes.get(td.outcome, 0) + 1
        fails = ", ".join(f"{k} {v}" for k, v in sorted(outcomes.items()) if k != "landed")
        print(
            f"{mode:>9}: landed {landed}/{len(tds)} = {landed / len(tds):.1%} "
            f"(95% CI {lo:.1%}..{hi:.1%}); failures: {fails or 'none'}; "
            f"{res.cases_per_s:.2f} cases/s ({wall:.1f} s with start-up), "
            f"{res.cpu_s / res.runs:.3f} worker CPU s/case "
            f"(load {os.getloadavg()[0]:.1f})"
        )
        print(f"{'':>9}  touchdown scatter: {scatter(tds)}")
        print(f"{'':>9}  failed runs: {[i for i, td in enumerate(tds) if not td.landed]}")


if __name__ == "__main__":
    main()
