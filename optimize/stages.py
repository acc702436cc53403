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
    ``lam_x`` (IPOPT) ``= to_stages.T @ lam_x`` (stages) since one copy of a variable carries its
    bounds (``bound_of``; t_f's: stage 0's copy) and the others none or its lower bound alone
    (``lower_of``: t_f's later copies);
    ``lam_g`` (IPOPT) ``= g_from_stages @ lam_g`` (stages): ``A^T`` on the defects, a permutation
    on the path and rate rows.
    """

    to_stages: Any  # sparse (n_w stages, n_w IPOPT)
    bound_of: np.ndarray  # (n_w stages,): the IPOPT variable whose bounds apply, -1 for none
    # (each IPOPT variable's bounds apply to one stage variable)
    from_stages: Any  # sparse (n_w IPOPT, n_w stages)
    g_from_stages: Any  # sparse (n_g IPOPT, n_g stages)
    n_stages: int
    lbg: np.ndarray  # bounds of the stage-ordered constraints
    ubg: np.ndarray
    # (n_w stages,): the IPOPT variable whose lower bound alone applies, -1 for none
    lower_of: np.ndarray | None = None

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

    @cached_property
    def _lower_only(self) -> tuple[np.ndarray, np.ndarray]:
        """The stage variables with a lower bound alone (a mask) and whose they take."""
        of = np.full(self.bound_of.size, -1) if self.lower_of is None else self.lower_of
        low = of >= 0
        return low, of[low]

    def bounds(self, lbx: np.ndarray, ubx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """IPOPT-layout variable bounds -> stage-layout ones (carried end values free)."""
        has, of = self._bounded
        low, low_of = self._lower_only
        lo = np.full(self.bound_of.size, -np.inf)
        hi = np.full(self.bound_of.size, np.inf)
        lo[has], hi[has] = lbx[of], ubx[of]
        lo[low] = lbx[low_of]
        return lo, hi

    def unsolved(self, x0: np.ndarray, n_g: int) -> dict:
        """What a run that raised leaves: its start, no cost, zero multipliers."""
        return {"x": x0, "f": np.nan, "lam_g": np.zeros(n_g), "lam_x": np.zeros(x0.size)}

    def bound_duals(self, lam_g: np.ndarray, lam_x: np.ndarray) -> dict[str, np.ndarray]:
        """IPOPT-layout multipliers -> the stage layout's of its bounds and inequality rows
        (``lam_x0``, ``lam_g0``): each bound's multiplier shared among the copies that carry it
        (a lower bound's also with its lower-only copies),
        the inequality rows' permuted (a one-to-one map, ``g_from_stages``' transpose there).
        The equality rows' entries are zero: ``A^T`` on the defects has no cheap inverse, and a
        solver re-estimates them from the bounds' (:func:`optimize.ipm` by least squares)."""
        has, of = self._bounded
        low, low_of = self._lower_only
        copies = np.bincount(of, minlength=lam_x.size)
        lam_x_st = np.zeros(self.bound_of.size)
        lam_x_st[has] = lam_x[of] / copies[of]
        if low.any():  # a lower bound's multiplier (< 0) shared with its lower-only copies
            lower = copies + np.bincount(low_of, minlength=lam_x.size)
            neg = np.minimum(lam_x, 0.0)
            shared = np.flatnonzero(lower > copies)
            at = np.isin(of, shared)
            lam_x_st[np.flatnonzero(has)[at]] = (neg / lower + np.maximum(lam_x, 0.0) / copies)[
                of[at]
            ]
            lam_x_st[low] = (neg / lower)[low_of]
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
    n_st = model.layout.size
    limited = [k for k in range(N_CONTROLS) if rate_limited[k]]
    n_x = n_st + 1 + len(limited)
    sizes = [int(d) for d in mesh.segment_sizes]
    n_hull = 4 if problem.ground_clearance else 0
    n_cone = 2 if problem.glide_slope else 0
    offs = _ipopt_row_offsets(mesh, layout, n_hull, n_cone, rate_limited)
    shape = _StageShape(np.array(sizes), mesh.starts, n_st, limited, n_hull + n_cone)
    maps = _stage_maps(shape, layout, offs, n_hull, n_cone)
    if not graph:
        return None, maps
    sym: Any = ca.SX if STAGE_SYMBOLICS == "sx" else ca.MX
    par = sym.sym("p", len(PARAM_NAMES) + len(sizes))
    # The stage functions' fixed parameters: the NLP's, then this vehicle's and scaling's numbers.
    fixed = ca.vertcat(par[: len(PARAM_NAMES)], ca.DM(stage_parameters(model, scaling, problem)))
    stage_funs, end_fun = stage_functions(model, mesh, scaling, problem)
    offset = shape.offset
    w = sym.sym("w", shape.n_w)
    lengths = par[len(PARAM_NAMES) :]
    seg_start = [ca.sum1(lengths[:j]) for j in range(len(sizes))]
    g_parts: list[Any] = []
    cost: Any = 0
    if STAGE_SYMBOLICS == "mx-map":
        starts_row = ca.horzcat(*seg_start)
        g_parts, cost = _mapped_stages(stage_funs, sizes, offset, n_x, w, fixed, par, starts_row)
    else:
        for j, d in enumerate(sizes):
            o, o_next = int(offset[j]), int(offset[j + 1])
            xk, uk, xn = w[o : o + n_x], w[o + n_x : o_next], w[o_next : o_next + n_x]
            seg_j = par[len(PARAM_NAMES) + j]
            gap, path, c = stage_funs[d](xk, uk, xn, fixed, seg_j, seg_start[j])
            g_parts += [gap, path]
            cost = cost + c
    g_parts.append(end_fun(w[int(offset[-1]) : shape.n_w], fixed))
    g = ca.vertcat(*g_parts)
    assert shape.n_rows == int(g.shape[0])
    return {"x": w, "p": par, "f": cost, "g": g}, maps


@dataclass(frozen=True)
class _StageShape:
    """Where each stage's variables and rows start in the stage-ordered vectors (module
    docstring): stage ``j`` (segment ``j``; the last, ``n_seg``, is the final state alone)."""

    sizes: np.ndarray  # (n_seg,) points per segment
    starts: np.ndarray  # (n_seg + 1,) each stage's first point in the IPOPT layout
    n_st: int
    limited: list[int]  # the rate-limited controls
    n_path: int  # path rows per state point

    @property
    def n_x(self) -> int:
        """A stage's state: the segment's first point, t_f's copy, the carried end values."""
        return self.n_st + 1 + len(self.limited)

    @cached_property
    def offset(self) -> np.ndarray:
        """(n_seg + 1,): each stage's first variable (its controls are the points' controls
        and the interior states)."""
        n_u = N_CONTROLS * self.sizes + self.n_st * (self.sizes - 1)
        return np.concatenate([[0], np.cumsum(self.n_x + n_u)]).astype(int)

    @property
    def n_w(self) -> int:
        return int(self.offset[-1]) + self.n_x

    def row_counts(self, d: np.ndarray) -> np.ndarray:
        """Rows of a segment of ``d`` points (stage order: gap, interior, jumps, path, rates)."""
        n_r = len(self.limited)
        return self.n_x + self.n_st * (d - 1) + n_r + self.n_path * d + 2 * n_r * (d - 1)

    @cached_property
    def row0(self) -> np.ndarray:
        """(n_seg + 1,): each stage's first constraint row (the last: the final point's)."""
        return np.concatenate([[0], np.cumsum(self.row_counts(self.sizes))]).astype(int)

    @property
    def n_rows(self) -> int:
        return int(self.row0[-1]) + self.n_path


def _placed(
    rows: np.ndarray, cols: np.ndarray, vals: np.ndarray, coef: np.ndarray, at: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A per-stage pattern of sparse entries placed at several stages: entry ``e`` of stage
    ``i`` is row ``at[i, 0] + rows[e]``, column ``cols[e] + coef[e] . at[i, 1:]``, value
    ``vals[e]``; ``at`` (stages, 1 + k) holds each stage's first row and its ``k`` shifts."""
    at = np.asarray(at, dtype=int).reshape(-1, 1 + coef.shape[1])
    r = at[:, :1] + rows[None, :]
    c = cols[None, :] + at[:, 1:] @ coef.T
    return r.ravel(), c.ravel(), np.broadcast_to(vals, r.shape).ravel()


def _stage_maps(
    shape: _StageShape, layout: Layout, offs: dict, n_hull: int, n_cone: int
) -> StageMaps:
    """:class:`StageMaps` of a stage layout, from its sparse entries (pattern by pattern,
    every stage of one segment size at once: the entry order does not matter, the sparse
    matrices sort their entries)."""
    to_r, to_c, to_v, pick = _primal_entries(shape, layout)
    to_stages = sps.csr_matrix((to_v, (to_r, to_c)), shape=(shape.n_w, layout.n_w))
    from_stages = sps.csr_matrix(
        (np.ones(int(pick.sum())), (to_c[pick], to_r[pick])), shape=(layout.n_w, shape.n_w)
    )
    g_r, g_c, g_v, eq = _row_entries(shape, offs, n_hull, n_cone)
    g_back = sps.csr_matrix((g_v, (g_r, g_c)), shape=(offs["n_g"], shape.n_rows))
    # Each IPOPT variable's bounds on the one stage variable it is read back from (t_f's: stage
    # 0's copy). t_f's later copies, equal to it through their equality rows, keep its lower
    # bound: each is its stage's own time scale. Not its far upper bound: on every copy its
    # complementarity products inflated the average the adaptive barrier picks mu from, and
    # the first solve's iterations grew with the mesh (docs/optimize.md, "At size").
    bound_of = np.full(shape.n_w, -1)
    bound_of[to_r[pick]] = to_c[pick]
    lower_of = np.full(shape.n_w, -1)
    lower_of[shape.offset[1:] + shape.n_st] = layout.n_w - 1
    return StageMaps(
        to_stages=to_stages,
        bound_of=bound_of,
        lower_of=lower_of,
        from_stages=from_stages,
        g_from_stages=g_back,
        n_stages=len(shape.sizes),
        lbg=np.zeros(shape.n_rows),
        ubg=np.where(eq, 0.0, np.inf),
    )


def _primal_entries(
    shape: _StageShape, layout: Layout
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``to_stages``' entries (stage variable, IPOPT variable, value) and which of them
    ``from_stages`` reads back: per stage its state point, t_f's copy (read from stage 0),
    the carried end values (the previous segment's control polynomial at its end; stage 0:
    the first control), then its points' controls and interior states."""
    n_st, sizes, starts, offset = shape.n_st, shape.sizes, shape.starts, shape.offset
    n_seg, n_x = len(sizes), shape.n_x
    parts: list[tuple[np.ndarray, ...]] = []

    def add(entries: tuple[np.ndarray, ...], source: bool) -> None:
        parts.append((*entries, np.full(entries[0].size, source)))

    # The state point and t_f's copy, at every stage (column shift: n_st per point).
    head = np.arange(n_st + 1)
    head_cols = np.append(np.arange(n_st), layout.n_w - 1)
    head_coef = np.append(np.full(n_st, n_st), 0)[:, None]
    r, c, v = _placed(head, head_cols, np.ones(n_st + 1), head_coef, np.c_[offset, starts])
    is_tf = np.tile(head == n_st, n_seg + 1)
    first_tf = np.zeros(r.size, dtype=bool)
    first_tf[n_st] = True  # stage 0's copy is t_f itself
    parts.append((r, c, v, ~is_tf | first_tf))
    u0 = layout.n_x  # IPOPT's first control
    for k, ctl in enumerate(shape.limited):
        row = n_st + 1 + k
        one = np.ones(1)
        add((np.array([row]), np.array([u0 + ctl]), one), False)  # stage 0: the first control
        for d in np.unique(sizes):
            js = np.flatnonzero(sizes == d) + 1  # the stages after a segment of d points
            cols = u0 + N_CONTROLS * np.arange(d) + ctl
            at = np.c_[offset[js], starts[js - 1]]
            coef = np.full((d, 1), N_CONTROLS)
            add(_placed(np.full(d, row), cols, end_extrapolation_row(int(d)), coef, at), False)
    for d in np.unique(sizes):
        js = np.flatnonzero(sizes == d)
        n_ctl, n_int = N_CONTROLS * d, n_st * (d - 1)
        rows = n_x + np.arange(n_ctl + n_int)
        cols = np.concatenate([u0 + np.arange(n_ctl), n_st + np.arange(n_int)])
        coef = np.concatenate([np.full(n_ctl, N_CONTROLS), np.full(n_int, n_st)])[:, None]
        add(_placed(rows, cols, np.ones(rows.size), coef, np.c_[offset[js], starts[js]]), True)
    return tuple(np.concatenate([p[i] for p in parts]) for i in range(4))  # type: ignore


def _row_entries(
    shape: _StageShape, offs: dict, n_hull: int, n_cone: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``g_from_stages``' entries (IPOPT row, stage row, value) and the stage rows' equality
    mask. A segment's rows: the gap (its end state by quadrature, t_f carried, the carried end
    values), the interior integral rows, each limited control's continuity (minus the IPOPT
    jump row), its points' path rows, each limited control's rate rows (minus, plus); then the
    final point's path rows. The defects' multipliers ``lam_Delta`` (d rows x n_st) are
    ``A^T lam_E`` of the integral rows E 1..d (the last one the gap's)."""
    n_st, sizes, starts, row0 = shape.n_st, shape.sizes, shape.starts, shape.row0
    n_x, n_path = shape.n_x, shape.n_path
    b0 = np.concatenate([[0], np.cumsum(sizes - 1)])  # rate rows before each segment
    eq = np.zeros(shape.n_rows, dtype=bool)
    parts: list[tuple[np.ndarray, ...]] = []
    k = np.arange(n_st)
    for d in np.unique(sizes):
        js = np.flatnonzero(sizes == d)
        n_eq = n_x + n_st * (d - 1) + len(shape.limited)
        eq[(row0[js, None] + np.arange(n_eq)).ravel()] = True
        amat = integration_matrix(int(d))
        e, r_delta = np.nonzero(amat)  # E row e + 1 of point r_delta's defect
        stage = (np.where(e == d - 1, 0, n_x + n_st * e)[:, None] + k).ravel()
        ipopt = ((n_st * r_delta)[:, None] + k).ravel()
        vals = np.repeat(amat[e, r_delta], n_st)
        coef = np.full((ipopt.size, 1), n_st)
        st, ip, v = _placed(stage, ipopt, vals, coef, np.c_[row0[js], starts[js]])
        parts.append((ip, st, v))
        for i, ctl in enumerate(shape.limited):
            jump0, minus0, plus0 = offs["rates"][ctl]
            later = js[js > 0]
            continuity = row0[later] + n_x + n_st * (d - 1) + i
            parts.append((jump0 + later - 1, continuity, np.full(later.size, -1.0)))
            for side, first in enumerate((minus0, plus0)):
                rel = n_eq + n_path * d + (2 * i + side) * (d - 1) + np.arange(d - 1)
                ip = (first + b0[js, None] + np.arange(d - 1)).ravel()
                parts.append((ip, (row0[js, None] + rel).ravel(), np.ones(ip.size)))
        if n_path:
            ip, rel = _path_entries(starts[js, None] + np.arange(d), offs, n_hull, n_cone)
            parts.append((ip, (row0[js, None] + n_eq + rel).ravel(), np.ones(ip.size)))
    if n_path:
        ip, rel = _path_entries(np.array([[int(starts[-1])]]), offs, n_hull, n_cone)
        parts.append((ip, int(row0[-1]) + rel.ravel(), np.ones(ip.size)))
    g_r, g_c, g_v = (np.concatenate([p[i] for p in parts]) for i in range(3))
    return g_r, g_c, g_v, eq


def _path_entries(
    points: np.ndarray, offs: dict, n_hull: int, n_cone: int
) -> tuple[np.ndarray, np.ndarray]:
    """The path rows of ``points`` (stages, d): their IPOPT rows (flat) and their stage rows
    relative to the stage's first path row (stages, d x (n_hull + n_cone)): per point its hull
    rows, then its cone."""
    hull = offs["hull"] + n_hull * points[..., None] + np.arange(n_hull)
    cone = offs["cone"] + n_cone * points[..., None] + np.arange(n_cone)
    ip = np.concatenate([hull, cone], axis=-1)  # (stages, d, n_path)
    n_path = n_hull + n_cone
    rel = np.arange(points.shape[1] * n_path)
    return ip.ravel(), np.broadcast_to(rel, (points.shape[0], rel.size))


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
