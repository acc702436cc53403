"""Pontryagin audit of a solution: Hamiltonian, stationarity, KKT signs, costate dynamics.

Every derivative of the physics here is exact (CasADi AD of :func:`starship_mj.physics.rhs`); the
seed's hand-derived adjoint equations (seed section V.b.3, which treat ``C(alpha)`` as constants)
are
evaluated beside them to say how far they are from the exact ones on our solution (SPEC erratum 2);
they belong to the seed's problem, so a plan with a mass state or a steady wind reports them empty.
The Hamiltonian and costates follow the plan's model (:class:`starship_mj.planning.PlanModel`):
the mass costate comes with the mass state. With a binding control-rate limit ``H = 0`` no longer
holds for ``L + lambda . f`` alone (the rate constraints scale with ``t_f``, so their multipliers
enter the final-time condition; ``docs/optimize.md``).

Conventions: ``H = L + lambda . f`` with ``L = 1/2 (w_thr throttle^2 + w_g delta^2)``; the augmented
``H_bar = H + mu . u``. Necessary conditions checked (the problem is autonomous, t_f free):

* ``H(t) = 0`` (Hamiltonian evolution + value condition);
* ``lambda_r_up``, ``lambda_r_north`` constant (``dH/dr = 0``);
* ``dH/du + mu = 0`` with ``mu <= 0`` at a lower bound, ``>= 0`` at an upper bound, ``mu = 0``
  strictly inside (SPEC erratum 3);
* ``lambda' = -dH/dx``, the costate derivative taken from the transcription's costate polynomials.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import casadi as ca
import numpy as np

from optimize.solution import Solution
from optimize.transcription import running_cost
from starship_mj.fingerprint import ContentCache
from starship_mj.physics import (
    BASE_LAYOUT,
    N_CONTROLS,
    N_STATES,
    OMEGA,
    PHI,
    R_NORTH,
    R_UP,
    V_EPS_M_S,
    V_NORTH,
    V_UP,
    VehicleParams,
    aero_coefficients,
    casadi_ops,
    params_key,
)
from starship_mj.planning import PlanModel
from starship_mj.trajectory import differentiation_matrix

# A control is "at a bound" when within this distance of it (throttle units / rad); IPOPT's
# interior point ends ~tol away from active bounds.
ACTIVE_BOUND_TOL = 1e-6
# |mu| below this counts as zero for the sign conditions (same units as dH/du).
MU_ZERO_TOL = 1e-6
# |mu| * (distance to the bound mu claims) above this breaks complementarity; IPOPT ends with
# products ~ its barrier parameter (< 1e-8 at tol 1e-8).
COMPLEMENTARITY_TOL = 1e-6
# The audit's target: max |H| at 100 nodes (docs/optimize.md, "Pontryagin audit").
HAMILTONIAN_TARGET = 1e-4


@dataclass(frozen=True)
class AuditReport:
    """Figures of the Pontryagin audit (JSON-ready floats).

    ``costate_residual_*`` is ``lambda' + dH/dx`` per state, absolute (costate units per second)
    and relative to the largest ``|dH/dx|`` of that state along the trajectory (or, where that
    vanishes, ``max |lambda| / t_f``); ``*_interior`` leaves out segments next to a control-bound
    switch, where the costate polynomial interpolates a kink. ``seed_adjoint_*`` compares the
    seed's hand-derived adjoint right-hand side with the exact ``dH/dx`` on the same points
    (same relative scale); ``frozen_coefficient_*`` is the part due to ``d alpha / d x`` alone.
    """

    hamiltonian_max_abs: float
    hamiltonian_mean: float
    hamiltonian_std: float
    hamiltonian_target: float
    hamiltonian_ok: bool
    lambda_r_up_mean: float
    lambda_r_up_max_dev: float
    lambda_r_north_mean: float
    lambda_r_north_max_dev: float
    stationarity_max_abs: dict[str, float]
    kkt_sign_violations: int
    kkt_counts: dict[str, dict[str, int]]
    costate_residual_max_abs: dict[str, float]
    costate_residual_relative: dict[str, float]
    costate_residual_relative_interior: dict[str, float]
    seed_adjoint_discrepancy_max_abs: dict[str, float]
    seed_adjoint_discrepancy_relative: dict[str, float]
    frozen_coefficient_discrepancy_relative: dict[str, float]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# Hamiltonian functions by vehicle parameters and wind (contents, not ids); a few suffice: a
# sweep audits one vehicle at a time.
H_CACHE_SIZE = 8
_H_CACHE: ContentCache[ca.Function] = ContentCache(H_CACHE_SIZE)


def _hamiltonian_functions(model: PlanModel) -> ca.Function:
    key = (params_key(model.params), model.wind)
    return _H_CACHE.get(key, lambda: _build_hamiltonian_function(model))


def _build_hamiltonian_function(model: PlanModel) -> ca.Function:
    n_st = model.layout.size
    x = ca.SX.sym("x", n_st)
    u = ca.SX.sym("u", N_CONTROLS)
    lam = ca.SX.sym("lam", n_st)
    # Weights: throttle, gimbal, pad distance (1/m^2), and the pad's north (m).
    wts = ca.SX.sym("w", 4)
    f = ca.vertcat(*model.rhs([x[i] for i in range(n_st)], [u[0], u[1]], casadi_ops()))
    running = running_cost(x[R_NORTH], u[0], u[1], wts[0], wts[1], wts[2], wts[3])
    h = 0.5 * running + ca.dot(lam, f)
    return ca.Function(
        "hamiltonian",
        [x, u, lam, wts],
        [h, ca.gradient(h, x), ca.gradient(h, u)],
        ["x", "u", "lam", "w"],
        ["H", "dHdx", "dHdu"],
    )


def hamiltonian_derivatives(
    sol: Solution, x: np.ndarray, u: np.ndarray, lam: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact (AD) ``H`` (n,), ``dH/dx`` (n, n_states), ``dH/du`` (n, 2) at n points."""
    fun = _hamiltonian_functions(sol.plan).map(len(x))
    c, pad_north = sol.scenario.cost, sol.scenario.final.north_m
    weights = [c.throttle_weight, c.gimbal_weight, c.pad_distance_weight_per_m2, pad_north]
    wts = np.tile(weights, (len(x), 1))
    h, hx, hu = fun(x.T, u.T, lam.T, wts.T)
    return np.asarray(h).ravel(), np.asarray(hx).T, np.asarray(hu).T


def seed_adjoint_rhs(
    x: np.ndarray, u: np.ndarray, lam: np.ndarray, p: VehicleParams, literal: bool = True
) -> np.ndarray:
    """The seed's hand-derived ``dH/dx`` (seed V.b.3), rotation corrected (SPEC erratum 1).

    ``C(alpha)`` is treated as constant (no ``d alpha / d x``), as in the seed. ``literal`` keeps
    the seed's extra ``lambda_omega (-l_cm F_max T cos delta / I)`` term in ``dH/dphi`` (a gimbal
    derivative that does not belong there); without it this is the exact derivative with frozen
    coefficients. Returns shape (n, N_STATES).
    """
    r_v_up, v_n, phi = x[:, V_UP], x[:, V_NORTH], x[:, PHI]
    thr, dlt = u[:, 0], u[:, 1]
    l_rup, l_rn, l_vup, l_vn, l_phi, l_om = (lam[:, i] for i in range(N_STATES))
    sp, cp = np.sin(phi), np.cos(phi)
    v_bx = r_v_up * cp + v_n * sp
    v_bz = -r_v_up * sp + v_n * cp
    inv = 1.0 / np.sqrt(r_v_up**2 + v_n**2 + V_EPS_M_S**2)
    cx, cz, cm = aero_coefficients(v_bx * inv, v_bz * inv, p.aero)
    cx, cz, cm = (np.broadcast_to(np.asarray(c, float), phi.shape) for c in (cx, cz, cm))
    rho, lref, dref, m, inertia = (
        p.air_density_kg_m3,
        p.ref_length_m,
        p.ref_diameter_m,
        p.mass_kg,
        p.pitch_inertia_kg_m2,
    )
    fmax, lcm = p.max_thrust_n, p.cm_to_gimbal_m
    a_up = cx * cp - cz * sp  # corrected rotation (erratum 1)
    a_n = cx * sp + cz * cp
    k_f = rho * lref * dref / m
    k_m = rho * lref * math.pi * (dref / 2) ** 2 / inertia
    q_ld = 0.5 * rho * (r_v_up**2 + v_n**2) * lref * dref
    out = np.zeros_like(x)
    for col, v in ((V_UP, r_v_up), (V_NORTH, v_n)):
        lam_r = l_rup if col == V_UP else l_rn
        out[:, col] = lam_r + l_vup * k_f * v * a_up + l_vn * k_f * v * a_n + l_om * k_m * v * cm
    out[:, PHI] = (
        l_vup * (-fmax * thr * np.sin(phi + dlt) - q_ld * (cx * sp + cz * cp)) / m
        + l_vn * (fmax * thr * np.cos(phi + dlt) - q_ld * (cz * sp - cx * cp)) / m
    )
    if literal:
        out[:, PHI] += l_om * (-lcm * fmax * thr * np.cos(dlt)) / inertia
    out[:, OMEGA] = l_phi
    return out


def costate_derivative(sol: Solution) -> np.ndarray:
    """``lambda'`` at the collocation points from each segment's costate polynomial; (N, n_states)."""
    tr = sol.trajectory
    starts = np.concatenate([[0], np.cumsum(tr.segment_sizes)]).astype(int)
    out = np.empty_like(sol.costate)
    for a, b in zip(starts[:-1], starts[1:], strict=True):
        d = differentiation_matrix(tr.time_s[a:b])
        out[a:b] = d @ sol.costate[a:b]
    return out


def _per_state(values: np.ndarray, names: tuple[str, ...]) -> dict[str, float]:
    return {name: float(v) for name, v in zip(names, values, strict=True)}


def audit(sol: Solution) -> AuditReport:
    """Check a solution against Pontryagin's necessary conditions (module docstring)."""
    tr = sol.trajectory
    x, u, lam = tr.state[:-1], tr.control, sol.costate
    h, hx, hu = hamiltonian_derivatives(sol, x, u, lam)
    mu = sol.control_bound_multipliers

    v = sol.scenario.vehicle
    g_max = math.radians(v.gimbal_max_deg)
    lower = np.array([v.throttle_min, -g_max])
    upper = np.array([v.throttle_max, g_max])
    stationarity = np.max(np.abs(hu + mu), axis=0)
    violations = 0
    counts: dict[str, dict[str, int]] = {}
    for k, name in enumerate(("throttle", "gimbal")):
        at_lo = u[:, k] <= lower[k] + ACTIVE_BOUND_TOL
        at_hi = u[:, k] >= upper[k] - ACTIVE_BOUND_TOL
        inside = ~(at_lo | at_hi)
        # mu < 0 claims the lower bound, mu > 0 the upper one (CasADi lam_x = z_U - z_L). A claim
        # is a violation unless complementarity holds: |mu| * distance to that bound is ~0. This
        # covers the interior case (mu = 0 for |delta| < limit, erratum 3) without a cut-off on
        # "at the bound" at the weakly active points next to a switch.
        gap = np.where(mu[:, k] < 0, u[:, k] - lower[k], upper[k] - u[:, k])
        bad = (np.abs(mu[:, k]) > MU_ZERO_TOL) & (np.abs(mu[:, k]) * gap > COMPLEMENTARITY_TOL)
        violations += int(np.sum(bad))
        counts[name] = {
            "at_lower": int(at_lo.sum()),
            "at_upper": int(at_hi.sum()),
            "interior": int(inside.sum()),
            "sign_violations": int(bad.sum()),
        }

    lam_dot = costate_derivative(sol)
    resid = lam_dot + hx
    # Scale per state: the largest |dH/dx|, or |lambda| / t_f where dH/dx vanishes (positions).
    scale = np.maximum(np.max(np.abs(hx), axis=0), np.max(np.abs(lam), axis=0) / tr.t_final_s)
    scale = np.maximum(scale, 1e-300)
    # Interior of the control arcs: away from segments where a control bound switches on/off,
    # where the costate polynomial of the segment interpolates a kink.
    smooth = _smooth_segments_mask(sol, lower, upper)
    resid_in = np.where(smooth[:, None], resid, 0.0)

    names = sol.plan.layout.names
    # The seed's adjoint equations are those of its own problem: constant mass, still air.
    seed_problem = sol.plan.layout == BASE_LAYOUT and sol.plan.wind is None
    seed_diff = frozen_diff = np.zeros(0)
    if seed_problem:
        seed = seed_adjoint_rhs(x, u, lam, sol.params, literal=True)
        frozen = seed_adjoint_rhs(x, u, lam, sol.params, literal=False)
        seed_diff = np.max(np.abs(seed - hx), axis=0)
        frozen_diff = np.max(np.abs(frozen - hx), axis=0)
    seed_names = BASE_LAYOUT.names if seed_problem else ()

    lr_up, lr_n = lam[:, R_UP], lam[:, R_NORTH]
    h_max = float(np.max(np.abs(h)))
    return AuditReport(
        hamiltonian_max_abs=h_max,
        hamiltonian_mean=float(np.mean(h)),
        hamiltonian_std=float(np.std(h)),
        hamiltonian_target=HAMILTONIAN_TARGET,
        hamiltonian_ok=bool(h_max <= HAMILTONIAN_TARGET),
        lambda_r_up_mean=float(np.mean(lr_up)),
        lambda_r_up_max_dev=float(np.max(np.abs(lr_up - np.mean(lr_up)))),
        lambda_r_north_mean=float(np.mean(lr_n)),
        lambda_r_north_max_dev=float(np.max(np.abs(lr_n - np.mean(lr_n)))),
        stationarity_max_abs={"throttle": float(stationarity[0]), "gimbal": float(stationarity[1])},
        kkt_sign_violations=violations,
        kkt_counts=counts,
        costate_residual_max_abs=_per_state(np.max(np.abs(resid), axis=0), names),
        costate_residual_relative=_per_state(np.max(np.abs(resid), axis=0) / scale, names),
        costate_residual_relative_interior=_per_state(
            np.max(np.abs(resid_in), axis=0) / scale, names
        ),
        seed_adjoint_discrepancy_max_abs=_per_state(seed_diff, seed_names),
        seed_adjoint_discrepancy_relative=_per_state(
            seed_diff / scale[: seed_diff.size], seed_names
        ),
        frozen_coefficient_discrepancy_relative=_per_state(
            frozen_diff / scale[: frozen_diff.size], seed_names
        ),
    )


def _smooth_segments_mask(sol: Solution, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """(N,) True for points of segments whose controls are all on one arc (no bound switch)."""
    tr = sol.trajectory
    u = tr.control
    arc = np.zeros(u.shape, dtype=int)
    arc[u <= lower + ACTIVE_BOUND_TOL] = -1
    arc[u >= upper - ACTIVE_BOUND_TOL] = 1
    starts = np.concatenate([[0], np.cumsum(tr.segment_sizes)]).astype(int)
    mask = np.ones(len(u), dtype=bool)
    for j, (a, b) in enumerate(zip(starts[:-1], starts[1:], strict=True)):
        # The segment and its neighbours must share one arc (a switch inside a neighbour bends
        # the state polynomial that this segment's costate depends on).
        lo, hi = starts[max(j - 1, 0)], starts[min(j + 2, len(starts) - 1)]
        if np.any(arc[lo:hi] != arc[a]):
            mask[a:b] = False
    return mask
