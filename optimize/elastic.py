"""``diagnose(scenario) -> Diagnosis``: the least-violation landing of a start that cannot land.

When :func:`optimize.solve` finds no feasible landing, this second solve says which constraint
fails and by how much (``docs/optimize.md``, "Infeasible starts"). It is the same transcription
(LGR segments, the plan's physics, control bounds and rate limits kept hard: they are the
vehicle's) with the *requirements* made elastic: the final state, the CM above the ground, the
hull clearance, the glide slope and the dry mass each get a nonnegative slack ``s``, and the cost
becomes ``ELASTIC_PENALTY * sum(s) + J``. An L1 penalty is exact: with a large enough weight
every slack that can be zero is zero, so what remains is the violation that cannot be avoided.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from optimize.problem import (
    BASE_IPOPT_OPTIONS,
    boundary_and_scaling,
    initial_guess,
    problem_parameters,
    time_guess_s,
)
from optimize.transcription import (
    APPROACH_PARAM,
    DEFAULT_DEGREE,
    PARAM_NAMES,
    T_FINAL_MAX_S,
    T_FINAL_MIN_S,
    Scaling,
    clearance_constraints,
    make_mesh,
    node_s,
    plan_running_cost,
    point_dynamics,
    rate_constraints,
    sparse_dm,
)
from starship_mj.errors import SolveError
from starship_mj.physics import (
    BASE_LAYOUT,
    MASS,
    R_NORTH,
    R_UP,
    VehicleParams,
    params_key,
)
from starship_mj.planning import PlanModel, plan_model
from starship_mj.scenario import Scenario
from starship_mj.trajectory import Trajectory

# Weight of the scaled slacks against the landing cost (~1.5 for the seed): large enough that
# the penalty is exact (it exceeds every constraint multiplier seen on seed-like starts).
ELASTIC_PENALTY = 1e4
# A slack above this (in scaled units: 1e-6 of the position, velocity or mass scale) is a
# violation; below it is the interior-point solver's distance to zero.
VIOLATION_TOL = 1e-6
# The NLP solver's settings for the diagnosis.
ELASTIC_MAX_ITER = 3000
# Two starts agree (diagnose's stop_when_agreed) when they violate the same requirements by
# amounts this close (relative): the same least-violation point reached twice. On the seed's
# 21 x 21 box the starts that agree do so to the printed digit (docs/envelope.md).
AGREE_REL_TOL = 1e-3


@dataclass(frozen=True)
class Diagnosis:
    """The least-violation solve of a landing problem.

    Attributes
    ----------
    status : str
        ``"infeasible"`` (some requirement is violated at the least-violation optimum),
        ``"feasible"`` (none is: the start can land, the first solve failed from its guess) or,
        if the elastic solve itself did not converge, IPOPT's return status.
    violations : dict
        Constraint name -> ``{"amount": float, "unit": str}`` for each violated requirement
        (final-state components as ``final.<state>``, path constraints by their name: the
        largest violation along the flight).
    trajectory : Trajectory
        The least-violation trajectory (the plan's states, controls, time grid).
    cost : float
        The landing cost ``J`` of that trajectory (penalty not included).
    """

    status: str
    violations: dict[str, dict[str, Any]]
    trajectory: Trajectory
    cost: float
    iterations: int
    solve_time_s: float
    return_status: str
    # One summary per start tried (:func:`diagnose`'s ``starts``), in order: label, status,
    # largest violation (its constraint's unit), iterations.
    starts: tuple[dict[str, Any], ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """The ``diagnosis.json`` document."""
        return {
            "status": self.status,
            "violations": self.violations,
            "t_final_s": self.trajectory.t_final_s,
            "cost": self.cost,
            "iterations": self.iterations,
            "solve_time_s": self.solve_time_s,
            "ipopt_return_status": self.return_status,
            "starts": [dict(st) for st in self.starts],
            "final_state": {
                name: float(self.trajectory.state[-1, i])
                for i, name in enumerate(_names(self.trajectory))
            },
        }

    def arrays(self) -> dict[str, np.ndarray]:
        """The ``diagnosis.npz`` arrays (the trajectory's, as in ``solution.npz``)."""
        tr = self.trajectory
        return {
            "time_s": tr.time_s,
            "state": tr.state,
            "control": tr.control,
            "segment_sizes": tr.segment_sizes,
        }


def _names(tr: Trajectory) -> tuple[str, ...]:
    extra = ("mass",) if tr.state.shape[1] > BASE_LAYOUT.size else ()
    return (*BASE_LAYOUT.names, *extra)


@dataclass(frozen=True)
class _Requirement:
    """A group of elastic constraints ``g(w) + s >= 0`` (``s`` its slacks)."""

    name: str
    unit: str
    scale: float
    expr: Any  # (k, 1) scaled expression that must be >= 0


def diagnose(
    scenario: Scenario,
    *,
    nodes: int | None = None,
    degree: int = DEFAULT_DEGREE,
    params: VehicleParams | None = None,
    verbose: bool = False,
    starts: Sequence[float | Trajectory] = (1.0,),
    max_iterations: int = ELASTIC_MAX_ITER,
    accept: Callable[[Trajectory], bool] | None = None,
    stop_when_agreed: bool = False,
) -> Diagnosis:
    """Solve the least-violation problem of ``scenario`` (module docstring).

    Same arguments as :func:`optimize.solve`, and:

    starts : sequence of float or Trajectory
        Where the least-violation solve starts, tried in order on one built solver until one
        finds no violation: a float is the Hermite guess of :func:`optimize.solve` over that
        multiple of its guessed final time, a Trajectory (e.g. a neighbouring start's plan) is
        resampled onto the mesh. The problem is not convex, so a violation found from one start
        may vanish from another (``docs/envelope.md``). The answer is the start with no
        violation, else the one whose largest violation is smallest; ``starts`` lists them all.
    max_iterations : int
        IPOPT's iteration limit per start.
    accept : callable, optional
        A check of a violation-free trajectory (e.g. that it stays above the ground between the
        collocation points too): one it refuses is recorded as ``"rejected"`` and the next start
        is tried; a rejected start never beats one that converged.
    stop_when_agreed : bool
        Also stop at the first start whose violations agree with an earlier start's
        (:func:`agree`): two starts that reach the same least-violation point.

    Raises :class:`SolveError` only for bad arguments; a non-converged elastic solve is reported
    in :attr:`Diagnosis.status`.
    """
    model = plan_model(scenario, params)
    p = model.params
    n = int(nodes if nodes is not None else scenario.solver.nodes)
    if n < 4 or degree < 1:
        raise SolveError(f"nodes must be >= 4 and degree >= 1, got {n} and {degree}")
    mesh = make_mesh(n, degree)
    x0, xf, scaling = boundary_and_scaling(scenario, p)
    opts = dict(BASE_IPOPT_OPTIONS)
    opts.update(
        tol=float(scenario.solver.tolerance),
        max_iter=int(max_iterations),
        max_cpu_time=float(scenario.solver.max_cpu_s),
        print_level=5 if verbose else 0,
    )
    solver, nlp, n_core, reqs, shapes = _built(scenario, model, mesh, scaling, xf, opts)
    lbx, ubx = _elastic_bounds(scenario, model, mesh, scaling, x0, n_core, nlp)
    par = np.concatenate([problem_parameters(scenario, model), mesh.segment_lengths])
    lbg = np.zeros(nlp["g"].shape[0])
    ubg = np.full(lbg.size, np.inf)
    ubg[: shapes["n_equal"]] = 0.0
    best: Diagnosis | None = None
    answers: list[Diagnosis] = []
    tried: list[dict[str, Any]] = []
    iterations, elapsed = 0, 0.0
    for start in starts:
        label, w0 = _start_vector(start, scenario, model, mesh, scaling, lbx, ubx)
        t0 = time.perf_counter()
        result = solver(x0=w0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg, p=par)
        elapsed += time.perf_counter() - t0
        stats = solver.stats()
        iterations += int(stats.get("iter_count", 0))
        got = _diagnosis(result, stats, mesh, scaling, p.layout.size, scenario, n_core, reqs, par)
        if got.status == "feasible" and accept is not None and not accept(got.trajectory):
            got = dataclasses.replace(got, status="rejected")
        tried.append(
            {
                "start": label,
                "status": got.status,
                "largest_violation": largest_violation(got),
                "iterations": int(stats.get("iter_count", 0)),
            }
        )
        seen = best is not None and stop_when_agreed and any(agree(got, d) for d in answers)
        answers.append(got)
        if best is None or _better(got, best):
            best = got
        if best.status == "feasible" or seen:
            break
    if best is None:
        raise SolveError("diagnose needs at least one start")
    return dataclasses.replace(
        best, iterations=iterations, solve_time_s=elapsed, starts=tuple(tried)
    )


def agree(a: Diagnosis, b: Diagnosis) -> bool:
    """Whether two converged diagnoses found the same violation: both ``"infeasible"``, the same
    violated requirements, each amount within :data:`AGREE_REL_TOL` (relative)."""
    if a.status != "infeasible" or b.status != "infeasible":
        return False
    if a.violations.keys() != b.violations.keys():
        return False
    return all(
        math.isclose(v["amount"], b.violations[k]["amount"], rel_tol=AGREE_REL_TOL)
        for k, v in a.violations.items()
    )


def largest_violation(diagnosis: Diagnosis) -> float:
    """The largest violation amount of a diagnosis (each in its constraint's unit; 0 if none)."""
    return max((float(v["amount"]) for v in diagnosis.violations.values()), default=0.0)


def _better(a: Diagnosis, b: Diagnosis) -> bool:
    """Whether diagnosis ``a`` beats ``b``: converged first, then the smaller largest violation."""
    rank = {"feasible": 0, "infeasible": 1, "rejected": 3}
    ka, kb = rank.get(a.status, 2), rank.get(b.status, 2)
    return ka < kb or (ka == kb and largest_violation(a) < largest_violation(b))


def _diagnosis(
    result: dict[str, Any],
    stats: dict[str, Any],
    mesh: Any,
    scaling: Scaling,
    n_st: int,
    scenario: Scenario,
    n_core: int,
    reqs: list[_Requirement],
    par: np.ndarray,
) -> Diagnosis:
    """One elastic run's answer: its trajectory, cost and the violations its slacks show."""
    w = np.asarray(result["x"]).ravel()
    trajectory, cost = _trajectory(w, mesh, scaling, n_st, scenario, par)
    slacks = w[n_core:]
    violations: dict[str, dict[str, Any]] = {}
    offset = 0
    for req in reqs:
        k = int(req.expr.shape[0])
        s = slacks[offset : offset + k]
        offset += k
        if s.size and float(np.max(s)) > VIOLATION_TOL:
            violations[req.name] = {"amount": float(np.max(s)) * req.scale, "unit": req.unit}
    return_status = str(stats.get("return_status", "unknown"))
    if return_status not in ("Solve_Succeeded", "Solved_To_Acceptable_Level"):
        status = return_status
    else:
        status = "infeasible" if violations else "feasible"
    return Diagnosis(
        status=status,
        violations=violations,
        trajectory=trajectory,
        cost=cost,
        iterations=int(stats.get("iter_count", 0)),
        solve_time_s=0.0,
        return_status=return_status,
    )


# Built elastic solvers, most recent last: a sweep diagnoses many starts of one structure.
_BUILT: OrderedDict[tuple[Any, ...], tuple[Any, ...]] = OrderedDict()
_BUILT_SIZE = 8


def _built(
    scenario: Scenario,
    model: PlanModel,
    mesh: Any,
    scaling: Scaling,
    xf: np.ndarray,
    opts: dict[str, Any],
) -> tuple[Any, dict[str, Any], int, list[_Requirement], dict[str, int]]:
    """The elastic solver and its NLP, cached on everything they are built from.

    The start is not part of the NLP (it is fixed by the variable bounds), so neighbouring
    starts share one built solver.
    """
    c = scenario.constraints
    key = (
        params_key(model.params),
        model.wind,
        model.has_mass,
        model.dry_mass_kg,
        model.throttle_rate_max_per_s > 0,
        model.gimbal_rate_max_rad_s > 0,
        tuple(mesh.segment_sizes.tolist()),
        scaling,
        tuple(float(v) for v in xf),
        c.ground_clearance,
        c.glide_slope_deg > 0,
        c.approach_accel_m_s2 > 0,  # its k is a parameter; whether it shapes is structure
        scenario.cost.pad_distance_weight_per_m2 > 0,
        float(scenario.vehicle.length_m),
        float(scenario.vehicle.diameter_m),
        tuple(sorted((k, repr(v)) for k, v in opts.items())),
    )
    got = _BUILT.get(key)
    if got is None:
        nlp, n_core, reqs, shapes = _elastic_nlp(scenario, model, mesh, scaling, xf)
        solver = ca.nlpsol(
            "elastic", "ipopt", nlp, {"ipopt": opts, "print_time": False, "expand": True}
        )
        got = (solver, nlp, n_core, reqs, shapes)
        _BUILT[key] = got
        while len(_BUILT) > _BUILT_SIZE:
            _BUILT.popitem(last=False)
    _BUILT.move_to_end(key)
    return got


def _elastic_nlp(
    scenario: Scenario, model: PlanModel, mesh: Any, scaling: Scaling, xf: np.ndarray
) -> tuple[dict[str, Any], int, list[_Requirement], dict[str, int]]:
    """The elastic NLP: variables (X, U, t_f, slacks), equalities first, then inequalities."""
    n, n_st = mesh.n_nodes, model.layout.size
    n_core = n_st * (n + 1) + 2 * n + 1
    w_core = ca.MX.sym("w", n_core)
    par = ca.MX.sym("p", len(PARAM_NAMES) + len(mesh.segment_sizes))
    xs, us = np.array(scaling.state), np.array(scaling.control)
    x_scaled = ca.reshape(w_core[: n_st * (n + 1)], n_st, n + 1)
    u_scaled = ca.reshape(w_core[n_st * (n + 1) : n_core - 1], 2, n)
    tf = w_core[-1] * scaling.time_s
    x_phys = x_scaled * ca.repmat(ca.DM(xs), 1, n + 1)
    u_phys = u_scaled * ca.repmat(ca.DM(us), 1, n)
    seg_len = par[len(PARAM_NAMES) :]
    n_seg = len(mesh.segment_sizes)
    owner = np.repeat(np.arange(n_seg), mesh.segment_sizes)
    half = 0.5 * ca.mtimes(seg_len.T, sparse_dm(n_seg, n, owner, np.arange(n), np.ones(n)))
    f_all = point_dynamics(model).map(n)(x_phys[:, :n], u_phys)
    d_big = sparse_dm(n, n + 1, *mesh.differentiation_triplets())
    defects = ca.mtimes(x_scaled, d_big.T) - (f_all / ca.repmat(ca.DM(xs), 1, n)) * (
        tf * ca.repmat(half, n_st, 1)
    )
    rate_limited = (model.throttle_rate_max_per_s > 0, model.gimbal_rate_max_rad_s > 0)
    rates, rate_equal = rate_constraints(mesh, u_phys, tf, seg_len, par, scaling, rate_limited)
    time_to_go = ((1.0 - node_s(mesh, seg_len)) * tf).T
    reqs = _requirements(scenario, model, x_phys, xs, xf, par, time_to_go)
    n_slack = sum(int(r.expr.shape[0]) for r in reqs)
    slack = ca.MX.sym("s", n_slack)
    elastic, offset = [], 0
    for r in reqs:
        k = int(r.expr.shape[0])
        elastic.append(r.expr + slack[offset : offset + k])
        offset += k
    equal = [ca.vec(defects), rates[np.nonzero(rate_equal)[0].tolist()]]
    inequal = [rates[np.nonzero(~rate_equal)[0].tolist()], *elastic]
    g = ca.vertcat(*equal, *inequal)
    qw = half * ca.DM(mesh.lgr_weights).T
    pad_cost = scenario.cost.pad_distance_weight_per_m2 > 0
    running = plan_running_cost(x_phys[R_NORTH, :n], u_phys[0, :], u_phys[1, :], par, pad_cost)
    cost = 0.5 * tf * ca.dot(qw, running)
    nlp = {
        "x": ca.vertcat(w_core, slack),
        "p": par,
        "f": cost + ELASTIC_PENALTY * ca.sum1(slack),
        "g": g,
    }
    n_equal = int(sum(int(e.shape[0]) for e in equal))
    return nlp, n_core, reqs, {"n_equal": n_equal}


def _requirements(
    scenario: Scenario,
    model: PlanModel,
    x_phys: Any,
    xs: np.ndarray,
    xf: np.ndarray,
    par: Any,
    time_to_go_s: Any,
) -> list[_Requirement]:
    """The elastic requirements, each ``expr >= 0`` in scaled units (one-sided pairs for =).

    ``time_to_go_s`` (1, N + 1): shapes the ground clearance when
    ``[constraints] approach_accel_m_s2 > 0`` (:func:`optimize.transcription.clearance_constraints`).
    """
    reqs = []
    end = x_phys[:, -1]
    for i, (name, unit) in enumerate(zip(BASE_LAYOUT.names, BASE_LAYOUT.units, strict=True)):
        scale = float(xs[i])
        unit_shown, shown = (
            ("deg", math.degrees(scale)) if unit.startswith("rad") else (unit, scale)
        )
        if unit == "rad/s":
            unit_shown = "deg/s"
        gap = (end[i] - float(xf[i])) / scale
        reqs.append(_Requirement(f"final.{name}", unit_shown, shown, ca.vertcat(gap, -gap)))
    r_up = x_phys[R_UP, :]
    reqs.append(_Requirement("cm_above_ground", "m", float(xs[R_UP]), (r_up / xs[R_UP]).T))
    if scenario.constraints.ground_clearance:
        hull = dataclasses.replace(
            model.params,
            ref_length_m=scenario.vehicle.length_m,
            ref_diameter_m=scenario.vehicle.diameter_m,
        )
        shaped = time_to_go_s if scenario.constraints.approach_accel_m_s2 > 0 else None
        corners = clearance_constraints(hull, x_phys, shaped, par[APPROACH_PARAM])
        expr = ca.vec(corners) / xs[R_UP]
        reqs.append(_Requirement("ground_clearance", "m", float(xs[R_UP]), expr))
    if scenario.constraints.glide_slope_deg > 0:
        dn = x_phys[R_NORTH, :] - par[2]
        cone = ca.vertcat(r_up - par[3] * dn, r_up + par[3] * dn)
        reqs.append(_Requirement("glide_slope", "m", float(xs[R_UP]), ca.vec(cone) / xs[R_UP]))
    if model.has_mass and model.dry_mass_kg > 0:
        above = (end[MASS] - model.dry_mass_kg) / xs[MASS]
        reqs.append(_Requirement("dry_mass", "kg", float(xs[MASS]), above))
    return reqs


def _elastic_bounds(
    scenario: Scenario,
    model: PlanModel,
    mesh: Any,
    scaling: Scaling,
    x0: np.ndarray,
    n_core: int,
    nlp: dict[str, Any],
) -> tuple[np.ndarray, np.ndarray]:
    """Variable bounds: start fixed, controls and t_f bounded, slacks >= 0."""
    n, n_st = mesh.n_nodes, model.layout.size
    xs, us = np.array(scaling.state), np.array(scaling.control)
    xl = np.full((n + 1, n_st), -np.inf)
    xu = np.full((n + 1, n_st), np.inf)
    xl[0] = xu[0] = x0 / xs
    if model.has_mass:
        xl[1:, MASS] = 0.0
        xu[1:, MASS] = x0[MASS] / xs[MASS]
    v = scenario.vehicle
    g = math.radians(v.gimbal_max_deg)
    ul = np.tile([v.throttle_min / us[0], -g / us[1]], (n, 1))
    uu = np.tile([v.throttle_max / us[0], g / us[1]], (n, 1))
    n_slack = int(nlp["x"].shape[0]) - n_core
    lbx = np.concatenate(
        [xl.ravel(), ul.ravel(), [T_FINAL_MIN_S / scaling.time_s], np.zeros(n_slack)]
    )
    ubx = np.concatenate(
        [xu.ravel(), uu.ravel(), [T_FINAL_MAX_S / scaling.time_s], np.full(n_slack, np.inf)]
    )
    return lbx, ubx


def _start_vector(
    start: float | Trajectory,
    scenario: Scenario,
    model: PlanModel,
    mesh: Any,
    scaling: Scaling,
    lbx: np.ndarray,
    ubx: np.ndarray,
) -> tuple[str, np.ndarray]:
    """A start's label and its scaled variable vector (slacks 0, clipped to the bounds)."""
    if isinstance(start, Trajectory):
        t_f = start.t_final_s
        t = mesh.s * t_f
        xg, ug = start.state_at(t), start.control_at(t[:-1])
        label = f"plan t_f={t_f:.3g} s"
    else:
        t_f = time_guess_s(scenario) * float(start)
        xg, ug = initial_guess(scenario, model.params, mesh, t_f)
        label = f"hermite t_f={t_f:.3g} s"
    if xg.shape[1] != model.layout.size:
        raise SolveError(
            f"diagnose: a start with {xg.shape[1]} states for a plan of {model.layout.size}"
        )
    xs, us = np.array(scaling.state), np.array(scaling.control)
    n_slack = lbx.size - (xg.size + ug.size + 1)
    w0 = np.concatenate(
        [(xg / xs).ravel(), (ug / us).ravel(), [t_f / scaling.time_s], np.zeros(n_slack)]
    )
    return label, np.clip(w0, lbx, ubx)


def _trajectory(
    w: np.ndarray, mesh: Any, scaling: Scaling, n_st: int, scenario: Scenario, par: np.ndarray
) -> tuple[Trajectory, float]:
    n = mesh.n_nodes
    x = w[: n_st * (n + 1)].reshape(n + 1, n_st) * np.array(scaling.state)
    u = w[n_st * (n + 1) : n_st * (n + 1) + 2 * n].reshape(n, 2) * np.array(scaling.control)
    tf = max(float(w[n_st * (n + 1) + 2 * n]) * scaling.time_s, T_FINAL_MIN_S)
    pad_cost = scenario.cost.pad_distance_weight_per_m2 > 0
    running = plan_running_cost(x[:-1, R_NORTH], u[:, 0], u[:, 1], par, pad_cost)
    cost = 0.5 * tf * float(np.dot(mesh.quad_weights, running))
    tr = Trajectory(time_s=mesh.s * tf, state=x, control=u, segment_sizes=mesh.segment_sizes.copy())
    return tr, cost
