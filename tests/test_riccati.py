"""The Riccati KKT solve (optimize/riccati.py, riccati_kkt.c) against a dense solve and a closed form."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from optimize.riccati import NotPositiveDefinite, StageShape, solve_kkt

# A dense LU of the same well-conditioned KKT matrix agrees to rounding: 1e-10 leaves room for
# the condition numbers (~1e4) of these random problems.
DENSE_TOL = 1e-10
# The discrete Riccati solution from scipy is itself an iteration converged to ~1e-12.
DARE_TOL = 1e-9


def _random_problem(rng: np.random.Generator, n_stages: int) -> tuple[StageShape, dict]:
    """Stages of varying sizes: stage 0 fixes part of x_0, the last stage fixes part of x_N and
    has no control, inner stages have equality and inequality rows."""
    nx = rng.integers(3, 6, n_stages)
    nu = rng.integers(3, 7, n_stages)
    nu[-1] = 0
    ne = np.array([min(int(rng.integers(0, 3)), int(u) - 1) if u > 1 else 0 for u in nu])
    ne[0] = int(nx[0]) - 1  # x_0 fixed but one component (a free final time, say)
    ne[-1] = 2  # terminal rows in x only: passed back through the dynamics
    ni = rng.integers(0, 3, n_stages)
    blocks: dict[str, list] = {k: [] for k in ("H", "g", "AB", "b", "CD", "e", "GI", "sig", "diag")}
    for k in range(n_stages):
        nz = int(nx[k] + nu[k])
        m = rng.normal(size=(nz, nz))
        h = m @ m.T / nz + 0.05 * np.eye(nz)
        blocks["H"].append(h.ravel(order="F"))
        blocks["g"].append(rng.normal(size=nz))
        blocks["diag"].append(rng.uniform(0.0, 1.0, nz))
        if k < n_stages - 1:
            blocks["AB"].append(rng.normal(size=(int(nx[k + 1]), nz)).ravel(order="F"))
            blocks["b"].append(rng.normal(size=int(nx[k + 1])))
        cd = rng.normal(size=(int(ne[k]), nz))
        if k == 0:  # unit rows fixing x_0[1:]
            cd = np.zeros((int(ne[k]), nz))
            cd[np.arange(ne[k]), 1 + np.arange(ne[k])] = 1.0
        blocks["CD"].append(cd.ravel(order="F"))
        blocks["e"].append(rng.normal(size=int(ne[k])))
        blocks["GI"].append(rng.normal(size=(int(ni[k]), nz)).ravel(order="F"))
        blocks["sig"].append(rng.uniform(0.1, 2.0, int(ni[k])))
    flat = {k: np.concatenate(v) if v else np.zeros(0) for k, v in blocks.items()}
    return StageShape.of(nx, nu, ne, ni), flat


def _dense_solve(shape: StageShape, b: dict, delta: float) -> tuple[np.ndarray, np.ndarray]:
    """The same KKT system assembled whole and solved by LU: z, then [pi; mu]."""
    nz = shape.nz.astype(int)
    oz = np.concatenate([[0], np.cumsum(nz)])
    n = int(oz[-1])
    hess = np.zeros((n, n))
    rows_dyn, rows_eq, c_dyn, c_eq = [], [], [], []
    o = dict.fromkeys(("H", "AB", "b", "CD", "e", "GI", "sig"), 0)
    for k in range(shape.n_stages):
        z0, m, ne, ni = int(oz[k]), int(nz[k]), int(shape.ne[k]), int(shape.ni[k])
        blk = b["H"][o["H"] : o["H"] + m * m].reshape(m, m, order="F")
        gi = b["GI"][o["GI"] : o["GI"] + ni * m].reshape(ni, m, order="F")
        sig = b["sig"][o["sig"] : o["sig"] + ni]
        diag = b["diag"][z0 : z0 + m] + delta
        hess[z0 : z0 + m, z0 : z0 + m] = blk + np.diag(diag) + gi.T @ np.diag(sig) @ gi
        o["H"] += m * m
        o["GI"] += ni * m
        o["sig"] += ni
        if k < shape.n_stages - 1:
            nxn = int(shape.nx[k + 1])
            ab = b["AB"][o["AB"] : o["AB"] + nxn * m].reshape(nxn, m, order="F")
            row = np.zeros((nxn, n))
            row[:, z0 : z0 + m] = -ab
            row[:, int(oz[k + 1]) : int(oz[k + 1]) + nxn] = np.eye(nxn)
            rows_dyn.append(row)
            c_dyn.append(-b["b"][o["b"] : o["b"] + nxn])
            o["AB"] += nxn * m
            o["b"] += nxn
        cd = b["CD"][o["CD"] : o["CD"] + ne * m].reshape(ne, m, order="F")
        row = np.zeros((ne, n))
        row[:, z0 : z0 + m] = cd
        rows_eq.append(row)
        c_eq.append(b["e"][o["e"] : o["e"] + ne])
        o["CD"] += ne * m
        o["e"] += ne
    jac = np.vstack(rows_dyn + rows_eq)
    c0 = np.concatenate(c_dyn + c_eq)
    kkt = np.block([[hess, jac.T], [jac, np.zeros((jac.shape[0],) * 2)]])
    sol = np.linalg.solve(kkt, -np.concatenate([b["g"], c0]))
    return sol[:n], sol[n:]


@pytest.mark.parametrize("seed", range(6))
def test_riccati_matches_a_dense_kkt_solve(seed: int) -> None:
    rng = np.random.default_rng(seed)
    shape, blocks = _random_problem(rng, n_stages=int(rng.integers(2, 9)))
    delta = 0.0 if seed % 2 == 0 else 0.3
    z, pi, mu = solve_kkt(shape, blocks, delta)
    z_ref, y_ref = _dense_solve(shape, blocks, delta)
    scale = max(1.0, float(np.max(np.abs(z_ref))), float(np.max(np.abs(y_ref))))
    assert np.max(np.abs(z - z_ref)) <= DENSE_TOL * scale
    assert np.max(np.abs(np.concatenate([pi, mu]) - y_ref)) <= DENSE_TOL * scale


def test_riccati_gives_the_lqr_of_the_discrete_are() -> None:
    """With the DARE's P as terminal cost the finite-horizon optimum is u_k = -K x_k exactly, and
    the costate is pi_k = -P x_{k+1}."""
    rng = np.random.default_rng(7)
    nx, nu, n_stages = 4, 2, 12
    a = rng.normal(size=(nx, nx)) * 0.6
    bmat = rng.normal(size=(nx, nu))
    q = np.diag(rng.uniform(0.5, 2.0, nx))
    r = np.diag(rng.uniform(0.5, 2.0, nu))
    p_are = scipy.linalg.solve_discrete_are(a, bmat, q, r)
    gain = np.linalg.solve(r + bmat.T @ p_are @ bmat, bmat.T @ p_are @ a)
    x0 = rng.normal(size=nx)
    stage_h = scipy.linalg.block_diag(q, r).ravel(order="F")
    shape = StageShape.of(
        [nx] * n_stages, [nu] * (n_stages - 1) + [0], [nx] + [0] * (n_stages - 1), [0] * n_stages
    )
    blocks = {
        "H": np.concatenate([stage_h] * (n_stages - 1) + [p_are.ravel(order="F")]),
        "g": np.zeros(int(np.sum(shape.nz))),
        "AB": np.concatenate([np.hstack([a, bmat]).ravel(order="F")] * (n_stages - 1)),
        "b": np.zeros(nx * (n_stages - 1)),
        "CD": np.hstack([np.eye(nx), np.zeros((nx, nu))]).ravel(order="F"),
        "e": -x0,
        "GI": np.zeros(0),
        "sig": np.zeros(0),
        "diag": np.zeros(int(np.sum(shape.nz))),
    }
    z, pi, _ = solve_kkt(shape, blocks)
    step = nx + nu
    x = [z[k * step : k * step + nx] for k in range(n_stages)]
    u = [z[k * step + nx : (k + 1) * step] for k in range(n_stages - 1)]
    assert np.max(np.abs(x[0] - x0)) <= DARE_TOL
    for k in range(n_stages - 1):
        assert np.max(np.abs(u[k] + gain @ x[k])) <= DARE_TOL * max(1.0, np.abs(x[k]).max())
        assert np.max(np.abs(pi[k * nx : (k + 1) * nx] + p_are @ x[k + 1])) <= DARE_TOL


def test_riccati_refuses_a_hessian_without_positive_curvature() -> None:
    """A stage Hessian negative on the free directions: the wrong inertia is reported, and the
    delta that makes it positive definite is accepted."""
    rng = np.random.default_rng(3)
    shape, blocks = _random_problem(rng, n_stages=4)
    blocks = dict(blocks, H=-blocks["H"] * 10.0, diag=np.zeros_like(blocks["g"]))
    blocks["sig"] = np.zeros_like(blocks["sig"])
    with pytest.raises(NotPositiveDefinite):
        solve_kkt(shape, blocks)
    biggest = max(np.abs(blocks["H"]).max() * 10, 1.0)
    z, _, _ = solve_kkt(shape, blocks, delta=biggest * 40)
    assert np.all(np.isfinite(z))


def test_riccati_rejects_blocks_of_the_wrong_length() -> None:
    shape, blocks = _random_problem(np.random.default_rng(0), n_stages=3)
    with pytest.raises(ValueError, match="^H has"):
        solve_kkt(shape, dict(blocks, H=blocks["H"][:-1]))
