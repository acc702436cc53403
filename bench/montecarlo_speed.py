"""Monte Carlo throughput: dispersed cases (each flown open loop AND with tracking) per second.

Solves the scenario (default: the seed; ``--scenario realistic`` for the world beyond the plan)
once, then runs the same seeded campaign on a local process pool of 1 and 2 workers (and, with
``--dask``, on a 2-worker Dask LocalCluster), all on the native flight path
(``starship_mj.sim.native``), plus 2 workers on the Python reference path for the ratio; and
prints cases/s, the speed-up over 1 worker, and the time of one flight per mode and path in this
process (with each run's world built, as the workers do), and the floor: a case's MuJoCo steps
times MuJoCo's own RK4 step on the flights' model (in C, no callback), against a case's CPU. Results are checked to be identical
across executors and paths (same seed -> same per-run outcomes, world draws included).

    python bench/montecarlo_speed.py [--runs 100] [--seed 0] [--dask] [--scenario NAME ...]

Without ``--scenario`` it benchmarks the seed, then ``realistic``, in one run.

Targets: >= 60 cases/s on a 2-core machine in the seed's world (stretch 100), >= 30
in the realistic world; near-linear speed-up from 1 to 2 workers. On a shared machine the
wall-clock columns absorb the other load: the "idle-machine" column (slots / CPU per case) is
the figure to compare.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import time
from collections.abc import Iterator

import numpy as np

from optimize import solve
from starship_mj import montecarlo as mc
from starship_mj.campaign_world import draw_world, effects_present
from starship_mj.cbuild import DISABLE_ENV
from starship_mj.scenario import resolve_scenario_arg

TARGET_CASES_PER_S = 60.0  # the seed's calm, ideal world
WORLD_TARGET_CASES_PER_S = 30.0  # a world beyond the plan (wind, actuators, sensors + EKF)


def _flight_times(
    reference, scenario, repeats: int = 5, native: bool = True
) -> dict[str, tuple[float, float]]:
    payload = mc.make_payload(reference, scenario, flight_options={"native": native})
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


def _floor(reference, scenario, repeats: int = 11) -> tuple[float, float, float]:
    """``(steps, floor_s, cpu_s)`` per dispersed case (both modes), in this process: the MuJoCo
    steps a case takes, what MuJoCo's own RK4 step costs on the flights' model (no callback,
    contacts off, :mod:`mujoco.rollout`: the best case, a flight also settles on contacts)
    times those steps, and the case's CPU through the campaign's code (native path)."""
    import mujoco
    from mujoco import rollout

    from starship_mj.guidance import CAMPAIGN_LATENCY, make_controller
    from starship_mj.sim import fly
    from starship_mj.sim.model import DEFAULT_TIMESTEP_S, flight_model
    from starship_mj.sim.replay import _DISABLE_CONTACT

    ctx = mc._context(mc.make_payload(reference, scenario))
    vehicle = mc.draw_dispersions(scenario.dispersions, 12345, repeats)
    world = draw_world(scenario.dispersions, 12345, repeats, mc.TRUNCATION_SIGMA)
    steps, cpus = [], []
    for row in np.hstack([vehicle, world]):
        x0, flown, cm = mc.dispersed_case(ctx.nominal_state, ctx.params, row[: vehicle.shape[1]])
        built = ctx.world_for(row[vehicle.shape[1] :])
        c0, n = time.process_time(), 0
        for mode in mc.MODES:
            law = make_controller(mode, reference, scenario, latency_default=CAMPAIGN_LATENCY)
            r = fly(reference, scenario, mode, initial_state=x0, flown_params=flown,
                    cm_offset_m=cm, world=built, record=False, controller=law)  # fmt: skip
            n += r.n_steps
        cpus.append(time.process_time() - c0)
        steps.append(n)
    model = flight_model(scenario.vehicle.geometry, ctx.params, DEFAULT_TIMESTEP_S)
    model.opt.disableflags = _DISABLE_CONTACT
    data = mujoco.MjData(model)
    data.qpos[:] = (0.0, 500.0, 1.5)  # high above the ground, falling
    kind = mujoco.mjtState.mjSTATE_FULLPHYSICS
    start = np.empty((1, mujoco.mj_stateSize(model, kind)))
    mujoco.mj_getState(model, data, start[0], kind)
    per_step = []
    for _ in range(repeats):  # steps in C, no callback (mujoco.rollout)
        c0 = time.process_time()
        rollout.rollout(model, data, start, nstep=1000)
        per_step.append((time.process_time() - c0) / 1000)
    n_steps = statistics.median(steps)
    return n_steps, n_steps * min(per_step), statistics.median(cpus)


@contextlib.contextmanager
def _reference_path(on: bool) -> Iterator[None]:
    """With ``on``, no compiled code at all (``STARSHIP_MJ_NO_NATIVE``): the flights' Python
    callback AND the navigation filter's CasADi virtual machine, the references."""
    before = os.environ.get(DISABLE_ENV)
    if on:
        os.environ[DISABLE_ENV] = "1"
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(DISABLE_ENV, None)
        else:
            os.environ[DISABLE_ENV] = before


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dask", action="store_true", help="also a 2-worker Dask LocalCluster")
    ap.add_argument(
        "--scenario",
        action="append",
        default=None,
        help="scenario file or preset, repeatable ('seed' for the seed; default: seed and "
        "realistic, one after the other in this run)",
    )
    args = ap.parse_args()
    for name in args.scenario or ["seed", "realistic"]:
        _bench(None if name == "seed" else name, args)


def _bench(scenario_arg: str | None, args: argparse.Namespace) -> None:
    """Every figure of one scenario's campaign (see the module docstring)."""
    sol = solve(resolve_scenario_arg(scenario_arg))
    assert sol.success, sol.status
    reference, scenario = sol.trajectory, sol.scenario
    print(
        f"machine: {mc.default_workers()} CPU(s), load average {os.getloadavg()[0]:.2f} before "
        f"the benchmark; {args.runs} dispersed cases x 2 modes, scenario {scenario.name}"
    )
    for native, path in ((True, "native"), (False, "Python")):
        with _reference_path(not native):
            times = _flight_times(reference, scenario, 11, native)
        for mode, (t, c) in times.items():
            print(
                f"  one {mode:>9} flight, {path:>6} path (median, in-process): "
                f"{t * 1e3:6.1f} ms wall, {c * 1e3:6.1f} ms CPU"
            )

    steps, floor, case_cpu = _floor(reference, scenario)
    print(
        f"  floor: {steps:.0f} MuJoCo steps per case x MuJoCo's own step = {floor * 1e3:.1f} ms "
        f"CPU per case ({2 / floor:.0f} cases/s on 2 slots); a case here takes "
        f"{case_cpu * 1e3:.1f} ms CPU ({case_cpu / floor:.2f}x the floor)"
    )

    kw = {"seed": args.seed, "progress": False, "nominal": False}
    results = {}
    loads = {}
    for workers in (1, 2):
        r = mc.run_campaign(reference, scenario, args.runs, workers=workers, **kw)
        results[f"pool-{workers}"] = r
        loads[f"pool-{workers}"] = os.getloadavg()[0]
    python_path = {"native": False}
    with _reference_path(True):  # the workers start inside: they inherit the switch
        results["py-pool-2"] = mc.run_campaign(
            reference, scenario, args.runs, workers=2, flight_options=python_path, **kw
        )
    loads["py-pool-2"] = os.getloadavg()[0]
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
    native_cpu = results["pool-2"].cpu_s / results["pool-2"].runs
    python_cpu = results["py-pool-2"].cpu_s / results["py-pool-2"].runs
    print(
        f"  CPU per case, native / Python path (2 workers, one run): "
        f"{native_cpu * 1e3:.1f} / {python_cpu * 1e3:.1f} ms = {native_cpu / python_cpu:.2f}"
    )
    best = max(r.cases_per_s for name, r in results.items() if not name.startswith("py-"))
    idle = max(
        r.slots * r.runs / r.cpu_s for name, r in results.items() if not name.startswith("py-")
    )
    for mode in mc.MODES:
        s = mc.mode_summary(base, mode)
        lo, hi = s["landed_fraction_ci95"]
        print(f"  {mode:>9}: landed {s['landed_fraction']:.1%} (95% CI {lo:.1%}..{hi:.1%})")
    worldly = any(effects_present(scenario).values())
    target = WORLD_TARGET_CASES_PER_S if worldly else TARGET_CASES_PER_S
    verdict = "meets" if best >= target else "MISSES"
    idle_verdict = "meets" if idle >= target else "MISSES"
    print(
        f"best throughput {best:.2f} cases/s (wall): {verdict} the {target:g} cases/s target; "
        f"idle-machine estimate {idle:.2f} cases/s: {idle_verdict} it; results identical across "
        f"executors and paths"
    )


if __name__ == "__main__":
    main()
