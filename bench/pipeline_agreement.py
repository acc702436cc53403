"""The default solver's whole pipeline against IPOPT's, on the five cross-check cases.

The issue asks the default solver and IPOPT for the same t_f to 1e-6 relative. On one mesh the
two solve the same NLP and agree to their tolerance; through the whole pipeline (a loose first
solve, then the mesh moved onto its control switches and solved again) each refined mesh
follows its own solver's loose first solve, so the two pipelines solve slightly different NLPs.
This prints, per case (tests/test_fatrop.py's five) and node count, both solvers' one-mesh and
pipeline t_f, their relative differences against the 1e-6 target, the costs', the iterations,
and how far the two refined meshes' segment boundaries lie apart (fraction of t_f).

    python bench/pipeline_agreement.py [--nodes 100 ...]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from test_fatrop import CASES  # noqa: E402

import optimize  # noqa: E402
from optimize.solve import solution_mesh_lengths  # noqa: E402

# The cross-check: the default pipeline's t_f equals IPOPT's to this (relative).
TF_REL_TARGET = 1e-6


def rel(a: float, b: float) -> float:
    return abs(a / b - 1.0)


def case_rows(name: str, scenario, nodes: int) -> dict:
    """Both solvers' one-mesh and pipeline solutions of one case, compared."""
    out: dict = {"case": name, "nodes": nodes}
    for refine in (False, True):
        a = optimize.solve(scenario, nodes=nodes, refine=refine, solver="ipopt")
        b = optimize.solve(scenario, nodes=nodes, refine=refine)
        kind = "pipeline" if refine else "one mesh"
        out[kind] = {
            "t_f_ipopt_s": a.t_final_s,
            "t_f_default_s": b.t_final_s,
            "t_f_rel": rel(b.t_final_s, a.t_final_s),
            "cost_rel": rel(b.cost, a.cost),
            "iterations": (a.iterations, b.iterations),
            "solver": b.solver,
        }
        if refine:
            bounds = [np.cumsum(solution_mesh_lengths(s)) for s in (a, b)]
            out["mesh_shift_max"] = float(np.max(np.abs(bounds[0] - bounds[1])))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", type=int, nargs="+", default=[100])
    args = ap.parse_args()
    print(
        f"{'case':18s} {'nodes':>5} {'kind':8s} {'t_f IPOPT s':>17} {'t_f default s':>17} "
        f"{'t_f rel':>8} {'cost rel':>8} {'iter':>7}  target t_f rel <= {TF_REL_TARGET:g}"
    )
    worst = 0.0
    for nodes in args.nodes:
        for name, scenario in CASES.items():
            r = case_rows(name, scenario, nodes)
            for kind in ("one mesh", "pipeline"):
                k = r[kind]
                verdict = "met" if k["t_f_rel"] <= TF_REL_TARGET else "NOT met"
                it = f"{k['iterations'][0]}/{k['iterations'][1]}"
                extra = (
                    f"  mesh boundaries apart <= {r['mesh_shift_max']:.1e}"
                    if kind == "pipeline"
                    else ""
                )
                print(
                    f"{name:18s} {nodes:5d} {kind:8s} {k['t_f_ipopt_s']:17.12f} "
                    f"{k['t_f_default_s']:17.12f} {k['t_f_rel']:8.1e} {k['cost_rel']:8.1e} "
                    f"{it:>7}  {verdict}{extra}",
                    flush=True,
                )
            worst = max(worst, r["pipeline"]["t_f_rel"])
    print(f"worst pipeline t_f difference {worst:.2e} (target <= {TF_REL_TARGET:g})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
