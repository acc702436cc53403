"""``starship-mj serve [--port P] [--host H]``: the live local viewer (``docs/viewer.md``).

Serves the page and its API (:mod:`starship_mj.viewer`) until SIGINT or SIGTERM (exit 130 / 143).
Only 127.0.0.1 unless ``--host`` says otherwise, which warns: the API has no authentication.
"""

from __future__ import annotations

import argparse
import sys

from starship_mj.errors import ScenarioError

DEFAULT_PORT = 8765


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--port", type=int, default=DEFAULT_PORT, metavar="P",
        help=f"TCP port (default {DEFAULT_PORT}; 0 picks a free one and prints the URL)",
    )  # fmt: skip
    parser.add_argument(
        "--host", default="127.0.0.1", metavar="H",
        help="address to listen on (default 127.0.0.1; anything else warns: no authentication)",
    )  # fmt: skip
    parser.add_argument("--quiet", action="store_true", help="no line per API request")


def run(args: argparse.Namespace) -> int:
    if not 0 <= args.port <= 65535:  # before the heavy imports: a typo answers at once
        raise ScenarioError(f"--port: must be in [0, 65535], got {args.port}")
    from starship_mj.viewer.server import LOOPBACK_HOSTS, ViewerServer
    from starship_mj.viewer.session import ViewerSession

    if args.host not in LOOPBACK_HOSTS:
        print(
            f"serve: warning: listening on {args.host}, not only this machine: anyone who can "
            "reach it can run solves and flights here (the viewer has no authentication)",
            file=sys.stderr,
        )
    session = ViewerSession()
    try:
        server = ViewerServer((args.host, args.port), session, None if args.quiet else sys.stderr)
    except OSError as exc:
        session.close()
        raise ScenarioError(
            f"--host/--port: cannot listen on {args.host}:{args.port} ({exc.strerror})"
        ) from None
    print(f"serve: {server.url} (Ctrl-C stops)", flush=True)
    # SIGINT / SIGTERM raise Interrupted here, in the main thread (the CLI's handlers,
    # starship_mj.interrupts): the socket and the table folder go, the CLI exits 130 / 143.
    try:
        server.serve_forever()
    finally:
        server.server_close()
        session.close()
    return 0
