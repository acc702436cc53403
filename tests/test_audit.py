"""The Pontryagin audit's building blocks, checked against independent derivatives."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import optimize
from optimize.audit import audit, costate_derivative, hamiltonian_derivatives, seed_adjoint_rhs
from starship_mj.physics import params_from_scenario, rhs_array
from starship_mj.scenario import default_scenario

# Central finite differences with step 1e-6 on O(1..1e3) values: ~1e-7 relative error.
FD_REL_TOL = 1e-5


@pytest.fixture(scope="module")
def solution() -> optimize.Solution:
    return optimize.solve(default_scenario(), nodes=60)


def _points(rng: np.random.Generator, n: int = 7) -> tuple[np.ndarray, ...]:
    x = np.column_stack(
        [
            rng.uniform(20, 500, n),
            rng.uniform(-20, 20, n),
            rng.uniform(-120, -1, n),
            rng.uniform(-10, 10, n),
            rng.uniform(-1.6, 0.2, n),
            rng.uniform(-0.5, 0.5, n),
        ]
    )
    u = np.column_stack([rng.uniform(0.15, 1.0, n), rng.uniform(-0.2, 0.2, n)])
    lam = rng.normal(size=(n, 6))
    return x, u, lam


def test_ad_derivatives_match_finite_differences(solution: optimize.Solution) -> None:
    # AD side: optimize.audit.hamiltonian_derivatives; other side: central differences of
    # H = L + lambda . rhs_array (NumPy physics).
    x, u, lam = _points(np.random.default_rng(1))
    h, hx, hu = hamiltonian_derivatives(solution, x, u, lam)
    p = solution.params

    def ham(xx: np.ndarray, uu: np.ndarray) -> np.ndarray:
        return 0.5 * (uu[:, 0] ** 2 + uu[:, 1] ** 2) + np.sum(lam * rhs_array(xx, uu, p), axis=1)

    np.testing.assert_allclose(h, ham(x, u), rtol=1e-12)
    for k in range(6):
        step = 1e-6 * np.maximum(1.0, np.abs(x[:, k]))
        xp, xm = x.copy(), x.copy()
        xp[:, k] += step
        xm[:, k] -= step
        fd = (ham(xp, u) - ham(xm, u)) / (2 * step)
        np.testing.assert_allclose(hx[:, k], fd, rtol=FD_REL_TOL, atol=1e-9)
    for k in range(2):
        up, um = u.copy(), u.copy()
        up[:, k] += 1e-7
        um[:, k] -= 1e-7
        fd = (ham(x, up) - ham(x, um)) / 2e-7
        np.testing.assert_allclose(hu[:, k], fd, rtol=FD_REL_TOL, atol=1e-9)


def test_seed_adjoint_without_air_is_exact_up_to_its_stray_term(
    solution: optimize.Solution,
) -> None:
    # Without aerodynamics, C(alpha) plays no role: the frozen-coefficient seed adjoint must equal
    # the exact one, and the literal seed text differs by its lambda_omega l F T cos(delta) / I.
    x, u, lam = _points(np.random.default_rng(2))
    scen = default_scenario()
    scen = dataclasses.replace(
        scen, environment=dataclasses.replace(scen.environment, air_density_kg_m3=0.0)
    )
    vacuum = dataclasses.replace(solution, params=params_from_scenario(scen), scenario=scen)
    _, hx, _ = hamiltonian_derivatives(vacuum, x, u, lam)
    frozen = seed_adjoint_rhs(x, u, lam, vacuum.params, literal=False)
    np.testing.assert_allclose(frozen, hx, rtol=1e-10, atol=1e-12)
    literal = seed_adjoint_rhs(x, u, lam, vacuum.params, literal=True)
    p = vacuum.params
    stray = lam[:, 5] * (-p.cm_to_gimbal_m * p.max_thrust_n * u[:, 0] * np.cos(u[:, 1]))
    np.testing.assert_allclose(literal[:, 4] - hx[:, 4], stray / p.pitch_inertia_kg_m2, rtol=1e-10)


def test_costate_derivative_of_polynomials_is_exact() -> None:
    sol = optimize.solve(default_scenario(), nodes=40)
    t = sol.trajectory.collocation_time_s
    # Degree <= d - 1 in each segment: differentiated exactly.
    fake = dataclasses.replace(sol, costate=np.column_stack([t**k for k in range(3)] * 2))
    got = costate_derivative(fake)
    want = np.column_stack([np.zeros_like(t), np.ones_like(t), 2 * t] * 2)
    np.testing.assert_allclose(got, want, atol=1e-9)


def test_audit_report_is_json_ready(solution: optimize.Solution) -> None:
    import json

    rep = audit(solution).to_dict()
    json.dumps(rep)
    assert set(rep["costate_residual_max_abs"]) == {
        "r_up",
        "r_north",
        "v_up",
        "v_north",
        "phi",
        "omega",
    }
    assert rep["kkt_counts"]["throttle"]["at_lower"] > 0  # the seed-like minimum-throttle arc
