"""``starship-mj serve [--port P] [--host H]``: the live local viewer (``docs/viewer.md``).

Serves the page and its API (:mod:`starship_mj.viewer`) until SIGINT or SIGTERM (exit 130 / 143).
Only 127.0.0.1 unless ``--host`` says otherwise, which warns: the API has no authentication.
"""

from __future__ import annotations

import argparse
import signal
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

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


class _Stop(BaseException):
    """SIGTERM while serving (SIGINT arrives as KeyboardInterrupt)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


@contextmanager
def _sigterm_stops() -> Iterator[None]:
    """Within the block SIGTERM raises :class:`_Stop` in the main thread (default: die at once,
    leaving the table folder behind)."""

    def handler(signum: int, frame: FrameType | None) -> None:
        raise _Stop(signum)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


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
    try:
        with _sigterm_stops():
            server.serve_forever()
    except KeyboardInterrupt:
        print("serve: stopped (SIGINT)", file=sys.stderr)
        return 130
    except _Stop as stop:
        print(f"serve: stopped ({signal.Signals(stop.signum).name})", file=sys.stderr)
        return 128 + stop.signum
    finally:
        server.server_close()
        session.close()
    return 0
