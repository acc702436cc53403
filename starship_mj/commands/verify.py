"""``starship-mj verify DIR``: re-propagate a solution with solve_ivp and report the errors."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from starship_mj.defaults import (
    DEFAULT_PITCH_TOLERANCE_DEG,
    DEFAULT_POSITION_TOLERANCE_M,
    INTERPOLATIONS,
)
from starship_mj.errors import ScenarioError, VerificationError
from starship_mj.outputs import check_writable, publish


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("folder", type=Path, metavar="DIR", help="solution folder (from solve)")
    p.add_argument(
        "--interpolation",
        action="append",
        choices=INTERPOLATIONS,
        help="control interpolation(s) to propagate with; the first decides pass/fail "
        "(default: consistent, then linear and zoh for comparison)",
    )
    p.add_argument(
        "--tolerance",
        type=float,
        default=DEFAULT_POSITION_TOLERANCE_M,
        metavar="METRES",
        help=f"max position error allowed (default {DEFAULT_POSITION_TOLERANCE_M} m)",
    )
    p.add_argument(
        "--pitch-tolerance",
        type=float,
        default=DEFAULT_PITCH_TOLERANCE_DEG,
        metavar="DEG",
        help=f"max pitch error allowed (default {DEFAULT_PITCH_TOLERANCE_DEG} deg)",
    )
    p.add_argument("--no-plot", action="store_true", help="skip the verification plot")


def run(args: argparse.Namespace) -> int:
    from starship_mj.planning import plan_model
    from starship_mj.plots import plot_verification
    from starship_mj.results import load_solution, write_json
    from starship_mj.verify import verify_solution

    for name in ("tolerance", "pitch_tolerance"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value > 0):
            raise ScenarioError(f"--{name.replace('_', '-')}: must be finite and > 0, got {value}")
    folder = load_solution(args.folder)
    check_writable(folder.path, "DIR")
    interpolations = tuple(dict.fromkeys(args.interpolation or INTERPOLATIONS))
    plan = plan_model(folder.scenario)  # the world the plan was solved in (its [plan] flags)
    wind = plan.wind_at if plan.wind is not None else None
    doc, props = verify_solution(folder.trajectory, plan.params, interpolations, wind)
    doc["tolerance"] = {"position_m": args.tolerance, "pitch_deg": args.pitch_tolerance}
    passed = (
        doc["max_position_error_m"] <= args.tolerance
        and doc["max_pitch_error_deg"] <= args.pitch_tolerance
    )
    doc["passed"] = passed
    doc["solution_id"] = folder.solution_id
    with publish(folder.path, "verify") as staging:
        write_json(staging / "verify.json", doc)
        if not args.no_plot:
            plot_verification(folder.trajectory, props, staging / "verify_states.png")
    for name, figs in doc["by_interpolation"].items():
        print(
            f"{name:>10}: max position error {figs['max_position_error_m']:.3e} m, "
            f"velocity {figs['max_velocity_error_m_s']:.3e} m/s, "
            f"pitch {figs['max_pitch_error_deg']:.3e} deg"
        )
    if not passed:
        raise VerificationError(
            f"{interpolations[0]} re-propagation exceeds tolerance: position "
            f"{doc['max_position_error_m']:.3g} m (limit {args.tolerance:g}), pitch "
            f"{doc['max_pitch_error_deg']:.3g} deg (limit {args.pitch_tolerance:g})"
        )
    print(f"verify: passed; wrote {args.folder / 'verify.json'}")
    return 0
