"""The ``starship-mj`` command line: subcommands dispatched to :mod:`starship_mj.commands`.

Errors the library raises on purpose (:class:`~starship_mj.errors.StarshipError`) become one line on
stderr and their exit code (SPEC section 3); anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import warnings
from collections.abc import Sequence

from starship_mj import __version__
from starship_mj.errors import StarshipError

# Subcommand -> one-line description (the order of the help text).
COMMANDS = {
    "solve": "solve the optimal landing (CasADi + IPOPT) and audit it against Pontryagin",
    "verify": "re-propagate a solution's controls with solve_ivp and report the errors",
    "replay": "fly a solution in MuJoCo, open loop or with the tracking layer",
    "render": "render a replay to an MP4 (off-screen, EGL or OSMesa) plus a poster PNG",
    "montecarlo": "dispersed MuJoCo landings, locally or on a Dask cluster",
    "run": "the whole study in one folder: solve, verify, replay, Monte Carlo, video, report",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="starship-mj",
        description="Solve, verify and fly the optimal belly-flop landing of a Starship-like "
        "vehicle.",
        epilog="Exit codes: 0 ok, 2 invalid input, 3 optimizer failed, 4 verification tolerance "
        "exceeded, 5 no off-screen GL backend, 1 unexpected error (a bug).",
    )
    parser.add_argument("--version", action="version", version=f"starship-mj {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, description in COMMANDS.items():
        try:
            module = importlib.import_module(f"starship_mj.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"starship_mj.commands.{name}":
                raise
            p = sub.add_parser(name, help=f"(not built yet) {description}")
            p.set_defaults(handler=_not_built, command_name=name)
            continue
        p = sub.add_parser(name, help=description, description=description)
        module.add_arguments(p)
        p.set_defaults(handler=module.run, command_name=name)
    return parser


def _not_built(args: argparse.Namespace) -> int:
    print(f"starship-mj {args.command_name}: not built yet in this version", file=sys.stderr)
    return 1


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit code."""
    args = build_parser().parse_args(argv)
    with warnings.catch_warnings():
        warnings.simplefilter("default")
        try:
            return int(args.handler(args))
        except StarshipError as exc:
            message = " ".join(str(exc).split())  # exactly one line
            print(f"starship-mj {args.command_name}: error: {message}", file=sys.stderr)
            return exc.exit_code
        except KeyboardInterrupt:
            print(f"starship-mj {args.command_name}: interrupted", file=sys.stderr)
            return 130
