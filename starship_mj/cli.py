"""The ``starship-mj`` command line: subcommands dispatched to :mod:`starship_mj.commands`.

Errors the library raises on purpose (:class:`~starship_mj.errors.StarshipError`) become one line on
stderr and their exit code (SPEC section 3; docs/reliability.md); SIGINT / SIGTERM end the command
with 130 / 143 after the cleanup the exception unwinds through; an OS error the machine caused (disk
full, read-only folder) and memory running out are exit 6. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import warnings
from collections.abc import Sequence
from typing import Any

from starship_mj import interrupts
from starship_mj.commands import build_parser, command_of
from starship_mj.errors import Interrupted, StarshipError, environment_fault
from starship_mj.outputs import environment_failure, is_environment_error

# The BLAS thread counts (OpenBLAS, NumPy's, SciPy's and CasADi's copies; OpenMP) a command runs
# with unless the user set them: see :func:`one_blas_thread`.
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")

# Seconds an interrupted command's interpreter exit may take before the process ends with its exit
# code anyway (docs/reliability.md, "An interrupt ends the command"). CPython's exit joins the worker
# pools' manager threads and every non-daemon child without a timeout: one stuck there would leave a
# command that has said "interrupted" still running.
SHUTDOWN_GRACE_S = 10.0


def one_blas_thread() -> None:
    """One BLAS thread per process, unless the user chose otherwise (docs/reliability.md, "BLAS
    threads"). The tool's matrices are small, and its parallel work (``run``'s two stages at a
    time, the worker pools) already fills the cores with processes: a BLAS thread per core in
    each of them spins against the others. Only while NumPy is not loaded yet: OpenBLAS reads the
    variables once, when it is loaded (the children inherit them)."""
    if "numpy" in sys.modules:
        return
    for variable in BLAS_THREAD_VARIABLES:
        os.environ.setdefault(variable, "1")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit code."""
    one_blas_thread()
    # Signals are ours from the start: a command's work begins by importing the engines (seconds).
    argv = sys.argv[1:] if argv is None else list(argv)
    with interrupts.handled():
        try:
            command = command_of(argv)
            parser = build_parser(define=() if command is None else (command,))
            args = parser.parse_args(argv)
        except (Interrupted, KeyboardInterrupt) as exc:
            return _interrupted("starship-mj", exc)
        return _run(args)


def _run(args: Any) -> int:
    name = args.command_name
    with warnings.catch_warnings():
        warnings.simplefilter("default")
        warnings.showwarning = _one_line_warning(name)
        try:
            code = int(args.handler(args))
            interrupts.check()  # a signal a C library swallowed still ends the command as one
            return code
        except StarshipError as exc:
            return _fail(name, exc, exc.exit_code)
        except OSError as exc:
            if not is_environment_error(exc):
                raise
            failure = environment_failure(exc, "the environment failed")
            return _fail(name, failure, failure.exit_code)
        except MemoryError as exc:  # the machine ran out: its failure, not a bug's traceback
            out_of_memory = environment_fault(exc, "the command")
            assert out_of_memory is not None
            return _fail(name, out_of_memory, out_of_memory.exit_code)
        except (Interrupted, KeyboardInterrupt) as exc:
            return _interrupted(f"starship-mj {name}", exc)


def _interrupted(who: str, exc: BaseException) -> int:
    signum = exc.signum if isinstance(exc, Interrupted) else int(signal.SIGINT)
    print(f"{who}: interrupted ({Interrupted(signum)})", file=sys.stderr)
    _exit_within(128 + signum, SHUTDOWN_GRACE_S)
    return 128 + signum


def _exit_within(code: int, grace_s: float) -> None:
    """End the process with ``code`` if it is still running ``grace_s`` seconds from now (a daemon
    timer: it runs through the interpreter's exit, where the joins that can hang are)."""

    def exit_now() -> None:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):  # closed or broken: nothing more can be written there
                pass
        os._exit(code)

    timer = threading.Timer(grace_s, exit_now)
    timer.daemon = True
    timer.start()


def _fail(name: str, exc: BaseException, code: int) -> int:
    message = " ".join(str(exc).split())  # exactly one line
    print(f"starship-mj {name}: error: {message}", file=sys.stderr)
    return code


def _one_line_warning(name: str) -> Any:
    """A ``warnings.showwarning`` that prints one line: no file name, no source line."""

    def show(message: Warning | str, category: type[Warning], *_: Any, **__: Any) -> None:
        text = " ".join(str(message).split())
        print(f"starship-mj {name}: warning: {text} ({category.__name__})", file=sys.stderr)

    return show
