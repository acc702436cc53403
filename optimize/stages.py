"""The same LGR transcription, stage-ordered for FATROP's Riccati recursion.

FATROP solves optimal-control NLPs of the form ``x_{k+1} - F_k(x_k, u_k) = 0`` plus per-stage path
constraints, exploiting the banded KKT matrix (``docs/optimize.md``, "FATROP"). CasADi detects the
stages from the sparsity of the constraint Jacobian when the variables are ordered stage by stage
and each stage's gap-closing rows come first. Here one stage is one LGR segment:

* stage state ``x_j``: the segment's first state point, a copy of ``t_f`` (``t_f' = 0``), and for
  each rate-limited control the previous segment's control polynomial at its end;
* stage "control" ``u_j``: the segment's controls at its ``d`` points, then its ``d - 1`` interior
  state points;
* gap rows: the segment's end state by the Radau quadrature (the integral form of the collocation
  equations: ``X_i = X_0 + h/2 (A F)_i`` with ``A = D[:, 1:]^-1``, the last row closing the gap),
  ``t_f`` carried, and the end value of each limited control's polynomial;
* path rows: the interior integral-form rows, the control continuity, the path and rate
  constraints of the segment's points.

The integral form is ``A`` times the differential form of :mod:`optimize.transcription`, so the
primal solution is the same; the multipliers map back through ``A^T`` (:class:`StageMaps`), and a
solution from either solver warm-starts the other.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from functools import cached_property, lru_cache
from typing import Any

import casadi as ca
import numpy as np
import scipy.sparse as sps

from optimize import stage_physics
from optimize.compiled import compiled_nlpsol
from optimize.transcription import (
    APPROACH_PARAM,
    CACHE_SIZE,
    PARAM_NAMES,
    RATE_PARAMS,
    BuiltNLP,
    Layout,
    Mesh,
    NLPProblem,
    Scaling,
    bernstein_derivative_matrix,
    clearance_constraints,
    end_extrapolation_row,
    glide_cone,
    lgr_points,
    lgr_weights,
    nlp_problem,
    plan_running_cost,
    segment_d,
    structure_key,
)
from starship_mj.fingerprint import ContentCache
from starship_mj.physics import N_CONTROLS, R_NORTH, R_UP, casadi_ops
from starship_mj.planning import PlanModel

# How the stage NLP is traced: "sx" (the stage functions inlined into one SX graph), "mx" (an MX
# graph of stage-function calls, derivatives by MX AD) or "mx-expand" (that graph expanded to SX).
STAGE_SYMBOLICS = "sx"
# Compile every function FATROP evaluates to C (optimize.compiled.compiled_nlpsol). Off: the
# stage graph's C is ~5 MB at 100 nodes, ~3 min to compile at -O2 for ~20 % less solve CPU
# (docs/optimize.md, "Compiled solvers").
STAGE_COMPILED = False


@lru_cache(maxsize=64)
def integration_matrix(d: int) -> np.ndarray:
    """(d, d): ``A = D[:, 1:]^-1`` of a segment's LGR differentiation matrix ``D`` (d, d + 1).

    The rows of ``D`` sum to zero, so ``D X = c F`` is ``X[1:] = X[0] + c A F``; the last row of
    ``A`` holds the LGR quadrature weights.
    """
    return np.linalg.inv(segment_d(d)[:, 1:])


@dataclass(frozen=True)
class StageMaps:
    """Linear maps between the IPOPT layout (:class:`Layout`) and the stage-ordered one.

    ``to_stages`` maps a scaled IPOPT vector ``w`` to the stage vector (``t_f`` copied into every
    stage, the carried control end values computed); ``from_stages`` picks ``w`` back. Multipliers:
    ``lam_x`` (IPOPT) ``= to_stages.T @ lam_x`` (stages) since the copies share one bound each;
    ``lam_g`` (IPOPT) ``= g_from_stages @ lam_g`` (stages): ``A^T`` on the defects, a permutation
    on the path and rate rows.
    """

    to_stages: Any  # sparse (n_w stages, n_w IPOPT)
    bound_of: np.ndarray  # (n_w stages,): the IPOPT variable whose bounds apply, -1 for none
    from_stages: Any  # sparse (n_w IPOPT, n_w stages)
    g_from_stages: Any  # sparse (n_g IPOPT, n_g stages)
    n_stages: int
    lbg: np.ndarray  # bounds of the stage-ordered constraints
    ubg: np.ndarray

    # What every call maps through, derived once (a transpose alone is ~0.1 ms a call): the
    # maps are frozen fields, so each derived value lives exactly as long as what it is of.
    @cached_property
    def to_stages_t(self) -> Any:
        """``to_stages.T`` (sparse (n_w IPOPT, n_w stages))."""
        return self.to_stages.T

    @cached_property
    def g_to_stages(self) -> Any:
        """``g_from_stages.T`` (sparse (n_g stages, n_g IPOPT))."""
        return self.g_from_stages.T

    @cached_property
    def picks(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        """:func:`selection` of ``to_stages`` and of ``from_stages``."""
        return selection(self.to_stages), selection(self.from_stages)

    @cached_property
    def _bounded(self) -> tuple[np.ndarray, np.ndarray]:
        """The stage variables with bounds (a mask) and the IPOPT variables they take them of."""
        has = self.bound_of >= 0
        return has, self.bound_of[has]

    def bounds(self, lbx: np.ndarray, ubx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """IPOPT-layout variable bounds -> stage-layout ones (carried end values free)."""
        has, of = self._bounded
        lo = np.full(self.bound_of.size, -np.inf)
        hi = np.full(self.bound_of.size, np.inf)
        lo[has], hi[has] = lbx[of], ubx[of]
        return lo, hi

    def unsolved(self, x0: np.ndarray, n_g: int) -> dict:
        """What a run that raised leaves: its start, no cost, zero multipliers."""
        return {"x": x0, "f": np.nan, "lam_g": np.zeros(n_g), "lam_x": np.zeros(x0.size)}

    def bound_duals(self, lam_g: np.ndarray, lam_x: np.ndarray) -> dict[str, np.ndarray]:
        """IPOPT-layout multipliers -> the stage layout's of its bounds and inequality rows
        (``lam_x0``, ``lam_g0``): each bound's multiplier shared among the copies that carry it,
        the inequality rows' permuted (a one-to-one map, ``g_from_stages``' transpose there).
        The equality rows' entries are zero: ``A^T`` on the defects has no cheap inverse, and a
        solver re-estimates them from the bounds' (:func:`optimize.ipm` by least squares)."""
        has, of = self._bounded
        copies = np.bincount(of, minlength=lam_x.size)
        lam_x_st = np.zeros(self.bound_of.size)
        lam_x_st[has] = lam_x[of] / copies[of]
        lam_g_st = np.where(self.ubg > 0.0, self.g_to_stages @ lam_g, 0.0)
        return {"lam_g0": lam_g_st, "lam_x0": lam_x_st}

    def call(
        self,
        solver: Any,
        par: np.ndarray,
        bounds: dict,
        x0: np.ndarray,
        duals: dict[str, np.ndarray] | None = None,
    ) -> dict:
        """Run the stage solver from an IPOPT-layout start (``duals``: stage-layout
        multipliers too, :meth:`bound_duals`); the result in the IPOPT layout."""
        lbx, ubx = self.bounds(bounds["lbx"], bounds["ubx"])
        to_picks, from_picks = self.picks
        res = solver(
            p=par,
            x0=times(self.to_stages, to_picks, x0),
            lbx=lbx,
            ubx=ubx,
            lbg=self.lbg,
            ubg=self.ubg,
            **(duals or {}),
        )
        return {
            "x": times(self.from_stages, from_picks, np.asarray(res["x"]).ravel()),
            "f": res["f"],
            "lam_g": self.g_from_stages @ np.asarray(res["lam_g"]).ravel(),
            "lam_x": self._lam_x(np.asarray(res["lam_x"]).ravel()),
        }

    def _lam_x(self, lam_x: np.ndarray) -> np.ndarray:
        """``to_stages.T @ lam_x``; where ``to_stages`` is a selection, each IPOPT variable's
        sum of its copies' entries in stage order from 0.0, as the sparse product adds them."""
        picks = self.picks[0]
        if picks is None or not _plain(lam_x, self.to_stages.shape[0]):
            return self.to_stages_t @ lam_x
        return np.bincount(picks, weights=lam_x, minlength=self.to_stages.shape[1])


def selection(m: Any) -> np.ndarray | None:
    """The column each row of sparse ``m`` picks where every row holds one entry, 1.0 (``m``
    copies entries); None for any other matrix."""
    csr = sps.csr_matrix(m)
    if np.any(np.diff(csr.indptr) != 1) or np.any(csr.data != 1.0):
        return None
    return csr.indices.astype(np.intp)


def _plain(x: Any, n: int) -> bool:
    """``x`` is a float64 vector of ``n`` entries (what a product by index equals bit for bit)."""
    return isinstance(x, np.ndarray) and x.dtype == np.float64 and x.shape == (n,)


def times(m: Any, picks: np.ndarray | None, x: Any) -> Any:
    """``m @ x`` with ``picks = selection(m)``: by index where ``m`` is a selection, to the bit
    (the sparse product's row sum is ``0.0 + 1.0 * x_j``, which is ``x_j + 0.0``: -0.0 becomes
    0.0, nothing else changes) and ~10x faster; else the sparse product."""
    if picks is None or not _plain(x, m.shape[1]):
        return m @ x
    return x[picks] + 0.0


class _Rows:
    """Collects constraint rows as (IPOPT row, coefficient) lists, one entry per stage row."""

    def __init__(self) -> None:
        self.n = 0
        self.eq: list[bool] = []
        self.rows: list[int] = []  # stage row index
        self.cols: list[int] = []  # IPOPT row index
        self.vals: list[float] = []

    def add(self, count: int, equality: bool, ipopt_rows: Any = None, sign: float = 1.0) -> None:
        if ipopt_rows is not None:
            self.rows += list(range(self.n, self.n + count))
            self.cols += [int(r) for r in ipopt_rows]
            self.vals += [sign] * count
        self.eq += [equality] * count
        self.n += count


def _ipopt_row_offsets(mesh: Mesh, layout: Layout, n_hull: int, n_cone: int, limited: Any) -> dict:
    """Where the path and rate rows of each kind start in the IPOPT constraint vector."""
    n, n_seg = mesh.n_nodes, len(mesh.segment_sizes)
    hull0 = layout.n_defects
    cone0 = hull0 + n_hull * (n + 1)
    rate0 = cone0 + n_cone * (n + 1)
    n_b = int(sum(max(int(d) - 1, 0) for d in mesh.segment_sizes))
    rates = {}
    for k, on in enumerate(limited):
        if on:
            n_jump = n_seg - 1
            rates[k] = (rate0, rate0 + n_jump, rate0 + n_jump + n_b)  # jumps, minus, plus
            rate0 += n_jump + 2 * n_b
    return {"hull": hull0, "cone": cone0, "rates": rates, "n_g": rate0}


def build_stage_nlp(
    model: PlanModel,
    mesh: Mesh,
    scaling: Scaling,
    layout: Layout,
    problem: NLPProblem,
    fatrop_options: dict[str, Any],
) -> tuple[Any, StageMaps, float]:
    """The FATROP solver of the stage-ordered transcription (module docstring), its maps and
    its build time (s).

    Same NLP as :func:`optimize.transcription.build_nlp` with the same scaling, parameters
    (``PARAM_NAMES`` then segment lengths) and bounds (mapped by :class:`StageMaps`).
    """
    t0 = time.perf_counter()
    nlp, maps = stage_nlp(model, mesh, scaling, layout, problem)
    assert nlp is not None
    make = compiled_nlpsol if STAGE_COMPILED else ca.nlpsol
    solver = make(
        "landing_stages",
        "fatrop",
        nlp,
        {
            "structure_detection": "auto",
            "equality": [bool(b) for b in maps.ubg == 0.0],
            "expand": STAGE_SYMBOLICS == "mx-expand",
            "print_time": False,
            "record_time": True,
            "fatrop": fatrop_options,
        },
    )
    return solver, maps, time.perf_counter() - t0


def stage_nlp(
    model: PlanModel,
    mesh: Mesh,
    scaling: Scaling,
    layout: Layout,
    problem: NLPProblem,
    graph: bool = True,
) -> tuple[dict[str, Any] | None, StageMaps]:
    """The stage-ordered NLP (``{"x", "p", "f", "g"}``, any solver's) and its maps; the
    equality rows are those with ``maps.ubg == 0`` (their ``lbg`` is 0 too). ``graph=False``:
    the maps only (no expression graph: None in its place)."""
    rate_limited = problem.limits(model)
    ground_clearance, glide_slope = problem.ground_clearance, problem.glide_slope
    n_st = model.layout.size
    limited = [k for k in range(N_CONTROLS) if rate_limited[k]]
    n_r = len(limited)
    n_x = n_st + 1 + n_r
    sizes = [int(d) for d in mesh.segment_sizes]
    starts = mesh.starts
    n_seg = len(sizes)
    n_hull = 4 if ground_clearance else 0
    n_cone = 2 if glide_slope else 0
    offs = _ipopt_row_offsets(mesh, layout, n_hull, n_cone, rate_limited)

    sym: Any = ca.SX if STAGE_SYMBOLICS == "sx" else ca.MX
    g_parts: list[Any] = []
    cost: Any = 0
    par = sym.sym("p", len(PARAM_NAMES) + n_seg)
    # The stage functions' fixed parameters: the NLP's, then this vehicle's and scaling's numbers.
    fixed = ca.vertcat(par[: len(PARAM_NAMES)], ca.DM(stage_parameters(model, scaling, problem)))
    if graph:
        stage_funs, end_fun = stage_functions(model, mesh, scaling, problem)

    # Variable offsets and the IPOPT <-> stage maps of the primal vector.
    n_u = [N_CONTROLS * d + n_st * (d - 1) for d in sizes]
    offset = np.concatenate([[0], np.cumsum([n_x + m for m in n_u])]).astype(int)
    n_w = int(offset[-1]) + n_x
    to_r, to_c, to_v, direct = [], [], [], []

    def put(stage_idx: int, ipopt_idx: int, value: float = 1.0, source: bool = True) -> None:
        to_r.append(stage_idx)
        to_c.append(ipopt_idx)
        to_v.append(value)
        direct.append(source)  # where from_stages reads the IPOPT variable back

    n = mesh.n_nodes
    x_at = lambda p, k: n_st * p + k  # noqa: E731 (IPOPT layout: X row-major, U, t_f)
    u_at = lambda p, c: layout.n_x + N_CONTROLS * p + c  # noqa: E731
    for j, d in enumerate([*sizes, 0]):
        o, a = int(offset[j]), int(starts[j])
        for k in range(n_st):
            put(o + k, x_at(a, k))
        put(o + n_st, layout.n_w - 1, source=j == 0)
        for r, c in enumerate(limited):
            if j == 0:
                put(o + n_st + 1 + r, u_at(0, c), source=False)
            else:  # the previous segment's polynomial at its end
                dp, ap = sizes[j - 1], int(starts[j - 1])
                for i, v in enumerate(end_extrapolation_row(dp)):
                    put(o + n_st + 1 + r, u_at(ap + i, c), float(v), source=False)
        for i in range(d):
            for c in range(N_CONTROLS):
                put(o + n_x + N_CONTROLS * i + c, u_at(a + i, c))
        for i in range(1, d):
            for k in range(n_st):
                put(o + n_x + N_CONTROLS * d + n_st * (i - 1) + k, x_at(a + i, k))
    to_stages = sps.csr_matrix((to_v, (to_r, to_c)), shape=(n_w, layout.n_w))
    pick = np.array(direct)
    from_stages = sps.csr_matrix(
        (np.ones(int(pick.sum())), (np.array(to_c)[pick], np.array(to_r)[pick])),
        shape=(layout.n_w, n_w),
    )

    # The NLP: stage by stage, gap rows first, then the stage's path rows.
    w = sym.sym("w", n_w)
    rows = _Rows()
    g_back_r, g_back_c, g_back_v = [], [], []  # lam_g IPOPT = G @ lam_g stages (defects)
    seg_start = [ca.sum1(par[len(PARAM_NAMES) : len(PARAM_NAMES) + j]) for j in range(n_seg)]
    if graph and STAGE_SYMBOLICS == "mx-map":
        starts_row = ca.horzcat(*seg_start)
        g_parts, cost = _mapped_stages(stage_funs, sizes, offset, n_x, w, fixed, par, starts_row)
    for j, d in enumerate(sizes):
        o, a = int(offset[j]), int(starts[j])
        if graph and STAGE_SYMBOLICS != "mx-map":
            xk = w[o : o + n_x]
            uk = w[o + n_x : o + n_x + n_u[j]]
            xn = w[int(offset[j + 1]) : int(offset[j + 1]) + n_x]
            seg_j = par[len(PARAM_NAMES) + j]
            gap, path, c = stage_funs[d](xk, uk, xn, fixed, seg_j, seg_start[j])
            g_parts += [gap, path]
            cost = cost + c
        # lam_Delta (d rows x n_st) = A^T lam_E, E rows 1..d: interior rows in path, the last
        # one the gap row.
        amat = integration_matrix(d)
        gap0 = rows.n
        rows.add(n_st, True)
        rows.add(1, True)  # t_f carried: no IPOPT row
        rows.add(n_r, True)  # end values carried (multiplier: minus the continuity one's)
        interior0 = rows.n
        rows.add(n_st * (d - 1), True)
        for i in range(1, d + 1):  # E row i
            base = gap0 if i == d else interior0 + n_st * (i - 1)
            for r_delta in range(d):
                if amat[i - 1, r_delta] != 0.0:
                    for k in range(n_st):
                        g_back_r.append(x_at(a + r_delta, k))
                        g_back_c.append(base + k)
                        g_back_v.append(float(amat[i - 1, r_delta]))
        for c_k in limited:
            jump0 = offs["rates"][c_k][0]
            rows.add(1, True, [jump0 + j - 1] if j > 0 else None, -1.0)
        _path_rows(rows, offs, a, d, n_hull, n_cone)
        for c_k in limited:
            _, minus0, plus0 = offs["rates"][c_k]
            b0 = int(sum(max(s - 1, 0) for s in sizes[:j]))
            rows.add(d - 1, False, range(minus0 + b0, minus0 + b0 + d - 1))
            rows.add(d - 1, False, range(plus0 + b0, plus0 + b0 + d - 1))
    x_end = w[int(offset[-1]) : n_w]
    if graph:
        g_parts.append(end_fun(x_end, fixed))
    _path_rows(rows, offs, n, 1, n_hull, n_cone)
    g = ca.vertcat(*g_parts) if graph else None
    assert g is None or rows.n == int(g.shape[0])
    n_g_ip = offs["n_g"]
    g_back = sps.csr_matrix(
        (
            np.concatenate([g_back_v, rows.vals]),
            (np.concatenate([g_back_r, rows.cols]), np.concatenate([g_back_c, rows.rows])),
        ),
        shape=(n_g_ip, rows.n),
    )
    bound_of = np.full(n_w, -1)
    bound_of[np.array(to_r)[pick]] = np.array(to_c)[pick]
    bound_of[offset + n_st] = layout.n_w - 1  # every copy of t_f has t_f's bounds
    maps = StageMaps(
        to_stages=to_stages,
        bound_of=bound_of,
        from_stages=from_stages,
        g_from_stages=g_back,
        n_stages=n_seg,
        lbg=np.zeros(rows.n),
        ubg=np.where(rows.eq, 0.0, np.inf),
    )
    return ({"x": w, "p": par, "f": cost, "g": g} if graph else None), maps


def stage_functions(
    model: PlanModel, mesh: Mesh, scaling: Scaling, problem: NLPProblem
) -> tuple[dict[int, Any], Any]:
    """The SX stage functions of :func:`stage_nlp`, one per segment size ``d``
    (``(x_j, u_j, x_{j+1}, fixed parameters, segment length, segment start) -> (gap, path,
    cost)``), and the final state's ``(x_N, fixed parameters) -> path rows``.

    Their fixed parameters are the NLP's (:data:`PARAM_NAMES`) then the stage physics vector
    (:func:`stage_parameters`: vehicle, aero table, hull, scaling): the functions hold no number
    of the vehicle or the scaling, so vehicles and scalings of one :func:`stage_shape` share
    them (``model`` and ``scaling`` only set the numbers the physics' tests read).

    Raises ValueError for a cost term the stage functions do not write (a re-plan's hand-over
    term): a stage solver must refuse it rather than drop it.
    """
    if getattr(problem, "handover", None) is not None:
        raise ValueError("the stage-ordered NLP has no hand-over cost term: solve it with IPOPT")
    rate_limited = problem.limits(model)
    limited = [k for k in range(N_CONTROLS) if rate_limited[k]]
    n_x = model.layout.size + 1 + len(limited)
    point = _point_terms(model, scaling, problem)
    sizes = {int(d) for d in mesh.segment_sizes}
    return {d: _stage_function(d, point, n_x, limited) for d in sizes}, _end_function(point, n_x)


def stage_parameters(model: PlanModel, scaling: Scaling, problem: NLPProblem) -> np.ndarray:
    """The stage physics vector of :func:`stage_functions` (after the NLP's parameters):
    :func:`optimize.stage_physics.values` of the planned vehicle, the problem's hull and the
    scaling."""
    hull_m = (problem.hull_length_m, problem.hull_diameter_m)
    return stage_physics.values(model.params, hull_m, scaling)


def stage_shape(model: PlanModel, scaling: Scaling, problem: NLPProblem) -> tuple[Any, ...]:
    """What the stage functions' graph depends on besides the mesh's segment sizes: the state
    layout, the wind profile, the constraint and cost set (rate limits resolved against
    ``model``, no hull numbers), the aero table's size, which numbers are 0 or 1, and the
    outcome of every test the physics makes of its numbers (:class:`optimize.stage_physics.
    Known`: the mass state, the table's zero harmonics, the widest foot). Equal shapes trace to
    equal graphs."""
    return _point_terms(model, scaling, problem).shape


def _flags(model: PlanModel, problem: NLPProblem) -> NLPProblem:
    """The constraint and cost set without its numbers (the hull's are stage parameters)."""
    return dataclasses.replace(
        problem, hull_length_m=0.0, hull_diameter_m=0.0, rate_limited=problem.limits(model)
    )


# Traced point terms by their numbers: a solve asks for its structure once per mesh.
_POINTS: ContentCache[_PointTerms] = ContentCache(CACHE_SIZE)


def _point_terms(model: PlanModel, scaling: Scaling, problem: NLPProblem) -> _PointTerms:
    numbers = stage_parameters(model, scaling, problem).tobytes()
    key = (numbers, model.layout.names, model.wind, _flags(model, problem))
    return _POINTS.get(key, lambda: _PointTerms(model, scaling, problem))


def _mapped_stages(
    stage_funs: dict[int, Any],
    sizes: list[int],
    offset: np.ndarray,
    n_x: int,
    w: Any,
    fixed: Any,
    par: Any,
    seg_start: Any,
) -> tuple[list[Any], Any]:
    """Constraint parts (stage by stage) and cost from one mapped call per run of equal segments.

    Stage ``j``'s variables are the contiguous block ``w[offset[j] : offset[j + 1]]``, so a run of
    equal segments is one (block length, stages) matrix; the next stage's state is the next
    column's head. ``map`` keeps the MX graph (and its derivatives) a few nodes at any N.
    """
    parts, cost = [], 0
    j0 = 0
    while j0 < len(sizes):
        j1 = j0
        while j1 < len(sizes) and sizes[j1] == sizes[j0]:
            j1 += 1
        count, length = j1 - j0, int(offset[j0 + 1] - offset[j0])
        block = ca.reshape(w[int(offset[j0]) : int(offset[j1])], length, count)
        nxt = w[int(offset[j1]) : int(offset[j1]) + n_x]
        xn = ca.horzcat(block[:n_x, 1:], nxt) if count > 1 else nxt
        seg = par[len(PARAM_NAMES) + j0 : len(PARAM_NAMES) + j1].T
        mapped = stage_funs[sizes[j0]].map(f"stages{j0}", "serial", count, [3], [2])
        s0 = seg_start[:, j0:j1]
        gap, path, c = mapped(block[:n_x, :], block[n_x:, :], xn, fixed, seg, s0)
        parts.append(ca.vec(ca.vertcat(gap, path)))
        cost = cost + c
        j0 = j1
    return parts, cost


def _path_rows(rows: _Rows, offs: dict, a: int, d: int, n_hull: int, n_cone: int) -> None:
    """Book the path rows of points ``a .. a + d - 1``: per point its hull rows, then its cone."""
    for p in range(a, a + d):
        rows.add(n_hull, False, range(offs["hull"] + n_hull * p, offs["hull"] + n_hull * (p + 1)))
        rows.add(n_cone, False, range(offs["cone"] + n_cone * p, offs["cone"] + n_cone * (p + 1)))


class _PointTerms:
    """What the stage functions evaluate at one point (scaled in, scaled out), the vehicle and
    the scaling read from the fixed parameters (:mod:`optimize.stage_physics`), and the shape
    of the graph that makes (:func:`stage_shape`)."""

    def __init__(self, model: PlanModel, scaling: Scaling, problem: NLPProblem) -> None:
        self.model, self.scaling = model, scaling
        self.hull_m = (problem.hull_length_m, problem.hull_diameter_m)
        self.ground_clearance, self.glide_slope = problem.ground_clearance, problem.glide_slope
        self.approach, self.pad_cost = problem.approach, problem.pad_cost
        self.n_st = model.layout.size
        self.n_physics = stage_physics.layout_of(model.params).size
        # The point dynamics (x, u, physics) -> x': the one physics on Known numbers.
        x = ca.SX.sym("x", self.n_st)
        u = ca.SX.sym("u", N_CONTROLS)
        physics = stage_physics.symbol(model.params)
        traced = self._physics(physics)
        vehicle = dataclasses.replace(model, params=traced.params)
        xdot = vehicle.rhs([x[i] for i in range(self.n_st)], [u[0], u[1]], casadi_ops())
        xdot_sx = ca.vertcat(*(stage_physics.sx(v) for v in xdot))
        self.f_point = ca.Function("f", [x, u, physics], [xdot_sx])
        # The hull's tests too (traced whether or not the problem keeps it above the ground).
        hull = self._physics(physics)
        clearance_constraints(hull.hull, x, None, 0.0)
        self.shape = (
            model.layout.names,
            model.wind,
            _flags(model, problem),
            stage_physics.layout_of(model.params),
            tuple(traced.tape),
            tuple(hull.tape),
        )

    def _physics(self, physics: Any) -> stage_physics.Traced:
        return stage_physics.traced(self.model.params, self.hull_m, self.scaling, physics)

    def traced(self, fixed: Any) -> stage_physics.Traced:
        """The vehicle, hull and scaling of a stage function's fixed parameters ``fixed``."""
        return self._physics(fixed[len(PARAM_NAMES) :])

    def path(
        self, x_scaled: Any, fixed: Any, traced: stage_physics.Traced, time_to_go_s: Any = None
    ) -> Any:
        """Path rows at one state point: the outline's corner heights (less the approach
        shape's ``1/2 k tau^2`` with ``approach``), then the glide-slope cone."""
        x = x_scaled * traced.state_scale
        scale_up = traced.state_scale[R_UP]
        parts = []
        if self.ground_clearance:
            ttg = time_to_go_s if self.approach else None
            corners = clearance_constraints(traced.hull, x, ttg, fixed[APPROACH_PARAM])
            parts.append(corners / scale_up)
        if self.glide_slope:
            parts.append(glide_cone(x, fixed) / scale_up)
        return ca.vertcat(*parts) if parts else ca.SX(0, 1)


def _stage_function(d: int, point: _PointTerms, n_x: int, limited: list[int]) -> Any:
    """SX ``(x_j, u_j, x_{j+1}, fixed parameters, segment length, segment start) -> (gap,
    path, cost)``; the segment's length and start are in normalised time."""
    n_st = point.n_st
    xk = ca.SX.sym("xk", n_x)
    uk = ca.SX.sym("uk", N_CONTROLS * d + n_st * (d - 1))
    xn = ca.SX.sym("xn", n_x)
    fixed = ca.SX.sym("fixed", len(PARAM_NAMES) + point.n_physics)
    seg_len = ca.SX.sym("seg_len")
    seg_start = ca.SX.sym("seg_start")
    traced = point.traced(fixed)
    xs, us = traced.state_scale, traced.control_scale
    x0, tf_s, uprev = xk[:n_st], xk[n_st], xk[n_st + 1 :]
    u = ca.reshape(uk[: N_CONTROLS * d], N_CONTROLS, d)  # column i = control at point i
    x_in = ca.reshape(uk[N_CONTROLS * d :], n_st, d - 1)
    x_pts = ca.horzcat(x0, x_in)  # the d collocation points
    tf = tf_s * traced.time_scale
    half = 0.5 * seg_len
    u_phys = u * ca.repmat(us, 1, d)
    physics = fixed[len(PARAM_NAMES) :]
    f = point.f_point.map(d)(x_pts * ca.repmat(xs, 1, d), u_phys, physics)
    f = f / ca.repmat(xs, 1, d)
    quad = ca.mtimes(f, ca.DM(integration_matrix(d)).T) * (tf * half)  # n_st x d
    x_next = ca.horzcat(x_in, xn[:n_st])
    e = x_next - ca.repmat(x0, 1, d) - quad  # column i - 1: integral row i
    end_row = ca.DM(end_extrapolation_row(d)).T
    gap = ca.vertcat(
        e[:, d - 1],
        xn[n_st] - tf_s,
        *[xn[n_st + 1 + r] - ca.mtimes(u[c, :], end_row.T) for r, c in enumerate(limited)],
    )
    path = [ca.vec(e[:, : d - 1])]
    path += [u[c, 0] - uprev[r] for r, c in enumerate(limited)]
    s_pts = seg_start + ca.DM((lgr_points(d) + 1.0) / 2.0) * seg_len
    path += [point.path(x_pts[:, i], fixed, traced, (1.0 - s_pts[i]) * tf) for i in range(d)]
    bern = ca.DM(bernstein_derivative_matrix(d))
    for c in limited:
        scale = us[c]
        rate_tf = ca.mtimes(bern, u_phys[c, :].T) / half  # du/dtau / h = t_f du/dt
        limit = fixed[RATE_PARAMS[c]]
        path += [(limit * tf - rate_tf) / scale, (limit * tf + rate_tf) / scale]
    north = x_pts[R_NORTH, :] * xs[R_NORTH]
    running = plan_running_cost(north, u_phys[0, :], u_phys[1, :], fixed, point.pad_cost)
    cost = 0.5 * tf * half * ca.dot(ca.DM(lgr_weights(d)), running.T)
    inputs = [xk, uk, xn, fixed, seg_len, seg_start]
    return ca.Function(f"stage{d}", inputs, [gap, ca.vertcat(*path), cost])


def _end_function(point: _PointTerms, n_x: int) -> Any:
    """SX ``(x_N, fixed parameters) -> path rows`` of the final state point."""
    xe = ca.SX.sym("xe", n_x)
    fixed = ca.SX.sym("fixed", len(PARAM_NAMES) + point.n_physics)
    path = point.path(xe[: point.n_st], fixed, point.traced(fixed))
    return ca.Function("end", [xe, fixed], [path])


_CACHE: ContentCache[BuiltNLP] = ContentCache(CACHE_SIZE)


def clear_cache() -> None:
    """Forget every built stage solver and traced point (benchmarks time cold builds)."""
    _CACHE.clear()
    _POINTS.clear()


def stage_built_nlp(
    solver: Any,
    maps: StageMaps,
    described: tuple[PlanModel, Mesh, Scaling, Layout, NLPProblem],
    solver_name: str,
    options: dict[str, Any],
    build_time_s: float,
) -> BuiltNLP:
    """A stage solver described in the IPOPT layout (``layout``, ``lbg``, ``ubg``), so bounds,
    guesses and solutions are shared with IPOPT; ``stages`` runs the stage solver on it."""
    model, mesh, scaling, layout, problem = described
    rate_limited = problem.limits(model)
    n_cone = 2 if problem.glide_slope else 0
    offs = _ipopt_row_offsets(mesh, layout, problem.n_path - n_cone, n_cone, rate_limited)
    ubg = np.full(offs["n_g"], np.inf)
    ubg[: layout.n_defects] = 0.0
    for jump0, minus0, _ in offs["rates"].values():
        ubg[jump0:minus0] = 0.0
    return BuiltNLP(
        solver=solver,
        mesh=mesh,
        layout=layout,
        scaling=scaling,
        ground_clearance=problem.ground_clearance,
        glide_slope=problem.glide_slope,
        build_time_s=build_time_s,
        options=options,
        model=model,
        lbg=np.zeros(offs["n_g"]),
        ubg=ubg,
        rate_limited=rate_limited,
        approach=problem.approach,
        pad_cost=problem.pad_cost,
        solver_name=solver_name,
        stages=maps,
    )


def build_fatrop_nlp(
    model: PlanModel,
    mesh: Mesh,
    scaling: Scaling,
    problem: NLPProblem | None = None,
    *,
    fatrop_options: dict[str, Any],
    **fields: Any,
) -> BuiltNLP:
    """The cached FATROP counterpart of :func:`optimize.transcription.build_nlp` (the same
    ``problem``, or its fields as keywords).

    The returned :class:`BuiltNLP` describes the IPOPT layout (``layout``, ``lbg``, ``ubg``), so
    bounds, guesses and solutions are shared with IPOPT; ``stages`` runs the stage solver on it.
    """
    problem = nlp_problem(problem, fields)
    key = (
        STAGE_SYMBOLICS,
        STAGE_COMPILED,
        *structure_key(model, mesh, scaling, problem, fatrop_options),
    )

    def make() -> BuiltNLP:
        layout = Layout(mesh.n_nodes, problem.n_path, model.layout.size)
        solver, maps, build_s = build_stage_nlp(
            model, mesh, scaling, layout, problem, fatrop_options
        )
        described = (model, mesh, scaling, layout, problem)
        return stage_built_nlp(solver, maps, described, "fatrop", dict(fatrop_options), build_s)

    return _CACHE.get(key, make)
