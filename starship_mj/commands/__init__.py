"""One module per subcommand: ``add_arguments(parser)`` and ``run(args) -> exit code``.

Each is a thin layer over library functions; the library raises typed errors
(:mod:`starship_mj.errors`) and :func:`starship_mj.cli.main` turns them into one line + exit code.
:func:`build_parser` lives here (not in :mod:`starship_mj.cli`) because ``run`` reuses it to run
the other subcommands in-process.

Start-up cost: a command imports only its own module (:func:`command_of`), and each module imports
the engines (NumPy, SciPy, CasADi, MuJoCo, matplotlib) inside ``run``, so ``--help`` and a
refused argument answer without loading them (docs/architecture.md, "Start-up").
"""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Collection, Sequence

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


def command_of(argv: Sequence[str]) -> str | None:
    """The subcommand ``argv`` names (its first positional word), None if it names none.

    The top-level parser has no positional argument and no option taking a value, so the first
    word not starting with ``-`` is the subcommand.
    """
    word = next((a for a in argv if not a.startswith("-")), None)
    return word if word in COMMANDS else None


def build_parser(define: Collection[str] | None = None) -> argparse.ArgumentParser:
    """The ``starship-mj`` argument parser; each subcommand's ``handler`` is its ``run``.

    Parameters
    ----------
    define : collection of str, optional
        The subcommands whose modules are imported and whose arguments are defined (the one the
        command line names; none for ``starship-mj --help``); the others are listed by name and
        description only. None: all of them (``run`` parses every stage's arguments).
    """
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
        p = sub.add_parser(name, help=description, description=description)
        if define is None or name in define:
            module = importlib.import_module(f"starship_mj.commands.{name}")
            module.add_arguments(p)
            p.set_defaults(handler=module.run, command_name=name)
    return parser
