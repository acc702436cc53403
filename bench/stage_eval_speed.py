"""What the riccati solver's NLP evaluations cost, and what compiling them costs.

On the seed structure (100 nodes, one mesh, the riccati solve's own iterates), CPU medians from
one run (docs/optimize.md, "The stage evaluations in C"):

1. the derivative function's graph: operations and C size, the graph of the previous session
   (dense Jacobians and Hessian, no common subexpressions) beside today's (structural nonzeros,
   merged subexpressions, J' lam);
2. per call and per solve: ``StageBlocks`` on CasADi's virtual machine, ``StageBlocks`` with
   the stage functions in C (``in_c=True``), and the C evaluator (``optimize/stage_eval.c``)
   called through its ``ric_evaluator`` (from ctypes, preallocated arrays);
3. the compile of the stage functions (one library per segment size, one for the final state)
   in a fresh cache, per flag set, with the C evaluator's speed on each;
4. the first ``starship-mj solve --solver riccati`` in a fresh cache (``STARSHIP_MJ_NLP_CACHE``)
   against a warm one, the C loop evaluating through Python callbacks (the default) and with
   the C evaluator (``riccati_nlp.IPM_EVALUATOR``);
5. whole solves of the seed's mesh: the Python loop, the C loop (``riccati_nlp.IPM_LOOP``)
   evaluating through Python callbacks (``IPM_EVALUATOR = "python"``), and the C loop with the
   C evaluator (``"c"``, ``StageBlocks.c_evaluator``): the solver's CPU, of it the evaluations
   and the KKT solves (interleaved rounds).

    python bench/stage_eval_speed.py [--repeats 300] [--skip-cli]
"""

from __future__ import annotations

import argparse
import ctypes
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402

import optimize  # noqa: E402
from optimize import compiled, ipm, riccati_nlp  # noqa: E402
from optimize.stage_blocks import StageBlocks  # noqa: E402
from optimize.stage_eval import CEvaluator, RicEvaluator  # noqa: E402
from optimize.transcription import PARAM_NAMES  # noqa: E402
from starship_mj import cbuild  # noqa: E402
from starship_mj.scenario import default_scenario  # noqa: E402

NODES = 100
IEEE = ("-shared", "-fPIC", "-std=c99", "-ffp-contract=off", "-fno-fast-math")
FLAG_SETS = {"-O0": ("-O0", *IEEE), "-O1 (STAGE_CFLAGS)": compiled.STAGE_CFLAGS}
FLAG_SETS["-O2 (cbuild.CFLAGS)"] = cbuild.CFLAGS
FLAG_SETS["-O3"] = ("-O3", *IEEE)


def _seed_structure() -> tuple[StageBlocks, list[tuple[np.ndarray, ...]], dict[str, int], int]:
    """The seed's StageBlocks, the points its derivatives were taken at, the calls per solve."""
    calls = {"values": 0, "derivatives": 0}
    seen: list[tuple[Any, ...]] = []
    real_v, real_d = StageBlocks.values, StageBlocks.derivatives

    def values(self: StageBlocks, w: np.ndarray, par: np.ndarray) -> Any:
        calls["values"] += 1
        return real_v(self, w, par)

    def derivatives(self: StageBlocks, w: np.ndarray, par: np.ndarray, lam: np.ndarray) -> Any:
        calls["derivatives"] += 1
        seen.append((self, w.copy(), par.copy(), lam.copy()))
        return real_d(self, w, par, lam)

    StageBlocks.values, StageBlocks.derivatives = values, derivatives  # type: ignore[method-assign]
    try:
        sol = optimize.solve(default_scenario(), nodes=NODES, refine=False, solver="riccati")
    finally:
        StageBlocks.values, StageBlocks.derivatives = real_v, real_d  # type: ignore[method-assign]
    return seen[-1][0], [s[1:] for s in seen], calls, int(sol.iterations)


def _median_us(fn: Any, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.process_time()
        fn()
        times.append(time.process_time() - t0)
    return 1e6 * statistics.median(times)


def _previous_graph(fun: Any, n_x: int) -> Any:
    """The derivative function as the previous session built it: dense, no merging."""
    nz = n_x + int(fun.size1_in(1))
    z, xn = ca.SX.sym("z", nz), ca.SX.sym("xn", n_x)
    fixed, seg_len, seg_start = ca.SX.sym("fixed", len(PARAM_NAMES)), ca.SX.sym("l"), ca.SX.sym("s")
    gap, path, cost = fun(z[:n_x], z[n_x:], xn, fixed, seg_len, seg_start)
    lam = ca.SX.sym("lam", n_x + path.shape[0])
    hess = ca.hessian(cost + ca.dot(lam, ca.vertcat(gap, path)), z)[0]
    outputs = [gap, path, cost, ca.gradient(cost, z), ca.densify(-ca.jacobian(gap, z))]
    outputs += [ca.densify(ca.jacobian(path, z)), ca.densify(hess)]
    return ca.Function("previous_derivs", [z, xn, fixed, seg_len, seg_start, lam], outputs)


def _c_bytes(functions: list[Any]) -> int:
    generator = ca.CodeGenerator("size.c", {"with_header": False})
    for f in functions:
        generator.add(f)
    return len(str(generator.dump()))


def _merged(fun: Any) -> Any:
    """``fun`` with common subexpressions merged (``cse``: tried, not used)."""
    inputs = fun.sx_in()
    return ca.Function(fun.name(), inputs, fun.call(inputs), {"cse": True})


def graphs(blocks: StageBlocks) -> None:
    grp = blocks.groups[0]
    previous = _previous_graph(blocks.stage_funs[blocks.sizes[0]], blocks.n_x)
    t0 = time.process_time()
    merged = _merged(grp.functions[1])
    merge_ms = 1e3 * (time.process_time() - t0)
    rows = {
        "previous (dense)": previous,
        "today (nonzeros, with J lam)": grp.functions[1],
        "today, subexpressions merged (cse; not used)": merged,
        "values (line searches)": grp.functions[0],
    }
    print(f"\n1. the derivative function of a {blocks.sizes[0]}-point segment (nz {grp.nz})")
    print(f"   {'graph':<46} {'operations':>10} {'C bytes':>9}")
    for name, fun in rows.items():
        print(f"   {name:<46} {fun.n_instructions():>10} {_c_bytes([fun]):>9}")
    print(f"   merging it (cse) takes {merge_ms:.1f} ms CPU, paid per structure's build")


class _Direct:
    """The C evaluator's ric_evaluator called with preallocated arrays (no allocation)."""

    def __init__(self, ev: CEvaluator, w: np.ndarray, y: np.ndarray) -> None:
        b = ev.blocks
        self.arrays = [np.ascontiguousarray(w), np.ascontiguousarray(y), np.zeros(1)]
        self.arrays += [np.zeros(b.n_g), np.zeros(b.n_w), np.zeros(b.n_w), np.zeros(b.raw.size)]
        self.p = [a.ctypes.data_as(ctypes.POINTER(ctypes.c_double)) for a in self.arrays]
        self.owner = ev  # the address is valid while the evaluator lives
        self.ev = RicEvaluator.from_address(ev.address)

    def values(self) -> None:
        self.ev.values(self.ev.ctx, self.p[0], self.p[2], self.p[3])

    def derivatives(self) -> None:
        self.ev.derivatives(self.ev.ctx, *self.p)


def per_call(blocks: StageBlocks, points: list, calls: dict, iterations: int, repeats: int) -> None:
    w, par, lam = points[len(points) // 2]
    vm = StageBlocks(blocks.stage_funs, blocks.end_fun, blocks.sizes, blocks.n_x, blocks.eq)
    in_c = StageBlocks(
        blocks.stage_funs, blocks.end_fun, blocks.sizes, blocks.n_x, blocks.eq, in_c=True
    )
    ev = CEvaluator(vm)
    ev.bind(par)
    direct = _Direct(ev, w, lam)
    rows = {
        "StageBlocks, virtual machine": (
            lambda: vm.values(w, par),
            lambda: vm.derivatives(w, par, lam),
        ),
        "StageBlocks, in C (in_c=True)": (
            lambda: in_c.values(w, par),
            lambda: in_c.derivatives(w, par, lam),
        ),
        "C evaluator (ric_evaluator via ctypes)": (direct.values, direct.derivatives),
    }
    n_v, n_d = calls["values"], calls["derivatives"]
    print(
        f"\n2. per call and per solve (seed, {NODES} nodes, {len(blocks.sizes)} stages; one "
        f"solve: {iterations} iterations, {n_d} derivative and {n_v} value calls)"
    )
    print(f"   {'':<40} {'values us':>10} {'derivs us':>10} {'per solve ms':>13}")
    medians: dict[str, tuple[list[float], list[float]]] = {}
    for _ in range(3):  # interleaved rounds, the medians of all
        for name, (fv, fd) in rows.items():
            medians.setdefault(name, ([], []))
            medians[name][0].append(_median_us(fv, repeats // 3))
            medians[name][1].append(_median_us(fd, repeats // 3))
    for name, (tv, td) in medians.items():
        v, d = statistics.median(tv), statistics.median(td)
        print(f"   {name:<40} {v:>10.1f} {d:>10.1f} {(n_v * v + n_d * d) / 1e3:>13.2f}")


def _child_cpu_s() -> float:
    t = os.times()
    return t.children_user + t.children_system


def compiles(blocks: StageBlocks, points: list, repeats: int) -> None:
    w, par, lam = points[len(points) // 2]
    n_libs = len(blocks.groups) + 1
    print(
        f"\n3. compiling the stage functions ({n_libs} libraries: segment size "
        f"{sorted(set(blocks.sizes))} and the final state) in a fresh cache; then the C "
        "evaluator on each (interleaved rounds)"
    )
    print(f"   {'flags':<20} {'compile CPU s':>13} {'wall s':>8} {'C evaluator derivs us':>22}")
    saved = os.environ.get(compiled.CACHE_ENV)
    costs, direct = {}, {}
    try:
        for name, flags in FLAG_SETS.items():
            with tempfile.TemporaryDirectory() as tmp:
                os.environ[compiled.CACHE_ENV] = tmp
                c0, t0 = _child_cpu_s(), time.perf_counter()
                for grp_functions in [g.functions for g in blocks.groups] + [blocks.end_functions]:
                    compiled.compiled_library(list(grp_functions), flags)
                costs[name] = (_child_cpu_s() - c0, time.perf_counter() - t0)
                # Loaded before the folder goes (a loaded library outlives its file).
                direct[name] = _Direct(CEvaluator(blocks, par, cflags=flags), w, lam)
    finally:
        if saved is None:
            os.environ.pop(compiled.CACHE_ENV, None)
        else:
            os.environ[compiled.CACHE_ENV] = saved
    times: dict[str, list[float]] = {name: [] for name in FLAG_SETS}
    for _ in range(5):
        for name, d in direct.items():
            times[name].append(_median_us(d.derivatives, repeats // 5))
    for name, (cpu, wall) in costs.items():
        print(f"   {name:<20} {cpu:>13.2f} {wall:>8.2f} {statistics.median(times[name]):>22.1f}")


_CLI = (
    "import sys; from optimize import riccati_nlp; riccati_nlp.IPM_EVALUATOR = {evaluator!r}; "
    "from starship_mj.cli import main; sys.exit(main(sys.argv[1:]))"
)


def first_solves() -> None:
    print("\n4. `starship-mj solve --solver riccati --no-plots`, the whole command: wall s (CPU s")
    print("   of the command and its compilers)")
    print(f"   {'evaluations':<22} {'fresh cache':>16} {'warm cache':>16}")
    for evaluator in ("python", "c"):
        with tempfile.TemporaryDirectory() as tmp:
            env = {**os.environ, compiled.CACHE_ENV: str(Path(tmp) / "cache")}
            cells = []
            for run in range(2):
                cmd = [sys.executable, "-c", _CLI.format(evaluator=evaluator), "solve"]
                cmd += ["--solver", "riccati", "--no-plots", "--out", str(Path(tmp) / f"s{run}")]
                c0, t0 = _child_cpu_s(), time.perf_counter()
                subprocess.run(cmd, env=env, check=True, capture_output=True)
                cells.append(f"{time.perf_counter() - t0:.2f} ({_child_cpu_s() - c0:.2f})")
        label = "C evaluator" if evaluator == "c" else "Python callbacks (VM)"
        print(f"   {label:<22} {cells[0]:>16} {cells[1]:>16}")


def _loop_stats(loop: str, evaluator: str, rounds: int) -> list[dict[str, Any]]:
    """The solver's stats of ``rounds`` seed solves with this loop and evaluator
    (``riccati_nlp.IPM_LOOP``, ``riccati_nlp.IPM_EVALUATOR``)."""
    stats: list[dict[str, Any]] = []
    real_call = ipm.RiccatiSolver.__call__
    saved = riccati_nlp.IPM_LOOP, riccati_nlp.IPM_EVALUATOR

    def recorded(self: ipm.RiccatiSolver, **kw: Any) -> dict[str, Any]:
        out = real_call(self, **kw)
        stats.append(self.stats())
        return out

    ipm.RiccatiSolver.__call__ = recorded  # type: ignore[method-assign]
    riccati_nlp.IPM_LOOP, riccati_nlp.IPM_EVALUATOR = loop, evaluator
    try:
        riccati_nlp.clear_cache()
        for _ in range(rounds + 1):  # the first builds (and compiles): left out
            optimize.solve(default_scenario(), nodes=NODES, refine=False, solver="riccati")
    finally:
        ipm.RiccatiSolver.__call__ = real_call  # type: ignore[method-assign]
        riccati_nlp.IPM_LOOP, riccati_nlp.IPM_EVALUATOR = saved
        riccati_nlp.clear_cache()
    return stats[1:]


_STAT_KEYS = ("t_proc_total", "eval_s", "kkt_s")


def whole_solves(rounds: int) -> None:
    rows = {
        "Python loop (StageBlocks, VM)": ("python", "python"),
        "C loop, Python callbacks (VM)": ("c", "python"),
        "C loop, C evaluator": ("c", "c"),
    }
    print(f"\n5. whole solves, seed mesh ({NODES} nodes), CPU medians of {rounds} x 3 interleaved")
    print(f"   {'':<32} {'solver ms':>10} {'evals ms':>9} {'KKT ms':>8} {'iterations':>11}")
    got: dict[str, list[dict[str, Any]]] = {name: [] for name in rows}
    for _ in range(3):
        for name, (loop, evaluator) in rows.items():
            got[name] += _loop_stats(loop, evaluator, rounds)
    for name, stats in got.items():
        med = {k: 1e3 * statistics.median(s[k] for s in stats) for k in _STAT_KEYS}
        its = sorted({s["iter_count"] for s in stats})
        print(
            f"   {name:<32} {med['t_proc_total']:>10.1f} {med['eval_s']:>9.2f} "
            f"{med['kkt_s']:>8.2f} {str(its):>11}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=300)
    parser.add_argument("--skip-cli", action="store_true", help="leave out section 4")
    args = parser.parse_args()
    print(f"load average {os.getloadavg()[0]:.1f} (CPU medians; other work shares the machine)")
    riccati_nlp.clear_cache()
    blocks, points, calls, iterations = _seed_structure()
    graphs(blocks)
    per_call(blocks, points, calls, iterations, args.repeats)
    compiles(blocks, points, args.repeats)
    if not args.skip_cli:
        first_solves()
    whole_solves(rounds=5)


if __name__ == "__main__":
    main()
