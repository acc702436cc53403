"""The seed problem solved by peers beside ours, timed round robin in one run, with ratios.

Rows (100 collocation points unless ``--nodes``):

* ``ours ipopt`` / ``ours fatrop`` / ``ours riccati`` (our own interior point on the stages,
  docs/optimize.md "A solver of our own"): :func:`optimize.solve` (cached NLP, switch-aligned
  mesh refinement included: what ``starship-mj solve`` runs); ``ours ipopt+C`` (and with
  ``--fatrop-compiled`` ``ours fatrop+C``): the same with every function the solver evaluates
  compiled to C (:func:`optimize.compiled.compiled_nlpsol`; its build time includes the compile
  when the library is not cached yet: FATROP's takes minutes); ``ours riccati+C``: its C
  iteration evaluating the compiled stage functions from C (``riccati_nlp.IPM_EVALUATOR``);
* ``plain SX+IPOPT``: the textbook transcription written here from the CasADi examples: Radau
  collocation, ``d`` points per interval with the control at each point (as ours), one SX graph,
  ``expand``-style AD by ``nlpsol``, IPOPT/MUMPS defaults, the same scaling and Hermite guess, no
  refinement;
* ``rockit ipopt``: rockit's ``DirectCollocation`` (Radau, same ``d``, same intervals, one
  control per interval: rockit's piecewise-constant default, so its t_f differs at 1e-3) with a
  free final time, if rockit is installed (``pip install -e ".[bench]"``). rockit 0.6.7 with
  ``fatrop`` on this problem fails CasADi's structure detection (its free ``T`` is one global
  variable every interval reads), so that row is left out.

Each row: median wall and CPU time (solver-reported process time where the solver reports one)
of a solve with the NLP already built, the build time, iterations, t_f and cost, and the CPU
ratio against ``ours ipopt``; then each of our rows against the plain one and the 0.3x target
("met" / "NOT met"). The machine may be loaded: the CPU column is the steadier one.

    python bench/peers.py [--nodes 100] [--repeats 7] [--fatrop-compiled]
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402

import optimize  # noqa: E402
from optimize import riccati_nlp, stages, transcription  # noqa: E402
from optimize.solve import boundary_and_scaling, initial_guess, time_guess_s  # noqa: E402
from optimize.transcription import DEFAULT_DEGREE, lgr_points, make_mesh  # noqa: E402
from starship_mj.physics import R_UP, casadi_ops  # noqa: E402
from starship_mj.planning import plan_model  # noqa: E402
from starship_mj.scenario import Scenario, default_scenario  # noqa: E402

# The speed target: our 100-node solve in at most this share of the plain SX + IPOPT CPU time.
PLAIN_RATIO_TARGET = 0.3
Run = Callable[[], tuple[float, float, int, float, float]]  # -> wall, cpu, iterations, t_f, cost


def ours(scenario: Scenario, n: int, solver: str, compiled: bool = False) -> tuple[float, Run]:
    """``compiled``: every function the solver evaluates compiled to C (the build time
    includes the C compile unless the library is already in the cache)."""

    def solve() -> optimize.Solution:
        transcription.COMPILED = compiled and solver == "ipopt"
        stages.STAGE_COMPILED = compiled and solver == "fatrop"
        evaluator = riccati_nlp.IPM_EVALUATOR
        riccati_nlp.IPM_EVALUATOR = "c" if compiled and solver == "riccati" else evaluator
        try:
            return optimize.solve(scenario, nodes=n, solver=solver)
        finally:
            transcription.COMPILED = stages.STAGE_COMPILED = False
            riccati_nlp.IPM_EVALUATOR = evaluator

    t0 = time.perf_counter()
    solve()
    build = time.perf_counter() - t0

    def run() -> tuple[float, float, int, float, float]:
        s = solve()
        return s.solve_time_s, s.solve_cpu_s, s.iterations, s.t_final_s, s.cost

    return build, run


def _problem(scenario: Scenario) -> dict[str, Any]:
    model = plan_model(scenario)
    x0, xf, scaling = boundary_and_scaling(scenario, model.params)
    v = scenario.vehicle
    return {
        "model": model,
        "x0": x0,
        "xf": xf,
        "scaling": scaling,
        "u_lo": [v.throttle_min, -math.radians(v.gimbal_max_deg)],
        "u_hi": [v.throttle_max, math.radians(v.gimbal_max_deg)],
        "weights": (scenario.cost.throttle_weight, scenario.cost.gimbal_weight),
        "t_guess": time_guess_s(scenario),
    }


def plain_sx_ipopt(scenario: Scenario, n: int, degree: int) -> tuple[float, Run]:
    """Radau collocation in one SX graph (the CasADi direct_collocation example's shape)."""
    t0 = time.perf_counter()
    pb = _problem(scenario)
    model, sc = pb["model"], pb["scaling"]
    n_st, xs, us = model.layout.size, np.array(sc.state), np.array(sc.control)
    n_int = n // degree
    tau = np.concatenate([[0.0], (lgr_points(degree)[::-1] * -1 + 1) / 2])  # Radau IIA on [0, 1]
    tau = np.sort(tau)
    # Lagrange basis derivatives at the collocation points, and the quadrature weights.
    vand = np.vander(tau, increasing=True)
    coef = np.linalg.inv(vand)  # column j: coefficients of basis polynomial j
    dmat = np.array(
        [[sum(k * coef[k, j] * t ** (k - 1) for k in range(1, len(tau))) for j in range(len(tau))]
         for t in tau[1:]]
    )  # fmt: skip
    coef_c = np.linalg.inv(np.vander(tau[1:], increasing=True))  # the d collocation points
    quad = np.array([sum(coef_c[k, j] / (k + 1) for k in range(degree)) for j in range(degree)])
    ops = casadi_ops()
    tf_s = ca.SX.sym("tf")
    tf = tf_s * sc.time_s
    w, lbw, ubw, g, guess = [tf_s], [0.1 / sc.time_s], [1000.0 / sc.time_s], [], []
    mesh_guess = make_mesh(n, degree)
    xg, ug = initial_guess(scenario, model.params, mesh_guess, pb["t_guess"])
    guess.append(pb["t_guess"] / sc.time_s)
    h = 1.0 / n_int
    xk = ca.SX.sym("x0", n_st)
    w.append(xk)
    lbw += list(pb["x0"] / xs)
    ubw += list(pb["x0"] / xs)
    guess += list(xg[0] / xs)
    cost = 0
    for k in range(n_int):
        xc = [ca.SX.sym(f"x{k}_{j}", n_st) for j in range(degree)]
        uc = [ca.SX.sym(f"u{k}_{j}", 2) for j in range(degree)]
        for j in range(degree):
            w += [uc[j], xc[j]]
            x_lo = np.full(n_st, -np.inf)
            x_lo[R_UP] = 0.0  # the CM above the ground, as ours
            lbw += [*list(np.array(pb["u_lo"]) / us), *list(x_lo)]
            ubw += [*list(np.array(pb["u_hi"]) / us), *[np.inf] * n_st]
            p = min(k * degree + j, n - 1)
            guess += [*list(ug[p] / us), *list(xg[p + 1] / xs)]
        pts = [xk, *xc]
        for j in range(degree):
            xdot = sum(dmat[j, m] * pts[m] for m in range(len(pts))) / h
            xp, up = pts[j + 1] * xs, uc[j] * us
            f = ca.vertcat(*model.rhs([xp[i] for i in range(n_st)], [up[0], up[1]], ops))
            g.append(xdot - tf * f / xs)
            cost = cost + quad[j] * h * tf * 0.5 * (
                pb["weights"][0] * up[0] ** 2 + pb["weights"][1] * up[1] ** 2
            )
        xk = xc[-1]
    lbw[-n_st:] = list(pb["xf"] / xs)
    ubw[-n_st:] = list(pb["xf"] / xs)
    nlp = {"x": ca.vertcat(*w), "f": cost, "g": ca.vertcat(*g)}
    opts = {
        "print_time": False,
        "record_time": True,
        "ipopt": {"print_level": 0, "sb": "yes", "tol": 1e-8},
    }
    solver = ca.nlpsol("plain", "ipopt", nlp, opts)
    build = time.perf_counter() - t0
    args = {"x0": guess, "lbx": lbw, "ubx": ubw, "lbg": 0, "ubg": 0}

    def run() -> tuple[float, float, int, float, float]:
        t = time.perf_counter()
        r = solver(**args)
        wall = time.perf_counter() - t
        st = solver.stats()
        tf_v = float(r["x"][0]) * sc.time_s
        return wall, st["t_proc_total"], st["iter_count"], tf_v, float(r["f"])

    return build, run


def rockit_solve(scenario: Scenario, n: int, degree: int) -> tuple[float, Run]:
    import rockit  # noqa: PLC0415 (optional: the bench extra)

    t0 = time.perf_counter()
    pb = _problem(scenario)
    model, sc = pb["model"], pb["scaling"]
    n_st, xs = model.layout.size, np.array(sc.state)
    ocp = rockit.Ocp(T=rockit.FreeTime(pb["t_guess"]))
    x_s = ocp.state(n_st)
    u = ocp.control(2, order=0)
    x = x_s * ca.DM(xs)
    ops = casadi_ops()
    ocp.set_der(x_s, ca.vertcat(*model.rhs([x[i] for i in range(n_st)], [u[0], u[1]], ops)) / xs)
    ocp.subject_to(ocp.at_t0(x_s) == pb["x0"] / xs)
    ocp.subject_to(ocp.at_tf(x_s) == pb["xf"] / xs)
    ocp.subject_to(pb["u_lo"][0] <= (u[0] <= pb["u_hi"][0]))
    ocp.subject_to(pb["u_lo"][1] <= (u[1] <= pb["u_hi"][1]))
    ocp.subject_to(x_s[R_UP] >= 0, include_first=False, include_last=False)
    ocp.add_objective(
        ocp.integral(0.5 * (pb["weights"][0] * u[0] ** 2 + pb["weights"][1] * u[1] ** 2))
    )
    # The same Hermite guess, as polynomials of t (rockit 0.6.7's DirectCollocation fails on a
    # numeric state guess: `kron` is not imported there).
    mesh = make_mesh(n, degree)
    xg, ug = initial_guess(scenario, model.params, mesh, pb["t_guess"])
    t_g = mesh.s * pb["t_guess"]
    fits = [np.polyfit(t_g, xg[:, i] / xs[i], 3) for i in range(n_st)]
    ocp.set_initial(
        x_s,
        ca.vertcat(*[sum(float(ck) * ocp.t ** (3 - k) for k, ck in enumerate(c)) for c in fits]),
    )
    ocp.set_initial(u, ca.vertcat(float(np.mean(ug[:, 0])), 0.0))
    opts = {"expand": True, "print_time": False, "record_time": True}
    ocp.solver("ipopt", {**opts, "ipopt": {"print_level": 0, "sb": "yes", "tol": 1e-8}})
    ocp.method(rockit.DirectCollocation(N=n // degree, degree=degree, scheme="radau"))
    first = ocp.solve()
    build = time.perf_counter() - t0 - float(first.stats.get("t_wall_total", 0.0))

    def run() -> tuple[float, float, int, float, float]:
        t = time.perf_counter()
        s = ocp.solve()
        wall = time.perf_counter() - t
        st = s.stats
        return (
            wall,
            float(st.get("t_proc_total", wall)),
            int(st.get("iter_count", 0)),
            float(s.value(ocp.T)),
            float(s.value(ocp.objective)),
        )

    return build, run


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument(
        "--fatrop-compiled", action="store_true", help="add FATROP all in C (~3 min compile once)"
    )
    args = ap.parse_args()
    n, d = args.nodes, DEFAULT_DEGREE
    scenario = default_scenario()
    optimize.solve(scenario, nodes=20)  # load the plugins once, outside the timings
    optimize.solve(scenario, nodes=20, solver="fatrop")
    optimize.solve(scenario, nodes=20, solver="riccati")
    makers: dict[str, Callable[[], tuple[float, Run]]] = {
        "ours ipopt": lambda: ours(scenario, n, "ipopt"),
        "ours ipopt+C": lambda: ours(scenario, n, "ipopt", compiled=True),
        "ours fatrop": lambda: ours(scenario, n, "fatrop"),
        "ours riccati": lambda: ours(scenario, n, "riccati"),
        "ours riccati+C": lambda: ours(scenario, n, "riccati", compiled=True),
        **(
            {"ours fatrop+C": lambda: ours(scenario, n, "fatrop", compiled=True)}
            if args.fatrop_compiled
            else {}
        ),
        "plain SX+IPOPT": lambda: plain_sx_ipopt(scenario, n, d),
    }
    try:
        import rockit  # noqa: F401, PLC0415

        makers["rockit ipopt"] = lambda: rockit_solve(scenario, n, d)
    except ImportError:
        print("rockit not installed (pip install -e '.[bench]'): its rows are skipped")
    print(
        f"# peers: seed problem, {n} collocation points (segments/intervals of {d}), "
        f"{os.cpu_count()} CPUs, load avg {os.getloadavg()[0]:.1f}; {args.repeats} rounds"
    )
    builds, runs = {}, {}
    for name, make in makers.items():
        try:
            builds[name], runs[name] = make()
        except Exception as exc:  # a peer that cannot solve this problem is reported, not fatal
            print(f"{name}: failed to build or solve: {str(exc).splitlines()[-1][:100]}")
    samples: dict[str, list[tuple[float, float, int, float, float]]] = {k: [] for k in runs}
    for _ in range(args.repeats):  # round robin: the load falls on every row alike
        for name, run in runs.items():
            samples[name].append(run())
    print(f"{'':16s} {'wall ms':>8} {'cpu ms':>8} {'cpu/ours':>8} {'build ms':>9} {'iter':>5} "
          f"{'t_f s':>11} {'cost':>11}")  # fmt: skip
    ref_cpu = statistics.median(s[1] for s in samples["ours ipopt"])
    for name, rows in samples.items():
        wall = statistics.median(r[0] for r in rows)
        cpu = statistics.median(r[1] for r in rows)
        _, _, it, tf, cost = rows[-1]
        print(
            f"{name:16s} {wall * 1e3:8.1f} {cpu * 1e3:8.1f} {cpu / ref_cpu:8.2f} "
            f"{builds[name] * 1e3:9.0f} {it:5d} {tf:11.7f} {cost:11.8f}"
        )
    if "plain SX+IPOPT" in samples:
        # The target (docs/optimize.md, "Solve time against the targets"): ours at most 0.3x
        # the plain transcription's CPU time, in the same run.
        plain_cpu = statistics.median(s[1] for s in samples["plain SX+IPOPT"])
        for name in (k for k in samples if k.startswith("ours")):
            ratio = statistics.median(s[1] for s in samples[name]) / plain_cpu
            verdict = "met" if ratio <= PLAIN_RATIO_TARGET else "NOT met"
            print(
                f"{name:16s} CPU vs plain SX+IPOPT {ratio:5.2f}x  target <= {PLAIN_RATIO_TARGET}x  {verdict}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
