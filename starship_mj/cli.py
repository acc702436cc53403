"""The ``starship-mj`` command line: subcommands dispatched to :mod:`starship_mj.commands`.

Errors the library raises on purpose (:class:`~starship_mj.errors.StarshipError`) become one line on
stderr and their exit code (SPEC section 3); anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import sys
import warnings
from collections.abc import Sequence

from starship_mj.commands import build_parser
from starship_mj.errors import StarshipError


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
