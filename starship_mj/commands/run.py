"""``starship-mj run``: the whole study in one folder, from one command.

Each stage is the corresponding subcommand run in-process with the same arguments a user would type
(``solve``, ``verify``, ``replay`` x3, ``montecarlo``, the guidance comparison's ``solve`` and
``montecarlo`` in ``guidance/``, ``envelope``, ``render``), so ``run`` behaves exactly like the
individual commands: a failing stage stops the pipeline with its one-line error and exit code, and
what earlier stages wrote stays valid. ``report.md`` is written last, from the JSON files.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from starship_mj.commands.checks import check_control_period, check_world_timing
from starship_mj.errors import ScenarioError, StarshipError
from starship_mj.guidance import MODES
from starship_mj.outputs import can_lock, claim_output_folder, publish
from starship_mj.scenario import Scenario, resolve_scenario_arg, scenario_to_toml

# Stages run at once after the solve (commands/stages.py): two, the cores of a small machine; the
# Monte Carlo and envelope stages start their own worker pools besides.
STAGES_AT_ONCE = 2
# Monte Carlo campaign sizes: the full study and the --quick first look.
DEFAULT_RUNS = 200
QUICK_RUNS = 12
# The guidance comparison (every mode on the same draws, report "Guidance compared"): its own
# campaign in GUIDANCE_FOLDER, smaller than the main one because an MPC flight re-solves ~70
# times (~0.5 CPU-s against ~0.05 for the others: docs/guidance.md).
GUIDANCE_RUNS = 40
QUICK_GUIDANCE_RUNS = 8
# Video settings of --quick (a first look; the full run renders 1280x720 at 30 fps).
QUICK_VIDEO = ("--width", "640", "--height", "360", "--fps", "30", "--quality", "fast")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scenario",
        type=Path,
        metavar="FILE|PRESET",
        help="scenario TOML or preset (seed, realistic; default: seed)",
    )
    p.add_argument("--out", metavar="DIR", help="output folder (default: renders/<scenario name>)")
    p.add_argument(
        "--quick",
        action="store_true",
        help=f"trimmed sizes for CI and a first look ({QUICK_RUNS} Monte Carlo runs, 640x360 video)",
    )
    p.add_argument(
        "--runs",
        type=int,
        metavar="N",
        help=f"Monte Carlo runs (default {DEFAULT_RUNS}, --quick {QUICK_RUNS})",
    )
    p.add_argument("--workers", type=int, metavar="W", help="Monte Carlo worker processes")
    p.add_argument("--no-video", action="store_true", help="skip the MP4 (no GL needed)")
    p.add_argument(
        "--serial",
        action="store_true",
        help="run the stages one after another (default: after the solve, two at a time where "
        "two CPUs are available; the same files either way)",
    )


def _stages(args: argparse.Namespace, out: Path, scenario: Scenario) -> list[tuple[str, list[str]]]:
    from starship_mj.campaign_world import effects_present
    from starship_mj.envelope import coarse_axes

    folder = str(out)
    solve = ["solve", "--out", folder]
    if args.scenario is not None:
        solve += ["--scenario", str(args.scenario)]
    runs = args.runs if args.runs is not None else (QUICK_RUNS if args.quick else DEFAULT_RUNS)
    montecarlo = ["montecarlo", folder, "--runs", str(runs)]
    if args.workers is not None:
        montecarlo += ["--workers", str(args.workers)]
    # A scenario with a world beyond the plan also gets the per-effect table.
    by_effect = any(effects_present(scenario).values())
    if by_effect:
        montecarlo.append("--by-effect")
    stages = [
        ("solve + Pontryagin audit", solve),
        ("verify (solve_ivp)", ["verify", folder]),
        ("replay open loop (MuJoCo)", ["replay", folder, "--mode", "open-loop"]),
        ("replay tracking (MuJoCo)", ["replay", folder, "--mode", "tracking"]),
        ("replay mpc (MuJoCo, re-planning)", ["replay", folder, "--mode", "mpc"]),
        (f"Monte Carlo ({runs} runs x 2 modes{', by effect' if by_effect else ''})", montecarlo),
        *_guidance_stages(args, out),
    ]
    envelope_x, envelope_y = coarse_axes(scenario, args.quick)
    envelope = ["envelope", folder, "--x", envelope_x, "--y", envelope_y, "--no-progress"]
    if args.quick:
        envelope += ["--modes", "tracking"]
    if args.workers is not None:
        envelope += ["--workers", str(args.workers)]
    stages.append(("envelope (coarse grid, MuJoCo)", envelope))
    if not args.no_video:
        render = ["render", folder, "--mode", "tracking"]
        if args.quick:
            render += list(QUICK_VIDEO)
        stages.append(("render MP4 + poster", render))
    return stages


def _guidance_stages(args: argparse.Namespace, out: Path) -> list[tuple[str, list[str]]]:
    """The comparison of every mode: the same plan solved into ``guidance/``, then one campaign
    of every mode on the same draws there."""
    from starship_mj.report import GUIDANCE_FOLDER

    folder = str(out / GUIDANCE_FOLDER)
    solve = ["solve", "--out", folder]
    if args.scenario is not None:
        solve += ["--scenario", str(args.scenario)]
    runs = QUICK_GUIDANCE_RUNS if args.quick else GUIDANCE_RUNS
    if args.runs is not None:
        runs = min(runs, args.runs)
    campaign = ["montecarlo", folder, "--runs", str(runs), "--modes", ",".join(MODES)]
    campaign += ["--no-progress"]
    if args.workers is not None:
        campaign += ["--workers", str(args.workers)]
    return [
        ("solve for the guidance comparison", solve),
        (f"guidance compared ({runs} runs x {len(MODES)} modes)", campaign),
    ]


def run(args: argparse.Namespace) -> int:
    run_t0 = time.perf_counter()
    # A bad scenario file is refused before the engines load (one line, exit 2).
    scenario = resolve_scenario_arg(args.scenario)
    from starship_mj.commands import build_parser
    from starship_mj.commands.stages import StageResult, run_in_order, run_two_at_a_time
    from starship_mj.montecarlo import MAX_RUNS, check_workers, default_workers
    from starship_mj.report import write_report
    from starship_mj.sim.model import DEFAULT_TIMESTEP_S

    if args.runs is not None and not 1 <= args.runs <= MAX_RUNS:
        raise ScenarioError(f"--runs: must be in [1, {MAX_RUNS}], got {args.runs}")
    if args.workers is not None:
        check_workers(args.workers)
    # Validate the scenario's timing and the folder before any work.
    check_control_period(scenario, DEFAULT_TIMESTEP_S, "tracking.control_rate_hz")
    check_world_timing(scenario, DEFAULT_TIMESTEP_S)
    out = claim_output_folder(args.out if args.out is not None else Path("renders") / scenario.name)
    with publish(out, "scenario") as staging:
        (staging / "scenario.toml").write_text(scenario_to_toml(scenario), encoding="utf-8")

    parser = build_parser()
    stages = _stages(args, out, scenario)
    # The solve first; every later stage reads only its folder (two at a time, commands/stages.py).
    at_once = 1 if args.serial or not can_lock(out) else min(STAGES_AT_ONCE, default_workers())
    # The engines' imports and the checks above, before the first stage.
    results = [StageResult("start-up (imports, checks)", time.perf_counter() - run_t0, "ok")]
    total_t0 = run_t0
    try:
        code = run_in_order(stages[:1], parser, 1, len(stages), results)
        if code == 0 and at_once > 1:
            code = run_two_at_a_time(stages[1:], parser, 2, len(stages), results, at_once)
        elif code == 0:
            code = run_in_order(stages[1:], parser, 2, len(stages), results)
    except StarshipError:
        _print_summary(results, time.perf_counter() - total_t0)
        raise
    if code != 0:
        _print_summary(results, time.perf_counter() - total_t0)
        return code
    t0 = time.perf_counter()
    wall_s = t0 - total_t0
    report = write_report(out, {r.name: r.seconds for r in results}, wall_s)
    results.append(StageResult("report.md", time.perf_counter() - t0, "ok"))
    _print_summary(results, time.perf_counter() - total_t0)
    print(f"\nreport: {report}")
    return 0


def _print_summary(results: list[Any], total_s: float) -> None:
    width = max(len(r.name) for r in results)
    print("\n" + "stage".ljust(width) + "   time [s]  status")
    for r in results:
        print(f"{r.name.ljust(width)} {r.seconds:10.2f}  {r.status}")
    print(f"{'total (wall)'.ljust(width)} {total_s:10.2f}")
