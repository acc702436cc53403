"""``starship-mj montecarlo DIR --runs N``: dispersed MuJoCo landings, locally or on Dask."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

from starship_mj.commands.checks import check_control_period, check_world_timing
from starship_mj.defaults import CAMPAIGN_MODES as MODES
from starship_mj.defaults import MAX_RUNS, check_workers, default_workers
from starship_mj.errors import ScenarioError
from starship_mj.guidance import MODES as ALL_MODES
from starship_mj.guidance import check_modes
from starship_mj.outputs import check_writable
from starship_mj.scenario import resolve_scenario_arg, with_world

DEFAULT_RUNS = 1000


def add_executor_arguments(p: argparse.ArgumentParser) -> None:
    """``--workers`` and ``--scheduler``: where the work runs (Monte Carlo, envelope)."""
    p.add_argument(
        "--workers",
        type=int,
        metavar="W",
        help=f"local worker processes (default: CPU count, {default_workers()} here)",
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run on a Dask distributed cluster at ADDRESS (e.g. tcp://host:8786) "
        "instead of local processes; needs pip install 'starship-mj[cluster]'",
    )


def check_executor_arguments(args: argparse.Namespace) -> None:
    """One line (exit 2) for a bad ``--workers`` or both flags given, before any work."""
    if args.workers is not None:
        check_workers(args.workers)
    if args.scheduler is not None and args.workers is not None:
        raise ScenarioError(
            "--workers and --scheduler exclude each other (the cluster has its own)"
        )


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("folder", type=Path, metavar="DIR", help="solution folder (from solve)")
    p.add_argument(
        "--runs",
        type=int,
        default=DEFAULT_RUNS,
        metavar="N",
        help=f"number of dispersed cases, each flown in every mode (default {DEFAULT_RUNS})",
    )
    p.add_argument(
        "--modes",
        default=",".join(MODES),
        metavar="LIST",
        help=f"comma-separated modes to fly, of {', '.join(ALL_MODES)} (default {','.join(MODES)})",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        metavar="S",
        help="campaign seed; run i uses SeedSequence(S).spawn(N)[i] (default 0)",
    )
    add_executor_arguments(p)
    p.add_argument(
        "--chunk-size",
        type=int,
        metavar="K",
        help="runs per task sent to a worker (default: about 8 tasks per worker, "
        "at most 25); does not change results",
    )
    p.add_argument(
        "--scenario",
        type=Path,
        metavar="FILE|PRESET",
        help="take [dispersions], [touchdown] and [tracking] from this scenario file or preset "
        "(the vehicle and the reference stay the solution's)",
    )
    p.add_argument(
        "--world",
        type=Path,
        metavar="FILE",
        help="TOML holding any of [wind] [actuators] [propellant] [sensors]: replaces those "
        "sections for the flights (the plan stays the folder's)",
    )
    p.add_argument(
        "--dispersion-scale",
        type=float,
        default=1.0,
        metavar="K",
        help="multiply every [dispersions] 1-sigma value by K >= 0 (0: the nominal flight in "
        "every run; default 1)",
    )
    p.add_argument(
        "--by-effect",
        action="store_true",
        help="also fly the same runs with each world effect alone (wind, turbulence, gust, "
        "actuators, propellant, sensors) and with none: by_effect in montecarlo.json",
    )
    p.add_argument("--no-plot", action="store_true", help="skip the PNG plots")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    if args.runs < 1:
        raise ScenarioError(f"--runs: must be >= 1, got {args.runs}")
    if args.runs > MAX_RUNS:
        raise ScenarioError(f"--runs: must be <= {MAX_RUNS}, got {args.runs}")
    if args.chunk_size is not None and args.chunk_size < 1:
        raise ScenarioError(f"--chunk-size: must be >= 1, got {args.chunk_size}")
    if args.seed < 0:
        raise ScenarioError(f"--seed: must be >= 0, got {args.seed}")
    check_executor_arguments(args)
    try:
        modes = check_modes(args.modes)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None
    # The engines load once the arguments are known good (a refused one answers without them).
    from starship_mj.campaign_world import scaled_dispersions
    from starship_mj.montecarlo import by_effect, run_campaign, write_campaign
    from starship_mj.results import load_solution
    from starship_mj.sim.model import DEFAULT_TIMESTEP_S

    folder = load_solution(args.folder)
    scenario = folder.scenario
    if args.scenario is not None:
        user = resolve_scenario_arg(args.scenario)
        scenario = dataclasses.replace(
            scenario, dispersions=user.dispersions, touchdown=user.touchdown, tracking=user.tracking
        )
    if args.world is not None:
        scenario = with_world(scenario, args.world)
    scaled_dispersions(scenario, args.dispersion_scale)  # checked before any work
    check_control_period(scenario, DEFAULT_TIMESTEP_S, "tracking.control_rate_hz")
    check_world_timing(scenario, DEFAULT_TIMESTEP_S)
    check_writable(folder.path, "DIR")  # before the campaign, not after it
    result = run_campaign(
        folder.trajectory,
        scenario,
        args.runs,
        seed=args.seed,
        workers=args.workers,
        scheduler=args.scheduler,
        chunk_size=args.chunk_size,
        progress=not args.no_progress,
        modes=modes,
        dispersion_scale=args.dispersion_scale,
    )
    if args.by_effect:
        table = by_effect(
            folder.trajectory,
            scenario,
            args.runs,
            main=result,
            seed=args.seed,
            workers=args.workers,
            scheduler=args.scheduler,
            chunk_size=args.chunk_size,
            progress=not args.no_progress,
            dispersion_scale=args.dispersion_scale,
            modes=modes,
        )
        result = dataclasses.replace(result, by_effect=table)
    doc = write_campaign(
        result, args.folder, plots=not args.no_plot, solution_id=folder.solution_id
    )
    for mode in result.modes:
        m = doc[mode]
        lo, hi = m["landed_fraction_ci95"]
        fails = ", ".join(f"{k} {v}" for k, v in m["outcomes"].items() if k != "landed") or "none"
        print(
            f"{mode:>9}: landed {m['landed']}/{result.runs} = {m['landed_fraction']:.1%} "
            f"(95% CI {lo:.1%}..{hi:.1%}); failures: {fails}"
        )
    if result.by_effect is not None:
        _print_by_effect(result.by_effect)
    print(
        f"montecarlo: {result.runs} cases x {len(result.modes)} modes in {result.wall_s:.1f} s "
        f"({result.cases_per_s:.1f} cases/s, {result.executor}); "
        f"wrote {args.folder / 'montecarlo.json'}"
    )
    return 0


def _print_by_effect(table: dict[str, Any]) -> None:
    """One line per by-effect row: the landed fraction of each mode."""
    for name in table["effects"]:
        row = table["rows"][name]
        if not row["present"]:
            print(f"  effect {name:>10}: not in this world")
            continue
        modes = [m for m, v in row.items() if isinstance(v, dict)]  # the flown modes
        cells = ", ".join(f"{m} {row[m]['landed_fraction']:.1%}" for m in modes)
        print(f"  effect {name:>10}: landed {cells}")
