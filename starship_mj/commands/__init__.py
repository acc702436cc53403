"""One module per subcommand: ``add_arguments(parser)`` and ``run(args) -> exit code``.

Each is a thin layer over library functions; the library raises typed errors
(:mod:`starship_mj.errors`) and :func:`starship_mj.cli.main` turns them into one line + exit code.
:func:`build_parser` lives here (not in :mod:`starship_mj.cli`) because ``run`` reuses it to run
the other subcommands in-process.
"""

from __future__ import annotations

import argparse
import importlib

from starship_mj import __version__

# Subcommand -> one-line description (the order of the help text).
COMMANDS = {
    "solve": "solve the optimal landing (CasADi + IPOPT) and audit it against Pontryagin",
    "verify": "re-propagate a solution's controls with solve_ivp and report the errors",
    "replay": "fly a solution in MuJoCo, open loop or with the tracking layer",
    "render": "render a replay to an MP4 (off-screen, EGL or OSMesa) plus a poster PNG",
    "montecarlo": "dispersed MuJoCo landings, locally or on a Dask cluster",
    "envelope": "where a landing plan exists over a grid of starts, and which mode lands it",
    "run": "the whole study in one folder: solve, verify, replay, Monte Carlo, video, report",
    "serve": "the live local viewer: change the start, vehicle or world and watch it re-solved",
}


def build_parser() -> argparse.ArgumentParser:
    """The ``starship-mj`` argument parser; each subcommand's ``handler`` is its ``run``."""
    parser = argparse.ArgumentParser(
        prog="starship-mj",
        description="Solve, verify and fly the optimal belly-flop landing of a Starship-like "
        "vehicle.",
        epilog="Exit codes: 0 ok, 2 invalid input, 3 optimizer failed, 4 verification tolerance "
        "exceeded, 5 no off-screen GL backend, 6 the environment failed (disk full, read-only "
        "output, workers lost), 130/143 interrupted (SIGINT/SIGTERM), 1 unexpected error (a bug).",
    )
    parser.add_argument("--version", action="version", version=f"starship-mj {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, description in COMMANDS.items():
        module = importlib.import_module(f"starship_mj.commands.{name}")
        p = sub.add_parser(name, help=description, description=description)
        module.add_arguments(p)
        p.set_defaults(handler=module.run, command_name=name)
    return parser
