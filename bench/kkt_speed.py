"""The Riccati KKT solve (optimize/riccati_kkt.c) on the seed's own blocks, against a baseline.

The blocks are those our interior point builds (docs/optimize.md, "A solver of our own"): a
riccati solve of the seed scenario on one mesh (``refine=False``) at each ``--nodes`` (100 nodes
are 25 stages + the end, 1000 are 250, 1600 are 400) records every KKT call; the middle one is
timed (the middle of those that passed the inertia test), and for the first size also a call
that failed it. ``--baseline`` names a git
revision whose ``optimize/riccati_kkt.c`` is built beside today's (the same compiler flags,
through ``starship_mj/cbuild.py``) and timed round robin with it in the same run: median CPU µs
per solve and per stage, C calls through ctypes with the arrays ready. Then the whole riccati
solve at each ``--solve-nodes`` (one mesh, the NLP built) with each kernel, round robin: median
CPU ms and iterations. Both use the Python loop (``riccati_nlp.IPM_LOOP = "python"``: the C loop holds
the kernel in its own library, and needs the workspace API the baseline lacks); the C loop's
solve with this tree's kernel follows.

    python bench/kkt_speed.py [--nodes 100 1000 1600] [--repeats 21] [--baseline 7f3768a]
        [--solve-nodes 100] [--solve-repeats 7]

The default baseline, 7f3768a, is the kernel before the workspace rewrite.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import optimize  # noqa: E402
from optimize import ipm, riccati, riccati_nlp  # noqa: E402
from optimize.compiled import cache_dir  # noqa: E402
from starship_mj.cbuild import build  # noqa: E402
from starship_mj.scenario import default_scenario  # noqa: E402

BLOCK_NAMES = ("H", "g", "AB", "b", "CD", "e", "GI", "sig", "diag")
CALLS_PER_SAMPLE = 10  # KKT solves per timed sample (process_time resolves ~1 µs)


def baseline_library(revision: str) -> Any:
    """``ric_solve`` of ``optimize/riccati_kkt.c`` at ``revision``, built and loaded."""
    done = subprocess.run(
        ["git", "-C", str(ROOT), "show", f"{revision}:optimize/riccati_kkt.c"],
        capture_output=True,
        text=True,
        check=False,
    )
    if done.returncode != 0:
        sys.exit(f"kkt_speed: --baseline {revision}: {done.stderr.strip() or 'git show failed'}")
    lib = ctypes.CDLL(str(build(done.stdout, "riccati_kkt_baseline", cache_dir(), link=("-lm",))))
    vp = ctypes.c_void_p
    lib.ric_solve.restype = ctypes.c_int
    lib.ric_solve.argtypes = [ctypes.c_int, *[vp] * 13, *[ctypes.c_double] * 3, vp, vp, vp]
    return lib


def use_loop(loop: str) -> None:
    """Solve with the Python or the C interior-point loop from now on."""
    riccati_nlp.IPM_LOOP = loop
    riccati_nlp.clear_cache()


def recorded_calls(nodes: int) -> list[tuple[riccati.StageShape, dict, float, bool]]:
    """Every KKT call of a riccati solve of the seed at ``nodes`` (shape, blocks, delta, ok)."""
    calls: list[tuple[riccati.StageShape, dict, float, bool]] = []
    solve_kkt = ipm.solve_kkt

    def spy(shape: riccati.StageShape, blocks: dict, delta: float = 0.0) -> Any:
        kept = {k: np.array(blocks[k], dtype=np.float64) for k in BLOCK_NAMES}
        try:
            out = solve_kkt(shape, blocks, delta)
        except riccati.NotPositiveDefinite:
            calls.append((shape, kept, delta, False))
            raise
        calls.append((shape, kept, delta, True))
        return out

    ipm.solve_kkt = spy
    try:
        optimize.solve(default_scenario(), nodes=nodes, solver="riccati", refine=False)
    finally:
        ipm.solve_kkt = solve_kkt
    return calls


def old_call(lib: Any, shape: riccati.StageShape, blocks: dict, delta: float, out: list) -> int:
    return lib.ric_solve(
        shape.n_stages - 1,
        *[getattr(shape, n).ctypes.data for n in ("nx", "nu", "ne", "ni")],
        *[blocks[n].ctypes.data for n in BLOCK_NAMES],
        delta,
        riccati.RANK_RTOL,
        riccati.RANK_ATOL,
        *[a.ctypes.data for a in out],
    )


def new_call(shape: riccati.StageShape, blocks: dict, delta: float, out: list) -> int:
    ws = riccati._workspace(shape)
    return ws.lib.ric_ws_solve(
        ws.address,
        *[blocks[n].ctypes.data for n in BLOCK_NAMES],
        delta,
        riccati.RANK_RTOL,
        riccati.RANK_ATOL,
        *[a.ctypes.data for a in out],
    )


def time_kernels(old: Any, call: tuple, repeats: int) -> dict[str, float]:
    """Median CPU µs per solve of each kernel, round robin; checks they agree."""
    shape, blocks, delta, _ = call
    sizes = shape.sizes()
    outs = {k: [np.empty(sizes[n]) for n in ("g", "b", "e")] for k in ("old", "new")}
    run = {
        "old": lambda: old_call(old, shape, blocks, delta, outs["old"]),
        "new": lambda: new_call(shape, blocks, delta, outs["new"]),
    }
    status = {k: f() for k, f in run.items()}
    samples: dict[str, list[float]] = {k: [] for k in run}
    for _ in range(repeats):
        for k, f in run.items():
            c0 = time.process_time()
            for _ in range(CALLS_PER_SAMPLE):
                f()
            samples[k].append((time.process_time() - c0) / CALLS_PER_SAMPLE)
    result = {k: statistics.median(v) * 1e6 for k, v in samples.items()}
    if status["old"] == 0 and status["new"] == 0:
        ref = np.concatenate(outs["old"])
        scale = max(1.0, float(np.max(np.abs(ref))))
        result["max_diff_rel"] = float(np.max(np.abs(np.concatenate(outs["new"]) - ref))) / scale
    result["status_old"], result["status_new"] = status["old"], status["new"]
    return result


def timed_solves(nodes: int, repeats: int) -> tuple[float, int]:
    """Median CPU ms and iterations of the seed's one-mesh riccati solve (after one untimed)."""
    cpus, sol = [], None
    for i in range(repeats + 1):
        c0 = time.process_time()
        sol = optimize.solve(default_scenario(), nodes=nodes, solver="riccati", refine=False)
        if i > 0:
            cpus.append(time.process_time() - c0)
    assert sol is not None
    return statistics.median(cpus) * 1e3, sol.iterations


def whole_solve(old: Any, nodes: int, repeats: int) -> dict[str, tuple[float, int]]:
    """Median CPU ms and iterations of the seed's one-mesh riccati solve with each kernel
    (the Python loop, round robin)."""
    call_new = riccati._call

    def call_old(shape, arrays, delta, z, pi, mu):  # riccati._call with the baseline's ric_solve
        status = old_call(old, shape, arrays, delta, [z, pi, mu])
        if status > 0:
            raise riccati.NotPositiveDefinite(status - 1)
        if status != 0:
            raise MemoryError("baseline: out of memory")
        return z, pi, mu

    kernels = {"old": call_old, "new": call_new}
    samples: dict[str, list[float]] = {k: [] for k in kernels}
    iterations: dict[str, int] = {}
    try:
        for i in range(repeats + 1):
            for k, f in kernels.items():
                riccati._call = f
                c0 = time.process_time()
                sol = optimize.solve(
                    default_scenario(), nodes=nodes, solver="riccati", refine=False
                )
                if i > 0:  # the first round builds the NLP
                    samples[k].append(time.process_time() - c0)
                iterations[k] = sol.iterations
    finally:
        riccati._call = call_new
    return {k: (statistics.median(v) * 1e3, iterations[k]) for k, v in samples.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nodes", type=int, nargs="+", default=[100, 1000, 1600])
    parser.add_argument("--repeats", type=int, default=21)
    parser.add_argument("--solve-repeats", type=int, default=7)
    parser.add_argument("--baseline", default="7f3768a")
    parser.add_argument("--solve-nodes", type=int, nargs="+", default=[100])
    args = parser.parse_args(argv)
    if min(args.nodes + args.solve_nodes) < 1 or args.repeats < 1 or args.solve_repeats < 1:
        sys.exit("kkt_speed: --nodes, --repeats and --solve-repeats must be positive")
    old = baseline_library(args.baseline)
    loop = riccati_nlp.IPM_LOOP
    use_loop("python")
    print(
        f"# KKT solve, baseline {args.baseline} vs this tree, CPU medians of {args.repeats} x "
        f"{CALLS_PER_SAMPLE} calls, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}"
    )
    print("nodes stages call      old µs  new µs  old µs/stage new µs/stage  ratio  max|diff|")
    for nodes in args.nodes:
        calls = recorded_calls(nodes)
        solved = [c for c in calls if c[3]]
        picks = [("middle", solved[len(solved) // 2])]
        failed = [c for c in calls if not c[3]]
        if nodes == args.nodes[0] and failed:
            picks.append(("failing", failed[0]))
        for label, call in picks:
            r = time_kernels(old, call, args.repeats)
            stages = call[0].n_stages
            diff = (
                f"{r['max_diff_rel']:.1e}" if "max_diff_rel" in r else f"status {r['status_new']}"
            )
            print(
                f"{nodes:5d} {stages:6d} {label:8s} {r['old']:7.1f} {r['new']:7.1f} "
                f"{r['old'] / stages:12.2f} {r['new'] / stages:11.2f} {r['old'] / r['new']:6.2f}x"
                f"  {diff}"
            )
    for nodes in args.solve_nodes:
        whole = whole_solve(old, nodes, args.solve_repeats)
        print(
            f"seed riccati solve, {nodes} nodes, one mesh (CPU median of {args.solve_repeats}): "
            f"baseline {whole['old'][0]:.1f} ms / {whole['old'][1]} iterations, "
            f"this tree {whole['new'][0]:.1f} ms / {whole['new'][1]} iterations"
        )
    use_loop("c")
    for nodes in args.solve_nodes:
        cpu, iterations = timed_solves(nodes, args.solve_repeats)
        print(f"  the C loop, this tree, {nodes} nodes: {cpu:.1f} ms / {iterations} iterations")
    use_loop(loop)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
