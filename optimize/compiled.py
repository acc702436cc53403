"""CasADi functions compiled to C once and cached on disk by the content of their C source.

``compiled(f)`` writes ``f``'s C code (``ca.CodeGenerator``) and loads the shared library of
that text's hash from the cache folder, building it with the system C compiler the first time
(:func:`starship_mj.cbuild.casadi_external`, the project's one compile-and-cache core). Equal
functions (same graph, same constants) share one library across processes and sessions; any
change of the graph changes the source and so the hash. Measured in ``docs/optimize.md``
("Compiled derivatives"); off by default (``transcription.COMPILED``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from starship_mj.cbuild import cache_folder, casadi_external

# Folder of the compiled libraries (default ~/.cache/starship-mj/nlp).
CACHE_ENV = "STARSHIP_MJ_NLP_CACHE"


def cache_dir() -> Path:
    """Where the libraries live: ``$STARSHIP_MJ_NLP_CACHE`` or ``~/.cache/starship-mj/nlp``."""
    return cache_folder(CACHE_ENV, "nlp")


def compiled(function: Any) -> Any:
    """``function`` as a compiled external with the same name, inputs and outputs.

    Raises :class:`~starship_mj.errors.EnvironmentFailure` (exit 6) without a working C
    compiler: the machine's failure, not a solve that did not converge.
    """
    return casadi_external(function, cache_dir())
