"""``starship-mj envelope DIR --x KEY=LO:HI:N --y KEY=LO:HI:N``: where a landing exists, and lands."""

from __future__ import annotations

import argparse
from pathlib import Path

from starship_mj.commands.checks import check_control_period, check_world_timing
from starship_mj.commands.montecarlo import add_executor_arguments, check_executor_arguments
from starship_mj.defaults import CLEARANCE_APPROACH_ACCEL_M_S2, INITIAL_KEYS, SIM_MODES
from starship_mj.errors import ScenarioError
from starship_mj.guidance import MODES
from starship_mj.outputs import check_writable
from starship_mj.scenario import with_world


def add_arguments(p: argparse.ArgumentParser) -> None:
    keys = ", ".join(INITIAL_KEYS)
    p.add_argument("folder", type=Path, metavar="DIR", help="solution folder (from solve)")
    p.add_argument(
        "--x",
        required=True,
        metavar="KEY=LO:HI:N",
        help=f"columns: N values of the [initial] key KEY from LO to HI ({keys})",
    )
    p.add_argument("--y", required=True, metavar="KEY=LO:HI:N", help="rows, as --x")
    p.add_argument(
        "--modes",
        # The default stays the simulator's own laws: an MPC flight costs about a CPU-second.
        default=",".join(SIM_MODES),
        metavar="LIST",
        help=f"comma-separated modes to fly at each feasible point, of {', '.join(MODES)} "
        f"(default {','.join(SIM_MODES)}; 'none' for plans only)",
    )
    p.add_argument(
        "--world",
        type=Path,
        metavar="FILE",
        help="fly in this world (a TOML of [wind] [actuators] [propellant] [sensors] sections)",
    )
    p.add_argument(
        "--clearance",
        choices=("on", "off"),
        default="on",
        help="on (default): plan with the whole outline above the ground and the approach shape "
        "([constraints] ground_clearance = true, approach_accel_m_s2 = "
        f"{CLEARANCE_APPROACH_ACCEL_M_S2:g} unless the folder sets its own); "
        "off: the folder's constraints as they are",
    )
    add_executor_arguments(p)
    p.add_argument("--no-plot", action="store_true", help="skip envelope.png")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def parse_modes(text: str) -> tuple[str, ...]:
    """``--modes`` -> mode names (each of :data:`starship_mj.guidance.MODES`, no repeats;
    ``none``: no flights)."""
    from starship_mj.guidance import check_modes

    if text.strip() == "none":
        return ()
    try:
        return check_modes(text)  # the same rule and lines as montecarlo --modes
    except ValueError as exc:
        raise ScenarioError(f"{exc}; or none to fly nothing") from None


def run(args: argparse.Namespace) -> int:
    from optimize import solve
    from starship_mj.envelope import (
        landed_fraction,
        parse_axis,
        run_envelope,
        validate_grid,
        with_plan_clearance,
        write_envelope,
    )
    from starship_mj.results import load_solution
    from starship_mj.sim.model import DEFAULT_TIMESTEP_S

    x = parse_axis(args.x, "--x")
    y = parse_axis(args.y, "--y")
    modes = parse_modes(args.modes)
    check_executor_arguments(args)
    folder = load_solution(args.folder)
    planned = folder.scenario
    if args.clearance == "on":
        planned = with_plan_clearance(planned)
    scenario = planned
    if args.world is not None:
        scenario = with_world(scenario, args.world)
    validate_grid(scenario, x, y)
    if modes:  # the flights' timing, before the sweep (docs/reliability.md)
        check_control_period(scenario, DEFAULT_TIMESTEP_S, "tracking.control_rate_hz")
        check_world_timing(scenario, DEFAULT_TIMESTEP_S)
    check_writable(folder.path, "DIR")  # before the sweep, not after it
    # The folder keeps the plan, not the solver's vectors a warm start needs: solve its scenario
    # again (deterministic: the same plan; with the envelope's constraints when --clearance on)
    # as the seed point's warm start.
    base = solve(planned)
    result = run_envelope(
        base,
        x,
        y,
        modes,
        scenario=scenario,
        workers=args.workers,
        scheduler=args.scheduler,
        progress=not args.no_progress,
    )
    doc = write_envelope(
        result, args.folder, plots=not args.no_plot, solution_id=folder.solution_id
    )
    counts = doc["counts"]
    verdicts = ", ".join(f"{k} {v}" for k, v in counts["verdicts"].items())
    print(f"envelope: {counts['feasible']}/{counts['points']} points with a plan ({verdicts})")
    for mode in modes:
        frac = landed_fraction(doc, mode)
        shown = "n/a" if frac is None else f"{frac:.1%}"
        print(f"{mode:>9}: landed {counts['landed'][mode]}/{counts['feasible']} feasible = {shown}")
    print(
        f"envelope: {counts['points']} points in {result.wall_s:.1f} s ({result.executor}); "
        f"wrote {args.folder / 'envelope.json'}"
    )
    return 0
