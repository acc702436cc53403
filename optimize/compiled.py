"""CasADi functions and whole NLP solvers compiled to C once, cached on disk by the C source.

``compiled(f)`` writes ``f``'s C code (``ca.CodeGenerator``) and loads the shared library of
that text's hash from the cache folder, building it with the system C compiler the first time
(:func:`starship_mj.cbuild.casadi_external`, the project's one compile-and-cache core).
:func:`compiled_nlpsol` does the same for every function a solver evaluates (the NLP, its
gradient, the constraint Jacobian, the Lagrangian Hessian, given or derived by CasADi). Equal
graphs (same constants) share one library across processes and sessions; any change of the
graph changes the source and so the hash. Measured in ``docs/optimize.md`` ("Compiled
solvers"); off by default (``transcription.COMPILED``, ``stages.STAGE_COMPILED``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from starship_mj.cbuild import CFLAGS, build, cache_folder, casadi_external

# Folder of the compiled libraries (default ~/.cache/starship-mj/nlp).
CACHE_ENV = "STARSHIP_MJ_NLP_CACHE"
# The stage functions' flags: cbuild's at -O1. Measured on the seed's 4-point segment (one run,
# interleaved, docs/optimize.md "The stage evaluations in C"): compile 0.84 s CPU against 1.25 s
# at -O2, derivatives 0.66 against 0.63 us per stage; each new physics or constraint set
# compiles once, so the compile weighs more than 5 % of a ~0.6 ms evaluation per solve. The
# same IEEE operations at any -O (no fast-math, no contraction).
STAGE_CFLAGS = tuple("-O1" if flag == "-O2" else flag for flag in CFLAGS)


def cache_dir() -> Path:
    """Where the libraries live: ``$STARSHIP_MJ_NLP_CACHE`` or ``~/.cache/starship-mj/nlp``."""
    return cache_folder(CACHE_ENV, "nlp")


def compiled(function: Any) -> Any:
    """``function`` as a compiled external with the same name, inputs and outputs.

    Raises :class:`~starship_mj.errors.EnvironmentFailure` (exit 6) without a working C
    compiler: the machine's failure, not a solve that did not converge.
    """
    return casadi_external(function, cache_dir())


def compiled_library(functions: list[Any], cflags: Sequence[str] = STAGE_CFLAGS) -> Path:
    """The shared library of ``functions``' C code in one file (one compiler run), compiled on
    first use (with ``cflags``) and cached by that text; named after the first function."""
    import casadi as ca

    name = functions[0].name()
    generator = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    for function in functions:
        generator.add(function)
    return build(str(generator.dump()), name, cache_dir(), link=("-lm",), cflags=cflags)


def externals(library: Path, functions: list[Any]) -> list[Any]:
    """``functions`` as ``casadi.external`` s of their :func:`compiled_library` ``library``."""
    import casadi as ca

    return [ca.external(function.name(), str(library)) for function in functions]


def compiled_nlpsol(
    name: str, plugin: str, nlp: dict[str, Any], options: dict[str, Any], library: str | None = None
) -> Any:
    """``ca.nlpsol(name, plugin, nlp, options)`` with every function it evaluates in C.

    ``library``: the :func:`nlp_library` of this ``nlp`` already made (with any options of the
    same solver: they do not change the functions); None makes it.
    Raises :class:`~starship_mj.errors.EnvironmentFailure` without a working C compiler.
    """
    import casadi as ca

    if library is None or not Path(library).exists():
        library = nlp_library(name, plugin, nlp, options)
    given = {
        key: ca.external(value.name(), library)
        for key, value in options.items()
        if isinstance(value, ca.Function)
    }
    return ca.nlpsol(name, plugin, library, {**options, **given})


def nlp_library(name: str, plugin: str, nlp: dict[str, Any], options: dict[str, Any]) -> str:
    """The path of the compiled library of every function ``ca.nlpsol(name, plugin, nlp,
    options)`` evaluates.

    The solver is first made on CasADi's virtual machine, which derives its functions
    (``nlp_f``, ``nlp_g``, ``nlp_grad_f``, ``nlp_jac_g``, ``nlp_hess_l``, ``nlp_grad``, or the
    ``jac_g`` / ``hess_lag`` given in ``options``); their C code and the NLP's, in one file, is
    the library's cache key, so a solver of it runs the same operations in the same order
    (:data:`starship_mj.cbuild.CFLAGS`).
    """
    import casadi as ca

    virtual = ca.nlpsol(name, plugin, nlp, options)
    generator = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    generator.add(virtual.oracle())
    for function in virtual.get_function():
        generator.add(virtual.get_function(function))
    return str(build(str(generator.dump()), name, cache_dir(), link=("-lm",)))
