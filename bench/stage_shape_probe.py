"""What FATROP and IPOPT cost per iteration on stages of the condensed shape (nx 7, nu 8).

Our stage-ordered transcription (``optimize.stages``) gives FATROP stages of ``nx`` 7 and ``nu``
26 with 18 equality rows (each segment's interior collocation states are stage controls held by
the collocation rows). A solver that eliminated those states per segment would see stages of
``nx`` 7 (the state and ``t_f``) and ``nu`` 8 (the segment's 4 controls of 2). This probe builds
a problem of that shape from the same physics, bounds and cost: 25 stages, each one explicit RK4
step per control point (a different discretisation, so its t_f differs from ours at 1e-4), and
solves it with FATROP and IPOPT from the seed's solution. Printed per solver: iterations, the
solver's CPU, its function evaluations and the rest (the solver's own work) per iteration, the
figure ``docs/optimize.md`` ("Where an iteration goes") compares with our stages. The function
evaluations here are slow (CasADi's virtual machine over nested RK4 expressions) and are not
what is measured.

    python bench/stage_shape_probe.py [--rounds 5]
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402

import optimize  # noqa: E402
from optimize.solve import boundary_and_scaling  # noqa: E402
from optimize.transcription import T_FINAL_MAX_S, T_FINAL_MIN_S, point_dynamics  # noqa: E402
from starship_mj.physics import BASE_SLICE, R_UP, scenario_params  # noqa: E402
from starship_mj.planning import plan_model  # noqa: E402
from starship_mj.scenario import Scenario, default_scenario  # noqa: E402

STAGES = 25  # the seed's 100 nodes in segments of 4
POINTS = 4  # control points per stage
TOL = 1e-8  # the seed's [solver] tolerance


def stage_function(scenario: Scenario) -> tuple[Any, Any]:
    """SX ``(x (n + 1), u (2 POINTS)) -> (next x, stage cost)``, scaled, and the scaling."""
    model = plan_model(scenario, scenario_params(scenario))
    scaling = boundary_and_scaling(scenario, model.params)[2]
    xs, us = np.array(scaling.state), np.array(scaling.control)
    f = point_dynamics(model)
    n_st = len(xs)
    x = ca.SX.sym("x", n_st + 1)
    u = ca.SX.sym("u", 2 * POINTS)
    step_s = x[n_st] * scaling.time_s / (STAGES * POINTS)
    state: Any = x[:n_st] * ca.DM(xs)
    cost: Any = 0
    weights = (scenario.cost.throttle_weight, scenario.cost.gimbal_weight)
    for i in range(POINTS):
        ui = u[2 * i : 2 * i + 2] * ca.DM(us)
        k1 = f(state, ui)
        k2 = f(state + step_s / 2 * k1, ui)
        k3 = f(state + step_s / 2 * k2, ui)
        k4 = f(state + step_s * k3, ui)
        cost += 0.5 * step_s * (weights[0] * ui[0] ** 2 + weights[1] * ui[1] ** 2)
        state = state + step_s / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    out = ca.vertcat(state / ca.DM(xs), x[n_st])
    return ca.Function("stage", [x, u], [out, cost]), scaling


def stage_problem(scenario: Scenario, guess: Any) -> tuple[dict, dict, float, int]:
    """The stage-ordered NLP, its bounds and start (from ``guess``, a Trajectory), the time
    scale (s) of its ``t_f`` variables and the index of the first one."""
    stage, scaling = stage_function(scenario)
    model = plan_model(scenario, scenario_params(scenario))
    x0, xf, _ = boundary_and_scaling(scenario, model.params)
    xs, us, ts = np.array(scaling.state), np.array(scaling.control), scaling.time_s
    n_st = len(xs)
    gimbal = math.radians(scenario.vehicle.gimbal_max_deg)
    u_lo = [scenario.vehicle.throttle_min / us[0], -gimbal / us[1]] * POINTS
    u_hi = [scenario.vehicle.throttle_max / us[0], gimbal / us[1]] * POINTS
    parts, gaps, cost = [], [], 0
    lbw: list[float] = []
    ubw: list[float] = []
    w0: list[float] = []
    xk = ca.SX.sym("x0", n_st + 1)
    for k in range(STAGES + 1):
        parts.append(xk)
        lo, hi = np.full(n_st + 1, -np.inf), np.full(n_st + 1, np.inf)
        lo[R_UP] = 0.0
        lo[n_st], hi[n_st] = T_FINAL_MIN_S / ts, T_FINAL_MAX_S / ts
        if k == 0:
            lo[:n_st] = hi[:n_st] = x0 / xs
        if k == STAGES:
            lo[BASE_SLICE] = hi[BASE_SLICE] = xf[BASE_SLICE] / xs[BASE_SLICE]
        lbw += list(lo)
        ubw += list(hi)
        t_s = guess.t_final_s * k / STAGES
        w0 += [*(guess.state_at(np.array([t_s]))[0] / xs), guess.t_final_s / ts]
        if k == STAGES:
            break
        uk = ca.SX.sym(f"u{k}", 2 * POINTS)
        parts.append(uk)
        lbw += u_lo
        ubw += u_hi
        at = guess.t_final_s * (k + (np.arange(POINTS) + 0.5) / POINTS) / STAGES
        w0 += list((guess.control_at(at) / us).ravel())
        nxt, c = stage(xk, uk)
        cost += c
        xk = ca.SX.sym(f"x{k + 1}", n_st + 1)
        gaps.append(xk - nxt)
    g = ca.vertcat(*gaps)
    n_g = int(g.shape[0])
    bounds = {"x0": w0, "lbx": lbw, "ubx": ubw, "lbg": np.zeros(n_g), "ubg": np.zeros(n_g)}
    return {"x": ca.vertcat(*parts), "f": cost, "g": g}, bounds, ts, n_st


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    scenario = default_scenario()
    ours = optimize.solve(scenario)
    nlp, bounds, ts, t_index = stage_problem(scenario, ours.trajectory)
    n_g = int(nlp["g"].shape[0])
    common = {"print_time": False, "record_time": True}
    solvers = {
        "fatrop": ca.nlpsol(
            "probe",
            "fatrop",
            nlp,
            {
                **common,
                "structure_detection": "auto",
                "equality": [True] * n_g,
                "fatrop": {"print_level": 0, "tol": TOL},
            },
        ),
        "ipopt": ca.nlpsol(
            "probe",
            "ipopt",
            nlp,
            {
                **common,
                "ipopt": {
                    "print_level": 0,
                    "sb": "yes",
                    "tol": TOL,
                    "mu_strategy": "adaptive",
                    "mumps_pivot_order": 6,
                },
            },
        ),
    }
    print(
        f"# {STAGES} stages of nx {t_index + 1}, nu {2 * POINTS}; started from the seed's solution"
    )
    for name, solver in solvers.items():
        rows = []
        for _ in range(args.rounds):
            res = solver(**bounds)
            stats = solver.stats()
            evals = sum(v for k, v in stats.items() if k.startswith("t_proc_nlp"))
            rows.append((stats["t_proc_total"], evals, int(stats["iter_count"])))
        total = statistics.median(r[0] for r in rows)
        evals = statistics.median(r[1] for r in rows)
        iters = max(rows[0][2], 1)
        print(
            f"{name:7s} {'converged' if stats['success'] else 'FAILED':9s} {iters:3d} iterations, "
            f"CPU {total * 1e3:6.1f} ms, function evaluations {evals * 1e3:6.1f} ms, "
            f"rest per iteration {(total - evals) / iters * 1e3:5.2f} ms; "
            f"t_f {float(res['x'][t_index]) * ts:.5f} s"
        )
    print(f"(ours, LGR collocation: t_f {ours.t_final_s:.5f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
