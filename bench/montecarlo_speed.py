"""Monte Carlo throughput: dispersed cases (each flown open loop AND with tracking) per second.

Solves the default scenario once, then runs the same seeded campaign on a local process pool of
1 and 2 workers (and, with ``--dask``, on a 2-worker Dask LocalCluster), and prints cases/s, the
speed-up over 1 worker, and the time of one flight per mode in this process. Results are checked to
be identical across executors (same seed -> same per-run outcomes).

    python bench/montecarlo_speed.py [--runs 100] [--seed 0] [--dask]

Target (issue 6): >= 20 cases/s on a 2-core machine, near-linear speed-up from 1 to 2 workers.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np

from optimize import solve
from starship_mj import montecarlo as mc
from starship_mj.scenario import default_scenario

TARGET_CASES_PER_S = 20.0


def _flight_times(reference, scenario, repeats: int = 5) -> dict[str, float]:  # type: ignore[no-untyped-def]
    payload = mc.make_payload(reference, scenario)
    ctx = mc._context(payload)
    draws = mc.draw_dispersions(scenario.dispersions, 12345, repeats)
    out = {}
    for mode in mc.MODES:
        mc.fly_case(ctx, draws[0], mode)  # warm: gains, model compile
        times, cpus = [], []
        for d in draws:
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
    args = ap.parse_args()

    sol = solve(default_scenario())
    assert sol.success, sol.status
    reference, scenario = sol.trajectory, sol.scenario
    print(
        f"machine: {mc.default_workers()} CPU(s), load average {os.getloadavg()[0]:.2f} before "
        f"the benchmark; {args.runs} dispersed cases x 2 modes"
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
    verdict = "meets" if best >= TARGET_CASES_PER_S else "MISSES"
    print(
        f"best throughput {best:.2f} cases/s: {verdict} the {TARGET_CASES_PER_S:g} cases/s target; "
        f"results identical across executors"
    )


if __name__ == "__main__":
    main()
