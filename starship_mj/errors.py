"""Typed errors. The library raises them; the CLI turns each into one line and an exit code.

Exit codes follow SPEC section 3: 2 invalid input, 3 optimizer failure, 4 verification tolerance
exceeded, 5 no off-screen GL backend, 1 anything unexpected (a bug).
"""

from __future__ import annotations


class StarshipError(Exception):
    """Base class of every error the CLI reports as one line."""

    exit_code = 1


class ScenarioError(StarshipError, ValueError):
    """Invalid scenario, aerodynamic table or command-line argument (names the key)."""

    exit_code = 2


class SolutionFolderError(StarshipError):
    """A solution folder is missing, incomplete or corrupt."""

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
