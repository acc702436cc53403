"""The Riccati KKT solve (optimize/riccati_kkt.c) on the seed's own blocks, against a baseline.

The blocks are those our interior point builds (docs/optimize.md, "A solver of our own"): a
riccati solve of the seed scenario on one mesh (``refine=False``, the Python loop, which is
bit-identical to the C loop) at each ``--nodes`` (100 nodes are 25 stages + the end, 1000 are
250, 1600 are 400) records every KKT call. ``--baseline`` names a git revision whose
``optimize/riccati_kkt.c`` is built beside today's (the same compiler flags, through
``starship_mj/cbuild.py``). Per size, over every recorded call that both kernels solve:

- the KKT residual ratio of each kernel's answer with its refinement off (IPOPT's measure,
  ``|r| / (min(|sol|, 1e6 |rhs|) + |rhs|)``, the residual from numpy): median and largest;
- the refinement steps each kernel takes with its refinement on (the baseline's counted by a
  copy whose refinement reports them; this tree's from ``ric_ws_stats``), in all;
- this tree's carried rows (docs/optimize.md, "The KKT kernel"): rows and row-stages per call;
- median CPU µs per call and per stage of the middle call, round robin, as each kernel runs.

Then ``--paired TREE`` (a worktree with its own ``.venv``, e.g. last session's final code) times
the whole seed solve in both trees, one child process per tree and round, alternated: the
one-mesh solve at each ``--solve-nodes`` and the default pipeline (100 nodes, refined), CPU
median of ``--solve-repeats`` after an untimed first solve, and iterations.

    python bench/kkt_speed.py [--nodes 100 1000 1600] [--repeats 21] [--baseline 46ad176]
        [--paired /work/wt-base] [--solve-nodes 100 1000 1600] [--solve-repeats 3]
        [--rounds 2]

The default baseline, 46ad176, is the kernel that eliminated every row at one stage.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

BLOCK_NAMES = ("H", "g", "AB", "b", "CD", "e", "GI", "sig", "diag")
CALLS_PER_SAMPLE = 10  # KKT solves per timed sample (process_time resolves ~1 µs)
MAX_COND = 1e6  # IPOPT's residual ratio caps |sol| at this times |rhs| (riccati_kkt.c's too)
_REFINE = "#define RIC_REFINE_STEPS 10"
_BASELINE_REFINE_CALL = "    ric_refine(ws, H, g, AB, b, CD, e, GI, sig, diag, delta, z, pi, mu);"


def _patched(source: str, old: str, new: str) -> str:
    if old not in source:
        sys.exit(f"kkt_speed: the kernel source lacks {old.strip()!r}: cannot build its variant")
    return source.replace(old, new)


def _load(source: str, name: str) -> Any:
    from optimize.compiled import cache_dir
    from starship_mj.cbuild import build

    lib = ctypes.CDLL(str(build(source, name, cache_dir(), link=("-lm",))))
    vp = ctypes.c_void_p
    lib.ric_ws_create.restype = vp
    lib.ric_ws_create.argtypes = [ctypes.c_int, vp, vp, vp, vp]
    lib.ric_ws_solve.restype = ctypes.c_int
    lib.ric_ws_solve.argtypes = [vp, *[vp] * 9, *[ctypes.c_double] * 3, vp, vp, vp]
    if hasattr(lib, "ric_ws_stats"):
        lib.ric_ws_stats.restype = None
        lib.ric_ws_stats.argtypes = [vp, vp]
    return lib


def kernels(revision: str) -> dict[str, Any]:
    """The baseline's and this tree's kernel, each as run and with its refinement off."""
    done = subprocess.run(
        ["git", "-C", str(ROOT), "show", f"{revision}:optimize/riccati_kkt.c"],
        capture_output=True,
        text=True,
        check=False,
    )
    if done.returncode != 0:
        sys.exit(f"kkt_speed: --baseline {revision}: {done.stderr.strip() or 'git show failed'}")
    base = _patched(
        done.stdout, _BASELINE_REFINE_CALL, "    ric_bench_steps = " + _BASELINE_REFINE_CALL.strip()
    )
    base = "int ric_bench_steps;\n" + base
    ours = (ROOT / "optimize" / "riccati_kkt.c").read_text()
    off = "#define RIC_REFINE_STEPS 0"
    return {
        "base": _load(base, "riccati_kkt_baseline"),
        "base-off": _load(_patched(base, _REFINE, off), "riccati_kkt_baseline_off"),
        "ours": _load(ours, "riccati_kkt_bench"),
        "ours-off": _load(_patched(ours, _REFINE, off), "riccati_kkt_bench_off"),
    }


class Runner:
    """One workspace per kernel and stage shape; solves a recorded call."""

    def __init__(self, libs: dict[str, Any]) -> None:
        self.libs, self.ws = libs, {}

    def solve(self, name: str, call: tuple, out: list[np.ndarray]) -> int:
        from optimize import riccati

        shape, blocks, delta = call[:3]
        lib, key = self.libs[name], (name, shape.key())
        if key not in self.ws:
            sizes = [getattr(shape, n).ctypes.data for n in ("nx", "nu", "ne", "ni")]
            self.ws[key] = lib.ric_ws_create(shape.n_stages - 1, *sizes)
        return lib.ric_ws_solve(
            self.ws[key],
            *[blocks[n].ctypes.data for n in BLOCK_NAMES],
            delta,
            riccati.RANK_RTOL,
            riccati.RANK_ATOL,
            *[a.ctypes.data for a in out],
        )

    def steps(self, name: str, call: tuple) -> tuple[int, int, int]:
        """Refinement steps, rows carried and row-stages of the last solve of ``call``."""
        lib = self.libs[name]
        if hasattr(lib, "ric_ws_stats"):
            stats = np.zeros(4, dtype=np.int32)
            lib.ric_ws_stats(self.ws[(name, call[0].key())], stats.ctypes.data)
            return int(stats[0]), int(stats[1]), int(stats[2])
        return int(ctypes.c_int.in_dll(lib, "ric_bench_steps").value), 0, 0


def recorded_calls(nodes: int) -> list[tuple]:
    """Every KKT call of the seed's one-mesh riccati solve at ``nodes``: (shape, blocks, delta,
    solved); a re-solve with the same factors (``again``) is recorded as a solve of its own."""
    import optimize
    from optimize import ipm, riccati
    from starship_mj.scenario import default_scenario

    calls: list[tuple] = []
    solve_kkt = ipm.solve_kkt

    def spy(shape: Any, blocks: dict, delta: float = 0.0, again: bool = False) -> Any:
        kept = {k: np.array(blocks[k], dtype=np.float64) for k in BLOCK_NAMES}
        try:
            out = solve_kkt(shape, blocks, delta, again)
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


def residual_ratio(
    shape: Any, b: dict, delta: float, z: np.ndarray, pi: np.ndarray, mu: np.ndarray
) -> float:
    """IPOPT's residual ratio of (z, pi, mu) for the stage QP (signs as riccati_kkt.c's)."""
    nx, nu, ne, ni = (getattr(shape, n).astype(int) for n in ("nx", "nu", "ne", "ni"))
    nz, n = nx + nu, len(nx)
    o = dict.fromkeys(("H", "GI", "sig", "CD", "AB"), 0)
    oz = opi = omu = 0
    parts: list[np.ndarray] = []
    rows: list[np.ndarray] = []
    for k in range(n):
        m = int(nz[k])
        hess = b["H"][o["H"] : o["H"] + m * m].reshape(m, m, order="F")
        gi = b["GI"][o["GI"] : o["GI"] + ni[k] * m].reshape(ni[k], m, order="F")
        sig = b["sig"][o["sig"] : o["sig"] + ni[k]]
        cd = b["CD"][o["CD"] : o["CD"] + ne[k] * m].reshape(ne[k], m, order="F")
        o["H"], o["GI"], o["sig"], o["CD"] = (
            o["H"] + m * m,
            o["GI"] + ni[k] * m,
            o["sig"] + ni[k],
            o["CD"] + ne[k] * m,
        )
        zk = z[oz : oz + m]
        r = hess @ zk + (b["diag"][oz : oz + m] + delta) * zk + gi.T @ (sig * (gi @ zk))
        r += b["g"][oz : oz + m] + cd.T @ mu[omu : omu + ne[k]]
        rows.append(cd @ zk + b["e"][omu : omu + ne[k]])
        omu += int(ne[k])
        if k > 0:
            r[: nx[k]] += pi[opi - nx[k] : opi]
        if k < n - 1:
            n1 = int(nx[k + 1])
            ab = b["AB"][o["AB"] : o["AB"] + n1 * m].reshape(n1, m, order="F")
            o["AB"] += n1 * m
            r -= ab.T @ pi[opi : opi + n1]
            rows.append(z[oz + m : oz + m + n1] - ab @ zk - b["b"][opi : opi + n1])
            opi += n1
        parts.append(r)
        oz += m
    res = float(np.max(np.abs(np.concatenate(parts + rows))))
    rhs = max(float(np.max(np.abs(b[k]), initial=0.0)) for k in ("g", "b", "e"))
    sol = max(float(np.max(np.abs(v), initial=0.0)) for v in (z, pi, mu))
    return res / (min(sol, MAX_COND * rhs) + rhs)


def accuracy(runner: Runner, calls: list[tuple]) -> dict[str, Any]:
    """Residual ratios with the refinement off, steps with it on, carried rows (this tree)."""
    out: dict[str, Any] = {"ratios": {"base": [], "ours": []}, "steps": {"base": 0, "ours": 0}}
    carried, row_stages, both = [], [], 0
    for call in calls:
        shape = call[0]
        sizes = shape.sizes()
        vecs = {k: [np.empty(sizes[n]) for n in ("g", "b", "e")] for k in runner.libs}
        status = {k: runner.solve(k, call, vecs[k]) for k in runner.libs}
        if any(status.values()):
            continue
        both += 1
        for k in ("base", "ours"):
            out["ratios"][k].append(residual_ratio(shape, call[1], call[2], *vecs[k + "-off"]))
            steps, rows, stages = runner.steps(k, call)
            out["steps"][k] += steps
            if k == "ours":
                carried.append(rows)
                row_stages.append(stages)
    out["solved"], out["carried"], out["row_stages"] = both, carried, row_stages
    return out


def time_call(runner: Runner, call: tuple, repeats: int) -> dict[str, float]:
    """Median CPU µs per solve of each kernel as run, round robin."""
    sizes = call[0].sizes()
    outs = {k: [np.empty(sizes[n]) for n in ("g", "b", "e")] for k in ("base", "ours")}
    samples: dict[str, list[float]] = {k: [] for k in outs}
    for _ in range(repeats):
        for k, out in outs.items():
            c0 = time.process_time()
            for _ in range(CALLS_PER_SAMPLE):
                runner.solve(k, call, out)
            samples[k].append((time.process_time() - c0) / CALLS_PER_SAMPLE)
    return {k: statistics.median(v) * 1e6 for k, v in samples.items()}


def kkt_table(args: argparse.Namespace) -> None:
    from optimize import riccati_nlp

    riccati_nlp.IPM_LOOP = "python"  # ipm.solve_kkt is the Python loop's (bit-identical)
    riccati_nlp.clear_cache()
    runner = Runner(kernels(args.baseline))
    print(
        f"# KKT solve, baseline {args.baseline} vs this tree, {os.cpu_count()} CPUs, "
        f"load {os.getloadavg()[0]:.1f}; ratios with the refinement off, steps with it on"
    )
    print(
        "nodes stages calls | residual ratio base: median max | this tree: median max | "
        "steps base ours | carried rows, row-stages | middle call µs/stage base ours"
    )
    for nodes in args.nodes:
        calls = [c for c in recorded_calls(nodes) if c[3]]
        acc = accuracy(runner, calls)
        t = time_call(runner, calls[len(calls) // 2], args.repeats)
        stages = calls[0][0].n_stages
        rb, ro = np.array(acc["ratios"]["base"]), np.array(acc["ratios"]["ours"])
        print(
            f"{nodes:5d} {stages:6d} {acc['solved']:3d}/{len(calls):<3d}| "
            f"{np.median(rb):9.1e} {rb.max():8.1e} | {np.median(ro):9.1e} {ro.max():8.1e} | "
            f"{acc['steps']['base']:4d} {acc['steps']['ours']:4d} | "
            f"{max(acc['carried'])} rows, {statistics.median(acc['row_stages']):.0f} | "
            f"{t['base'] / stages:6.2f} {t['ours'] / stages:6.2f}"
        )


def child(nodes: list[int], repeats: int) -> None:
    """In a tree's own venv: the seed's solve times, as one JSON line."""
    sys.path.insert(0, os.getcwd())
    import optimize
    from starship_mj.scenario import default_scenario

    def timed(**kw: Any) -> tuple[float, int]:
        optimize.solve(default_scenario(), **kw)  # builds the NLP (and compiles on first use)
        cpus, sol = [], None
        for _ in range(repeats):
            c0 = time.process_time()
            sol = optimize.solve(default_scenario(), **kw)
            cpus.append(time.process_time() - c0)
        assert sol is not None
        return statistics.median(cpus) * 1e3, sol.iterations

    out = {f"one mesh {n}": timed(nodes=n, solver="riccati", refine=False) for n in nodes}
    out["pipeline 100"] = timed()
    print(json.dumps(out))


def paired(args: argparse.Namespace) -> None:
    trees = {"this tree": ROOT, "paired": args.paired.resolve()}
    runs: dict[str, list[dict]] = {k: [] for k in trees}
    for _ in range(args.rounds):
        for label, tree in trees.items():
            cmd = [
                str(tree / ".venv" / "bin" / "python"),
                str(Path(__file__).resolve()),
                "--child",
                "--solve-nodes",
                *map(str, args.solve_nodes),
                "--solve-repeats",
                str(args.solve_repeats),
            ]
            env = dict(os.environ, OMP_NUM_THREADS="1")
            done = subprocess.run(
                cmd, cwd=tree, capture_output=True, text=True, env=env, check=False
            )
            if done.returncode != 0:
                sys.exit(f"kkt_speed: the solves in {tree} failed: {done.stderr.strip()[-400:]}")
            runs[label].append(json.loads(done.stdout.strip().splitlines()[-1]))
    print(
        f"# seed solves, CPU ms (median of {args.solve_repeats} per round, median of "
        f"{args.rounds} alternated rounds) / iterations; paired tree {trees['paired']}"
    )
    for key in runs["this tree"][0]:
        cells = []
        for label in trees:
            ms = statistics.median(r[key][0] for r in runs[label])
            cells.append(f"{label} {ms:8.1f} ms / {runs[label][0][key][1]:2d} it")
        ratio = statistics.median(r[key][0] for r in runs["this tree"]) / statistics.median(
            r[key][0] for r in runs["paired"]
        )
        print(f"{key:14s} " + "   ".join(cells) + f"   ratio {ratio:.2f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nodes", type=int, nargs="*", default=[100, 1000, 1600])
    parser.add_argument("--repeats", type=int, default=21)
    parser.add_argument("--baseline", default="46ad176")
    parser.add_argument("--paired", type=Path, default=None)
    parser.add_argument("--solve-nodes", type=int, nargs="+", default=[100, 1000, 1600])
    parser.add_argument("--solve-repeats", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    counts = [*args.nodes, *args.solve_nodes, args.repeats, args.solve_repeats, args.rounds]
    if min(counts) < 1:
        sys.exit("kkt_speed: node counts, --repeats, --solve-repeats and --rounds must be positive")
    if args.child:
        child(args.solve_nodes, args.solve_repeats)
        return 0
    if args.paired is not None and not (args.paired / ".venv" / "bin" / "python").exists():
        sys.exit(f"kkt_speed: --paired {args.paired}: no .venv/bin/python there")
    sys.path.insert(0, str(ROOT))
    if args.nodes:
        kkt_table(args)
    if args.paired is not None:
        paired(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
