"""The stage-ordered NLP's values and derivatives as the Riccati KKT solve's blocks.

:func:`optimize.stages.stage_nlp` writes one stage per LGR segment; its variables are contiguous
per stage (``z_k = [x_k; u_k]``, the last stage ``x_N`` alone), its rows too (gap rows, then the
stage's path rows: equality rows first, then inequality rows). Here each distinct segment size
``d`` gets one SX function of a stage's values, gradient, dense Jacobians and Lagrangian
Hessian, mapped over the stages of that size; gathers (index arrays built once) copy their
entries into the column-major blocks :func:`optimize.riccati.solve_kkt` takes.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from optimize.compiled import compiled_library, externals
from optimize.riccati import StageShape
from optimize.stage_eval import CEvaluator, Evaluation


class _Group:
    """The stages of one segment size: their mapped functions evaluated into fixed buffers
    (``casadi.Function.buffer``: no conversion of CasADi matrices), and their gathers."""

    def __init__(self, blocks: StageBlocks, fun: Any, d: int, in_c: bool) -> None:
        n_x = blocks.n_x
        self.stages = np.array([j for j, s in enumerate(blocks.sizes) if s == d])
        c = int(self.stages.size)
        self.nz = nz = n_x + int(fun.size1_in(1))
        values, derivs = _stage_derivatives(fun, d, n_x)
        self.functions = (values, derivs)  # one stage's, unmapped (the C evaluator's)
        # Their compiled library (the C evaluator's too), when in C.
        self.library = compiled_library([values, derivs]) if in_c else None
        if self.library is not None:
            values, derivs = externals(self.library, [values, derivs])
        values, derivs = values.map(c), derivs.map(c)
        self.n_path = n_path = int(values.size1_out(1))
        o, r0 = blocks.offset[self.stages], blocks.row0[self.stages]
        self.idx_z = o[:, None] + np.arange(nz)[None, :]
        self.idx_xn = blocks.offset[self.stages + 1][:, None] + np.arange(n_x)[None, :]
        self.idx_rows = r0[:, None] + np.arange(n_x + n_path)[None, :]
        n_fixed = blocks.n_fixed
        self.z, self.xn = np.zeros((c, nz)), np.zeros((c, n_x))
        self.fixed, self.seg, self.start = np.zeros((c, n_fixed)), np.zeros(c), np.zeros(c)
        self.lam = np.zeros((c, n_x + n_path))
        self.gap, self.path, self.cost = np.zeros((c, n_x)), np.zeros((c, n_path)), np.zeros(c)
        self.grad, self.jt = np.zeros((c, nz)), np.zeros((c, nz))
        # Each stage's structural nonzeros of AB, J, H (CasADi's column-major order) in raw.
        self.nonzero = {
            n: _nonzero_index(self.functions[1].sparsity_out(4 + i))
            for i, n in enumerate(("AB", "J", "H"))
        }
        self.at = {"AB": 0, "J": 0, "H": 0}
        self.counts = {n: c * int(np.sum(m >= 0)) for n, m in self.nonzero.items()}
        inputs = [self.z, self.xn, self.fixed, self.seg, self.start]
        self.values_buffer = _Bound(values, inputs, [self.gap, self.path, self.cost])
        self.derivs_fun = derivs
        self.derivs_buffer: _Bound | None = None

    def bind_raw(self, raw: np.ndarray) -> None:
        """Point the derivative outputs at their parts of ``raw`` (after ``at`` is set)."""
        parts = [raw[self.at[n] : self.at[n] + self.counts[n]] for n in ("AB", "J", "H")]
        inputs = [self.z, self.xn, self.fixed, self.seg, self.start, self.lam]
        outputs = [self.gap, self.path, self.cost, self.grad, *parts, self.jt]
        self.derivs_buffer = _Bound(self.derivs_fun, inputs, outputs)

    def load(self, w: np.ndarray, par: np.ndarray, n_fixed: int) -> None:
        self.z[:] = w[self.idx_z]
        self.xn[:] = w[self.idx_xn]
        self.fixed[:] = par[None, :n_fixed]
        seg = par[n_fixed:]
        self.seg[:] = seg[self.stages]
        self.start[:] = np.concatenate([[0.0], np.cumsum(seg)])[self.stages]


class _Bound:
    """A function's evaluation on fixed arrays (``casadi.Function.buffer``), which it keeps."""

    def __init__(self, fun: Any, inputs: list[np.ndarray], outputs: list[np.ndarray]) -> None:
        self.buffer, self.evaluate = fun.buffer()
        self.arrays = (inputs, outputs)
        for i, a in enumerate(inputs):
            self.buffer.set_arg(i, a.data)
        for i, a in enumerate(outputs):
            self.buffer.set_res(i, a.data)

    def __call__(self) -> None:
        self.evaluate()


def _nonzero_index(sparsity: Any) -> np.ndarray:
    """(rows, cols): each entry's index among the structural nonzeros, -1 where none."""
    index = np.full((sparsity.size1(), sparsity.size2()), -1, dtype=np.intp)
    rows, cols = sparsity.get_triplet()
    index[rows, cols] = np.arange(sparsity.nnz())
    return index


def _stage_derivatives(fun: Any, d: int, n_x: int) -> tuple[Any, Any]:
    """One stage's ``(z, x_next, fixed, seg_len, seg_start) -> (gap, path, cost)`` and, with the
    rows' multipliers ``lam`` too, ``-> (gap, path, cost, grad cost, -d gap/dz, d path/dz,
    Hessian of the Lagrangian, J' lam on z)``; the matrices sparse (their structural nonzeros
    only). Not merged (``cse``): that costs ~20 ms per structure's build, and gcc compiles
    the unmerged code as fast and as fast-running (docs/optimize.md, "The stage evaluations in
    C")."""
    nz = n_x + int(fun.size1_in(1))
    z = ca.SX.sym("z", nz)
    xn = ca.SX.sym("xn", n_x)
    fixed = ca.SX.sym("fixed", int(fun.size1_in(3)))
    seg_len, seg_start = ca.SX.sym("seg_len"), ca.SX.sym("seg_start")
    gap, path, cost = fun(z[:n_x], z[n_x:], xn, fixed, seg_len, seg_start)
    lam = ca.SX.sym("lam", n_x + path.shape[0])
    rows = ca.dot(lam, ca.vertcat(gap, path))
    hess = ca.hessian(cost + rows, z)[0]
    inputs = [z, xn, fixed, seg_len, seg_start]
    values = ca.Function(f"stage_values{d}", inputs, [gap, path, cost])
    outputs = [gap, path, cost, ca.gradient(cost, z), -ca.jacobian(gap, z)]
    outputs += [ca.jacobian(path, z), hess, ca.gradient(rows, z)]
    derivs = ca.Function(f"stage_derivs{d}", [*inputs, lam], outputs)
    return values, derivs


def _put(out: np.ndarray, starts: np.ndarray, blocks: np.ndarray) -> None:
    """Write ``blocks`` (count, ...), each flat, into ``out`` at ``starts`` (one slice where
    they follow each other, as the stages of one segment size mostly do)."""
    size = int(np.prod(blocks.shape[1:]))
    if starts.size and np.array_equal(starts, starts[0] + size * np.arange(starts.size)):
        out[starts[0] : starts[0] + size * starts.size] = blocks.ravel()
    else:
        out[starts[:, None] + np.arange(size)] = blocks.reshape(starts.size, size)


def _sequential_sum(values: np.ndarray) -> float:
    """The sum in index order (``np.sum`` sums pairwise): the C evaluator's order."""
    return float(np.add.accumulate(values)[-1]) if values.size else 0.0


class StageBlocks:
    """Values, derivatives and KKT blocks of one stage-ordered NLP structure.

    Parameters
    ----------
    stage_funs, end_fun
        :func:`optimize.stages.stage_functions` of the structure.
    sizes
        Segment sizes ``d_j`` (stage ``j``).
    n_x
        Stage state size.
    eq
        (n_g,) bool: which rows are equalities (the rest are ``>= 0`` rows).
    in_c
        Compile the stage functions to C (:func:`optimize.compiled.compiled_library`).
    """

    def __init__(
        self,
        stage_funs: dict[int, Any],
        end_fun: Any,
        sizes: list[int],
        n_x: int,
        eq: np.ndarray,
        in_c: bool = False,
    ) -> None:
        self.stage_funs, self.end_fun = stage_funs, end_fun
        self.n_x = n_x
        # The fixed parameters' count: the NLP's, then the stage physics vector
        # (optimize.stages.stage_functions); par is they, then the segment lengths.
        self.n_fixed = int(end_fun.size1_in(1))
        self.sizes = [int(d) for d in sizes]
        n_seg = len(self.sizes)
        n_u = [int(stage_funs[d].size1_in(1)) for d in self.sizes]
        self.nz = np.array([n_x + m for m in n_u] + [n_x])
        self.offset = np.concatenate([[0], np.cumsum(self.nz)]).astype(int)
        self.n_w = int(self.offset[-1])
        n_path = [int(stage_funs[d].size1_out(1)) for d in self.sizes]
        self.n_end = int(end_fun.size1_out(0))
        rows = [n_x + p for p in n_path] + [self.n_end]
        self.row0 = np.concatenate([[0], np.cumsum(rows)]).astype(int)
        self.n_g = int(self.row0[-1])
        self.eq = np.asarray(eq, dtype=bool)
        assert self.eq.size == self.n_g
        self.gap_rows = (self.row0[:n_seg, None] + np.arange(n_x)).ravel()
        self.ineq_rows = np.flatnonzero(~self.eq)
        # Per stage (counts by differences of the running count of equality rows): its first
        # path row, after its gap rows (the last stage has none).
        self.path0 = first = self.row0[:-1] + np.where(np.arange(n_seg + 1) < n_seg, n_x, 0)
        n_eq_before = np.concatenate([[0], np.cumsum(self.eq)])
        self.n_eq_path = n_eq_before[self.row0[1:]] - n_eq_before[first]
        self.n_ineq = np.diff(self.row0) - (
            n_eq_before[self.row0[1:]] - n_eq_before[self.row0[:-1]]
        )
        # Stage rows: equalities first, then inequalities.
        in_front = n_eq_before[first + self.n_eq_path] - n_eq_before[first]
        assert np.array_equal(in_front, self.n_eq_path), "equality after an inequality row"
        self.groups = [_Group(self, stage_funs[d], d, in_c) for d in sorted(set(self.sizes))]
        self._end_functions(end_fun, in_c)
        at = 0
        for grp in self.groups:
            for name in ("AB", "J", "H"):
                grp.at[name] = at
                at += grp.counts[name]
        self.end_at = {"J": at, "H": at + self._end_counts["J"]}
        at += self._end_counts["J"] + self._end_counts["H"]
        self._zero_at, self._one_at = at, at + 1
        self.raw = np.zeros(at + 2)
        self.raw[self._one_at] = 1.0
        for grp in self.groups:
            grp.bind_raw(self.raw)
        end_parts = [
            self.raw[self.end_at["J"] : self.end_at["H"]],
            self.raw[self.end_at["H"] : at],
        ]
        self._end_derivs = _Bound(
            self._end_derivs_fun,
            [self.x_end, self.fixed_end, self.lam_end],
            [self.path_end, *end_parts, self.jt_end],
        )
        self._gathers: dict[bytes, tuple[StageShape, dict[str, np.ndarray], np.ndarray]] = {}
        # What a solver derives per set of fixed variables (optimize.ipm), shared by its solvers.
        self.structures: dict[bytes, Any] = {}
        # C evaluators no solve holds (lend_c_evaluator): one per concurrent solve, reused.
        self._idle_evaluators: list[CEvaluator] = []

    def _end_functions(self, fun: Any, in_c: bool) -> None:
        n_x = self.n_x
        x = ca.SX.sym("x", n_x)
        fixed = ca.SX.sym("fixed", self.n_fixed)
        path = fun(x, fixed)
        lam = ca.SX.sym("lam", path.shape[0])
        rows = ca.dot(lam, path)
        hess = ca.hessian(rows, x)[0]
        values = ca.Function("end_values", [x, fixed], [path])
        outputs = [path, ca.jacobian(path, x), hess, ca.gradient(rows, x)]
        derivs = ca.Function("end_derivs", [x, fixed, lam], outputs)
        self.end_functions = (values, derivs)  # the C evaluator's
        self._end_nonzero = {
            "J": _nonzero_index(derivs.sparsity_out(1)),
            "H": _nonzero_index(derivs.sparsity_out(2)),
        }
        self._end_counts = {n: int(np.sum(m >= 0)) for n, m in self._end_nonzero.items()}
        self.end_library = compiled_library([values, derivs]) if in_c else None
        if self.end_library is not None:
            values, derivs = externals(self.end_library, [values, derivs])
        self.x_end, self.fixed_end = np.zeros(n_x), np.zeros(self.n_fixed)
        self.lam_end, self.path_end = np.zeros(self.n_end), np.zeros(self.n_end)
        self.jt_end = np.zeros(n_x)
        self._end_values = _Bound(values, [self.x_end, self.fixed_end], [self.path_end])
        self._end_derivs_fun = derivs

    def c_evaluator(self, par: np.ndarray) -> Any:
        """The C evaluator of these blocks bound to ``par``
        (:class:`optimize.stage_eval.CEvaluator`: the compiled stage functions called from C,
        compiled on first use; the interior point's C loop borrows one through
        :meth:`lend_c_evaluator` instead)."""
        return CEvaluator(self, par)

    def lend_c_evaluator(self, par: np.ndarray) -> CEvaluator:
        """A C evaluator of these blocks bound to ``par`` for one solve: one the last solve
        handed back (:meth:`keep_c_evaluator`), else a new one (~0.05 ms a solve less). Its
        scratch carries nothing from one evaluation to the next (every output is written
        before it is read) and :meth:`CEvaluator.bind` rewrites every parameter, so a reused
        one evaluates the same bits as a new one. Concurrent solves each get their own."""
        try:
            ev = self._idle_evaluators.pop()  # atomic: two solves never get the same one
        except IndexError:
            return CEvaluator(self, par)
        ev.blocks = self
        ev.bind(par)
        return ev

    def keep_c_evaluator(self, ev: Any) -> None:
        """Keep ``ev`` for the next :meth:`lend_c_evaluator` once its solve is over (a C
        evaluator of these blocks; anything else is left alone). A kept one holds no
        reference to the blocks until lent again: no cycle, so the blocks still go as soon as
        their last user lets go (a cycle waits for the garbage collector, whose pass over a
        structure's CasADi graphs then lands inside someone's timed call)."""
        if isinstance(ev, CEvaluator) and ev.blocks is self:
            ev.blocks = None
            self._idle_evaluators.append(ev)

    def ready_c_evaluator(self) -> None:
        """Have a C evaluator of these blocks at hand for the next :meth:`lend_c_evaluator`
        (its libraries compiled or found, loaded): a machine that cannot build them fails here,
        before any solve (:class:`~starship_mj.errors.EnvironmentFailure`)."""
        if not self._idle_evaluators:
            self.keep_c_evaluator(CEvaluator(self))

    def gathers(self, fixed: np.ndarray) -> tuple[StageShape, dict[str, np.ndarray], np.ndarray]:
        """The Riccati shape, the index in ``raw`` of every entry of ``H``, ``AB``, ``CD`` and
        ``GI``, and the variables of the fixed rows (in ``mu``'s order, after each stage's
        path equalities), for this set of fixed variables (cached by it)."""
        key = np.packbits(fixed).tobytes()
        if key not in self._gathers:
            self._gathers[key] = self._make_gathers(fixed)
        return self._gathers[key]

    def _make_gathers(
        self, fixed: np.ndarray
    ) -> tuple[StageShape, dict[str, np.ndarray], np.ndarray]:
        n_stages = len(self.sizes) + 1
        nz, n_x = self.nz, self.n_x
        fixed_vars = np.flatnonzero(fixed)  # stage by stage, as each stage's mu rows take them
        stage_of = np.searchsorted(self.offset, fixed_vars, side="right") - 1
        n_fix = np.bincount(stage_of, minlength=n_stages)
        ne = self.n_eq_path + n_fix
        # Each stage's block of each output: nz_k lines (one per column) of this many entries.
        width = {
            "H": nz,
            "AB": np.append(np.full(n_stages - 1, n_x), 0),
            "CD": ne,
            "GI": self.n_ineq,
        }
        at = {n: np.concatenate([[0], np.cumsum(nz * w)]).astype(int) for n, w in width.items()}
        idx = {n: np.empty(int(a[-1]), dtype=np.intp) for n, a in at.items()}
        for stages, nonzero, first, per_stage in self._stage_kinds():
            counts = zip(self.n_eq_path[stages], self.n_ineq[stages], strict=True)
            for n_eqp, n_in in sorted(set(counts)):
                ks = stages[(self.n_eq_path[stages] == n_eqp) & (self.n_ineq[stages] == n_in)]
                pos = np.searchsorted(stages, ks)  # each stage's place in its group
                rows = {"H": ("H", np.arange(nz[ks[0]])), "AB": ("AB", np.arange(n_x))}
                rows |= {"CD": ("J", np.arange(n_eqp)), "GI": ("J", n_eqp + np.arange(n_in))}
                for name, (out, rws) in rows.items():
                    if out not in nonzero:  # the final state: no dynamics
                        continue
                    # (stages, nz, rows): index in raw, one line per column; zeros: zero slot.
                    entry = np.ascontiguousarray(nonzero[out][rws, :].T)
                    one = np.where(entry >= 0, first[out] + entry, self._zero_at)
                    lines = one + (pos * per_stage[out])[:, None, None] * (entry >= 0)
                    plain = n_fix[ks] == 0 if name == "CD" else np.ones(ks.size, dtype=bool)
                    _put(idx[name], at[name][ks[plain]], lines[plain])
                    for k, block in zip(ks[~plain], lines[~plain], strict=True):
                        # Its equality rows, then a unit column per fixed variable (its mu row).
                        local = fixed_vars[stage_of == k] - self.offset[k]
                        unit = np.where(
                            np.arange(block.shape[0])[:, None] == local[None, :],
                            self._one_at,
                            self._zero_at,
                        )
                        idx[name][at[name][k] : at[name][k + 1]] = np.hstack([block, unit]).ravel()
        shape = StageShape.of([n_x] * n_stages, nz - n_x, ne, self.n_ineq)
        return shape, idx, fixed_vars.astype(np.intp)

    def _stage_kinds(self) -> list[tuple[np.ndarray, dict, dict, dict]]:
        """Per set of stages evaluated together (each segment size's group, then the final
        state): its stages, the nonzero index of each output, each output's first entry in
        ``raw`` and its entries per stage."""
        kinds = []
        for grp in self.groups:
            per_stage = {n: grp.counts[n] // grp.stages.size for n in grp.counts}
            kinds.append((grp.stages, grp.nonzero, grp.at, per_stage))
        end = np.array([len(self.sizes)])
        kinds.append((end, self._end_nonzero, self.end_at, {"J": 0, "H": 0}))
        return kinds

    # -- evaluations ------------------------------------------------------------------------------

    def _load_end(self, w: np.ndarray, par: np.ndarray) -> None:
        self.x_end[:] = w[self.offset[-2] :]
        self.fixed_end[:] = par[: self.n_fixed]

    def values(self, w: np.ndarray, par: np.ndarray) -> Evaluation:
        """f and g at ``w`` (stage layout)."""
        g = np.empty(self.n_g)
        f = 0.0
        for grp in self.groups:
            grp.load(w, par, self.n_fixed)
            grp.values_buffer()
            f += _sequential_sum(grp.cost)
            g[grp.idx_rows[:, : self.n_x]] = grp.gap
            g[grp.idx_rows[:, self.n_x :]] = grp.path
        self._load_end(w, par)
        self._end_values()
        g[self.row0[-2] :] = self.path_end
        return Evaluation(f, g)

    def derivatives(self, w: np.ndarray, par: np.ndarray, lam: np.ndarray) -> Evaluation:
        """Values, gradient, ``J' lam`` and the derivative entries (:attr:`raw`, overwritten by
        the next call) at ``w`` with the rows' multipliers ``lam`` (n_g) in the Hessian."""
        g = np.empty(self.n_g)
        grad = np.zeros(self.n_w)
        jt_y = np.zeros(self.n_w)
        f = 0.0
        n_x = self.n_x
        for grp in self.groups:
            grp.load(w, par, self.n_fixed)
            grp.lam[:] = lam[grp.idx_rows]
            assert grp.derivs_buffer is not None
            grp.derivs_buffer()
            f += _sequential_sum(grp.cost)
            g[grp.idx_rows[:, :n_x]] = grp.gap
            g[grp.idx_rows[:, n_x:]] = grp.path
            grad[grp.idx_z] = grp.grad
            # J' lam: each stage's rows on z_k, and its gap rows' lam on x_{k+1} (d gap/dx' = I).
            # Each entry gets at most two terms, so their order does not matter.
            jt_y[grp.idx_z] += grp.jt
            jt_y[grp.idx_xn] += grp.lam[:, :n_x]
        self._load_end(w, par)
        self.lam_end[:] = lam[self.row0[-2] :]
        self._end_derivs()
        g[self.row0[-2] :] = self.path_end
        jt_y[self.offset[-2] :] += self.jt_end
        return Evaluation(f, g, grad, jt_y, self.raw)
