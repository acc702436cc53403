"""The stage-ordered NLP's values and derivatives as the Riccati KKT solve's blocks.

:func:`optimize.stages.stage_nlp` writes one stage per LGR segment; its variables are contiguous
per stage (``z_k = [x_k; u_k]``, the last stage ``x_N`` alone), its rows too (gap rows, then the
stage's path rows: equality rows first, then inequality rows). Here each distinct segment size
``d`` gets one SX function of a stage's values, gradient, dense Jacobians and Lagrangian
Hessian, mapped over the stages of that size; gathers (index arrays built once) copy their
entries into the column-major blocks :func:`optimize.riccati.solve_kkt` takes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from optimize.compiled import compiled
from optimize.riccati import StageShape
from optimize.transcription import PARAM_NAMES


@dataclass
class _Group:
    """The stages of one segment size: their mapped functions and where their entries go."""

    stages: np.ndarray  # stage indices
    nz: int
    n_path: int
    values: Any  # mapped (z, xn, fixed, seg_len, seg_start) -> (gap, path, cost)
    derivs: Any  # mapped (..., lam) -> (gap, path, cost, grad, AB, Jpath, hess)


@dataclass
class Evaluation:
    """One evaluation of the NLP at a point (stage layout)."""

    f: float
    g: np.ndarray  # (n_g,)
    grad_f: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (n_w,)
    jt_y: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (n_w,) J' lam
    raw: np.ndarray = field(default_factory=lambda: np.zeros(0))  # the gathers' source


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
        Compile the stage functions to C (:func:`optimize.compiled.compiled`).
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
        self.n_x = n_x
        self.sizes = [int(d) for d in sizes]
        n_seg = len(self.sizes)
        n_u = [int(stage_funs[d].size1_in(1)) for d in self.sizes]
        self.nz = np.array([n_x + m for m in n_u] + [n_x])
        self.offset = np.concatenate([[0], np.cumsum(self.nz)]).astype(int)
        self.n_w = int(self.offset[-1])
        n_path = [int(stage_funs[d].size1_out(1)) for d in self.sizes]
        n_end = int(end_fun.size1_out(0))
        rows = [n_x + p for p in n_path] + [n_end]
        self.row0 = np.concatenate([[0], np.cumsum(rows)]).astype(int)
        self.n_g = int(self.row0[-1])
        self.eq = np.asarray(eq, dtype=bool)
        assert self.eq.size == self.n_g
        self.gap_rows = np.concatenate(
            [np.arange(self.row0[k], self.row0[k] + n_x) for k in range(n_seg)]
        )
        self.ineq_rows = np.flatnonzero(~self.eq)
        self.eq_path_rows = np.setdiff1d(np.flatnonzero(self.eq), self.gap_rows)
        self.n_eq_path = np.array(
            [int(np.sum(self.eq[self.row0[k] + (n_x if k < n_seg else 0) : self.row0[k + 1]]))
             for k in range(n_seg + 1)]
        )
        self.n_ineq = np.array(
            [int(np.sum(~self.eq[self.row0[k] : self.row0[k + 1]])) for k in range(n_seg + 1)]
        )
        for k in range(n_seg + 1):  # stage rows: equalities first, then inequalities
            first = self.row0[k] + (n_x if k < n_seg else 0)
            stage_eq = self.eq[first : self.row0[k + 1]]
            assert not np.any(stage_eq[self.n_eq_path[k] :]), "equality after an inequality row"
        self.groups = [
            self._group(stage_funs[d], d, n_x, in_c) for d in sorted(set(self.sizes))
        ]
        self.end = self._end(end_fun, n_x, in_c)
        self._layout_raw()
        self._gathers: dict[bytes, tuple[StageShape, dict[str, np.ndarray], np.ndarray]] = {}

    def _group(self, fun: Any, d: int, n_x: int, in_c: bool) -> _Group:
        stages = np.array([j for j, s in enumerate(self.sizes) if s == d])
        nz = n_x + int(fun.size1_in(1))
        z = ca.SX.sym("z", nz)
        xn = ca.SX.sym("xn", n_x)
        fixed = ca.SX.sym("fixed", len(PARAM_NAMES))
        seg_len, seg_start = ca.SX.sym("seg_len"), ca.SX.sym("seg_start")
        gap, path, cost = fun(z[:n_x], z[n_x:], xn, fixed, seg_len, seg_start)
        lam = ca.SX.sym("lam", n_x + path.shape[0])
        lagrangian = cost + ca.dot(lam, ca.vertcat(gap, path))
        hess, grad_l = ca.hessian(lagrangian, z)
        del grad_l
        inputs = [z, xn, fixed, seg_len, seg_start]
        values = ca.Function(f"stage_values{d}", inputs, [gap, path, cost])
        derivs = ca.Function(
            f"stage_derivs{d}",
            [*inputs, lam],
            [
                gap,
                path,
                cost,
                ca.gradient(cost, z),
                ca.densify(-ca.jacobian(gap, z)),
                ca.densify(ca.jacobian(path, z)),
                ca.densify(hess),
            ],
        )
        if in_c:
            values, derivs = compiled(values), compiled(derivs)
        count = int(stages.size)
        return _Group(stages, nz, int(path.shape[0]), values.map(count), derivs.map(count))

    def _end(self, fun: Any, n_x: int, in_c: bool) -> tuple[Any, Any]:
        x = ca.SX.sym("x", n_x)
        fixed = ca.SX.sym("fixed", len(PARAM_NAMES))
        path = fun(x, fixed)
        lam = ca.SX.sym("lam", path.shape[0])
        hess = ca.hessian(ca.dot(lam, path), x)[0]
        values = ca.Function("end_values", [x, fixed], [path])
        derivs = ca.Function(
            "end_derivs",
            [x, fixed, lam],
            [path, ca.densify(ca.jacobian(path, x)), ca.densify(hess)],
        )
        if in_c:
            values, derivs = compiled(values), compiled(derivs)
        return values, derivs

    # -- where each derivative output lies in the raw vector ------------------------------------

    def _layout_raw(self) -> None:
        """Offsets of every group's outputs in :attr:`Evaluation.raw` (C order of each matrix)."""
        at = 0
        self._raw_at: list[dict[str, int]] = []
        for grp in self.groups:
            c = int(grp.stages.size)
            shapes = {
                "AB": self.n_x * c * grp.nz,
                "J": grp.n_path * c * grp.nz,
                "H": grp.nz * c * grp.nz,
            }
            offs = {}
            for name, count in shapes.items():
                offs[name] = at
                at += count
            self._raw_at.append(offs)
        n_end = int(self.n_ineq[-1] + self.n_eq_path[-1])
        self._end_at = {"J": at, "H": at + n_end * self.n_x}
        at += n_end * self.n_x + self.n_x * self.n_x
        self._zero_at, self._one_at = at, at + 1
        self.raw_size = at + 2

    def _stage_index(self, k: int) -> tuple[int, int]:
        """(group number, position in the group) of stage ``k < N``."""
        for gi, grp in enumerate(self.groups):
            hit = np.flatnonzero(grp.stages == k)
            if hit.size:
                return gi, int(hit[0])
        raise IndexError(k)

    def _entry(self, k: int, name: str, row: int, col: int) -> int:
        """Raw index of entry (row, col) of stage ``k``'s output ``name`` ("AB", "J", "H")."""
        if k == len(self.sizes):
            ncols = self.n_x
            return self._end_at[name] + row * ncols + col
        gi, pos = self._stage_index(k)
        grp = self.groups[gi]
        ncols = int(grp.stages.size) * grp.nz
        return self._raw_at[gi][name] + row * ncols + pos * grp.nz + col

    def gathers(self, fixed: np.ndarray) -> tuple[StageShape, dict[str, np.ndarray], np.ndarray]:
        """The Riccati shape, the raw-vector index of every entry of ``H``, ``AB``, ``CD`` and
        ``GI``, and the variables of the fixed rows (in ``mu``'s order after each stage's path
        equalities), for this set of fixed variables (cached by it)."""
        key = np.packbits(fixed).tobytes()
        if key not in self._gathers:
            self._gathers[key] = self._make_gathers(fixed)
        return self._gathers[key]

    def _make_gathers(
        self, fixed: np.ndarray
    ) -> tuple[StageShape, dict[str, np.ndarray], np.ndarray]:
        n_stages = len(self.sizes) + 1
        nz = self.nz
        idx: dict[str, list[int]] = {"H": [], "AB": [], "CD": [], "GI": []}
        fixed_vars: list[int] = []
        ne = []
        for k in range(n_stages):
            m = int(nz[k])
            local_fixed = np.flatnonzero(fixed[self.offset[k] : self.offset[k + 1]])
            fixed_vars += [int(self.offset[k] + i) for i in local_fixed]
            n_eqp, n_in = int(self.n_eq_path[k]), int(self.n_ineq[k])
            ne.append(n_eqp + local_fixed.size)
            for col in range(m):
                idx["H"] += [self._entry(k, "H", r, col) for r in range(m)]
                if k < n_stages - 1:
                    idx["AB"] += [self._entry(k, "AB", r, col) for r in range(self.n_x)]
                for r in range(n_eqp):
                    idx["CD"].append(self._entry(k, "J", r, col))
                for i in local_fixed:
                    idx["CD"].append(self._one_at if col == i else self._zero_at)
                idx["GI"] += [self._entry(k, "J", n_eqp + r, col) for r in range(n_in)]
        shape = StageShape.of([self.n_x] * n_stages, nz - self.n_x, ne, self.n_ineq)
        gathers = {k: np.array(v, dtype=np.intp) for k, v in idx.items()}
        return shape, gathers, np.array(fixed_vars, dtype=np.intp)

    # -- evaluations ------------------------------------------------------------------------------

    def _stage_inputs(self, grp: _Group, w: np.ndarray, par: np.ndarray) -> list[np.ndarray]:
        o = self.offset
        z = np.stack([w[o[k] : o[k + 1]] for k in grp.stages], axis=1)
        xn = np.stack([w[o[k + 1] : o[k + 1] + self.n_x] for k in grp.stages], axis=1)
        fixed = np.tile(par[: len(PARAM_NAMES)][:, None], (1, grp.stages.size))
        seg = par[len(PARAM_NAMES) :]
        starts = np.concatenate([[0.0], np.cumsum(seg)])
        return [z, xn, fixed, seg[grp.stages][None, :], starts[grp.stages][None, :]]

    def values(self, w: np.ndarray, par: np.ndarray) -> Evaluation:
        """f and g at ``w`` (stage layout)."""
        g = np.empty(self.n_g)
        f = 0.0
        for grp in self.groups:
            gap, path, cost = grp.values(*self._stage_inputs(grp, w, par))
            f += float(np.sum(cost))
            self._put_rows(g, grp, np.asarray(gap), np.asarray(path))
        x_end = w[self.offset[-2] :]
        g[self.row0[-2] :] = np.asarray(self.end[0](x_end, par[: len(PARAM_NAMES)])).ravel()
        return Evaluation(f, g)

    def _put_rows(self, g: np.ndarray, grp: _Group, gap: np.ndarray, path: np.ndarray) -> None:
        rows = np.vstack([gap, path])  # (n_x + n_path, count)
        for pos, k in enumerate(grp.stages):
            g[self.row0[k] : self.row0[k + 1]] = rows[:, pos]

    def derivatives(self, w: np.ndarray, par: np.ndarray, lam: np.ndarray) -> Evaluation:
        """Values, gradient, ``J' lam`` and the raw derivative entries at ``w`` with the row
        multipliers ``lam`` (n_g) in the Hessian (objective factor 1)."""
        g = np.empty(self.n_g)
        grad = np.zeros(self.n_w)
        jt_y = np.zeros(self.n_w)
        raw = np.empty(self.raw_size)
        raw[self._zero_at], raw[self._one_at] = 0.0, 1.0
        f = 0.0
        o, n_x = self.offset, self.n_x
        for grp, at in zip(self.groups, self._raw_at, strict=True):
            c, nz = int(grp.stages.size), grp.nz
            lam_g = np.stack([lam[self.row0[k] : self.row0[k + 1]] for k in grp.stages], axis=1)
            out = grp.derivs(*self._stage_inputs(grp, w, par), lam_g)
            gap, path, cost, gr, ab, jp, hs = (np.asarray(v) for v in out)
            f += float(np.sum(cost))
            self._put_rows(g, grp, gap, path)
            raw[at["AB"] : at["AB"] + ab.size] = ab.ravel()
            raw[at["J"] : at["J"] + jp.size] = jp.ravel()
            raw[at["H"] : at["H"] + hs.size] = hs.ravel()
            # J' lam per stage: -AB' lam_gap + Jpath' lam_path on z_k, + lam_gap on x_{k+1}.
            ab3 = ab.reshape(n_x, c, nz)
            jp3 = jp.reshape(grp.n_path, c, nz)
            jt = -np.einsum("rcz,rc->cz", ab3, lam_g[:n_x]) + np.einsum(
                "rcz,rc->cz", jp3, lam_g[n_x:]
            )
            for pos, k in enumerate(grp.stages):
                grad[o[k] : o[k + 1]] = gr[:, pos]
                jt_y[o[k] : o[k + 1]] += jt[pos]
                jt_y[o[k + 1] : o[k + 1] + n_x] += lam_g[:n_x, pos]
        x_end = w[o[-2] :]
        lam_end = lam[self.row0[-2] :]
        path, jend, hend = (
            np.asarray(v) for v in self.end[1](x_end, par[: len(PARAM_NAMES)], lam_end)
        )
        g[self.row0[-2] :] = path.ravel()
        raw[self._end_at["J"] : self._end_at["J"] + jend.size] = jend.ravel()
        raw[self._end_at["H"] : self._end_at["H"] + hend.size] = hend.ravel()
        jt_y[o[-2] :] += jend.T @ lam_end
        return Evaluation(f, g, grad, jt_y, raw)
