"""Real-time factor of the MuJoCo replay, per mode, at the default timestep.

Run: ``python bench/replay_speed.py [--timestep S] [--repeats N]``. Solves the default scenario
(or reads ``--solution DIR``), then times :func:`starship_mj.sim.fly` for each mode. The
real-time factor is simulated seconds (powered flight + settling) per wall second; the per-step
cost is the flight's wall time over its MuJoCo steps (RK4: four force-callback calls per step).
The tracking gain design is timed separately (done once per reference, reused by Monte Carlo).
Wall times are the best of the repeats; the CPU time (``time.process_time``) is printed too.
``--world NAME|FILE`` flies a world beyond the plan: a preset's sections (``realistic``) or a world
TOML (``[wind] [actuators] [propellant] [sensors]``); the world is built once, outside the timing.
"""

from __future__ import annotations

import argparse
import statistics
import time

from starship_mj.scenario import default_scenario
from starship_mj.sim import design_tracking, fly
from starship_mj.sim.model import DEFAULT_TIMESTEP_S
from starship_mj.sim.replay import nominal_params


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--solution", help="solution folder (default: solve the seed scenario)")
    parser.add_argument("--timestep", type=float, default=DEFAULT_TIMESTEP_S)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--world", help="a preset name or a world TOML to fly in")
    args = parser.parse_args()

    if args.solution:
        from starship_mj.results import load_solution

        folder = load_solution(args.solution)
        reference, scenario = folder.trajectory, folder.scenario
    else:
        import optimize

        scenario = default_scenario()
        reference = optimize.solve(scenario).trajectory
    params = nominal_params(scenario)
    world_kw = {}
    if args.world:
        world_kw["world"] = _world(args.world, scenario, reference)

    t0 = time.perf_counter()
    gains = design_tracking(reference, scenario, params)
    design_s = time.perf_counter() - t0
    print(
        f"timestep {args.timestep:.6g} s; t_f {reference.t_final_s:.3f} s; "
        f"tracking design {design_s * 1e3:.1f} ms"
    )
    for mode in ("open-loop", "tracking"):
        fly(reference, scenario, mode, gains=gains, timestep_s=args.timestep, **world_kw)  # warm
        walls, cpus, powered, result = [], [], [], None
        for _ in range(args.repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            result = fly(
                reference, scenario, mode, gains=gains, timestep_s=args.timestep, record=False,
                **world_kw,
            )  # fmt: skip
            walls.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
            powered.append(result.powered_wall_s)
        assert result is not None
        # Best of the repeats: a shared machine only ever makes a run slower.
        wall, powered_wall, cpu = min(walls), min(powered), statistics.median(cpus)
        sim_s = result.n_steps * result.timestep_s
        td = result.touchdown_time_s or float("nan")
        n_powered = round(td / result.timestep_s) if td == td else result.n_steps
        print(
            f"{mode:>9}: {result.outcome}, touchdown {td:.3f} s; whole run {result.n_steps} steps "
            f"({sim_s:.2f} s simulated incl. settling) {wall * 1e3:.1f} ms: "
            f"{sim_s / wall:.0f}x real time; powered flight {n_powered} steps "
            f"{powered_wall * 1e3:.1f} ms: {td / powered_wall:.0f}x real time, "
            f"{powered_wall / n_powered * 1e6:.1f} us/step (best of {args.repeats}; "
            f"median CPU time of a whole run {cpu * 1e3:.1f} ms)"
        )


def _world(text: str, scenario, reference):  # type: ignore[no-untyped-def]
    """The world of ``text`` (a preset name or a world TOML) around the scenario's plan."""
    import dataclasses
    from pathlib import Path

    from starship_mj.scenario import WORLD_SECTIONS, resolve_scenario_arg, with_world
    from starship_mj.world.build import build_world

    if Path(text).is_file():
        flown = with_world(scenario, text)
    else:
        preset = resolve_scenario_arg(text)
        sections = {s: getattr(preset, s) for s in WORLD_SECTIONS}
        flown = dataclasses.replace(scenario, **sections, dispersions=preset.dispersions)
    return build_world(flown, reference.time_s, reference.state)


if __name__ == "__main__":
    main()
