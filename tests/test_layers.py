"""The architecture as a test: no module imports from a layer above it (STYLE.md), engines are
independent of each other, and no two modules import each other, however indirectly. Lazy imports
inside functions count too."""

from __future__ import annotations

import ast
from collections.abc import Mapping
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# Layer of each module (longest dotted prefix wins); data flows upward only.
LAYERS = {
    "starship_mj": 0,  # package __init__ (version)
    "starship_mj.errors": 0,
    "starship_mj.interrupts": 0,
    "starship_mj.inputs": 0,
    "starship_mj.outputs": 0,
    "starship_mj.scenario": 0,
    "starship_mj.aero": 0,
    "starship_mj.physics": 0,
    "starship_mj.fingerprint": 0,  # content hashes for caches
    "starship_mj.layout": 0,  # the named state layout
    "starship_mj.defaults": 0,  # names, defaults and limits the CLI shows before any work
    "starship_mj.geometry": 0,
    "starship_mj.trajectory": 0,
    "starship_mj.codegen": 0,
    "starship_mj.cbuild": 0,  # compile C once, cache the library by content (native, EKF, NLP)
    "starship_mj.compare": 0,
    "starship_mj.results": 0,
    "starship_mj.stats": 0,
    "mjcf": 0,
    "starship_mj.plots": 1,
    "starship_mj.gl_backend": 1,
    "starship_mj.hud": 1,
    "starship_mj.world": 1,  # pure world models (wind, actuators, sensors, EKF) the engines call
    "starship_mj.planning": 1,  # what the plan knows of the world (engines: optimize, verify)
    # A campaign's world draws and one-effect worlds: pure functions of the scenario.
    "starship_mj.campaign_world": 1,
    "starship_mj.vehicle_spec": 1,  # the MuJoCo vehicle (MjSpec), shared by sim and render
    # The campaign plots read result data (run table + montecarlo.json), never the engine.
    "starship_mj.montecarlo_plots": 1,
    # The envelope plot reads envelope.json's document, never the sweep.
    "starship_mj.envelope_plots": 1,
    "optimize": 2,  # engines
    "starship_mj.verify": 2,
    "starship_mj.sim": 2,
    # Flight modes by name; the MPC re-plans with the optimizer, so it sits above both engines.
    "starship_mj.guidance": 3,
    "starship_mj.render": 3,  # consumers of engines' results
    "starship_mj.montecarlo": 3,
    "starship_mj.envelope": 3,  # solves (optimize) and flies (sim) through montecarlo's executors
    "starship_mj.report": 3,
    "starship_mj.viewer": 3,  # the local viewer's server: a consumer of the engines, like report
    "starship_mj.commands": 4,
    "starship_mj.cli": 5,
    "starship_mj.__main__": 5,
}
# Engines: none imports another (STYLE.md, "No engine imports another engine").
ENGINES = ("optimize", "starship_mj.verify", "starship_mj.sim")


def _longest_prefix(module: str, names: Mapping[str, object] | set[str]) -> str | None:
    """The longest dotted prefix of ``module`` (itself included) that is in ``names``."""
    parts = module.split(".")
    for n in range(len(parts), 0, -1):
        key = ".".join(parts[:n])
        if key in names:
            return key
    return None


def _layer_key(module: str) -> str | None:
    return _longest_prefix(module, LAYERS)


def _modules() -> list[tuple[str, Path]]:
    out = []
    for package in ("starship_mj", "optimize", "mjcf"):
        for path in sorted((ROOT / package).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
            out.append((".".join(parts), path))
    return out


def _imports(path: Path, module: str) -> set[str]:
    names = set()
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative import
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            names.add(base)
    return names


MODULES = _modules()


def test_every_module_has_a_layer():
    assert [m for m, _ in MODULES if _layer_key(m) is None] == []


@pytest.mark.parametrize(("module", "path"), MODULES, ids=[m for m, _ in MODULES])
def test_no_import_from_a_layer_above(module: str, path: Path):
    own = _layer_key(module)
    assert own is not None
    bad = []
    for imported in _imports(path, module):
        key = _layer_key(imported)
        if key is None:
            continue  # third-party
        if LAYERS[key] > LAYERS[own]:
            bad.append(f"{imported} (layer {LAYERS[key]} > {LAYERS[own]})")
        mine = next((e for e in ENGINES if own.startswith(e)), None)
        theirs = next((e for e in ENGINES if key.startswith(e)), None)
        if mine and theirs and mine != theirs:
            bad.append(f"{imported} (engine {mine} imports engine {theirs})")
    assert bad == [], f"{module} imports {bad}"


def _import_graph() -> dict[str, set[str]]:
    """Project module -> the project modules it imports (``from pkg import x`` counts as pkg)."""
    known = {m for m, _ in MODULES}
    graph: dict[str, set[str]] = {}
    for module, path in MODULES:
        targets = {_longest_prefix(name, known) for name in _imports(path, module)}
        graph[module] = {t for t in targets if t is not None and t != module}
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as a list of modules (first == last), or None (depth-first search)."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*path[path.index(nxt) :], nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_cycle_finder_finds_a_planted_cycle():
    # The check below can fail: a two-module cycle like the old montecarlo <-> montecarlo_plots.
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycle(graph) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycles():
    # Parent packages import their submodules (``sim/__init__`` re-exports ``sim.replay``), so an
    # edge from a submodule to its own package is not a cycle of concepts: drop those.
    graph = {m: {t for t in ts if not m.startswith(t + ".")} for m, ts in _import_graph().items()}
    assert _cycle(graph) is None, " -> ".join(_cycle(graph) or [])


def test_montecarlo_plots_do_not_import_the_engine():
    graph = _import_graph()
    assert "starship_mj.montecarlo" not in graph["starship_mj.montecarlo_plots"]


def test_envelope_plots_do_not_import_the_sweep():
    graph = _import_graph()
    assert "starship_mj.envelope" not in graph["starship_mj.envelope_plots"]


# STYLE.md: functions that do one named thing. A function this long (docstring included) is
# several, whatever it is named.
MAX_FUNCTION_LINES = 200


def test_no_function_is_200_lines_long():
    long = []
    for module, path in MODULES:
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = (node.end_lineno or node.lineno) - node.lineno + 1
                if lines >= MAX_FUNCTION_LINES:
                    long.append(f"{module}.{node.name}: {lines} lines")
    assert long == []


# The engines and plotting libraries a command loads when it does its work, never before: asking
# for help or refusing an argument must not cost their import (about a second; docs/architecture.md).
HEAVY_PACKAGES = ("numpy", "scipy", "casadi", "mujoco", "matplotlib", "dask", "distributed", "tqdm")
# Command lines that must answer without them.
LIGHT_COMMAND_LINES = (
    (),  # importing the CLI module alone
    ("--help",),
    ("--version",),
    ("solve", "--help"),
    ("replay", "--help"),
    ("run", "--help"),
    ("serve", "--help"),
    ("verify", "--help"),
    ("montecarlo", "--help"),
    ("envelope", "--help"),
    ("montecarlo", "DIR", "--runs", "0"),  # refused (exit 2) before any work
    ("solve", "--nodes", "3", "--out", "x"),  # refused (exit 2) before any work
)
_PROBE = """
import contextlib, io, json, sys
from starship_mj.cli import main
argv = json.loads(sys.argv[1])
if argv:
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        try:
            main(argv)
        except SystemExit:
            pass
print(json.dumps(sorted({name.split(".")[0] for name in sys.modules})))
"""


@pytest.mark.parametrize("argv", LIGHT_COMMAND_LINES, ids=lambda a: " ".join(a) or "import")
def test_the_cli_loads_no_engine_before_the_work(argv, tmp_path):
    import json
    import subprocess
    import sys

    proc = subprocess.run(
        [sys.executable, "-c", _PROBE, json.dumps(list(argv))],
        capture_output=True, text=True, cwd=tmp_path, check=True, timeout=60,
    )  # fmt: skip
    loaded = set(json.loads(proc.stdout))
    assert "starship_mj.cli".split(".")[0] in loaded  # the probe did import the CLI
    assert sorted(loaded.intersection(HEAVY_PACKAGES)) == []
