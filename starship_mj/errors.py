"""Typed errors. The library raises them; the CLI turns each into one line and an exit code.

Exit codes follow SPEC section 3 and its reliability contract (docs/reliability.md): 2 invalid
input, 3 optimizer failure, 4 verification tolerance exceeded, 5 no off-screen GL backend, 6 the
environment failed the computation, 130 / 143 interrupted by SIGINT / SIGTERM, 1 anything
unexpected (a bug).
"""

from __future__ import annotations

import signal


class StarshipError(Exception):
    """Base class of every error the CLI reports as one line."""

    exit_code = 1


class ScenarioError(StarshipError, ValueError):
    """Invalid scenario, aerodynamic table or command-line argument (names the key)."""

    exit_code = 2


class SolutionFolderError(StarshipError):
    """A solution folder is missing, incomplete, corrupt or mixes outputs of two solutions."""

    exit_code = 2


class SolveError(StarshipError):
    """The optimizer did not converge or the problem is infeasible."""

    exit_code = 3


class VerificationError(StarshipError):
    """A verification tolerance was exceeded."""

    exit_code = 4


class RenderBackendError(StarshipError):
    """No working off-screen OpenGL backend (EGL, OSMesa)."""

    exit_code = 5


class EnvironmentFailure(StarshipError):
    """The environment failed the computation: disk full, read-only output, workers lost."""

    exit_code = 6


# Exceptions that are the machine's failure, never an outcome of the computation (docs/reliability.md
# "Flights and the environment"): memory exhausted, or the operating system refusing a file, a pipe,
# a socket or a process. Everything else a flight raises is what its physics produced.
ENVIRONMENT_FAULTS: tuple[type[BaseException], ...] = (MemoryError, OSError, EnvironmentFailure)


def environment_fault(exc: BaseException, doing: str) -> EnvironmentFailure | None:
    """The exit-6 error for ``exc`` when it is one of :data:`ENVIRONMENT_FAULTS`, else None.

    ``doing`` names what failed (``"a tracking flight"``); the message is one line.
    """
    if isinstance(exc, EnvironmentFailure):
        return exc
    if not isinstance(exc, ENVIRONMENT_FAULTS):
        return None
    detail = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
    text = " ".join(f"{type(exc).__name__}: {detail}".split()).rstrip(": ")
    return EnvironmentFailure(f"the environment failed {doing} ({text})")


class Interrupted(BaseException):
    """SIGINT or SIGTERM arrived: stop at once (a ``BaseException``, like ``KeyboardInterrupt``,
    so that no ``except Exception`` recording a run's failure can swallow it).

    Parameters
    ----------
    signum : int
        The signal number; the exit code is ``128 + signum`` (130 for SIGINT, 143 for SIGTERM).
    """

    def __init__(self, signum: int) -> None:
        self.signum = int(signum)
        super().__init__(signal.Signals(self.signum).name)

    def __reduce__(self) -> tuple[type[Interrupted], tuple[int]]:
        # Rebuilt from the signal number (its args hold the name): a stage's child process sends
        # it back to ``run`` through a pipe (commands/stages.py).
        return (type(self), (self.signum,))

    @property
    def exit_code(self) -> int:
        return 128 + self.signum
