"""Where an envelope sweep's time goes: solves by outcome, flights by mode, pool start-up, imports.

Runs one grid over the box of ``bench/envelope_speed.py`` in this process (a one-thread executor,
so every call is timed here) with timing wrappers around the envelope's solve, flight and
diagnosis steps, and measures separately what a process pool adds (start-up, the imports a
worker pays before its first point).

    python bench/envelope_profile.py [--size 7] [--modes tracking]

CPU seconds are this process's (``time.process_time``), wall seconds ``time.perf_counter``.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import os
import subprocess
import sys
import time
from collections import defaultdict
from typing import Any

from starship_mj import envelope
from starship_mj.envelope import parse_axis, run_envelope

BOX = ("altitude_m", 300.0, 800.0, "v_up_m_s", -160.0, -80.0)
# What a worker imports before its first point (the envelope, the solver, the simulator).
WORKER_IMPORTS = "import starship_mj.envelope, optimize, optimize.elastic, starship_mj.sim"


class Tally:
    """CPU and wall seconds and counts per label."""

    def __init__(self) -> None:
        self.cpu: dict[str, float] = defaultdict(float)
        self.wall: dict[str, float] = defaultdict(float)
        self.count: dict[str, int] = defaultdict(int)

    def add(self, label: str, cpu_s: float, wall_s: float) -> None:
        self.cpu[label] += cpu_s
        self.wall[label] += wall_s
        self.count[label] += 1

    def show(self, title: str) -> None:
        print(title)
        for label in sorted(self.cpu, key=lambda k: -self.cpu[k]):
            print(
                f"  {label:<40} {self.count[label]:4d} calls  CPU {self.cpu[label]:7.2f} s  "
                f"wall {self.wall[label]:7.2f} s"
            )


def timed(tally: Tally, fn: Any, label_of: Any) -> Any:
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        c0, w0 = time.process_time(), time.perf_counter()
        out = fn(*args, **kwargs)
        tally.add(label_of(out, args, kwargs), time.process_time() - c0, time.perf_counter() - w0)
        return out

    return wrapper


def _worker_ready(_: int) -> int:
    import optimize.elastic  # noqa: F401  (what a worker's first point imports)
    import starship_mj.sim  # noqa: F401

    return os.getpid()


def pool_start_s(workers: int) -> float:
    """Wall seconds from creating a process pool to every worker having the solver and simulator
    imported."""
    t0 = time.perf_counter()
    with cf.ProcessPoolExecutor(workers) as pool:
        list(pool.map(_worker_ready, range(workers)))
        return time.perf_counter() - t0


def import_s() -> float:
    """Wall seconds a fresh interpreter takes for the worker's imports."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", WORKER_IMPORTS], check=True)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=7)
    ap.add_argument("--modes", default="tracking")
    args = ap.parse_args()
    modes = tuple(m for m in args.modes.split(",") if m)
    print(f"machine: {os.cpu_count()} CPU(s), load average {os.getloadavg()[0]:.2f}")
    print(f"fresh interpreter's worker imports: {import_s():.2f} s wall")
    print(f"process pool of 2, start-up with the imports: {pool_start_s(2):.2f} s wall")
    from optimize import solve
    from starship_mj.scenario import default_scenario

    c0, w0 = time.process_time(), time.perf_counter()
    base = solve(default_scenario())
    print(
        f"seed solve: CPU {time.process_time() - c0:.2f} s, wall {time.perf_counter() - w0:.2f} s"
    )
    solves, flights = Tally(), Tally()
    envelope.solve_point = timed(
        solves, envelope.solve_point, lambda out, a, k: f"solve -> {out[0].verdict}"
    )
    envelope.fly_point = timed(
        flights, envelope.fly_point, lambda out, a, k: f"flights ({','.join(a[2])})"
    )
    rungs = Tally()
    ladder = envelope._Ladder  # the rungs inside the solves above
    ladder.diagnose = timed(  # type: ignore[method-assign]
        rungs, ladder.diagnose, lambda out, a, k: "elastic diagnosis"
    )
    ladder.solve = timed(  # type: ignore[method-assign]
        rungs, ladder.solve, lambda out, a, k: a[1].split(" from")[0]
    )
    kx, x0, x1, ky, y0, y1 = BOX
    x = parse_axis(f"{kx}={x0}:{x1}:{args.size}", "--x")
    y = parse_axis(f"{ky}={y0}:{y1}:{args.size}", "--y")
    c0, w0 = time.process_time(), time.perf_counter()
    with cf.ThreadPoolExecutor(1) as pool:
        result = run_envelope(base, x, y, modes, executor=pool, progress=False)
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    points = [p for row in result.points for p in row]
    print(f"\n{args.size} x {args.size} in one thread: CPU {cpu:.2f} s, wall {wall:.2f} s")
    solves.show("solves (by the point's verdict after that call):")
    rungs.show("their rungs:")
    flights.show("flights:")
    by: dict[str, list[int]] = defaultdict(list)
    for p in points:
        by[p.verdict].append(p.iterations)
    for verdict, its in sorted(by.items()):
        print(f"  {verdict}: {len(its)} points, IPOPT iterations {sum(its)} (max {max(its)})")
    for j, row in enumerate(result.points):
        for i, p in enumerate(row):
            if not p.feasible or len(p.ladder) > 1:
                print(
                    f"  ({x.values[i]:g}, {y.values[j]:g}) {p.verdict}, CPU {p.solve_cpu_s:.2f} s:"
                    f" {' -> '.join(p.ladder)}"
                )
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
