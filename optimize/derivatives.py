"""Exact first and second derivatives of the transcription, assembled from per-point blocks.

CasADi's generic AD of the mapped dynamics either builds slowly (SX: one big expression graph,
coloured Jacobian/Hessian) or evaluates slowly (MX: one directional sweep of the whole map per
colour). The structure is known, though: each collocation defect depends on its own point's
state and control through ``f`` (an n_states x (n_states + N_CONTROLS) block), on the segment's states through the constant
LGR matrix D, and on t_f (one column). So one small SX function gives, per point, ``f``, its
Jacobian nonzeros and the nonzeros of the Hessian of ``lambda . f``; it is mapped over the points
and the nonzeros are placed into fixed sparsity patterns computed once with NumPy. The cost and
the path constraints are cheap and left to CasADi's AD.

The functions returned are what ``ca.nlpsol`` accepts as ``jac_g`` and ``hess_lag``
(``[x, p] -> [g, jac_g_x]`` and ``[x, p, lam_f, lam_g] -> [triu_hess_gamma_x_x]``).
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from starship_mj.physics import N_CONTROLS


def point_function(f_point: Any, xs: np.ndarray, us: np.ndarray) -> tuple[Any, Any, Any]:
    """SX function ``(x_s(n), u_s(2), lam(n)) -> (F, dF nz, grad(lam.F), triu hess(lam.F) nz)``.

    ``F = f(xs * x_s, us * u_s) / xs`` is the scaled dynamics, n = ``len(xs)`` states. Returns
    the function and the sparsity patterns of ``dF/dz`` (n x n_z) and of ``triu(d2(lam.F)/dz2)``
    (n_z x n_z), n_z = n + 2, with ``z = (x_s, u_s)``.
    """
    n_st = len(xs)
    xsym = ca.SX.sym("x", n_st)
    usym = ca.SX.sym("u", N_CONTROLS)
    lam = ca.SX.sym("lam", n_st)
    z = ca.vertcat(xsym, usym)
    f_scaled: Any = f_point(xsym * ca.DM(xs), usym * ca.DM(us)) / ca.DM(xs)
    jac: Any = ca.jacobian(f_scaled, z)
    lf = ca.dot(lam, f_scaled)
    hess, grad = ca.hessian(lf, z)
    hess_u: Any = ca.triu(hess)
    fun = ca.Function(
        "point",
        [xsym, usym, lam],
        [f_scaled, ca.vertcat(*jac.nonzeros()), grad, ca.vertcat(*hess_u.nonzeros())],
    )
    return fun, jac.sparsity(), hess_u.sparsity()


def place(n_rows: int, n_cols: int, rows: np.ndarray, cols: np.ndarray, nz: Any) -> Any:
    """Sparse MX matrix with ``nz[k]`` at ``(rows[k], cols[k])`` (unique positions)."""
    order = np.lexsort((rows, cols))  # compressed-column order: by column, then row
    sp = ca.Sparsity.triplet(n_rows, n_cols, rows[order].tolist(), cols[order].tolist())
    return ca.MX(sp, nz[order.tolist()])


def _triplets(sp: ca.Sparsity) -> tuple[np.ndarray, np.ndarray]:
    rows, cols = sp.get_triplet()
    return np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64)


def dynamics_blocks(
    fun: Any,
    jac_sp: ca.Sparsity,
    hess_sp: ca.Sparsity,
    n: int,
    n_x: int,
    n_w: int,
    n_g: int,
    x_scaled: Any,
    u_scaled: Any,
    c: Any,
    dc_dtf: Any,
    lam_def: Any | None,
) -> dict[str, Any]:
    """Mapped per-point values placed into the NLP's Jacobian (and Hessian, given ``lam_def``).

    ``c`` (1 x N) is ``t_f * half_length_i`` (the defect's factor on F), ``dc_dtf`` (1 x N) its
    derivative with respect to the scaled t_f variable. Returns ``F`` (n_states x N), the
    dynamics part of the constraint Jacobian (n_g x n_w) and, with multipliers, of the Lagrangian
    Hessian (triu); n_states is ``x_scaled``'s row count.
    """
    n_st = int(x_scaled.shape[0])
    lam_in = lam_def if lam_def is not None else ca.MX.zeros(n_st, n)
    f_all, jnz, grad, hnz = fun.map(n)(x_scaled[:, :n], u_scaled, lam_in)
    # Columns of z = (x_s, u_s) of point i in the NLP vector.
    point = np.arange(n)[:, None]
    zcols = np.hstack(
        [n_st * point + np.arange(n_st), n_x + N_CONTROLS * point + np.arange(N_CONTROLS)]
    )
    jr, jc = _triplets(jac_sp)
    rows = (n_st * point + jr[None, :]).ravel()
    cols = zcols[point, jc[None, :]].ravel()
    jac_f = place(n_g, n_w, rows, cols, ca.vec(-jnz * ca.repmat(c, jnz.shape[0], 1)))
    # t_f column: d(-c_i F_i)/d tf_s.
    trow = np.arange(n_st * n)
    tcol = np.full(len(trow), n_w - 1)
    jac_t = place(n_g, n_w, trow, tcol, ca.vec(-f_all * ca.repmat(dc_dtf, n_st, 1)))
    out: dict[str, Any] = {"f": f_all, "jac": jac_f + jac_t}
    if lam_def is not None:
        hr, hc = _triplets(hess_sp)
        hrows = zcols[point, hr[None, :]].ravel()
        hcols = zcols[point, hc[None, :]].ravel()
        hess_z = place(n_w, n_w, hrows, hcols, ca.vec(-hnz * ca.repmat(c, hnz.shape[0], 1)))
        hess_t = place(
            n_w,
            n_w,
            zcols.ravel(),
            np.full(zcols.size, n_w - 1),
            ca.vec(-grad * ca.repmat(dc_dtf, n_st + N_CONTROLS, 1)),
        )
        out["hess"] = hess_z + hess_t
    return out
