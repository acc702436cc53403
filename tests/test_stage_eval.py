"""The stage evaluations in C (optimize/stage_eval.c behind optimize/stage_eval.h) against
StageBlocks' (optimize/stage_blocks.py), and StageBlocks' sparse blocks against CasADi's dense
derivatives.

The C evaluator calls the same generated code as StageBlocks(in_c=True) and adds in the same
order, and CasADi's virtual machine does the same IEEE operations as that code
(starship_mj/cbuild.py's flags): so every output is compared bit for bit, at the iterates of a
real solve, on the seed structure (one segment size) and on a non-uniform mesh of two sizes
with every path row (ground clearance, glide slope, rate limits).
"""

from __future__ import annotations

import ctypes
from typing import Any

import casadi as ca
import numpy as np
import pytest
from test_plan import ALL_CASE, SEED

import optimize
from optimize import riccati_nlp, stage_blocks
from optimize.stage_blocks import StageBlocks
from optimize.stage_eval import CEvaluator, RicEvaluator

# CasADi's dense derivatives and the sparse blocks come from different graphs of one function
# (reverse-over-forward against jacobian-of-gradient orders), so they agree to rounding: the
# entries are O(1e3) at most, and 1e-9 relative of the largest is far above rounding.
DENSE_REL_TOL = 1e-9


def _captured(
    monkeypatch, scenario: Any, nodes: int, in_c: bool, refine: bool = False
) -> tuple[StageBlocks, list]:
    """The StageBlocks of a riccati solve of ``scenario`` (the refined mesh's with ``refine``)
    and some of the points (w, par, lam) its derivatives were taken at."""
    monkeypatch.setattr(riccati_nlp, "STAGE_FUNCTIONS_IN_C", in_c)
    # The spy below sees StageBlocks.derivatives: the C loop calls it through Python callbacks.
    monkeypatch.setattr(riccati_nlp, "IPM_EVALUATOR", "python")
    riccati_nlp.clear_cache()
    seen: list[tuple[StageBlocks, np.ndarray, np.ndarray, np.ndarray]] = []
    real = stage_blocks.StageBlocks.derivatives

    def spy(self: StageBlocks, w: np.ndarray, par: np.ndarray, lam: np.ndarray) -> Any:
        seen.append((self, w.copy(), par.copy(), lam.copy()))
        return real(self, w, par, lam)

    monkeypatch.setattr(stage_blocks.StageBlocks, "derivatives", spy)
    sol = optimize.solve(scenario, nodes=nodes, refine=refine, solver="riccati")
    monkeypatch.setattr(stage_blocks.StageBlocks, "derivatives", real)
    riccati_nlp.clear_cache()
    assert sol.solver == "riccati" and sol.success and sol.refined == refine
    blocks = seen[-1][0]
    mine = [s[1:] for s in seen if s[0] is blocks]
    return blocks, mine[:: max(1, len(mine) // 4)]


def _assert_same(a: Any, b: Any) -> None:
    assert a.f == b.f
    for name in ("g", "grad_f", "jt_y", "raw"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape and np.array_equal(x, y), name


@pytest.mark.parametrize(
    ("scenario", "nodes", "refine", "sizes"),
    [(SEED, 100, False, {4}), (ALL_CASE, 30, False, {3, 4}), (SEED, None, True, {4})],
    ids=["seed", "mixed", "seed-refined"],
)
def test_the_c_evaluator_is_stage_blocks_to_the_bit(
    monkeypatch, scenario, nodes, refine, sizes
) -> None:
    """At the iterates of a solve; the refined mesh's segments have unequal lengths."""
    blocks, points = _captured(monkeypatch, scenario, nodes, in_c=True, refine=refine)
    assert set(blocks.sizes) == sizes
    spacing = points[-1][1][-len(blocks.sizes) :] / np.array(blocks.sizes)  # length per point
    assert refine == (np.ptp(spacing) > 0.1 * np.max(spacing))  # the refined mesh is uneven
    ev = CEvaluator(blocks)
    vm = StageBlocks(*_rebuilt(blocks), in_c=False)  # CasADi's virtual machine
    for w, par, lam in points:
        ev.bind(par)
        want = blocks.derivatives(w, par, lam)
        want.raw = want.raw.copy()  # StageBlocks overwrites its raw on the next call
        _assert_same(ev.derivatives(w, lam), want)
        on_vm = vm.derivatives(w, par, lam)
        _assert_same(on_vm, want)
        got, ref = ev.values(w), blocks.values(w, par)
        assert got.f == ref.f and np.array_equal(got.g, ref.g)
        assert got.f == want.f and np.array_equal(got.g, want.g)  # values() = derivatives()'s


def _rebuilt(blocks: StageBlocks) -> tuple[dict[int, Any], Any, list[int], int, np.ndarray]:
    """The constructor arguments of ``blocks`` (its stage functions kept by _Group)."""
    return blocks.stage_funs, blocks.end_fun, blocks.sizes, blocks.n_x, blocks.eq


def test_the_evaluator_address_is_a_ric_evaluator(monkeypatch) -> None:
    """What a C caller gets: a ric_evaluator whose functions are the evaluator's."""
    blocks, points = _captured(monkeypatch, ALL_CASE, 30, in_c=False)
    w, par, lam = points[-1]
    ev = blocks.c_evaluator(par)  # what the interior point's C loop takes
    assert isinstance(ev, CEvaluator) and ev.pending is None
    c_ev = RicEvaluator.from_address(ev.address)
    f, g = np.zeros(1), np.zeros(blocks.n_g)
    ptr = lambda a: a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))  # noqa: E731
    assert c_ev.values(c_ev.ctx, ptr(w), ptr(f), ptr(g)) == 0
    ref = blocks.values(w, par)
    assert f[0] == ref.f and np.array_equal(g, ref.g)


def test_sparse_blocks_are_the_dense_derivatives(monkeypatch) -> None:
    """The Riccati blocks gathered from the structural nonzeros (zeros from raw's zero slot)
    are CasADi's dense Jacobians and Lagrangian Hessian of each stage and of the final state
    (H, AB, and the path rows' CD and GI), and J' lam and the gradient are the dense
    Jacobian's and the cost's."""
    blocks, points = _captured(monkeypatch, ALL_CASE, 30, in_c=False)
    w, par, lam = points[-1]
    d = blocks.derivatives(w, par, lam)
    fixed = np.zeros(blocks.n_w, dtype=bool)
    shape, gat, _ = blocks.gathers(fixed)
    got = {name: d.raw[gat[name]] for name in ("H", "AB", "CD", "GI")}
    at = {
        "H": np.cumsum(np.r_[0, shape.nz * shape.nz]),
        "AB": np.cumsum(np.r_[0, shape.nz[:-1] * blocks.n_x]),
        "CD": np.cumsum(np.r_[0, shape.ne * shape.nz]),
        "GI": np.cumsum(np.r_[0, shape.ni * shape.nz]),
    }
    n_fixed = par.size - len(blocks.sizes)
    start = np.concatenate([[0.0], np.cumsum(par[n_fixed:])])
    jt_y, grad = np.zeros(blocks.n_w), np.zeros(blocks.n_w)
    for k in range(len(blocks.sizes) + 1):
        nz, last = int(blocks.nz[k]), k == len(blocks.sizes)
        z = ca.SX.sym("z", nz)
        xn = ca.SX.sym("xn", blocks.n_x)
        if last:
            gap, cost = ca.SX(0, 1), ca.SX(0)
            path = blocks.end_fun(z, par[:n_fixed])
        else:
            gap, path, cost = blocks.stage_funs[blocks.sizes[k]](
                z[: blocks.n_x], z[blocks.n_x :], xn, par[:n_fixed], par[n_fixed + k], start[k]
            )
        rows = blocks.row0[k] + np.arange(gap.shape[0] + path.shape[0])
        lagrangian = cost + ca.dot(ca.DM(lam[rows]), ca.vertcat(gap, path))
        dense = ca.Function(
            "dense",
            [z, xn],
            [
                ca.densify(m)
                for m in (
                    ca.hessian(lagrangian, z)[0],
                    -ca.jacobian(gap, z),
                    ca.jacobian(path, z),
                    ca.gradient(ca.dot(ca.DM(lam[rows]), ca.vertcat(gap, path)), z),
                    ca.gradient(cost, z),
                )
            ],
        )
        zk = w[blocks.offset[k] : blocks.offset[k + 1]]
        xk = w[blocks.offset[k + 1] : blocks.offset[k + 1] + blocks.n_x] if not last else zk[:0]
        hess, ab, jac, jt, gr = (
            np.array(m) for m in dense(zk, np.zeros(blocks.n_x) if last else xk)
        )
        n_eqp = int(blocks.n_eq_path[k])
        want = {"H": hess, "AB": ab, "CD": jac[:n_eqp], "GI": jac[n_eqp:]}
        for name, ref in want.items():
            if name == "AB" and last:
                continue
            n_rows = ref.shape[0]
            mat = got[name][at[name][k] : at[name][k + 1]].reshape(n_rows, nz, order="F")
            scale = max(1.0, float(np.max(np.abs(ref), initial=0.0)))
            assert np.max(np.abs(mat - ref), initial=0.0) <= DENSE_REL_TOL * scale, (name, k)
        jt_y[blocks.offset[k] : blocks.offset[k + 1]] += jt.ravel()
        grad[blocks.offset[k] : blocks.offset[k + 1]] += gr.ravel()
        if not last:  # d gap / d x_{k+1} = I
            jt_y[blocks.offset[k + 1] : blocks.offset[k + 1] + blocks.n_x] += lam[
                rows[: blocks.n_x]
            ]
    for name, ref in (("jt_y", jt_y), ("grad_f", grad)):
        scale = max(1.0, float(np.max(np.abs(ref))))
        assert np.max(np.abs(getattr(d, name) - ref)) <= DENSE_REL_TOL * scale, name


def test_a_lent_evaluator_comes_back_bound_to_the_next_parameters(monkeypatch) -> None:
    """StageBlocks.lend_c_evaluator hands out the evaluator the last solve kept, bound to the
    new solve's parameters: the bits of a new evaluator's there, not the old parameters';
    two solves at once get two evaluators."""
    blocks, points = _captured(monkeypatch, ALL_CASE, 30, in_c=False)
    w, par, lam = points[-1]
    before = par.copy()
    before[-len(blocks.sizes) :] *= 1.1  # other segment lengths
    first = blocks.lend_c_evaluator(before)
    stale = first.derivatives(w, lam)
    other = blocks.lend_c_evaluator(par)  # while the first is lent
    assert other is not first
    blocks.keep_c_evaluator(other)
    blocks.keep_c_evaluator(first)
    again = blocks.lend_c_evaluator(par)
    assert again is first  # the last one kept
    got, want = again.derivatives(w, lam), CEvaluator(blocks, par).derivatives(w, lam)
    _assert_same(got, want)
    assert not np.array_equal(stale.g, want.g)  # the parameters matter: bind took
    blocks.keep_c_evaluator(object())  # not one of these blocks' evaluators: left alone
    assert blocks.lend_c_evaluator(par) is other
    blocks.keep_c_evaluator(other)
    # A kept evaluator lets go of its blocks (no cycle: the blocks go with their last user,
    # not at a later garbage collection inside someone's timed call); lent, it has them.
    assert other.blocks is None and blocks.lend_c_evaluator(par).blocks is blocks
