"""A primal-dual interior-point method whose Newton steps are Riccati solves over the stages.

The NLP is the stage-ordered transcription (:mod:`optimize.stages`) with its rows split into
equalities ``c_E(w) = 0`` and inequalities ``c_I(w) >= 0`` (slacks ``s``), and variable bounds.
The method follows IPOPT's (Wächter and Biegler 2006; ``docs/optimize.md``, "A solver of our
own"): the barrier problem for a monotone sequence of ``mu``, a primal-dual Newton step with the
bound and slack multipliers eliminated, the fraction-to-the-boundary rule, a filter line search
on (constraint violation, barrier objective), IPOPT's inertia correction (raise ``delta_w`` until
every stage's reduced Hessian is positive definite) and its scaled convergence test. Fixed
variables (``lbx == ubx``) become unit rows of their stage, which the Riccati solve eliminates
(``x_0``) or passes back through the dynamics (the fixed final state).

:class:`RiccatiSolver` is called like a CasADi ``nlpsol`` on the stage layout
(``solver(p=, x0=, lbx=, ubx=, lbg=, ubg=)`` then ``solver.stats()``), so
:meth:`optimize.stages.StageMaps.call` runs it as it runs FATROP.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
import scipy.sparse as sps

from optimize import ipm_c
from optimize.riccati import NotPositiveDefinite, solve_kkt
from optimize.stage_blocks import StageBlocks

# IPOPT's defaults (its options of the same names).
KAPPA_EPS = 10.0  # barrier_tol_factor
KAPPA_MU = 0.2  # mu_linear_decrease_factor
THETA_MU = 1.5  # mu_superlinear_decrease_power
TAU_MIN = 0.99  # tau_min (fraction to the boundary)
S_MAX = 100.0  # s_max (scaling of the optimality error)
KAPPA_SIGMA = 1e10  # kappa_sigma (bound multipliers kept near mu / slack)
BOUND_RELAX = 1e-8  # bound_relax_factor
# Filter line search (Wächter and Biegler 2006, section 2.3).
GAMMA_THETA, GAMMA_PHI, DELTA_SWITCH = 1e-5, 1e-8, 1.0
S_THETA, S_PHI, ETA_PHI, GAMMA_ALPHA = 1.1, 2.3, 1e-8, 0.05
# Adaptive barrier (IPOPT's mu_strategy adaptive with its default quality-function oracle and
# obj-constr-filter globalisation): an iterate is progress when it is acceptable, with the margin
# FILTER_MARGIN_FACT * min(FILTER_MAX_MARGIN, E_0), to the (f, theta) filter of the earlier
# accepted ones, else a monotone phase starts at ADAPTIVE_MONOTONE_INIT times the average
# complementarity (adaptive_mu_monotone_init_factor); mu lies in [min(MU_MIN_ADAPTIVE,
# tol / (KAPPA_EPS + 1)), MU_MAX_FACT times the start's average complementarity] (IPOPT's mu_min
# default, mu_max_fact).
ADAPTIVE_MONOTONE_INIT, MU_MAX_FACT, MU_MIN_ADAPTIVE = 0.8, 1e3, 1e-11
# The monotone update's floor: tol * MU_MIN_FACTOR.
MU_MIN_FACTOR = 0.1
FILTER_MARGIN_FACT, FILTER_MAX_MARGIN = 1e-5, 1.0
# The quality function's search for sigma (quality_function_sigma_max, _section_sigma_tol,
# _max_section_steps; the 2-norm-squared measure, no centrality or balancing term).
SIGMA_MAX, SIGMA_MIN, SIGMA_TOL, SIGMA_STEPS = 100.0, 1e-6, 1e-2, 8
GOLDEN = (3.0 - math.sqrt(5.0)) / 2.0
# A run that ends so, adaptive or from a start with multipliers, is run again from the same
# primal start, monotone, with the multipliers on the central path (warm) or at one (cold).
RETRIED = ("Restoration_Failed", "Error_In_Step_Computation")
# Second-order corrections of a rejected full step (IPOPT's max_soc, kappa_soc).
SOC_MAX, SOC_KAPPA = 4, 0.99
# Inertia correction (first_hessian_perturbation, perturb_dec_fact, perturb_inc_fact(_first)).
DELTA_W0, KAPPA_W_MINUS, KAPPA_W_PLUS, KAPPA_W_PLUS_FIRST = 1e-4, 1.0 / 3.0, 8.0, 100.0
DELTA_W_MIN, DELTA_W_MAX = 1e-20, 1e40
# The start's equality multipliers: the least-squares estimate, dropped (zero) when its largest
# entry exceeds this (IPOPT's constr_mult_init_max).
Y_INIT_MAX = 1e3
# The filter's bounds on the violation (theta_max, theta_min: these factors of max(1, theta_0))
# and the line search's step reduction.
THETA_MAX_FACTOR, THETA_MIN_FACTOR, BACKTRACK = 1e4, 1e-4, 0.5
# What the iteration in C (optimize/ipm_loop.c, IPMOptions.loop == "c") is given of the above.
C_CONSTANTS = {
    "kappa_eps": KAPPA_EPS,
    "kappa_mu": KAPPA_MU,
    "theta_mu": THETA_MU,
    "tau_min": TAU_MIN,
    "s_max": S_MAX,
    "kappa_sigma": KAPPA_SIGMA,
    "gamma_theta": GAMMA_THETA,
    "gamma_phi": GAMMA_PHI,
    "delta_switch": DELTA_SWITCH,
    "s_theta": S_THETA,
    "s_phi": S_PHI,
    "eta_phi": ETA_PHI,
    "gamma_alpha": GAMMA_ALPHA,
    "mu_min_factor": MU_MIN_FACTOR,
    "soc_kappa": SOC_KAPPA,
    "delta_w0": DELTA_W0,
    "kappa_w_minus": KAPPA_W_MINUS,
    "kappa_w_plus": KAPPA_W_PLUS,
    "kappa_w_plus_first": KAPPA_W_PLUS_FIRST,
    "delta_w_min": DELTA_W_MIN,
    "delta_w_max": DELTA_W_MAX,
    "theta_max_factor": THETA_MAX_FACTOR,
    "theta_min_factor": THETA_MIN_FACTOR,
    "backtrack": BACKTRACK,
    "soc_max": SOC_MAX,
    "y_init_max": Y_INIT_MAX,
    "adaptive_monotone_init": ADAPTIVE_MONOTONE_INIT,
    "mu_max_fact": MU_MAX_FACT,
    "mu_min_adaptive": MU_MIN_ADAPTIVE,
    "filter_margin_fact": FILTER_MARGIN_FACT,
    "filter_max_margin": FILTER_MAX_MARGIN,
    "sigma_max": SIGMA_MAX,
    "sigma_min": SIGMA_MIN,
    "sigma_tol": SIGMA_TOL,
    "golden": GOLDEN,
    "bound_relax": BOUND_RELAX,
    "sigma_steps": SIGMA_STEPS,
}


@dataclass(frozen=True)
class IPMOptions:
    """tol: IPOPT's scaled optimality error; mu_init and bound_push: as IPOPT's (a warm start
    uses small ones, and then starts the bound multipliers on the central path)."""

    tol: float = 1e-8
    max_iter: int = 3000
    mu_init: float = 0.1
    bound_push: float = 1e-2
    bound_frac: float = 1e-2
    warm: bool = False
    max_cpu_s: float = math.inf
    print_level: int = 0
    # "monotone" (IPOPT's Fiacco-McCormick update), or "adaptive": IPOPT's free mode (mu from
    # its quality-function oracle each iteration) with its obj-constr-filter globalisation (a
    # monotone phase when an iterate makes no progress in f or theta; docs/optimize.md).
    mu_strategy: str = "monotone"
    # The equality multipliers start at their least-squares estimate (IPOPT's), else at zero;
    # a start with bound multipliers (``duals``) always takes the estimate.
    least_squares_y: bool = False
    # Where the iteration runs: "python" (_Run, the reference) or "c" (optimize/ipm_loop.c, one
    # call per solve, the same algorithm, both barrier updates; docs/optimize.md, "The iteration
    # in C"; stats' "loop" says where it ran).
    loop: str = "python"
    # What the C loop evaluates the NLP with (optimize/stage_eval.h): "python" (callbacks into
    # StageBlocks, the reference) or "c" (optimize/stage_eval.c: the compiled stage functions).
    evaluator: str = "python"

    def __post_init__(self) -> None:
        for name in ("loop", "evaluator"):
            if getattr(self, name) not in ("python", "c"):
                raise ValueError(f"{name} must be 'python' or 'c', not {getattr(self, name)!r}")


@dataclass
class _Point:
    """Primal-dual iterate: variables, slacks, equality multipliers, bound and slack ones."""

    w: np.ndarray
    s: np.ndarray
    y: np.ndarray  # (n_g,): equality rows' multipliers (inequality entries unused)
    zl: np.ndarray
    zu: np.ndarray
    v: np.ndarray


class _Structure:
    """What one set of fixed variables makes of a structure: the Riccati shape and gathers,
    where the Riccati's ``mu`` entries go, and the inequality rows' Jacobian pattern."""

    def __init__(self, blocks: StageBlocks, fixed: np.ndarray) -> None:
        self.shape, self.gat, self.fixed_vars = blocks.gathers(fixed)
        self._rows_of_mu(blocks)
        self._ineq_pattern(blocks)

    def _rows_of_mu(self, blocks: StageBlocks) -> None:
        """Each ``mu`` entry's path equality row (-1 for a fixed variable's row), and the index
        of every ``e`` entry in ``[g, 0]``: per stage its path equalities (after its gap rows;
        the last stage has none), then its fixed variables' rows."""
        ne = self.shape.ne.astype(np.intp)
        local = np.arange(int(ne.sum())) - np.repeat(np.cumsum(ne) - ne, ne)
        is_path = local < np.repeat(blocks.n_eq_path, ne)
        row = np.repeat(blocks.path0, ne) + local
        self.mu_row = np.where(is_path, row, -1).astype(np.intp)
        self.e_src = np.where(is_path, row, blocks.n_g).astype(np.intp)

    def _ineq_pattern(self, blocks: StageBlocks) -> None:
        """CSR pattern of the inequality rows' Jacobian (dense per stage block, in GI's
        column-major order: stage by stage, column by column)."""
        ni, nz = self.shape.ni.astype(np.intp), self.shape.nz.astype(np.intp)
        count = ni * nz
        local = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
        per_col = np.repeat(np.maximum(ni, 1), count)
        rows = np.repeat(np.cumsum(ni) - ni, count) + local % per_col
        cols = np.repeat(blocks.offset[: ni.size], count) + local // per_col
        data = np.arange(rows.size, dtype=float)
        shape = (int(ni.sum()), blocks.n_w)
        csr = sps.coo_matrix((data, (rows, cols)), shape=shape).tocsr()
        self.gi_perm = csr.data.astype(np.intp)  # CSR entry -> GI entry
        self.gi_csr = csr


class _Problem:
    """One call's data: blocks, parameters, relaxed bounds and their masks, the structure."""

    def __init__(
        self,
        blocks: StageBlocks,
        par: np.ndarray,
        lo: np.ndarray,
        hi: np.ndarray,
        structures: dict[bytes, Any],
    ) -> None:
        self.blocks, self.par = blocks, par
        self.lbx, self.ubx = lo, hi  # as given (the C relaxes them itself)
        finite_lo, finite_hi = np.isfinite(lo), np.isfinite(hi)
        self.fixed = finite_lo & (lo == hi)
        free = ~self.fixed
        self.has_l, self.has_u = finite_lo & free, finite_hi & free
        # The rows >= 0 relaxed as IPOPT relaxes every bound: a row held at exactly 0 by fixed
        # variables (the hull's corners at the fixed touchdown state) leaves its slack room.
        self.row_relax = BOUND_RELAX
        key = np.packbits(self.fixed).tobytes()
        if key not in structures:
            structures[key] = _Structure(blocks, self.fixed)
        st = structures[key]
        self.structure = st
        self.shape, self.gat, self.fixed_vars = st.shape, st.gat, st.fixed_vars
        self.mu_row, self.e_src = st.mu_row, st.e_src
        self.gi_perm, self.gi_csr = st.gi_perm, st.gi_csr
        self.eq, self.ineq = blocks.eq, blocks.ineq_rows

    @cached_property
    def lo(self) -> np.ndarray:
        """The lower bounds relaxed by IPOPT's bound_relax_factor (the C's relaxed_bounds)."""
        lo = self.lbx
        relax = BOUND_RELAX * np.maximum(1.0, np.abs(np.where(np.isfinite(lo), lo, 0.0)))
        return np.where(self.has_l, lo - relax, lo)

    @cached_property
    def hi(self) -> np.ndarray:
        """The upper bounds relaxed likewise."""
        hi = self.ubx
        relax = BOUND_RELAX * np.maximum(1.0, np.abs(np.where(np.isfinite(hi), hi, 0.0)))
        return np.where(self.has_u, hi + relax, hi)

    @cached_property
    def fixed_value(self) -> np.ndarray:
        """The fixed variables' values."""
        return self.lbx[self.fixed]

    def jac_ineq(self, gi: np.ndarray) -> Any:
        j = self.gi_csr.copy()
        j.data = gi[self.gi_perm]
        return j


# The C loop's own counts in RiccatiSolver.stats (a rerun adds them up).
_C_COUNTS = ("kkt_factorizations", "kkt_resolves")


class RiccatiSolver:
    """The interior-point method on one :class:`StageBlocks` structure (module docstring)."""

    def __init__(self, blocks: StageBlocks, options: IPMOptions) -> None:
        self.blocks = blocks
        self.options = options
        self._stats: dict[str, Any] = {}

    def load_libraries(self) -> None:
        """Build (or find in the compile cache) and load now what this solver's calls run in
        C: the iteration's library and, with the C evaluator, the stage functions'. A machine
        that cannot build them fails here (:class:`~starship_mj.errors.EnvironmentFailure`),
        before any solve: ``optimize.solve`` then hands the problem to IPOPT."""
        if self.options.loop == "c":
            ipm_c.load()
            if self.options.evaluator == "c":
                self.blocks.ready_c_evaluator()

    def stats(self) -> dict[str, Any]:
        """Of the last call: ``iter_count``, ``return_status``, ``success``, ``t_proc_total``
        (CPU seconds of the call), ``kkt_s`` (of it in the Riccati solves), ``eval_s`` (in the
        NLP evaluations), ``loop`` ("python" or "c": where the iteration ran); from the C loop
        also ``kkt_factorizations`` and ``kkt_resolves`` (the KKT solves that factorised, and
        those that reused the last factors)."""
        return dict(self._stats)

    def __call__(
        self,
        *,
        p: Any,
        x0: Any,
        lbx: Any,
        ubx: Any,
        lbg: Any = None,
        ubg: Any = None,
        lam_g0: Any = None,
        lam_x0: Any = None,
    ) -> dict[str, Any]:
        """Solve from ``x0``; with ``lam_x0`` and ``lam_g0`` (their inequality rows; both or
        neither) the bound and slack multipliers start from them, else on the central path
        (warm) or at one (cold)."""
        del lbg, ubg  # the row bounds are the structure's (equalities, rows >= 0)
        as_vec = lambda v: np.asarray(v, dtype=float).ravel()  # noqa: E731
        prob = _Problem(self.blocks, as_vec(p), as_vec(lbx), as_vec(ubx), self.blocks.structures)
        duals = None if lam_x0 is None else (as_vec(lam_g0), as_vec(lam_x0))
        point, fixed_multipliers, f, stats, lams = self._solve(
            prob, self.options, as_vec(x0), duals
        )
        plain = self.options
        if stats["return_status"] in RETRIED:  # built only then (~0.25 ms per call)
            plain = dataclasses.replace(plain, mu_strategy="monotone", least_squares_y=False)
        if plain is not self.options and (duals is not None or self.options != plain):
            # No restoration phase: the monotone update from the primal start instead.
            first = stats
            point, fixed_multipliers, f, stats, lams = self._solve(prob, plain, as_vec(x0), None)
            for key in ("iter_count", "kkt_s", "eval_s", "t_proc_total", *_C_COUNTS):
                if key in stats:
                    stats[key] += first[key]
        self._stats = stats
        lam_g, lam_x = lams or assembled_multipliers(prob, point, fixed_multipliers)
        return {"x": point.w, "f": f, "lam_g": lam_g, "lam_x": lam_x}

    def _solve(
        self,
        prob: _Problem,
        options: IPMOptions,
        x0: np.ndarray,
        duals: tuple[np.ndarray, np.ndarray] | None,
    ) -> tuple[_Point, np.ndarray, float, dict[str, Any], tuple[np.ndarray, np.ndarray] | None]:
        """One run: (last iterate, fixed variables' multipliers, cost, stats, the assembled
        ``(lam_g, lam_x)`` or None), in C where ``options.loop`` says so (both barrier updates,
        either start; the C assembles the multipliers), else in Python."""
        if options.loop == "c":
            given = None if duals is None else _pushed_multipliers(prob, duals, options.bound_push)
            w, s, y, zl, zu, v, fixed_multipliers, f, stats, lam_g, lam_x = ipm_c.solve(
                prob, options, C_CONSTANTS, x0, given
            )
            return _Point(w, s, y, zl, zu, v), fixed_multipliers, f, stats, (lam_g, lam_x)
        run = _Run(prob, options)
        point = run.solve(x0, duals)
        return point, run.fixed_multipliers, run.f, {**run.stats, "loop": "python"}, None


class _Run:
    """One solve: the iteration and its bookkeeping."""

    def __init__(self, prob: _Problem, options: IPMOptions) -> None:
        self.prob, self.opt = prob, options
        self.f = math.nan
        self.fixed_multipliers = np.zeros(prob.fixed_vars.size)
        self.stats: dict[str, Any] = {}
        self.delta_last = 0.0
        self.kkt_s = self.eval_s = 0.0
        self.free = options.mu_strategy == "adaptive"
        self.progress_filter: list[tuple[float, float]] = []
        self.compl_avg = self.dual_sq = self.primal_sq = 0.0
        self.mu_min = min(MU_MIN_ADAPTIVE, options.tol / (KAPPA_EPS + 1.0))
        self.mu_max = math.inf
        self.delta_now = 0.0
        self.step_context: tuple[Any, float] | None = None

    # -- the start ------------------------------------------------------------------------------

    def _start(self, w0: np.ndarray, duals: tuple[np.ndarray, np.ndarray] | None) -> _Point:
        """The first iterate: ``w0`` pushed inside its bounds, the slacks inside theirs, the
        bound and slack multipliers from ``duals`` (``(lam_g, lam_x)``, pushed to at least
        ``bound_push``), on the central path of ``mu_init`` (warm) or one, and the equality
        multipliers by least squares."""
        p, o = self.prob, self.opt
        w = w0.copy()
        lo, hi = p.lo, p.hi
        span = np.where(p.has_l & p.has_u, hi - lo, np.inf)
        push_l = np.minimum(
            o.bound_push * np.maximum(1.0, np.abs(np.nan_to_num(lo))), o.bound_frac * span
        )
        push_u = np.minimum(
            o.bound_push * np.maximum(1.0, np.abs(np.nan_to_num(hi))), o.bound_frac * span
        )
        w = np.where(p.has_l, np.maximum(w, lo + push_l), w)
        w = np.where(p.has_u, np.minimum(w, hi - push_u), w)
        w[p.fixed] = p.fixed_value
        ev = self._values(w)
        s = np.maximum(ev.g[p.ineq] + p.row_relax, o.bound_push)
        mu = o.mu_init
        if duals is not None:
            zl, zu, v = _pushed_multipliers(p, duals, o.bound_push)
        elif o.warm:  # bound multipliers on the central path of mu_init
            zl, zu, v = mu / (w - lo)[p.has_l], mu / (hi - w)[p.has_u], mu / s
        else:
            zl, zu, v = np.ones(int(p.has_l.sum())), np.ones(int(p.has_u.sum())), np.ones(s.size)
        pt = _Point(w, s, np.zeros(p.blocks.n_g), zl, zu, v)
        if duals is not None or o.least_squares_y:
            pt.y = self._least_squares_y(pt)
        return pt

    def _least_squares_y(self, pt: _Point) -> np.ndarray:
        """(n_g,): IPOPT's start of the equality multipliers: those that minimise the dual
        infeasibility ``|grad f + J_E' y - J_I' v - z_l + z_u|`` for the start's bound and slack
        multipliers (the Riccati solve of ``[[I, J_E'], [J_E, 0]]``), or zero where they exceed
        :data:`Y_INIT_MAX`."""
        p = self.prob
        lam = np.zeros(p.blocks.n_g)
        lam[p.ineq] = -pt.v
        t0 = time.process_time()
        d = p.blocks.derivatives(pt.w, p.par, lam)
        self.eval_s += time.process_time() - t0
        gi = d.raw[p.gat["GI"]]
        rhs = d.grad_f - p.jac_ineq(gi).T @ pt.v
        rhs[p.has_l] -= pt.zl
        rhs[p.has_u] += pt.zu
        blocks = {
            "H": np.zeros(p.gat["H"].size),
            "g": rhs,
            "AB": d.raw[p.gat["AB"]],
            "b": np.zeros(p.blocks.gap_rows.size),
            "CD": d.raw[p.gat["CD"]],
            "e": np.zeros(p.e_src.size),
            "GI": gi,
            "sig": np.zeros(pt.s.size),
            "diag": np.ones(p.blocks.n_w),
        }
        t0 = time.process_time()
        try:
            _, pi, mu_rows = solve_kkt(p.shape, blocks)
        except NotPositiveDefinite:
            return np.zeros(p.blocks.n_g)
        finally:
            self.kkt_s += time.process_time() - t0
        y = np.zeros(p.blocks.n_g)
        y[p.blocks.gap_rows] = pi
        on_row = p.mu_row >= 0
        y[p.mu_row[on_row]] = mu_rows[on_row]
        if not np.all(np.isfinite(y)) or np.max(np.abs(y), initial=0.0) > Y_INIT_MAX:
            return np.zeros(p.blocks.n_g)
        self.fixed_multipliers = mu_rows[~on_row]
        return y

    def _values(self, w: np.ndarray) -> Any:
        t0 = time.process_time()
        ev = self.prob.blocks.values(w, self.prob.par)
        self.eval_s += time.process_time() - t0
        return ev

    # -- measures -------------------------------------------------------------------------------

    def _theta(self, g: np.ndarray, s: np.ndarray) -> float:
        p = self.prob
        return float(np.sum(np.abs(g[p.eq])) + np.sum(np.abs(g[p.ineq] + p.row_relax - s)))

    def _phi(self, f: float, w: np.ndarray, s: np.ndarray, mu: float) -> float:
        p = self.prob
        dl, du = (w - p.lo)[p.has_l], (p.hi - w)[p.has_u]
        if np.any(dl <= 0) or np.any(du <= 0) or np.any(s <= 0):
            return math.inf
        return f - mu * float(np.sum(np.log(dl)) + np.sum(np.log(du)) + np.sum(np.log(s)))

    def _errors(self, pt: _Point, d: Any, mu: float) -> tuple[float, float]:
        """(E_mu, E_0): IPOPT's scaled optimality error for the barrier problem and the NLP;
        the average complementarity and the squared mean dual and primal infeasibilities are
        left for the adaptive barrier (:meth:`_quality`)."""
        p = self.prob
        dual = d.grad_f + d.jt_y
        dual[p.has_l] -= pt.zl
        dual[p.has_u] += pt.zu
        dual[p.fixed] = 0.0  # fixed variables are not variables of the problem
        primal = max(
            float(np.max(np.abs(d.g[p.eq]), initial=0.0)),
            float(np.max(np.abs(d.g[p.ineq] + p.row_relax - pt.s), initial=0.0)),
        )
        dl, du = (pt.w - p.lo)[p.has_l], (p.hi - pt.w)[p.has_u]
        prods = np.concatenate([dl * pt.zl, du * pt.zu, pt.s * pt.v])
        z_sum = float(np.sum(pt.zl) + np.sum(pt.zu) + np.sum(pt.v))
        n_z = prods.size
        y_sum = float(np.sum(np.abs(pt.y[p.eq])))
        n_all = p.blocks.n_w + p.blocks.n_g
        s_d = max(S_MAX, (y_sum + z_sum) / max(n_all, 1)) / S_MAX
        s_c = max(S_MAX, z_sum / max(n_z, 1)) / S_MAX
        dual_inf = float(np.max(np.abs(dual), initial=0.0)) / s_d
        e_mu = max(dual_inf, primal, float(np.max(np.abs(prods - mu), initial=0.0)) / s_c)
        compl = float(np.max(np.abs(prods), initial=0.0))
        e_0 = max(dual_inf, primal, compl / s_c)
        self.compl_avg = float(np.mean(prods)) if prods.size else 0.0
        free = ~p.fixed
        self.dual_sq = float(np.sum(dual[free] ** 2)) / max(int(free.sum()) + pt.s.size, 1)
        self.primal_sq = float(np.sum(self.residual(d.g, pt.s) ** 2)) / max(p.blocks.n_g, 1)
        return e_mu, e_0

    # -- the Newton step ------------------------------------------------------------------------

    def residual(self, g: np.ndarray, s: np.ndarray) -> np.ndarray:
        """(n_g,): the rows' residuals, ``c_E`` and ``c_I + relax - s``."""
        r = g.copy()
        r[self.prob.ineq] += self.prob.row_relax - s
        return r

    def _step(
        self,
        pt: _Point,
        d: Any,
        mu: float,
        residual: np.ndarray | None = None,
        delta: float | None = None,
    ) -> tuple[np.ndarray, ...]:
        """(dw, ds, dy, dzl, dzu, dv, grad of the barrier objective, the fixed variables'
        multipliers) of the primal-dual step, each linear in ``mu``; ``residual`` replaces the
        rows' residuals at ``pt`` (a second-order correction); ``delta``: the Hessian's
        perturbation, else found by the inertia correction."""
        p = self.prob
        res = self.residual(d.g, pt.s) if residual is None else residual
        raw = d.raw
        gi = raw[p.gat["GI"]]
        jac_i = p.jac_ineq(gi)
        dl, du = (pt.w - p.lo)[p.has_l], (p.hi - pt.w)[p.has_u]
        r_i = res[p.ineq]
        sig_w = np.zeros(p.blocks.n_w)
        sig_w[p.has_l] += pt.zl / dl
        sig_w[p.has_u] += pt.zu / du
        sig_s = pt.v / pt.s
        grad_b = d.grad_f.copy()
        grad_b[p.has_l] -= mu / dl
        grad_b[p.has_u] += mu / du
        rhs_g = grad_b + jac_i.T @ (sig_s * r_i - mu / pt.s)
        blocks = {
            "H": raw[p.gat["H"]],
            "g": rhs_g,
            "AB": raw[p.gat["AB"]],
            "b": -res[p.blocks.gap_rows],
            "CD": raw[p.gat["CD"]],
            "e": np.append(res, 0.0)[p.e_src],
            "GI": gi,
            "sig": sig_s,
            "diag": sig_w,
        }
        dw, pi, mu_rows = self._kkt(blocks, delta)
        dw[p.fixed] = 0.0
        y_plus = np.zeros(p.blocks.n_g)
        y_plus[p.blocks.gap_rows] = pi
        on_row = p.mu_row >= 0
        y_plus[p.mu_row[on_row]] = mu_rows[on_row]
        ds = jac_i @ dw + r_i
        dv = mu / pt.s - pt.v - sig_s * ds
        dzl = mu / dl - pt.zl - (pt.zl / dl) * dw[p.has_l]
        dzu = mu / du - pt.zu + (pt.zu / du) * dw[p.has_u]
        return dw, ds, y_plus - pt.y, dzl, dzu, dv, grad_b, mu_rows[~on_row]

    def _kkt(
        self, blocks: dict[str, np.ndarray], fixed_delta: float | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The Riccati solve with IPOPT's inertia correction of delta_w (``fixed_delta``: one
        solve with that perturbation, the one found for the same matrix before);
        :attr:`delta_now` is the perturbation used."""
        t0 = time.process_time()
        if fixed_delta is not None:  # the last solve's matrix: its factors again
            try:
                return solve_kkt(self.prob.shape, blocks, fixed_delta, again=True)
            finally:
                self.kkt_s += time.process_time() - t0
        delta = 0.0
        try:
            while True:
                try:
                    out = solve_kkt(self.prob.shape, blocks, delta)
                    break
                except NotPositiveDefinite:
                    if delta == 0.0:
                        delta = (
                            DELTA_W0
                            if self.delta_last == 0.0
                            else max(DELTA_W_MIN, KAPPA_W_MINUS * self.delta_last)
                        )
                    else:
                        delta *= KAPPA_W_PLUS_FIRST if self.delta_last == 0.0 else KAPPA_W_PLUS
                    if delta > DELTA_W_MAX:
                        raise
            if delta > 0.0:
                self.delta_last = delta
            self.delta_now = delta
            return out
        finally:
            self.kkt_s += time.process_time() - t0

    # -- the iteration --------------------------------------------------------------------------

    def solve(self, w0: np.ndarray, duals: tuple[np.ndarray, np.ndarray] | None = None) -> _Point:
        p, o = self.prob, self.opt
        cpu0 = time.process_time()
        pt = self._start(w0, duals)
        mu = o.mu_init
        ev = self._values(pt.w)
        theta0 = self._theta(ev.g, pt.s)
        theta_max = THETA_MAX_FACTOR * max(1.0, theta0)
        theta_min = THETA_MIN_FACTOR * max(1.0, theta0)
        filt: list[tuple[float, float]] = []
        status, it = "Maximum_Iterations_Exceeded", 0
        while True:
            lam = pt.y.copy()
            lam[p.ineq] = -pt.v
            t0 = time.process_time()
            d = p.blocks.derivatives(pt.w, p.par, lam)
            self.eval_s += time.process_time() - t0
            self.f = d.f
            e_mu, e_0 = self._errors(pt, d, mu)
            if o.print_level:
                print(f"{it:4d} f {d.f:.10e} E0 {e_0:.2e} mu {mu:.1e} delta {self.delta_last:.1e}")
            if e_0 <= o.tol:
                status = "Solve_Succeeded"
                break
            if it >= o.max_iter:
                break
            if time.process_time() - cpu0 > o.max_cpu_s:
                status = "Maximum_CpuTime_Exceeded"
                break
            try:
                mu_new, step = self._barrier(pt, d, mu, e_mu, e_0)
                if mu_new != mu or self.free:  # IPOPT resets the filter on every new mu
                    mu, filt = mu_new, []
                if step is None:
                    step = self._step(pt, d, mu)
            except NotPositiveDefinite:
                status = "Error_In_Step_Computation"
                break
            limits = (theta_max, theta_min)
            moved = self._take_step(pt, d, mu, e_0, step, limits, filt)
            if moved is None and self.free:  # free mode's step failed: a monotone phase
                self.free, filt = False, []
                mu = self._monotone_mu()
                try:
                    moved = self._take_step(pt, d, mu, e_0, self._step(pt, d, mu), limits, filt)
                except NotPositiveDefinite:
                    moved = None
            if moved is None:
                status = "Restoration_Failed"
                break
            pt = moved
            it += 1
        self.stats = {
            "iter_count": it,
            "return_status": status,
            "success": status == "Solve_Succeeded",
            "kkt_s": self.kkt_s,
            "eval_s": self.eval_s,
            "t_proc_total": time.process_time() - cpu0,
        }
        return pt

    def _take_step(
        self,
        pt: _Point,
        d: Any,
        mu: float,
        e_0: float,
        step: tuple[np.ndarray, ...],
        limits: tuple[float, float],
        filt: list[tuple[float, float]],
    ) -> _Point | None:
        """The next iterate along ``step`` (fraction to the boundary, filter line search), or
        None where the line search finds no acceptable point."""
        p = self.prob
        dw, ds, dy, dzl, dzu, dv, grad_b, fixed_step = step
        tau = max(TAU_MIN, 1.0 - (e_0 if self.free else mu))
        dl, du = (pt.w - p.lo)[p.has_l], (p.hi - pt.w)[p.has_u]
        a_max = min(
            _to_boundary(dl, dw[p.has_l], tau),
            _to_boundary(du, -dw[p.has_u], tau),
            _to_boundary(pt.s, ds, tau),
        )
        a_z = min(
            _to_boundary(pt.zl, dzl, tau),
            _to_boundary(pt.zu, dzu, tau),
            _to_boundary(pt.v, dv, tau),
        )
        self.step_context = (d, tau)
        phi0 = self._phi(d.f, pt.w, pt.s, mu)
        dphi = float(grad_b @ dw - mu * np.sum(ds / pt.s))
        theta = self._theta(d.g, pt.s)
        found = self._line_search(pt, dw, ds, a_max, mu, phi0, dphi, theta, *limits, filt)
        if found is None:
            return None
        alpha, w_t, s_t = found
        self.fixed_multipliers = self.fixed_multipliers + alpha * (
            fixed_step - self.fixed_multipliers
        )
        moved = _Point(
            w_t,
            s_t,
            pt.y + alpha * dy,
            pt.zl + a_z * dzl,
            pt.zu + a_z * dzu,
            pt.v + a_z * dv,
        )
        self._safeguard(moved, mu)
        return moved

    def _monotone_mu(self) -> float:
        """The barrier parameter a monotone phase of the adaptive mode starts from."""
        return min(max(ADAPTIVE_MONOTONE_INIT * self.compl_avg, self.mu_min), self.mu_max)

    def _barrier(
        self, pt: _Point, d: Any, mu: float, e_mu: float, e_0: float
    ) -> tuple[float, tuple[np.ndarray, ...] | None]:
        """This iteration's barrier parameter, and its step where the oracle computed it
        (module docstring; IPOPT's monotone update, or its adaptive mode)."""
        if self.opt.mu_strategy != "adaptive":
            mu_min = self.opt.tol * MU_MIN_FACTOR
            while mu > mu_min and e_mu <= KAPPA_EPS * mu:
                mu = max(mu_min, min(KAPPA_MU * mu, mu**THETA_MU))
                e_mu, _ = self._errors(pt, d, mu)
            return mu, None
        if not math.isfinite(self.mu_max):
            self.mu_max = MU_MAX_FACT * self.compl_avg
        theta = self._theta(d.g, pt.s)
        progress = self._progress(d.f, theta, e_0)
        if progress:
            self.free = True
            self.progress_filter.append((d.f, theta))
        elif self.free:  # no progress in free mode: a monotone phase
            self.free = False
            mu = self._monotone_mu()
        elif e_mu <= KAPPA_EPS * mu:  # monotone phase, barrier problem solved: one decrease
            mu = max(min(KAPPA_MU * mu, mu**THETA_MU), self.mu_min)
        if not self.free or self.compl_avg <= 0.0:
            return mu, None
        return self._quality_mu(pt, d, max(TAU_MIN, 1.0 - e_0))

    def _progress(self, f: float, theta: float, e_0: float) -> bool:
        """Whether (f, theta) is acceptable, with IPOPT's margin, to the adaptive barrier's
        filter of the earlier accepted iterates."""
        margin = FILTER_MARGIN_FACT * min(FILTER_MAX_MARGIN, e_0)
        return all(f + margin < fe or theta + margin < te for fe, te in self.progress_filter)

    def _quality_mu(self, pt: _Point, d: Any, tau: float) -> tuple[float, tuple[np.ndarray, ...]]:
        """IPOPT's quality-function oracle: the steps of ``mu = sigma * avg`` are the affine
        step (``mu = 0``) plus ``sigma`` times the centring one; ``sigma`` minimises the
        predicted KKT error after the fraction to the boundary (:meth:`_quality`), found by
        golden sections on (sigma_min, 1) or (1, sigma_max). Returns ``(mu, its step)``."""
        avg = self.compl_avg
        aff = self._step(pt, d, 0.0)
        cen = tuple(
            c - a for a, c in zip(aff, self._step(pt, d, avg, delta=self.delta_now), strict=True)
        )

        q = self._quality(pt, aff, cen, tau)
        one_minus = 1.0 - max(1e-4, SIGMA_TOL)
        q_1, q_1m = q(1.0), q(one_minus)
        if q_1m > q_1:
            up, lo = min(SIGMA_MAX, self.mu_max / avg), 1.0
            sigma = up if lo >= up else _golden(q, up, -1.0, lo, q_1)
        else:
            lo = max(SIGMA_MIN, self.mu_min / avg)
            up = min(max(lo, one_minus), self.mu_max / avg)
            sigma = lo if lo >= up else _golden(q, up, q_1m, lo, -1.0)
        mu = min(max(sigma * avg, self.mu_min), self.mu_max)
        return mu, _combined(aff, cen, mu / avg)

    def _quality(
        self,
        pt: _Point,
        aff: tuple[np.ndarray, ...],
        cen: tuple[np.ndarray, ...],
        tau: float,
    ) -> Any:
        """IPOPT's quality function (2-norm squared, per entry) of the step ``aff + sigma cen``
        as a function of ``sigma``: the dual and primal infeasibilities scaled by
        ``(1 - alpha)^2``, plus the complementarity after the step to the boundary."""
        p = self.prob
        gaps = np.concatenate([(pt.w - p.lo)[p.has_l], (p.hi - pt.w)[p.has_u], pt.s])
        mults = np.concatenate([pt.zl, pt.zu, pt.v])

        def towards(step: tuple[np.ndarray, ...]) -> tuple[np.ndarray, np.ndarray]:
            dw, ds, _, dzl, dzu, dv = step[:6]
            primal = np.concatenate([dw[p.has_l], -dw[p.has_u], ds])
            return primal, np.concatenate([dzl, dzu, dv])

        (aff_p, aff_d), (cen_p, cen_d) = towards(aff), towards(cen)

        def q(sigma: float) -> float:
            d_p, d_d = aff_p + sigma * cen_p, aff_d + sigma * cen_d
            a_p, a_d = _to_boundary(gaps, d_p, tau), _to_boundary(mults, d_d, tau)
            prods = (gaps + a_p * d_p) * (mults + a_d * d_d)
            compl = float(np.mean(prods**2)) if prods.size else 0.0
            return (1.0 - a_d) ** 2 * self.dual_sq + (1.0 - a_p) ** 2 * self.primal_sq + compl

        return q

    def _line_search(
        self,
        pt: _Point,
        dw: np.ndarray,
        ds: np.ndarray,
        a_max: float,
        mu: float,
        phi0: float,
        dphi: float,
        theta: float,
        theta_max: float,
        theta_min: float,
        filt: list[tuple[float, float]],
    ) -> tuple[float, np.ndarray, np.ndarray] | None:
        """The filter line search's step: (alpha, w, s), or None below the smallest step; a
        rejected full step that raised the violation gets second-order corrections first."""
        p = self.prob
        bounds = (theta_max, theta_min)
        if dphi < 0.0:
            a_min = GAMMA_ALPHA * min(
                GAMMA_THETA,
                GAMMA_PHI * theta / -dphi,
                DELTA_SWITCH * theta**S_THETA / (-dphi) ** S_PHI,
            )
        else:
            a_min = GAMMA_ALPHA * GAMMA_THETA
        alpha = a_max
        first = True
        while alpha >= a_min:
            w_t, s_t = pt.w + alpha * dw, pt.s + alpha * ds
            w_t[p.fixed] = p.fixed_value
            ev = self._values(w_t)
            th, ph = self._theta(ev.g, s_t), self._phi(ev.f, w_t, s_t, mu)
            verdict = self._acceptable(th, ph, alpha, phi0, dphi, theta, theta_max, theta_min, filt)
            if verdict is not None:
                return alpha, w_t, s_t
            if first and self.step_context is not None and th >= theta:
                found = self._second_order(pt, alpha, ev, s_t, phi0, dphi, theta, mu, filt, bounds)
                if found is not None:
                    return found
            first = False
            alpha *= BACKTRACK
        return None

    def _acceptable(
        self,
        th: float,
        ph: float,
        alpha: float,
        phi0: float,
        dphi: float,
        theta: float,
        theta_max: float,
        theta_min: float,
        filt: list[tuple[float, float]],
    ) -> bool | None:
        """The filter's verdict on a trial point: True (accepted), None (rejected); an
        accepted h-type step augments the filter."""
        if not (th <= theta_max and math.isfinite(ph)):
            return None
        switching = dphi < 0.0 and alpha * (-dphi) ** S_PHI > DELTA_SWITCH * theta**S_THETA
        f_type = theta <= theta_min and switching
        if f_type:
            ok = ph <= phi0 + ETA_PHI * alpha * dphi
        else:
            ok = th <= (1.0 - GAMMA_THETA) * theta or ph <= phi0 - GAMMA_PHI * theta
        if not (ok and all(th < tf or ph < pf for tf, pf in filt)):
            return None
        if not f_type:
            filt.append(((1.0 - GAMMA_THETA) * theta, phi0 - GAMMA_PHI * theta))
        return True

    def _second_order(
        self,
        pt: _Point,
        alpha: float,
        ev: Any,
        s_t: np.ndarray,
        phi0: float,
        dphi: float,
        theta: float,
        mu: float,
        filt: list[tuple[float, float]],
        bounds: tuple[float, float],
    ) -> tuple[float, np.ndarray, np.ndarray] | None:
        """IPOPT's second-order correction of a rejected full step: the same KKT matrix with
        the rows' residuals ``alpha c(x) + c(x + alpha d)``, up to SOC_MAX times while the
        violation falls by SOC_KAPPA."""
        p = self.prob
        assert self.step_context is not None
        d, tau = self.step_context
        res = alpha * self.residual(d.g, pt.s) + self.residual(ev.g, s_t)
        theta_prev = self._theta(ev.g, s_t)
        for _ in range(SOC_MAX):
            try:
                dw, ds = self._step(pt, d, mu, res)[:2]
            except NotPositiveDefinite:
                return None
            dl, du = (pt.w - p.lo)[p.has_l], (p.hi - pt.w)[p.has_u]
            a_soc = min(
                _to_boundary(dl, dw[p.has_l], tau),
                _to_boundary(du, -dw[p.has_u], tau),
                _to_boundary(pt.s, ds, tau),
            )
            w_t, s_t = pt.w + a_soc * dw, pt.s + a_soc * ds
            w_t[p.fixed] = p.fixed_value
            ev = self._values(w_t)
            th, ph = self._theta(ev.g, s_t), self._phi(ev.f, w_t, s_t, mu)
            if self._acceptable(th, ph, alpha, phi0, dphi, theta, *bounds, filt) is not None:
                return a_soc, w_t, s_t
            if th > SOC_KAPPA * theta_prev:
                return None
            theta_prev = th
            res = a_soc * res + self.residual(ev.g, s_t)
        return None

    def _safeguard(self, pt: _Point, mu: float) -> None:
        """Keep each bound multiplier within KAPPA_SIGMA of mu / slack (IPOPT's (16))."""
        p = self.prob
        for z, gap in (
            (pt.zl, (pt.w - p.lo)[p.has_l]),
            (pt.zu, (p.hi - pt.w)[p.has_u]),
            (pt.v, pt.s),
        ):
            np.clip(z, mu / (KAPPA_SIGMA * gap), KAPPA_SIGMA * mu / gap, out=z)


def assembled_multipliers(
    prob: _Problem, point: _Point, fixed_multipliers: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(lam_g, lam_x)`` of an iterate (IPOPT's signs, stage layout): the rows' multipliers
    with the inequality rows' ``-v``, the bound multipliers ``-zl + zu`` and the fixed
    variables' (the reference of ``optimize/ipm_loop.c``'s ``multipliers``)."""
    lam_g = point.y.copy()
    lam_g[prob.ineq] = -point.v
    lam_x = np.zeros(prob.blocks.n_w)
    lam_x[prob.has_l] -= point.zl
    lam_x[prob.has_u] += point.zu
    lam_x[prob.fixed_vars] = fixed_multipliers
    return lam_g, lam_x


def _pushed_multipliers(
    prob: _Problem, duals: tuple[np.ndarray, np.ndarray], push: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(zl, zu, v): a warm start's bound and slack multipliers from its ``(lam_g, lam_x)``
    (stage layout, IPOPT's signs), each at least ``push`` (warm_start_mult_bound_push)."""
    lam_g, lam_x = duals
    zl = np.maximum(-lam_x[prob.has_l], push)
    zu = np.maximum(lam_x[prob.has_u], push)
    return zl, zu, np.maximum(-lam_g[prob.ineq], push)


def _combined(
    aff: tuple[np.ndarray, ...], cen: tuple[np.ndarray, ...], sigma: float
) -> tuple[np.ndarray, ...]:
    """The step ``aff + sigma cen`` (every part of a step is linear in ``mu``)."""
    return tuple(a + sigma * c for a, c in zip(aff, cen, strict=True))


def _golden(q: Any, up: float, q_up: float, lo: float, q_lo: float) -> float:
    """IPOPT's golden-section search for the minimiser of ``q`` on [lo, up] (``q_up``,
    ``q_lo``: the values at the ends, negative where not evaluated), at most SIGMA_STEPS
    sections, to SIGMA_TOL relative; an end wins if its value is below the best inside."""
    up_in, lo_in = up, lo
    m1, m2 = lo + GOLDEN * (up - lo), lo + (1.0 - GOLDEN) * (up - lo)
    q1, q2 = q(m1), q(m2)
    for _ in range(SIGMA_STEPS):
        if up - lo < SIGMA_TOL * up:
            break
        if q1 > q2:
            lo, q_lo, m1, q1 = m1, q1, m2, q2
            m2 = lo + (1.0 - GOLDEN) * (up - lo)
            q2 = q(m2)
        else:
            up, q_up, m2, q2 = m2, q2, m1, q1
            m1 = lo + GOLDEN * (up - lo)
            q1 = q(m1)
    sigma, best = (m1, q1) if q1 < q2 else (m2, q2)
    if up == up_in:
        end_q = q(up) if q_up < 0.0 else q_up
        if end_q < best:
            sigma = up
    elif lo == lo_in:
        end_q = q(lo) if q_lo < 0.0 else q_lo
        if end_q < best:
            sigma = lo
    return sigma


def _to_boundary(x: np.ndarray, dx: np.ndarray, tau: float) -> float:
    """Largest alpha in (0, 1] with x + alpha dx >= (1 - tau) x (x > 0)."""
    neg = dx < 0.0
    if not np.any(neg):
        return 1.0
    return float(min(1.0, np.min(-tau * x[neg] / dx[neg])))
