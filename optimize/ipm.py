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

import math
import time
from dataclasses import dataclass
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
# Adaptive barrier (IPOPT's adaptive_mu_*): the KKT error must fall below this factor of the
# largest of the last ADAPTIVE_REFS accepted ones, else a monotone phase starts at
# ADAPTIVE_MONOTONE_INIT times the average complementarity; mu never below tol * MU_MIN_FACTOR.
ADAPTIVE_KAPPA, ADAPTIVE_REFS, ADAPTIVE_MONOTONE_INIT, MU_MIN_FACTOR = 0.9999, 4, 0.8, 0.1
# Second-order corrections of a rejected full step (IPOPT's max_soc, kappa_soc).
SOC_MAX, SOC_KAPPA = 4, 0.99
# Inertia correction (first_hessian_perturbation, perturb_dec_fact, perturb_inc_fact(_first)).
DELTA_W0, KAPPA_W_MINUS, KAPPA_W_PLUS, KAPPA_W_PLUS_FIRST = 1e-4, 1.0 / 3.0, 8.0, 100.0
DELTA_W_MIN, DELTA_W_MAX = 1e-20, 1e40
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
    # "monotone" (IPOPT's Fiacco-McCormick update), or "adaptive": IPOPT's free mode (mu by
    # Mehrotra's probing each iteration) with its KKT-error globalisation (a monotone phase when
    # the error stalls). Adaptive takes 16 iterations on the seed's mesh where monotone takes 24,
    # but on the mass + rate + wind case it ends in another local optimum (docs/optimize.md).
    mu_strategy: str = "monotone"
    # Where the iteration runs: "python" (_Run, the reference) or "c" (optimize/ipm_loop.c, one
    # call per solve, the same algorithm; docs/optimize.md, "The iteration in C"). The adaptive
    # barrier exists in Python only: with it, "c" runs the Python loop (stats' "loop" says so).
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
        of every ``e`` entry in ``[g, 0]``."""
        to_row, e_src = [], []
        for k in range(self.shape.n_stages):
            first = blocks.row0[k] + (blocks.n_x if k < self.shape.n_stages - 1 else 0)
            n_eqp = int(blocks.n_eq_path[k])
            rows = np.arange(first, first + n_eqp)
            n_fix = int(self.shape.ne[k]) - n_eqp
            to_row += [rows, np.full(n_fix, -1)]
            e_src += [rows, np.full(n_fix, blocks.n_g)]
        self.mu_row = np.concatenate(to_row).astype(np.intp)
        self.e_src = np.concatenate(e_src).astype(np.intp)

    def _ineq_pattern(self, blocks: StageBlocks) -> None:
        """CSR pattern of the inequality rows' Jacobian (dense per stage block)."""
        rows, cols = [], []
        r0 = 0
        for k in range(self.shape.n_stages):
            ni, nz = int(self.shape.ni[k]), int(self.shape.nz[k])
            r, c = np.meshgrid(np.arange(ni), np.arange(nz))  # GI's column-major order
            rows.append(r0 + r.ravel())
            cols.append(blocks.offset[k] + c.ravel())
            r0 += ni
        rr, cc = np.concatenate(rows), np.concatenate(cols)
        coo = sps.coo_matrix((np.arange(rr.size, dtype=float), (rr, cc)), shape=(r0, blocks.n_w))
        csr = coo.tocsr()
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
        self.fixed = np.isfinite(lo) & (lo == hi)
        self.has_l = np.isfinite(lo) & ~self.fixed
        self.has_u = np.isfinite(hi) & ~self.fixed
        relax = BOUND_RELAX * np.maximum(1.0, np.abs(np.where(np.isfinite(lo), lo, 0.0)))
        self.lo = np.where(self.has_l, lo - relax, lo)
        relax = BOUND_RELAX * np.maximum(1.0, np.abs(np.where(np.isfinite(hi), hi, 0.0)))
        self.hi = np.where(self.has_u, hi + relax, hi)
        self.fixed_value = lo[self.fixed]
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

    def jac_ineq(self, gi: np.ndarray) -> Any:
        j = self.gi_csr.copy()
        j.data = gi[self.gi_perm]
        return j


class RiccatiSolver:
    """The interior-point method on one :class:`StageBlocks` structure (module docstring)."""

    def __init__(self, blocks: StageBlocks, options: IPMOptions) -> None:
        self.blocks = blocks
        self.options = options
        self._stats: dict[str, Any] = {}

    def stats(self) -> dict[str, Any]:
        """Of the last call: ``iter_count``, ``return_status``, ``success``, ``t_proc_total``
        (CPU seconds of the call), ``kkt_s`` (of it in the Riccati solves), ``eval_s`` (in the
        NLP evaluations), ``loop`` ("python" or "c": where the iteration ran)."""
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
    ) -> dict[str, Any]:
        del lbg, ubg  # the row bounds are the structure's (equalities, rows >= 0)
        as_vec = lambda v: np.asarray(v, dtype=float).ravel()  # noqa: E731
        prob = _Problem(self.blocks, as_vec(p), as_vec(lbx), as_vec(ubx), self.blocks.structures)
        if self.options.loop == "c" and self.options.mu_strategy == "monotone":
            w, s, y, zl, zu, v, fixed_multipliers, f, self._stats = ipm_c.solve(
                prob, self.options, C_CONSTANTS, as_vec(x0)
            )
            point = _Point(w, s, y, zl, zu, v)
        else:
            run = _Run(prob, self.options)
            point = run.solve(as_vec(x0))
            self._stats = {**run.stats, "loop": "python"}
            fixed_multipliers, f = run.fixed_multipliers, run.f
        lam_g = point.y.copy()
        lam_g[prob.ineq] = -point.v
        lam_x = np.zeros(self.blocks.n_w)
        lam_x[prob.has_l] -= point.zl
        lam_x[prob.has_u] += point.zu
        lam_x[prob.fixed_vars] = fixed_multipliers
        return {"x": point.w, "f": f, "lam_g": lam_g, "lam_x": lam_x}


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
        self.kkt_refs: list[float] = []
        self.kkt_error = self.compl_avg = 0.0
        self.step_context: tuple[Any, float] | None = None

    # -- the start ------------------------------------------------------------------------------

    def _start(self, w0: np.ndarray) -> _Point:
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
        if o.warm:  # bound multipliers on the central path of mu_init
            zl, zu, v = mu / (w - lo)[p.has_l], mu / (hi - w)[p.has_u], mu / s
        else:
            zl, zu, v = np.ones(int(p.has_l.sum())), np.ones(int(p.has_u.sum())), np.ones(s.size)
        return _Point(w, s, np.zeros(p.blocks.n_g), zl, zu, v)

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
        :attr:`kkt_error` and :attr:`compl_avg` are left for the adaptive barrier."""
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
        self.kkt_error = dual_inf**2 + primal**2 + compl**2
        self.compl_avg = float(np.mean(prods)) if prods.size else 0.0
        return e_mu, e_0

    # -- the Newton step ------------------------------------------------------------------------

    def residual(self, g: np.ndarray, s: np.ndarray) -> np.ndarray:
        """(n_g,): the rows' residuals, ``c_E`` and ``c_I + relax - s``."""
        r = g.copy()
        r[self.prob.ineq] += self.prob.row_relax - s
        return r

    def _step(
        self, pt: _Point, d: Any, mu: float, residual: np.ndarray | None = None
    ) -> tuple[np.ndarray, ...]:
        """(dw, ds, dy, dzl, dzu, dv, grad of the barrier objective) of the primal-dual step;
        ``residual`` replaces the rows' residuals at ``pt`` (a second-order correction)."""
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
        dw, pi, mu_rows = self._kkt(blocks)
        dw[p.fixed] = 0.0
        y_plus = np.zeros(p.blocks.n_g)
        y_plus[p.blocks.gap_rows] = pi
        on_row = p.mu_row >= 0
        y_plus[p.mu_row[on_row]] = mu_rows[on_row]
        self.fixed_step = mu_rows[~on_row]
        ds = jac_i @ dw + r_i
        dv = mu / pt.s - pt.v - sig_s * ds
        dzl = mu / dl - pt.zl - (pt.zl / dl) * dw[p.has_l]
        dzu = mu / du - pt.zu + (pt.zu / du) * dw[p.has_u]
        return dw, ds, y_plus - pt.y, dzl, dzu, dv, grad_b

    def _kkt(self, blocks: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The Riccati solve with IPOPT's inertia correction of delta_w."""
        t0 = time.process_time()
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
            return out
        finally:
            self.kkt_s += time.process_time() - t0

    # -- the iteration --------------------------------------------------------------------------

    def solve(self, w0: np.ndarray) -> _Point:
        p, o = self.prob, self.opt
        cpu0 = time.process_time()
        pt = self._start(w0)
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
            mu_new = self._barrier(pt, d, mu, e_mu)
            if mu_new != mu:
                mu, filt = mu_new, []
            if it >= o.max_iter:
                break
            if time.process_time() - cpu0 > o.max_cpu_s:
                status = "Maximum_CpuTime_Exceeded"
                break
            try:
                dw, ds, dy, dzl, dzu, dv, grad_b = self._step(pt, d, mu)
            except NotPositiveDefinite:
                status = "Error_In_Step_Computation"
                break
            tau = max(TAU_MIN, 1.0 - mu)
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
            found = self._line_search(
                pt, dw, ds, a_max, mu, phi0, dphi, theta, theta_max, theta_min, filt
            )
            if found is None:
                status = "Restoration_Failed"
                break
            alpha, w_t, s_t = found
            pt = _Point(
                w_t,
                s_t,
                pt.y + alpha * dy,
                pt.zl + a_z * dzl,
                pt.zu + a_z * dzu,
                pt.v + a_z * dv,
            )
            self.fixed_multipliers = self.fixed_multipliers + alpha * (
                self.fixed_step - self.fixed_multipliers
            )
            self._safeguard(pt, mu)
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

    def _barrier(self, pt: _Point, d: Any, mu: float, e_mu: float) -> float:
        """The barrier parameter of this iteration (module docstring; IPOPT's monotone update,
        or its adaptive free mode with the KKT-error globalisation)."""
        o = self.opt
        mu_min = o.tol * MU_MIN_FACTOR
        if self.free:
            refs = self.kkt_refs
            if refs and self.kkt_error > ADAPTIVE_KAPPA * max(refs):
                self.free = False  # stalled: a monotone phase from the average complementarity
                return max(mu_min, ADAPTIVE_MONOTONE_INIT * self.compl_avg)
            refs.append(self.kkt_error)
            del refs[:-ADAPTIVE_REFS]
            return max(mu_min, self._probing_mu(pt, d))
        while mu > mu_min and e_mu <= KAPPA_EPS * mu:
            if o.mu_strategy == "adaptive":  # the barrier problem is solved: free mode again
                self.free, self.kkt_refs = True, [self.kkt_error]
                return max(mu_min, self._probing_mu(pt, d))
            mu = max(mu_min, min(KAPPA_MU * mu, mu**THETA_MU))
            e_mu, _ = self._errors(pt, d, mu)
        return mu

    def _probing_mu(self, pt: _Point, d: Any) -> float:
        """Mehrotra's probing (IPOPT's mu_oracle probing): the affine step's (mu = 0) average
        complementarity after the fraction to the boundary, sigma = (its ratio to today's)^3."""
        p = self.prob
        avg = self.compl_avg
        if avg <= 0.0:
            return 0.0
        try:
            dw, ds, _, dzl, dzu, dv, _ = self._step(pt, d, 0.0)
        except NotPositiveDefinite:
            return avg * 0.1
        dl, du = (pt.w - p.lo)[p.has_l], (p.hi - pt.w)[p.has_u]
        a_p = min(
            _to_boundary(dl, dw[p.has_l], 1.0),
            _to_boundary(du, -dw[p.has_u], 1.0),
            _to_boundary(pt.s, ds, 1.0),
        )
        a_d = min(
            _to_boundary(pt.zl, dzl, 1.0),
            _to_boundary(pt.zu, dzu, 1.0),
            _to_boundary(pt.v, dv, 1.0),
        )
        prods = np.concatenate(
            [
                (dl + a_p * dw[p.has_l]) * (pt.zl + a_d * dzl),
                (du - a_p * dw[p.has_u]) * (pt.zu + a_d * dzu),
                (pt.s + a_p * ds) * (pt.v + a_d * dv),
            ]
        )
        sigma = min(1.0, max(0.0, float(np.mean(prods)) / avg)) ** 3
        return sigma * avg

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


def _to_boundary(x: np.ndarray, dx: np.ndarray, tau: float) -> float:
    """Largest alpha in (0, 1] with x + alpha dx >= (1 - tau) x (x > 0)."""
    neg = dx < 0.0
    if not np.any(neg):
        return 1.0
    return float(min(1.0, np.min(-tau * x[neg] / dx[neg])))
