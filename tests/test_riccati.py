"""The Riccati KKT solve (optimize/riccati.py, riccati_kkt.c) against a dense solve and a closed form."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
import scipy.linalg
import scipy.sparse as sp

from optimize import riccati
from optimize.riccati import NonFiniteKKT, NotPositiveDefinite, StageShape, solve_kkt

# A dense LU of the same well-conditioned KKT matrix agrees to rounding: 1e-10 leaves room for
# the condition numbers (~1e4) of these random problems.
DENSE_TOL = 1e-10
# The discrete Riccati solution from scipy is itself an iteration converged to ~1e-12.
DARE_TOL = 1e-9
# KKT residual of a solve with dependent rows (no unique multipliers, so no dense reference):
# rounding of O(1) blocks through a few stages.
RESIDUAL_TOL = 1e-9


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


def _dense_kkt(shape: StageShape, b: dict, delta: float) -> tuple[np.ndarray, np.ndarray, int]:
    """The same KKT system assembled whole: the matrix, the right-hand side (unknowns z, then
    [pi; mu]) and the length of z (:func:`_sparse_kkt`'s, dense)."""
    kkt, rhs, n = _sparse_kkt(shape, b, delta)
    return kkt.toarray(), rhs, n


def _dense_solve(shape: StageShape, b: dict, delta: float) -> tuple[np.ndarray, np.ndarray]:
    """The dense KKT system solved by LU: z, then [pi; mu]."""
    kkt, rhs, n = _dense_kkt(shape, b, delta)
    sol = np.linalg.solve(kkt, rhs)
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


@pytest.mark.parametrize("seed", range(4))
def test_a_second_right_hand_side_reuses_the_factors(seed: int) -> None:
    """``again=True`` (ric_ws_resolve: the last solve's factors, new g, b, e) solves the same
    matrix with the new right-hand side: the dense solution of that system."""
    rng = np.random.default_rng(100 + seed)
    shape, blocks = _random_problem(rng, n_stages=int(rng.integers(2, 9)))
    delta = 0.0 if seed % 2 == 0 else 0.3
    solve_kkt(shape, blocks, delta)
    other = {**blocks, **{n: rng.standard_normal(blocks[n].size) for n in ("g", "b", "e")}}
    z, pi, mu = solve_kkt(shape, other, delta, again=True)
    z_ref, y_ref = _dense_solve(shape, other, delta)
    scale = max(1.0, float(np.max(np.abs(z_ref))), float(np.max(np.abs(y_ref))))
    assert np.max(np.abs(z - z_ref)) <= DENSE_TOL * scale
    assert np.max(np.abs(np.concatenate([pi, mu]) - y_ref)) <= DENSE_TOL * scale


def test_no_factors_to_reuse_after_a_failed_solve_or_none() -> None:
    """``again=True`` needs this thread's last solve of the shape to have succeeded: on a shape
    never solved, or after a solve refused as not positive definite, it raises instead of
    reading half-updated stages (a NULL buffer, under UBSan, before the guard)."""
    rng = np.random.default_rng(31)
    shape, blocks = _random_problem(rng, n_stages=11)  # a shape no other test here solves
    with pytest.raises(RuntimeError, match="without a successful solve"):
        solve_kkt(shape, blocks, 0.0, again=True)
    solve_kkt(shape, blocks, 0.0)
    solve_kkt(shape, blocks, 0.0, again=True)  # now there are factors
    nz = shape.nz.astype(int)
    indefinite = blocks["H"] - 50.0 * np.concatenate([np.eye(n).ravel() for n in nz])
    with pytest.raises(NotPositiveDefinite):
        solve_kkt(shape, {**blocks, "H": indefinite}, 0.0)
    with pytest.raises(RuntimeError, match="without a successful solve"):
        solve_kkt(shape, blocks, 0.0, again=True)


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


def test_workspaces_of_two_shapes_are_reused_without_crosstalk() -> None:
    """Solves alternating between two stage shapes (each its own cached C workspace) give the
    same bits as the first solve of each shape and as the one-call entry point ric_solve."""
    problems = [
        _random_problem(np.random.default_rng(s), n_stages=n) for s, n in ((11, 5), (12, 8))
    ]
    first = [solve_kkt(shape, blocks, 0.1) for shape, blocks in problems]
    for _ in range(3):
        for (shape, blocks), ref in zip(problems, first, strict=True):
            again = solve_kkt(shape, blocks, 0.1)
            for a, b in zip(again, ref, strict=True):
                assert np.array_equal(a, b)
    shape, blocks = problems[1]
    sizes = shape.sizes()
    out = [np.empty(sizes[k]) for k in ("g", "b", "e")]
    status = riccati._library().ric_solve(
        shape.n_stages - 1,
        *[getattr(shape, n).ctypes.data for n in ("nx", "nu", "ne", "ni")],
        *[
            np.ascontiguousarray(blocks[n]).ctypes.data
            for n in ("H", "g", "AB", "b", "CD", "e", "GI", "sig", "diag")
        ],
        0.1,
        riccati.RANK_RTOL,
        riccati.RANK_ATOL,
        *[a.ctypes.data for a in out],
    )
    assert status == 0
    for a, b in zip(out, first[1], strict=True):
        assert np.array_equal(a, b)


def _with_dependent_terminal_rows(rng: np.random.Generator) -> tuple[StageShape, dict]:
    """A random problem whose last stage repeats two of its rows (consistently) and adds their
    sum: five dependent rows beyond the two independent ones, more than the state count of some
    stages, so the rows passed back outgrow a stage's usual room."""
    shape, blocks = _random_problem(rng, n_stages=5)
    nx_n, ne_n = int(shape.nx[-1]), int(shape.ne[-1])
    cd = blocks["CD"][-ne_n * nx_n :].reshape(ne_n, nx_n, order="F")
    e = blocks["e"][-ne_n:]
    extra = [0, 1, 0, 1]
    cd_new = np.vstack([cd, cd[extra], cd.sum(axis=0)])
    e_new = np.concatenate([e, e[extra], [e.sum()]])
    ne = shape.ne.copy()
    ne[-1] = cd_new.shape[0]
    blocks = dict(blocks)
    blocks["CD"] = np.concatenate([blocks["CD"][: -ne_n * nx_n], cd_new.ravel(order="F")])
    blocks["e"] = np.concatenate([blocks["e"][:-ne_n], e_new])
    return StageShape.of(shape.nx, shape.nu, ne, shape.ni), blocks


@pytest.mark.parametrize("seed", range(3))
def test_dependent_rows_are_passed_back_and_the_kkt_conditions_hold(seed: int) -> None:
    """Dependent rows have no unique multipliers (the dense matrix is singular): the solve must
    still satisfy every row and the stationarity, and give the z of the problem without them."""
    rng = np.random.default_rng(100 + seed)
    shape, blocks = _with_dependent_terminal_rows(rng)
    z, pi, mu = solve_kkt(shape, blocks, 0.2)
    kkt, rhs, _ = _dense_kkt(shape, blocks, 0.2)
    sol = np.concatenate([z, pi, mu])
    scale = max(1.0, float(np.max(np.abs(sol))))
    assert np.max(np.abs(kkt @ sol - rhs)) <= RESIDUAL_TOL * scale
    rng = np.random.default_rng(100 + seed)
    z_ref, _ = _dense_solve(*_random_problem(rng, n_stages=5), 0.2)
    assert np.max(np.abs(z - z_ref)) <= DENSE_TOL * scale


@pytest.mark.parametrize("block", ["H", "g", "AB", "CD", "e", "diag"])
@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_a_nan_or_infinity_in_the_blocks_is_a_clean_failure(block: str, value: float) -> None:
    """A NaN or an infinity anywhere in the blocks ends the solve with NonFiniteKKT, not with a
    step of NaNs or a wrong-inertia report to raise delta on; the same workspace then solves
    the clean blocks as before."""
    shape, blocks = _random_problem(np.random.default_rng(21), n_stages=4)
    ref = solve_kkt(shape, blocks)
    bad = dict(blocks)
    bad[block] = blocks[block].copy()
    bad[block][len(bad[block]) // 2] = value
    with pytest.raises(NonFiniteKKT):
        solve_kkt(shape, bad)
    for a, b in zip(solve_kkt(shape, blocks), ref, strict=True):
        assert np.array_equal(a, b)


def test_one_workspace_follows_a_changing_rank_structure() -> None:
    """The same shape with and without dependent rows (other rows passed back, other rank at
    each stage) through one kept workspace: each solve gives the bits of its first solve."""
    rng = np.random.default_rng(31)
    shape, dependent = _with_dependent_terminal_rows(rng)
    plain = dict(dependent)
    ne_n, nx_n = int(shape.ne[-1]), int(shape.nx[-1])
    cd = plain["CD"][-ne_n * nx_n :].reshape(ne_n, nx_n, order="F").copy()
    cd[2:] = rng.normal(size=(ne_n - 2, nx_n))  # independent rows now: more than nx_n of them
    plain["CD"] = np.concatenate([plain["CD"][: -ne_n * nx_n], cd.ravel(order="F")])
    cd[2:] = cd[[0, 1, 0, 1, 1]]  # dependent again, other combination
    other = dict(plain, CD=np.concatenate([plain["CD"][: -ne_n * nx_n], cd.ravel(order="F")]))
    problems = [dependent, plain, other]
    first = []
    for blocks in problems:
        try:
            first.append(solve_kkt(shape, blocks, 0.2))
        except NotPositiveDefinite as err:
            first.append(err.stage)
    for blocks, ref in zip(problems * 2, first * 2, strict=True):
        try:
            again = solve_kkt(shape, blocks, 0.2)
        except NotPositiveDefinite as err:
            assert err.stage == ref
            continue
        for a, b in zip(again, ref, strict=True):
            assert np.array_equal(a, b)


def test_the_interior_point_ends_with_a_status_when_its_kkt_blocks_turn_nan(monkeypatch) -> None:
    """A NaN in the Hessian from the third KKT solve on: the riccati solve reports a failed
    step (no exception escapes: NonFiniteKKT is a NotPositiveDefinite to ipm.py)."""
    from test_plan import SEED

    import optimize
    from optimize import ipm, riccati_nlp

    solve = ipm.solve_kkt
    calls = [0]

    def poisoned(shape: StageShape, blocks: dict, delta: float = 0.0, again: bool = False) -> tuple:
        calls[0] += 1
        if calls[0] >= 3:
            blocks = dict(blocks, H=blocks["H"].copy())
            blocks["H"][7] = np.nan
        return solve(shape, blocks, delta, again)

    monkeypatch.setattr(ipm, "solve_kkt", poisoned)
    monkeypatch.setattr(riccati_nlp, "IPM_LOOP", "python")  # solve_kkt is the Python loop's
    riccati_nlp.clear_cache()
    sol = optimize.solve(
        SEED,
        nodes=40,
        solver="riccati",
        refine=False,
        fatrop_fallback=False,
        raise_on_failure=False,
        cold_fallback=False,
        homotopy=False,
        elastic_guess=False,
    )
    assert sol.solver == "riccati" and not sol.success
    assert sol.return_status == "Error_In_Step_Computation"


def _with_weak_last_controls(rng: np.random.Generator, weak: float) -> tuple[StageShape, dict]:
    """A random problem whose last controls reach the fixed end state only by ``weak`` (the
    touchdown state through one short segment of a fine mesh): the rows the last stage
    eliminates are ill-conditioned in u, ~1 / weak."""
    shape, blocks = _random_problem(rng, n_stages=6)
    nz = shape.nz.astype(int)
    nxn, k = int(shape.nx[-1]), shape.n_stages - 2
    size = nxn * int(nz[k])
    ab = blocks["AB"][-size:].reshape(nxn, int(nz[k]), order="F").copy()
    ab[:, int(shape.nx[k]) :] *= weak
    ab[0, int(shape.nx[k]) :] += 1.0  # one row of the end state stays well reached
    blocks = dict(blocks, AB=np.concatenate([blocks["AB"][:-size], ab.ravel(order="F")]))
    return shape, blocks


@pytest.mark.parametrize("seed", range(6))
def test_ill_conditioned_last_rows_are_refined_to_the_dense_solution(seed: int) -> None:
    """With the last controls reaching the end state by 1e-5 only, the recursion alone leaves
    multiplier errors up to 4e-2 of their size (measured with the refinement off: 8e-8 to 4e-2
    over these seeds); the refined solve is the dense LU's to DENSE_TOL (measured 1e-13 to
    4e-11)."""
    shape, blocks = _with_weak_last_controls(np.random.default_rng(200 + seed), weak=1e-5)
    z, pi, mu = solve_kkt(shape, blocks, 0.1)
    z_ref, y_ref = _dense_solve(shape, blocks, 0.1)
    scale = max(1.0, float(np.max(np.abs(z_ref))), float(np.max(np.abs(y_ref))))
    assert np.max(np.abs(z - z_ref)) <= DENSE_TOL * scale
    assert np.max(np.abs(np.concatenate([pi, mu]) - y_ref)) <= DENSE_TOL * scale


# The recursion alone, without its iterative refinement: the ratio IPOPT refines to (and
# riccati_kkt.c's RIC_REFINE_RATIO), so a solve that meets it takes no refinement step.
UNREFINED_RATIO_TOL = 1e-10
# The inertia test's eigenvalues: zero below this share of the largest (the matrices are O(1)).
EIGEN_ZERO_RTOL = 1e-9


@cache
def _unrefined_library() -> object:
    """riccati_kkt.c with its refinement off (RIC_REFINE_STEPS 0): the recursion's own answer."""
    source = riccati.SOURCE.read_text()
    assert "#define RIC_REFINE_STEPS 10" in source
    off = source.replace("#define RIC_REFINE_STEPS 10", "#define RIC_REFINE_STEPS 0")
    return riccati.load_library(off, "riccati_kkt_unrefined")


def _solve_unrefined(shape: StageShape, blocks: dict, delta: float) -> tuple:
    """(z, pi, mu, stats) of the recursion alone, on a fresh workspace."""
    ws = riccati._Workspace(shape, _unrefined_library())
    arrays = {n: np.ascontiguousarray(blocks[n], dtype=np.float64) for n in blocks}
    sizes = shape.sizes()
    z, pi, mu = (np.empty(sizes[n]) for n in ("g", "b", "e"))
    riccati._call(shape, arrays, delta, z, pi, mu, ws=ws)
    return z, pi, mu, riccati.last_solve_stats(shape, ws)


def _residual_ratio(shape: StageShape, blocks: dict, delta: float, z, pi, mu) -> float:
    """IPOPT's residual ratio |r| / (min(|sol|, 1e6 |rhs|) + |rhs|) of the sparse KKT system."""
    kkt, rhs, _ = _sparse_kkt(shape, blocks, delta)
    sol = np.concatenate([z, pi, mu])
    r = float(np.max(np.abs(kkt @ sol - rhs)))
    big_rhs, big_sol = float(np.max(np.abs(rhs))), float(np.max(np.abs(sol)))
    return r / (min(big_sol, 1e6 * big_rhs) + big_rhs)


def _sparse_kkt(shape: StageShape, b: dict, delta: float) -> tuple:
    """The stage QP's KKT system as a sparse matrix: Hessian blocks, then the dynamics rows
    (``x_{k+1} - A x - B u = b``) and the equality rows, unknowns ``z`` then ``[pi; mu]``; the
    right-hand side and the length of z."""
    nz = shape.nz.astype(int)
    oz = np.concatenate([[0], np.cumsum(nz)])
    n = int(oz[-1])

    def rows_at(z0: int, block: np.ndarray) -> sp.csr_matrix:
        m = block.shape[1]
        pad = (sp.csr_matrix((block.shape[0], z0)), sp.csr_matrix((block.shape[0], n - z0 - m)))
        return sp.hstack([pad[0], sp.csr_matrix(block), pad[1]])

    hess, dyn, eq, c_dyn, c_eq = [], [], [], [], []
    o = dict.fromkeys(("H", "AB", "b", "CD", "e", "GI", "sig"), 0)
    for k in range(shape.n_stages):
        z0, m, ne, ni = int(oz[k]), int(nz[k]), int(shape.ne[k]), int(shape.ni[k])
        blk = b["H"][o["H"] : o["H"] + m * m].reshape(m, m, order="F")
        gi = b["GI"][o["GI"] : o["GI"] + ni * m].reshape(ni, m, order="F")
        sig = b["sig"][o["sig"] : o["sig"] + ni]
        hess.append(blk + np.diag(b["diag"][z0 : z0 + m] + delta) + gi.T @ np.diag(sig) @ gi)
        o["H"], o["GI"], o["sig"] = o["H"] + m * m, o["GI"] + ni * m, o["sig"] + ni
        if k < shape.n_stages - 1:
            nxn = int(shape.nx[k + 1])
            ab = b["AB"][o["AB"] : o["AB"] + nxn * m].reshape(nxn, m, order="F")
            dyn.append(rows_at(z0, np.hstack([-ab, np.eye(nxn)])))
            c_dyn.append(-b["b"][o["b"] : o["b"] + nxn])
            o["AB"], o["b"] = o["AB"] + nxn * m, o["b"] + nxn
        eq.append(rows_at(z0, b["CD"][o["CD"] : o["CD"] + ne * m].reshape(ne, m, order="F")))
        c_eq.append(b["e"][o["e"] : o["e"] + ne])
        o["CD"], o["e"] = o["CD"] + ne * m, o["e"] + ne
    jac = sp.vstack(dyn + eq)
    kkt = sp.bmat([[sp.block_diag(hess), jac.T], [jac, None]], format="csr")
    return kkt, -np.concatenate([b["g"], *c_dyn, *c_eq]), n


class _FirstCall(BaseException):
    """Stops a solve at its first KKT call (BaseException: no fallback catches it)."""


def _seed_first_kkt_call(monkeypatch, nodes: int) -> tuple[StageShape, dict, float]:
    """The first KKT system of the seed's one-mesh riccati solve at ``nodes``."""
    from test_plan import SEED

    import optimize
    from optimize import ipm, riccati_nlp

    seen: list = []

    def first(shape: StageShape, blocks: dict, delta: float = 0.0, again: bool = False) -> tuple:
        seen.append((shape, {k: np.array(v, dtype=np.float64) for k, v in blocks.items()}, delta))
        raise _FirstCall

    monkeypatch.setattr(ipm, "solve_kkt", first)
    monkeypatch.setattr(riccati_nlp, "IPM_LOOP", "python")  # solve_kkt is the Python loop's
    riccati_nlp.clear_cache()
    with pytest.raises(_FirstCall):
        optimize.solve(SEED, nodes=nodes, solver="riccati", refine=False, fatrop_fallback=False)
    riccati_nlp.clear_cache()
    return seen[0]


def test_the_seeds_fine_mesh_kkt_is_solved_without_refinement(monkeypatch) -> None:
    """1000 nodes (250 stages): the last segment's touchdown rows are ill-conditioned in its
    controls (~5e9); the recursion carries them until their Psi is well conditioned. Alone
    (refinement off) it meets IPOPT's refinement ratio, so the kernel as built takes no step.
    Measured on this call: 8.5e-12; the kernel that eliminated them at the last stage left 8.7e-3
    (its refinement then took 1-3 steps per call)."""
    shape, blocks, delta = _seed_first_kkt_call(monkeypatch, 1000)
    z, pi, mu, stats = _solve_unrefined(shape, blocks, delta)
    assert stats["carried"] > 0 and stats["folds"] >= 1
    assert _residual_ratio(shape, blocks, delta, z, pi, mu) <= UNREFINED_RATIO_TOL
    solve_kkt(shape, blocks, delta)
    assert riccati.last_solve_stats(shape)["steps"] == 0


@pytest.mark.parametrize("seed", range(6))
def test_ill_conditioned_last_rows_are_exact_without_refinement(seed: int) -> None:
    """The weakly reached end state again, with the refinement off: the carried rows give the
    dense LU's answer to DENSE_TOL by the recursion alone (the kernel that eliminated them at the
    last stage: errors 8e-8 to 4e-2 of the solution's size on these seeds)."""
    shape, blocks = _with_weak_last_controls(np.random.default_rng(200 + seed), weak=1e-5)
    z, pi, mu, stats = _solve_unrefined(shape, blocks, 0.1)
    assert stats["carried"] > 0
    z_ref, y_ref = _dense_solve(shape, blocks, 0.1)
    scale = max(1.0, float(np.max(np.abs(z_ref))), float(np.max(np.abs(y_ref))))
    assert np.max(np.abs(z - z_ref)) <= DENSE_TOL * scale
    assert np.max(np.abs(np.concatenate([pi, mu]) - y_ref)) <= DENSE_TOL * scale


@pytest.mark.parametrize("seed", range(4))
def test_a_second_right_hand_side_with_carried_rows(seed: int) -> None:
    """ric_ws_resolve with carried rows: their f, the folded p and the multipliers follow the
    new right-hand side (the dense solution of the new system)."""
    rng = np.random.default_rng(300 + seed)
    shape, blocks = _with_weak_last_controls(rng, weak=1e-4)
    solve_kkt(shape, blocks, 0.2)
    assert riccati.last_solve_stats(shape)["carried"] > 0
    other = {**blocks, **{n: rng.standard_normal(blocks[n].size) for n in ("g", "b", "e")}}
    z, pi, mu = solve_kkt(shape, other, 0.2, again=True)
    z_ref, y_ref = _dense_solve(shape, other, 0.2)
    scale = max(1.0, float(np.max(np.abs(z_ref))), float(np.max(np.abs(y_ref))))
    assert np.max(np.abs(z - z_ref)) <= DENSE_TOL * scale
    assert np.max(np.abs(np.concatenate([pi, mu]) - y_ref)) <= DENSE_TOL * scale


def test_a_solve_reports_the_inertia_of_a_dense_eigenvalue_count() -> None:
    """Random problems, some with carried rows, their Hessians shifted down until many are
    indefinite: a solve succeeds exactly where the dense KKT matrix has the inertia (n_z, rows,
    0) (each carried row's negative eigenvalue is Psi's; a stage's failure is reported), and
    both verdicts occur. (Measured over 400 such problems: no refusal of a right inertia; the
    kernel that eliminated every row at one stage refused 1, seed 20 here.)"""
    verdicts, carried = set(), 0
    for seed in range(60):
        rng = np.random.default_rng(1000 + seed)
        if seed % 3 == 0:
            shape, blocks = _random_problem(rng, n_stages=int(rng.integers(2, 9)))
        else:
            shape, blocks = _with_weak_last_controls(rng, weak=10.0 ** -int(rng.integers(2, 7)))
        eye = np.concatenate([np.eye(n).ravel() for n in shape.nz.astype(int)])
        blocks = dict(blocks, H=blocks["H"] - rng.uniform(0.0, 1.5) * eye)
        kkt, _, n = _dense_kkt(shape, blocks, 0.0)
        eig = np.linalg.eigvalsh(kkt)
        zero = EIGEN_ZERO_RTOL * np.max(np.abs(eig))
        right = np.sum(eig > zero) == n and np.sum(eig < -zero) == kkt.shape[0] - n
        try:
            solve_kkt(shape, blocks, 0.0)
            solved = True
            carried += riccati.last_solve_stats(shape)["carried"]
        except NotPositiveDefinite:
            solved = False
        assert right == solved, f"seed {seed}: inertia right {right}, solved {solved}"
        verdicts.add(solved)
    assert verdicts == {True, False} and carried > 0


def _consistent_problem(
    rng: np.random.Generator, duplicate: float = 0.0
) -> tuple[StageShape, dict]:
    """Random shapes with more rows than controls at some stages (rows passed back or carried
    through stages with few controls of their own turn dependent), H positive definite, and
    b, e made from a random z: every row set has a solution and z is unique. ``duplicate``: the
    chance that a stage's second row is twice its first (explicitly dependent rows)."""
    n = int(rng.integers(1, 7))
    nx, nu = rng.integers(0, 6, n), rng.integers(0, 6, n)
    nx[0] = max(nx[0], 1)
    ne, ni = rng.integers(0, 8, n), rng.integers(0, 4, n)
    blocks: dict[str, list] = {k: [] for k in ("H", "g", "AB", "b", "CD", "e", "GI", "sig", "diag")}
    zs = [rng.normal(size=int(nx[k] + nu[k])) for k in range(n)]
    for k in range(n):
        nz = int(nx[k] + nu[k])
        m = rng.normal(size=(nz, nz))
        h = m @ m.T + 0.1 * np.eye(nz)
        if rng.random() < 0.3:
            h[np.abs(h) < 0.5] = 0.0  # sparse (the kernel's zero-skipping paths)
        blocks["H"].append(h.ravel(order="F"))
        blocks["g"].append(rng.normal(size=nz))
        blocks["diag"].append(rng.uniform(0.0, 1.0, nz))
        if k < n - 1:
            ab = rng.normal(size=(int(nx[k + 1]), nz))
            if rng.random() < 0.3:
                ab[rng.random(ab.shape) < 0.5] = 0.0
            blocks["AB"].append(ab.ravel(order="F"))
            blocks["b"].append(zs[k + 1][: nx[k + 1]] - ab @ zs[k])
        cd = rng.normal(size=(int(ne[k]), nz))
        if rng.random() < duplicate and ne[k] > 1:
            cd[1] = 2.0 * cd[0]
        if rng.random() < 0.2 and ne[k] > 0:
            cd[0, int(nx[k]) :] = 0.0  # a row without u
        blocks["CD"].append(cd.ravel(order="F"))
        blocks["e"].append(-cd @ zs[k])
        blocks["GI"].append(rng.normal(size=(int(ni[k]), nz)).ravel(order="F"))
        blocks["sig"].append(rng.uniform(0.1, 2.0, int(ni[k])))
    flat = {k: np.concatenate(v) if v else np.zeros(0) for k, v in blocks.items()}
    return StageShape.of(nx, nu, ne, ni), flat


# Rows turned dependent make the KKT matrix singular (cond 1e18 and more) though z is unique:
# the least-squares reference is feasible and stationary to ~1e-14; 1e-8 of z's size leaves
# room for the rank decisions (RANK_RTOL 1e-11) on these O(1) blocks.
DEPENDENT_Z_TOL = 1e-8


@pytest.mark.parametrize(
    ("first_seed", "count", "duplicate"), [(10_000, 150, 0.0), (20_000, 200, 0.3)]
)
def test_rows_turned_dependent_by_passing_back_give_the_unique_z(
    first_seed: int, count: int, duplicate: float
) -> None:
    """Consistent problems whose rows, passed back or carried through stages with few controls,
    turn dependent: z is the least-squares solution of the dense system's, and (z, pi, mu)
    satisfies every row and the stationarity. (The kernel that eliminated every row at one stage
    fails this on seed 10147. On 2000 problems of this kind the review's comparison counted a
    wrong z from it on 11, from this kernel on 4, the same problems; carrying without the rank
    test on the carried rows' control parts was wrong on 70. With duplicated rows: a carried row
    that the later pivots left without u, kept carried, gave a wrong z on seed 20152.)"""
    for seed in range(first_seed, first_seed + count):
        rng = np.random.default_rng(seed)
        shape, blocks = _consistent_problem(rng, duplicate)
        delta = 0.0 if seed % 2 else 0.5
        z, pi, mu = solve_kkt(shape, blocks, delta)
        kkt, rhs, n = _dense_kkt(shape, blocks, delta)
        z_ref = np.linalg.lstsq(kkt, rhs, rcond=None)[0][:n]
        scale = max(1.0, float(np.max(np.abs(z_ref))))
        assert np.max(np.abs(z - z_ref)) <= DEPENDENT_Z_TOL * scale, f"seed {seed}"
        sol = np.concatenate([z, pi, mu])
        big = max(scale, float(np.max(np.abs(sol), initial=0.0)))
        assert np.max(np.abs(kkt @ sol - rhs), initial=0.0) <= RESIDUAL_TOL * big, f"seed {seed}"
