"""The MPC's re-plans across its mass-estimate steps: IPOPT against our interior point (riccati).

Each thrust-to-mass estimate step ``eta`` (and aero estimate step) is its own re-planner, on the
vehicle ``starship_mj.guidance.mpc.replanner`` builds for it (mass and pitch inertia over
``eta``, force coefficients times ``aero / eta``). For each solver and step this prints making
the re-planner plus its first re-plan (this process's CPU, wall, and its compilers' CPU: with
riccati's stage functions reading the vehicle at run time, one library serves every step), the
median CPU and iterations of a re-plan from a moved start, and t_f against IPOPT's. Then how
many libraries each solver added to the compile cache (give it a fresh
``STARSHIP_MJ_NLP_CACHE`` to count them all).

    python bench/replan_steps.py [--steps 7] [--repeats 7]

A proposal's figures (docs/optimize.md, "Which solver is the default"): the MPC's re-plans stay
on IPOPT until the lead decides otherwise.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from solve_scaling import neighbour  # noqa: E402

import optimize  # noqa: E402
from optimize.compiled import cache_dir  # noqa: E402
from optimize.replan import Replanner  # noqa: E402
from optimize.solve import boundary_and_scaling  # noqa: E402
from starship_mj.guidance.mpc import AERO_STEP, ETA_STEP, REPLAN_IPOPT_OPTIONS  # noqa: E402
from starship_mj.physics import VehicleParams, scenario_params  # noqa: E402
from starship_mj.planning import plan_model  # noqa: E402
from starship_mj.scenario import default_scenario  # noqa: E402


def step_params(params: VehicleParams, eta: float, aero: float) -> VehicleParams:
    """The re-plan vehicle of one estimate step, as ``guidance.mpc.replanner`` makes it."""
    p = dataclasses.replace(
        params, mass_kg=params.mass_kg / eta, pitch_inertia_kg_m2=params.pitch_inertia_kg_m2 / eta
    )
    if aero != 1.0:
        p = dataclasses.replace(p, aero=p.aero.scaled(aero / eta, aero / eta, 1.0))
    return p


def _children_cpu() -> float:
    """CPU seconds of this process's finished children (the C compiler's runs)."""
    t = os.times()
    return t.children_user + t.children_system


def libraries() -> int:
    folder = cache_dir()
    return len(list(folder.glob("*.so"))) if folder.exists() else 0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=7, help="estimate steps (eta, then aero)")
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    scenario = default_scenario()
    plan = optimize.solve(scenario)
    params = scenario_params(scenario)
    scaling = boundary_and_scaling(scenario, plan_model(scenario, params).params)[2]
    start = boundary_and_scaling(neighbour(scenario), params)[0][:6]
    half = args.steps // 2
    steps = [(1.0 + ETA_STEP * (i - half), 1.0) for i in range(args.steps)]
    steps += [(1.0, 1.0 + AERO_STEP * (i + 1)) for i in range(2)]
    print(f"# {len(steps)} estimate steps, seed plan, {os.cpu_count()} CPUs, "
          f"load {os.getloadavg()[0]:.1f}; ms (CPU of this process unless wall or compiler)")  # fmt: skip
    print(
        " solver    eta   aero  make+1st      wall  compiler  re-plan  iter        t_f s   vs IPOPT"
    )
    tf_ipopt: dict[tuple[float, float], float] = {}
    for solver in ("ipopt", "riccati"):
        before = libraries()
        firsts, solves = [], []
        for eta, aero in steps:
            c0, t0, kids0 = time.process_time(), time.perf_counter(), _children_cpu()
            replanner = Replanner(
                scenario, plan, step_params(params, eta, aero), scaling,
                options=REPLAN_IPOPT_OPTIONS, solver=solver,
            )  # fmt: skip
            replanner.solve(start, plan)
            first = time.process_time() - c0
            first_wall, compiler = time.perf_counter() - t0, _children_cpu() - kids0
            cpus, iters = [], []
            for _ in range(args.repeats):
                c0 = time.process_time()
                r = replanner.solve(start, plan)
                cpus.append(time.process_time() - c0)
                iters.append(r.iterations)
            tf = r.t_final_s
            tf_ipopt.setdefault((eta, aero), tf)
            rel = abs(tf - tf_ipopt[(eta, aero)]) / tf_ipopt[(eta, aero)]
            firsts.append(first_wall)
            solves.append(statistics.median(cpus))
            print(f" {solver:8s} {eta:5.2f} {aero:5.2f} {first * 1e3:9.1f} {first_wall * 1e3:9.1f} "
                  f"{compiler * 1e3:8.0f} "
                  f"{solves[-1] * 1e3:8.2f} {statistics.median(iters):5.0f} {tf:12.6f} {rel:9.1e}"
                  f"{'' if r.success else '  ' + r.return_status}")  # fmt: skip
        print(f" {solver}: make + first re-plan wall median {statistics.median(firsts) * 1e3:.1f} ms "
              f"(max {max(firsts) * 1e3:.1f}), re-plan median {statistics.median(solves) * 1e3:.2f}"
              f" ms; {libraries() - before} libraries compiled")  # fmt: skip


if __name__ == "__main__":
    main()
