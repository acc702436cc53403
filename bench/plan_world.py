"""Solve time of the plan that knows the world against the plain problem, and convergence.

Prints, at the same node count, the median IPOPT wall time (and iterations) of the seed problem
and of the seed with each extension and all three (mass state at Isp 330 s, gimbal 15 deg/s and
throttle 1 /s rate limits, 8 m/s steady wind); target: all three <= 2x the plain problem. Then
the independent trapezoidal reference (tests/plan_reference.py) at 100-400 intervals beside the
LGR solution, the relative differences in t_f, cost and propellant.

    python bench/plan_world.py [--nodes 100] [--repeats 5]
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from plan_reference import solve_reference  # noqa: E402

import optimize  # noqa: E402
from starship_mj.scenario import Actuators, Propellant, Scenario, Wind  # noqa: E402

SEED = Scenario()
CASES = {
    "plain": SEED,
    "mass": dataclasses.replace(SEED, propellant=Propellant(isp_s=330.0)),
    "rate": dataclasses.replace(
        SEED, actuators=Actuators(gimbal_rate_max_deg_s=15.0, throttle_rate_max_per_s=1.0)
    ),
    "wind": dataclasses.replace(SEED, wind=Wind(speed_m_s=8.0)),
}
CASES["all"] = dataclasses.replace(
    CASES["mass"], actuators=CASES["rate"].actuators, wind=CASES["wind"].wind
)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--nodes", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-reference", action="store_true", help="timings only")
    args = ap.parse_args()
    print(
        f"solve time at {args.nodes} nodes, median of {args.repeats} round-robin repeats"
        " (cached NLP, cold start);"
    )
    print("IPOPT CPU is its process time, steadier than wall time on a shared machine")
    # Round robin over the cases, so the load of a shared machine falls on all of them alike.
    samples: dict[str, list[tuple[float, float, int]]] = {name: [] for name in CASES}
    for scen in CASES.values():
        optimize.solve(scen, nodes=args.nodes)  # build and cache the NLP
    last = {}
    for _ in range(args.repeats):
        for name, scen in CASES.items():
            t0 = time.perf_counter()
            last[name] = optimize.solve(scen, nodes=args.nodes)
            samples[name].append(
                (time.perf_counter() - t0, last[name].solve_cpu_s, last[name].iterations)
            )
    wall = {name: statistics.median(s[0] for s in runs) for name, runs in samples.items()}
    cpu = {name: statistics.median(s[1] for s in runs) for name, runs in samples.items()}
    for name, sol in last.items():
        iters = statistics.median(s[2] for s in samples[name])
        print(f"  {name:6s} wall {wall[name] * 1e3:7.1f} ms (x{wall[name] / wall['plain']:.2f})"
              f"  IPOPT CPU {cpu[name] * 1e3:7.1f} ms (x{cpu[name] / cpu['plain']:.2f})"
              f"  {iters:3.0f} iterations  t_f {sol.t_final_s:.5f} s  cost {sol.cost:.6f}")  # fmt: skip
    if args.no_reference:
        return
    print("convergence against the trapezoidal reference (relative differences ref/LGR - 1)")
    for name in ("mass", "rate", "wind", "all"):
        sol = optimize.solve(CASES[name], nodes=args.nodes)
        tr = sol.trajectory
        for n in (100, 200, 400):
            ref = solve_reference(CASES[name], sol.plan, n, (tr.time_s, tr.state, tr.control))
            dprop = (
                ref.propellant_kg / sol.propellant_used_kg - 1 if sol.propellant_used_kg else 0.0
            )
            print(f"  {name:5s} trapezoid {n:4d}: t_f {ref.t_final_s / sol.t_final_s - 1:+.2e}"
                  f"  cost {ref.cost / sol.cost - 1:+.2e}  propellant {dprop:+.2e}")  # fmt: skip


if __name__ == "__main__":
    main()
