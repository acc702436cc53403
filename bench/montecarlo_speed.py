"""Monte Carlo throughput: dispersed cases (each flown open loop AND with tracking) per second.

Solves the scenario (default: the seed; ``--scenario realistic`` for the world beyond the plan)
once, then runs the same seeded campaign on a local process pool of 1 and 2 workers (and, with
``--dask``, on a 2-worker Dask LocalCluster), and prints cases/s, the speed-up over 1 worker, and
the time of one flight per mode in this process (with each run's world built, as the workers do).
Results are checked to be identical across executors (same seed -> same per-run outcomes, world
draws included).

    python bench/montecarlo_speed.py [--runs 100] [--seed 0] [--dask] [--scenario realistic]

Targets: >= 20 cases/s on a 2-core machine in the seed's world (issue 6), >= 15 in the realistic
world (issue 13); near-linear speed-up from 1 to 2 workers.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np

from optimize import solve
from starship_mj import montecarlo as mc
from starship_mj.campaign_world import draw_world, effects_present
from starship_mj.scenario import resolve_scenario_arg

TARGET_CASES_PER_S = 20.0  # the seed's calm, ideal world
WORLD_TARGET_CASES_PER_S = 15.0  # a world beyond the plan (wind, actuators, sensors + EKF)


def _flight_times(reference, scenario, repeats: int = 5) -> dict[str, float]:  # type: ignore[no-untyped-def]
    payload = mc.make_payload(reference, scenario)
    ctx = mc._context(payload)
    vehicle = mc.draw_dispersions(scenario.dispersions, 12345, repeats)
    world = draw_world(scenario.dispersions, 12345, repeats, mc.TRUNCATION_SIGMA)
    draws = np.hstack([vehicle, world])  # the rows a campaign's workers fly
    out = {}
    for mode in mc.MODES:
        mc.fly_case(ctx, draws[0], mode)  # warm: gains, model compile
        times, cpus = [], []
        for d in draws:
            ctx.last_world = None  # each run builds its world (once for both modes)
            t0, c0 = time.perf_counter(), time.process_time()
            mc.fly_case(ctx, d, mode)
            times.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
        out[mode] = (statistics.median(times), statistics.median(cpus))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dask", action="store_true", help="also a 2-worker Dask LocalCluster")
    ap.add_argument("--scenario", default=None, help="scenario file or preset (default: seed)")
    args = ap.parse_args()

    sol = solve(resolve_scenario_arg(args.scenario))
    assert sol.success, sol.status
    reference, scenario = sol.trajectory, sol.scenario
    print(
        f"machine: {mc.default_workers()} CPU(s), load average {os.getloadavg()[0]:.2f} before "
        f"the benchmark; {args.runs} dispersed cases x 2 modes, scenario {scenario.name}"
    )
    for mode, (t, c) in _flight_times(reference, scenario, repeats=11).items():
        print(
            f"  one {mode:>9} flight (median, in-process): {t * 1e3:6.1f} ms wall, {c * 1e3:6.1f} ms CPU"
        )

    kw = {"seed": args.seed, "progress": False, "nominal": False}
    results = {}
    loads = {}
    for workers in (1, 2):
        r = mc.run_campaign(reference, scenario, args.runs, workers=workers, **kw)
        results[f"pool-{workers}"] = r
        loads[f"pool-{workers}"] = os.getloadavg()[0]
    if args.dask:
        import distributed

        with distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
        ) as cluster:
            results["dask-2"] = mc.run_campaign(
                reference, scenario, args.runs, scheduler=cluster, **kw
            )
            loads["dask-2"] = os.getloadavg()[0]

    base = results["pool-1"]
    # cpu ms/case: worker CPU time per case. slots / that is what an otherwise idle machine would
    # give; the wall-clock columns also absorb whatever else runs on a shared machine.
    print(
        f"{'executor':>10} {'wall s':>8} {'cases/s':>8} {'speed-up':>9} {'chunk':>6} "
        f"{'cpu ms/case':>12} {'idle-machine cases/s':>21} {'load after':>11}"
    )
    for name, r in results.items():
        cpu = r.cpu_s / r.runs
        print(
            f"{name:>10} {r.wall_s:8.2f} {r.cases_per_s:8.2f} "
            f"{base.wall_s / r.wall_s:8.2f}x {r.chunk_size:6d} {cpu * 1e3:12.1f} "
            f"{r.slots / cpu:21.2f} {loads[name]:11.2f}"
        )
        same = r.touchdowns == base.touchdowns and np.array_equal(r.draws, base.draws)
        assert same, f"{name}: per-run results differ from pool-1"
    best = max(r.cases_per_s for r in results.values())
    for mode in mc.MODES:
        s = mc.mode_summary(base, mode)
        lo, hi = s["landed_fraction_ci95"]
        print(f"  {mode:>9}: landed {s['landed_fraction']:.1%} (95% CI {lo:.1%}..{hi:.1%})")
    worldly = any(effects_present(scenario).values())
    target = WORLD_TARGET_CASES_PER_S if worldly else TARGET_CASES_PER_S
    verdict = "meets" if best >= target else "MISSES"
    print(
        f"best throughput {best:.2f} cases/s: {verdict} the {target:g} cases/s target; "
        f"results identical across executors"
    )


if __name__ == "__main__":
    main()
