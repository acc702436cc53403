"""The transcription against a problem with a known analytic optimum, at several node counts.

The dymos way (``examples/brachistochrone/test``: each transcription against t_f = 1.8016): the
project's own solver -- scenario in, :func:`optimize.solve` out, nothing bypassed -- on the 1-D
minimum-energy vertical landing in vacuum, whose optimum follows from Pontryagin's principle in
closed form (:func:`vertical_landing_optimum` derives it). The vacuum is the scenario's
``air_density_kg_m3 = 0`` (and, as a second route, a table of zero coefficients). Run with ``-s``
to see the convergence figures; ``docs/optimize.md`` quotes them.

This is the validation of the transcription; the seed's 8.85 s (``tests/test_optimize.py``) is a
regression value our aero moment level was calibrated to, not a validation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.optimize import fsolve

import optimize
from starship_mj.scenario import Scenario, default_scenario, scenario_from_dict, scenario_to_dict

# The optimum lies in the transcription's space (cubic position, linear throttle; LGR quadrature
# is exact for u^2), so degree-4 segments reproduce it up to IPOPT's tolerance (tol 1e-8 on the
# scaled problem): observed <= 2e-10 relative in t_f and cost.
EXACT_REL_TOL = 1e-8
# The throttle and costate profiles at the nodes (costates are multipliers: IPOPT's dual
# tolerance), observed <= 1e-8 relative.
EXACT_PROFILE_REL_TOL = 1e-6
# DOP853 at rtol 1e-12 over < 10 s ends within ~1e-9 m of the closed form's end state.
INTEGRATION_TOL = 1e-6
# Degree 1 is explicit Euler (the one point of each segment is its start): first order. Observed
# orders 0.98-1.05 between 16, 32 and 64 nodes.
EULER_ORDER_RANGE = (0.9, 1.1)
# With the throttle saturated at the start, the optimum has a kink inside a segment unless the
# mesh is refined: convergence is algebraic and uneven (it depends on where the kink falls).
# Observed mean order 2.2-2.4 from 16 to 128 nodes; 1.5 still says "better than first order".
KINK_MIN_MEAN_ORDER = 1.5
# The refine step moves a segment boundary onto the switch (to REFINE_SHIFT_TOL): observed
# <= 2e-6 relative in t_f and 1e-8 in cost at 16-128 nodes.
REFINED_REL_TOL = 1e-5
# Every solution keeps the vehicle upright with a zero gimbal (the symmetric optimum): IPOPT
# leaves round-off there.
SYMMETRY_TOL = 1e-9


@dataclass(frozen=True)
class VerticalOptimum:
    """The closed-form optimum: throttle ``u(t) = min(u_max, u_f + beta (t - t_f))``.

    SI units; throttle as a fraction of the maximum thrust; costates of the project's
    ``J = 1/2 integral(w u^2) dt`` convention.
    """

    t_final_s: float
    cost: float
    switch_s: float  # end of the full-throttle arc (0: the throttle never saturates)
    slope_1_s: float  # beta, d throttle / dt on the unsaturated arc
    final_throttle: float  # u_f = 2 g / a
    throttle_max: float
    accel_m_s2: float  # a = F_max / m
    weight: float

    def throttle(self, t: np.ndarray) -> np.ndarray:
        """u(t), shape of ``t``."""
        free = self.final_throttle + self.slope_1_s * (np.asarray(t) - self.t_final_s)
        return np.minimum(self.throttle_max, free)

    @property
    def lambda_r_up(self) -> float:
        """The constant position costate, ``w beta / a``."""
        return self.weight * self.slope_1_s / self.accel_m_s2

    def lambda_v_up(self, t: np.ndarray) -> np.ndarray:
        """The velocity costate, ``-w (u_f + beta (t - t_f)) / a`` (linear in t throughout)."""
        free = self.final_throttle + self.slope_1_s * (np.asarray(t) - self.t_final_s)
        return -self.weight * free / self.accel_m_s2


def vertical_landing_optimum(scenario: Scenario) -> VerticalOptimum:
    """Minimum-energy vertical landing in vacuum, by Pontryagin's principle.

    Upright, at rest in pitch, over the pad: by symmetry the lateral and pitch states stay at zero
    with zero gimbal (the gimbal only adds cost), leaving ``r' = v``, ``v' = -g + a u`` with
    ``a = F_max / m``, ``u`` in ``[u_min, u_max]``, ``J = 1/2 integral(w u^2) dt``, ``t_f`` free,
    ``r(0) = h_0, v(0) = v_0, r(t_f) = h_f, v(t_f) = 0``.

    * ``H = w u^2 / 2 + lambda_r v + lambda_v (-g + a u)``; ``lambda_r' = -dH/dr = 0`` and
      ``lambda_v' = -dH/dv = -lambda_r``: ``lambda_r`` is constant, ``lambda_v`` linear in t.
    * ``dH/du = 0``: ``u = -a lambda_v / w``, linear in t, clipped to the bounds; write it
      ``u = min(u_max, u_f + beta (t - t_f))`` with ``beta = a lambda_r / w`` (the throttle falls:
      ``beta < 0``, so only ``u_max`` can bind, at the start).
    * Free final time, autonomous: ``H = 0``. At ``t_f``, ``v = 0`` and ``lambda_v = -w u_f / a``:
      ``H = w u_f (g / a - u_f / 2) = 0``, so **u_f = 2 g / a** (twice the hover throttle).
    * No saturation: ``v(t_f) = v_0 + g t_f - a beta t_f^2 / 2 = 0`` and
      ``r(t_f) = h_0 + v_0 t_f + g t_f^2 / 2 - a beta t_f^3 / 3 = h_f`` give
      ``g t_f^2 - 2 v_0 t_f - 6 (h_0 - h_f) = 0``:
      **t_f = (v_0 + sqrt(v_0^2 + 6 g (h_0 - h_f))) / g**, ``beta = 2 (v_0 + g t_f) / (a t_f^2)``.
    * If that ``u(0) > u_max``: full throttle on ``[0, t_1]``, then linear over ``T = t_f - t_1``
      with ``beta = (u_f - u_max) / T``; ``v(t_f) = 0`` and ``r(t_f) = h_f`` are two polynomial
      equations in ``(t_1, T)``, solved to round-off.
    * ``J = w/2 (u_max^2 t_1 + u_f^2 T - u_f beta T^2 + beta^2 T^3 / 3)``.
    """
    v = scenario.vehicle
    g = scenario.environment.gravity_m_s2
    a = v.max_thrust_n / v.mass_kg
    h0, v0, hf = scenario.initial.altitude_m, scenario.initial.v_up_m_s, scenario.final_state()[0]
    u_f, u_max = 2.0 * g / a, v.throttle_max
    t_f = (v0 + math.sqrt(v0**2 + 6.0 * g * (h0 - hf))) / g
    beta = 2.0 * (v0 + g * t_f) / (a * t_f**2)
    t_1, span = 0.0, t_f
    if u_f - beta * t_f > u_max:
        acc = -g + a * u_max  # on the full-throttle arc

        def ends(z: np.ndarray) -> list[float]:
            t1, tt = z
            b = (u_f - u_max) / tt
            v1, r1 = v0 + acc * t1, h0 + v0 * t1 + acc * t1**2 / 2
            return [
                v1 + acc * tt + a * b * tt**2 / 2,
                r1 + v1 * tt + acc * tt**2 / 2 + a * b * tt**3 / 6 - hf,
            ]

        t_1, span = fsolve(ends, [0.5 * t_f, 0.5 * t_f], xtol=1e-14)
        assert np.max(np.abs(ends(np.array([t_1, span])))) < 1e-9
        beta, t_f = (u_f - u_max) / span, t_1 + span
    w = scenario.cost.throttle_weight
    cost = 0.5 * w * (u_max**2 * t_1 + u_f**2 * span - u_f * beta * span**2 + beta**2 * span**3 / 3)
    assert u_f - beta * (t_f - t_1) >= v.throttle_min  # the lower bound never binds here
    return VerticalOptimum(float(t_f), float(cost), float(t_1), float(beta), u_f, u_max, a, w)


def vacuum_scenario(
    altitude_m: float, air_density_kg_m3: float = 0.0, table: str = "default"
) -> Scenario:
    """The seed vehicle upright over the pad at ``altitude_m``, falling at the seed's 123 m/s."""
    d = scenario_to_dict(default_scenario())
    del d["final"]["altitude_m"]  # its default: cm_to_gimbal_m, the legs on the ground
    d["environment"]["air_density_kg_m3"] = air_density_kg_m3
    d["aero"]["table"] = table
    d["initial"].update(altitude_m=altitude_m, pitch_deg=0.0, pitch_rate_deg_s=0.0)
    return scenario_from_dict(d)


# The seed's 550 m: the throttle falls from 0.71 to 0.53, never saturating (t_f = 9.40 s).
SMOOTH = 550.0
# 300 m at the same speed: full throttle for the first 3.75 s (t_f = 4.89 s).
SATURATED = 300.0


def _errors(sol: optimize.Solution, ref: VerticalOptimum) -> tuple[float, float]:
    return abs(sol.t_final_s - ref.t_final_s), abs(sol.cost - ref.cost)


def _orders(nodes: tuple[int, ...], errors: list[float]) -> list[float]:
    """Observed order between consecutive node counts: log(e_k / e_k+1) / log(N_k+1 / N_k)."""
    return [
        math.log(errors[k] / errors[k + 1]) / math.log(nodes[k + 1] / nodes[k])
        for k in range(len(nodes) - 1)
    ]


def _print_table(title: str, nodes: tuple[int, ...], errs: list[tuple[float, float]]) -> None:
    print(f"\n{title}")
    print("  nodes   |t_f error| s   |cost error|   order(t_f)  order(cost)")
    orders_t = [math.nan, *_orders(nodes, [e[0] for e in errs])]
    orders_j = [math.nan, *_orders(nodes, [e[1] for e in errs])]
    for n, (et, ej), ot, oj in zip(nodes, errs, orders_t, orders_j, strict=True):
        print(f"  {n:5d}   {et:13.3e}   {ej:12.3e}   {ot:10.2f}   {oj:10.2f}")


def _assert_symmetric(sol: optimize.Solution) -> None:
    x, u = sol.trajectory.state, sol.trajectory.control
    assert np.max(np.abs(u[:, 1])) < SYMMETRY_TOL  # gimbal
    assert np.max(np.abs(x[:, [1, 3, 4, 5]])) < SYMMETRY_TOL  # north, v_north, pitch, rate


def test_closed_form_satisfies_its_own_conditions() -> None:
    # The derivation's algebra, checked by integrating its throttle (independent of the solver),
    # in two pieces split at the switch, where the throttle has its kink.
    from scipy.integrate import solve_ivp

    for altitude in (SMOOTH, SATURATED):
        s = vacuum_scenario(altitude)
        ref = vertical_landing_optimum(s)
        g = s.environment.gravity_m_s2
        y = np.array([s.initial.altitude_m, s.initial.v_up_m_s])

        def rhs(t: float, y: np.ndarray, g: float = g, ref: VerticalOptimum = ref) -> list[float]:
            return [y[1], -g + ref.accel_m_s2 * float(ref.throttle(t))]

        for span in ((0.0, ref.switch_s), (ref.switch_s, ref.t_final_s)):
            if span[1] > span[0]:
                piece = solve_ivp(
                    rhs,
                    span,
                    y,
                    method="DOP853",
                    rtol=1e-12,
                    atol=1e-10,
                )
                assert piece.success
                y = piece.y[:, -1]
        np.testing.assert_allclose(y, [s.final_state()[0], 0.0], atol=INTEGRATION_TOL)
        assert (ref.switch_s > 0) == (altitude == SATURATED)


def test_transcription_reproduces_the_polynomial_optimum() -> None:
    s = vacuum_scenario(SMOOTH)
    ref = vertical_landing_optimum(s)
    nodes = (8, 16, 32)
    errs = []
    for n in nodes:
        sol = optimize.solve(s, nodes=n)
        assert sol.success
        _assert_symmetric(sol)
        errs.append(_errors(sol, ref))
        assert sol.t_final_s == pytest.approx(ref.t_final_s, rel=EXACT_REL_TOL)
        assert sol.cost == pytest.approx(ref.cost, rel=EXACT_REL_TOL)
        t = sol.trajectory.collocation_time_s
        u = sol.trajectory.control[:, 0]
        np.testing.assert_allclose(u, ref.throttle(t), rtol=EXACT_PROFILE_REL_TOL)
        # The costates IPOPT's multipliers give are Pontryagin's.
        np.testing.assert_allclose(sol.costate[:, 0], ref.lambda_r_up, rtol=EXACT_PROFILE_REL_TOL)
        lam_v = ref.lambda_v_up(t)
        np.testing.assert_allclose(sol.costate[:, 2], lam_v, rtol=EXACT_PROFILE_REL_TOL)
    _print_table(
        f"vacuum landing from {SMOOTH:g} m, degree-4 segments (optimum t_f = "
        f"{ref.t_final_s:.6f} s, J = {ref.cost:.6f}): exact up to IPOPT's tolerance",
        nodes,
        errs,
    )


def test_euler_transcription_converges_at_first_order() -> None:
    s = vacuum_scenario(SMOOTH)
    ref = vertical_landing_optimum(s)
    nodes = (16, 32, 64)
    errs = [_errors(optimize.solve(s, nodes=n, degree=1, refine=False), ref) for n in nodes]
    _print_table(f"vacuum landing from {SMOOTH:g} m, degree 1 (explicit Euler)", nodes, errs)
    for k in (0, 1):
        for order in _orders(nodes, [e[k] for e in errs]):
            assert EULER_ORDER_RANGE[0] < order < EULER_ORDER_RANGE[1]


def test_kinked_optimum_converges_and_refinement_finds_the_switch() -> None:
    s = vacuum_scenario(SATURATED)
    ref = vertical_landing_optimum(s)
    nodes = (16, 32, 64, 128)
    plain = [_errors(optimize.solve(s, nodes=n, refine=False), ref) for n in nodes]
    _print_table(
        f"vacuum landing from {SATURATED:g} m (full throttle to {ref.switch_s:.4f} s; optimum "
        f"t_f = {ref.t_final_s:.6f} s, J = {ref.cost:.6f}), degree 4, uniform mesh",
        nodes,
        plain,
    )
    for k in (0, 1):
        mean_order = math.log(plain[0][k] / plain[-1][k]) / math.log(nodes[-1] / nodes[0])
        assert mean_order > KINK_MIN_MEAN_ORDER
    refined = []
    for n in nodes:
        sol = optimize.solve(s, nodes=n)  # the default: a boundary moved onto the switch
        _assert_symmetric(sol)
        refined.append(_errors(sol, ref))
        assert sol.t_final_s == pytest.approx(ref.t_final_s, rel=REFINED_REL_TOL)
        assert sol.cost == pytest.approx(ref.cost, rel=REFINED_REL_TOL)
    _print_table("  ... the same with the default switch-aligned refinement", nodes, refined)


def test_a_table_of_zero_coefficients_is_a_vacuum(tmp_path) -> None:
    # The user-table route to the same problem: sea-level air, but no aerodynamic coefficients.
    alpha = np.linspace(0.0, 360.0, 13)
    rows = "\n".join(f"{x:g},0,0,0" for x in alpha)
    (tmp_path / "zero.csv").write_text("alpha_deg,cx,cz,cm\n" + rows + "\n", encoding="utf-8")
    s = vacuum_scenario(SMOOTH, air_density_kg_m3=1.225, table=str(tmp_path / "zero.csv"))
    ref = vertical_landing_optimum(s)
    sol = optimize.solve(s, nodes=16)
    assert sol.t_final_s == pytest.approx(ref.t_final_s, rel=EXACT_REL_TOL)
    assert sol.cost == pytest.approx(ref.cost, rel=EXACT_REL_TOL)
