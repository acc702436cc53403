"""CasADi functions compiled to C once and cached on disk by the content of their C source.

``compiled(f)`` writes ``f``'s C code (``ca.CodeGenerator``), hashes it, and loads the shared
library of that hash from the cache folder, building it with the system C compiler the first
time. Equal functions (same graph, same constants) share one library across processes and
sessions; any change of the graph changes the source and so the hash. Measured in
``docs/optimize.md`` ("Compiled derivatives"); off by default (``transcription.COMPILED``).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import casadi as ca

from starship_mj.errors import EnvironmentFailure

# Folder of the compiled libraries (default ~/.cache/starship-mj/nlp; the flights' native
# callback keeps its own beside it, starship_mj/sim/native.py).
CACHE_ENV = "STARSHIP_MJ_NLP_CACHE"
# The compiler call: no fast-math and no FMA contraction keep the virtual machine's IEEE
# operations and their order (the seed's solve is bit-identical, tested at 20 nodes).
CFLAGS = ("-O2", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math")


def cache_dir() -> Path:
    """Where the libraries live: ``$STARSHIP_MJ_NLP_CACHE`` or ``~/.cache/starship-mj/nlp``."""
    env = os.environ.get(CACHE_ENV)
    return Path(env) if env else Path.home() / ".cache" / "starship-mj" / "nlp"


def compiled(function: Any) -> Any:
    """``function`` as a compiled external with the same name, inputs and outputs."""
    name = function.name()
    generator = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    generator.add(function)
    text = generator.dump()
    compiler = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    if compiler is None:
        # The machine lacks a tool: its failure (exit 6), not a solve that did not converge.
        raise EnvironmentFailure("compiled NLP functions need a C compiler (cc or gcc) on PATH")
    digest = hashlib.sha256("\0".join((text, *CFLAGS, compiler)).encode()).hexdigest()[:24]
    library = cache_dir() / f"{name}_{digest}.so"
    if not library.exists():
        with tempfile.TemporaryDirectory() as tmp:
            source = Path(tmp) / f"{name}.c"
            source.write_text(text)
            _build(source, library, compiler)
    return ca.external(name, str(library))


def _build(source: Path, library: Path, compiler: str) -> None:
    library.parent.mkdir(parents=True, exist_ok=True)
    partial = library.with_suffix(f".{os.getpid()}.tmp")
    try:
        subprocess.run(
            [compiler, *CFLAGS, str(source), "-o", str(partial)],
            check=True,
            capture_output=True,
            text=True,
        )
        os.replace(partial, library)  # atomic: a concurrent build never leaves half a library
    except subprocess.CalledProcessError as exc:
        said = (exc.stderr or "").strip().splitlines()
        detail = f": {said[-1]}" if said else ""
        raise EnvironmentFailure(
            f"compiling {source.name} with {compiler} failed (exit {exc.returncode}){detail}"
        ) from exc
    finally:
        partial.unlink(missing_ok=True)
