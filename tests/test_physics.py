"""The one physics definition: symbolic == numeric, derivatives, and physical sanity."""

from __future__ import annotations

import dataclasses
import math

import casadi as ca
import numpy as np
import pytest

from starship_mj import physics as ph

# Symbolic (CasADi SX) and numeric (Python floats) run the same operations: agreement is to
# round-off, scaled by the largest term (|v_up| ~ 123 m/s, accelerations ~ 40 m/s^2).
SYMBOLIC_NUMERIC_TOL = 1e-12
# NumPy's vectorised pow/exp/log may differ from the C library's by an ulp or two.
VECTOR_MATH_RTOL = 1e-15
# Central differences with h = 1e-6 (relative) have truncation + round-off error ~ 1e-7 relative.
JACOBIAN_FD_RTOL = 1e-6


def random_states(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = np.column_stack([
        rng.uniform(0, 600, n), rng.uniform(-100, 100, n), rng.uniform(-130, 30, n),
        rng.uniform(-40, 40, n), rng.uniform(-math.pi, math.pi, n), rng.uniform(-1, 1, n),
    ])  # fmt: skip
    u = np.column_stack([rng.uniform(0.15, 1.0, n), rng.uniform(-0.2094, 0.2094, n)])
    return x, u


def test_symbolic_and_numeric_agree(seed_params):
    f = ph.casadi_rhs_function(seed_params)
    x, u = random_states(200)
    for xi, ui in zip(x, u, strict=True):
        numeric = np.array(ph.rhs(tuple(xi), tuple(ui), seed_params))
        symbolic = np.array(f(xi, ui)).ravel()
        scale = max(1.0, float(np.max(np.abs(numeric))))
        assert np.max(np.abs(numeric - symbolic)) <= SYMBOLIC_NUMERIC_TOL * scale


def test_vectorised_numpy_matches_scalar(seed_params):
    x, u = random_states(50, seed=1)
    batch = ph.rhs_array(x, u, seed_params)
    for i in range(len(x)):
        np.testing.assert_allclose(batch[i], ph.rhs(tuple(x[i]), tuple(u[i]), seed_params),
                                   rtol=0, atol=1e-12)  # fmt: skip


def test_casadi_jacobian_matches_finite_differences(seed_params):
    xs, us = ca.SX.sym("x", 6), ca.SX.sym("u", 2)
    f = ph.casadi_rhs_function(seed_params)
    jac = ca.Function("rhs_jacobian", [xs, us], [ca.jacobian(f(xs, us), ca.vertcat(xs, us))])
    x, u = random_states(30, seed=2)
    for xi, ui in zip(x, u, strict=True):
        z = np.concatenate([xi, ui])
        analytic = np.array(jac(xi, ui))
        fd = np.empty_like(analytic)
        for j in range(8):
            h = 1e-6 * max(1.0, abs(z[j]))
            zp, zm = z.copy(), z.copy()
            zp[j] += h
            zm[j] -= h
            fd[:, j] = (np.array(ph.rhs(zp[:6], zp[6:], seed_params))
                        - np.array(ph.rhs(zm[:6], zm[6:], seed_params))) / (2 * h)  # fmt: skip
        scale = np.maximum(1.0, np.abs(analytic))
        assert np.max(np.abs(analytic - fd) / scale) < JACOBIAN_FD_RTOL


def test_hover_gives_zero_acceleration(seed_params):
    p = seed_params
    throttle = p.mass_kg * p.gravity_m_s2 / p.max_thrust_n
    xdot = ph.rhs((100.0, 0.0, 0.0, 0.0, 0.0, 0.0), (throttle, 0.0), p)
    np.testing.assert_allclose(xdot, 0.0, atol=1e-12)


def test_free_fall_without_air_is_g(seed_params):
    p = dataclasses.replace(seed_params, air_density_kg_m3=0.0)
    xdot = ph.rhs((300.0, 5.0, -50.0, 3.0, -1.0, 0.2), (0.0, 0.1), p)
    np.testing.assert_allclose(xdot, (-50.0, 3.0, -p.gravity_m_s2, 0.0, 0.2, 0.0), atol=1e-12)


def test_thrust_direction_and_torque_sign(seed_params):
    p = dataclasses.replace(seed_params, air_density_kg_m3=0.0)
    phi, delta, thr = -0.3, 0.1, 0.6
    f_up, f_north, moment = ph.wrench((100.0, 0, 0, 0, phi, 0), (thr, delta), p)
    thrust = thr * p.max_thrust_n
    assert f_up == pytest.approx(thrust * math.cos(phi + delta))
    assert f_north == pytest.approx(thrust * math.sin(phi + delta))
    # SPEC: M_tvc = -l_cm F sin(delta): a positive gimbal pitches the nose toward negative phi.
    assert moment == pytest.approx(-p.cm_to_gimbal_m * thrust * math.sin(delta))
    assert moment < 0


def test_aero_force_never_adds_energy(seed_params):
    x, _ = random_states(500, seed=3)
    for xi in x:
        f_up, f_north, _ = ph.wrench(tuple(xi), (0.0, 0.0), seed_params)
        assert f_up * xi[2] + f_north * xi[3] <= 1e-9


def test_pitch_moment_restores_tail_first_descent(seed_params):
    # Upright, falling: alpha = 180 deg. Pitch the nose slightly north (phi > 0): alpha < 180,
    # the moment must push phi back down, and vice versa.
    for phi, sign in ((0.05, -1), (-0.05, +1)):
        _, _, moment = ph.wrench((300.0, 0, -60.0, 0, phi, 0), (0.0, 0.0), seed_params)
        assert np.sign(moment) == sign


def test_belly_flop_moment_pitches_the_vehicle_upright(seed_params):
    _, _, moment = ph.wrench((550.0, 0, -123.0, 0, -math.pi / 2, 0), (0.0, 0.0), seed_params)
    assert moment > 0  # phi grows from -90 deg toward 0


def test_values_and_derivatives_finite_at_zero_airspeed(seed_params):
    xs, us = ca.SX.sym("x", 6), ca.SX.sym("u", 2)
    f = ph.casadi_rhs_function(seed_params)
    out = f(xs, us)
    z = ca.vertcat(xs, us)
    g = ca.Function("g", [xs, us], [out, ca.jacobian(out, z), ca.hessian(ca.sum1(out), z)[0]])
    for x in ((20.0, 0, 0, 0, 0, 0), (20.0, 0, 0, 0, -1.5, 0.3)):
        for value in g(x, (0.5, 0.05)):
            assert np.all(np.isfinite(np.array(value)))
    assert np.all(np.isfinite(ph.rhs((20.0, 0, 0, 0, 0, 0), (0.5, 0.0), seed_params)))


def test_scaled_aero_scales_each_column(seed_params):
    x = (300.0, 0, -80.0, 10.0, -1.0, 0.0)
    base = np.array(ph.wrench(x, (0.0, 0.0), seed_params))
    doubled = dataclasses.replace(seed_params, aero=seed_params.aero.scaled(2.0, 2.0, 2.0))
    np.testing.assert_allclose(np.array(ph.wrench(x, (0.0, 0.0), doubled)), 2 * base, rtol=1e-12)


def test_shifted_cm_transfers_the_aero_moment(seed_params):
    # Independent check in MuJoCo's 3-D frame (X north, Y, Z up; pitch positive about +Y): the
    # aero force acts through the nominal CM O; about the shifted CM P = O + d * nose the extra
    # moment is (O - P) x F. Thrust is unchanged (its arm already includes d in cm_to_gimbal_m).
    x, u, d = (300.0, 0.0, -80.0, 10.0, -1.0, 0.2), (0.6, 0.05), 0.7
    base = ph.wrench(x, u, seed_params)
    a_up, a_north, _ = ph.aero_wrench(x, seed_params)
    nose_xyz = np.array([math.sin(x[4]), 0.0, math.cos(x[4])])
    torque = np.cross(-d * nose_xyz, np.array([a_north, 0.0, a_up]))
    shifted = ph.shifted_cm_wrench(x, u, seed_params, d)
    assert shifted[:2] == base[:2]
    assert shifted[2] == pytest.approx(base[2] + torque[1], rel=1e-12)


def test_traced_physics_is_bit_identical_and_refuses_state_branches(seed_params):
    from starship_mj.codegen import compile_function, trace

    def fn(v_up, v_north, phi, throttle, gimbal, ops):
        return ph.wrench((0.0, 0.0, v_up, v_north, phi, 0.0), (throttle, gimbal), seed_params, ops)

    args = ("v_up", "v_north", "phi", "throttle", "gimbal")
    traced = compile_function("w", args, trace(fn, args, ("a", "b", "c")), "a, b, c")
    x, u = random_states(100, seed=5)
    for xi, ui in zip(x, u, strict=True):
        assert traced(xi[2], xi[3], xi[4], ui[0], ui[1]) == ph.wrench(
            tuple(xi), tuple(ui), seed_params
        )

    def branches(v, ops):
        return (v if v else 0.0,)

    with pytest.raises(TypeError, match="must not branch"):
        trace(branches, ("v",), ("out",))


# --- the state layout, the new operations, the mass flow ------------------------------------------


def test_state_layout_names_units_and_extension():
    base = ph.BASE_LAYOUT
    assert base.names == ph.STATE_NAMES and base.size == ph.N_STATES
    assert [base.index(n) for n in base.names] == list(range(base.size))
    grown = base.extended(("mass",), ("kg",))
    assert grown == ph.MASS_LAYOUT and grown.index("mass") == ph.MASS == base.size
    assert all(grown.index(n) == base.index(n) for n in base.names)  # base keeps its places
    assert grown.has("mass") and not base.has("mass")
    with pytest.raises(KeyError, match="no state 'mass'"):
        base.index("mass")
    with pytest.raises(ValueError, match="unique"):
        base.extended(("phi",), ("rad",))
    with pytest.raises(ValueError, match="units"):
        ph.StateLayout(("a", "b"), ("m",))


def test_saturations_and_switches_agree_on_every_backend():
    def law(a, b, ops):
        return (
            ops.fmin(ops.fmax(a, -1.0), 2.0),
            ops.where(a > b, ops.exp(b), ops.log(1.0 + b * b)),
            (a * a + 1.0) ** 0.142857,
        )

    rng = np.random.default_rng(9)
    pts = rng.normal(size=(50, 2)) * 3
    floats = np.array([law(float(a), float(b), ph.FLOAT_OPS) for a, b in pts])
    numpy = np.array(law(pts[:, 0], pts[:, 1], ph.NUMPY_OPS)).T
    a, b = ca.SX.sym("a"), ca.SX.sym("b")
    f = ca.Function("law", [a, b], [ca.vertcat(*law(a, b, ph.casadi_ops()))])
    symbolic = np.array([np.array(f(x, y)).ravel() for x, y in pts])
    np.testing.assert_allclose(numpy, floats, rtol=VECTOR_MATH_RTOL, atol=0.0)
    np.testing.assert_allclose(symbolic, floats, rtol=SYMBOLIC_NUMERIC_TOL, atol=0.0)


def test_mass_flow_and_inertia_scaling(seed_params):
    """m' = -F_max throttle / (Isp g0); at half the mass the same wrench accelerates twice as
    hard (the pitch inertia scales with the mass: I = I0 m / m0)."""
    p = dataclasses.replace(seed_params, isp_s=330.0)
    assert p.layout == ph.MASS_LAYOUT and seed_params.layout == ph.BASE_LAYOUT
    x6 = (300.0, 5.0, -80.0, 3.0, -0.8, 0.1)
    u = (0.6, 0.05)
    full = ph.rhs((*x6, p.mass_kg), u, p)
    half = ph.rhs((*x6, 0.5 * p.mass_kg), u, p)
    assert full[ph.MASS] == half[ph.MASS] == -p.max_thrust_n * u[0] / (330.0 * ph.G0_M_S2)
    assert full[:6] == ph.rhs(x6, u, seed_params)  # at the initial mass: the constant-mass rhs
    g = p.gravity_m_s2
    assert half[ph.V_UP] + g == pytest.approx(2.0 * (full[ph.V_UP] + g), rel=1e-14)
    assert half[ph.V_NORTH] == pytest.approx(2.0 * full[ph.V_NORTH], rel=1e-14)
    assert half[ph.OMEGA] == pytest.approx(2.0 * full[ph.OMEGA], rel=1e-14)


def test_wind_is_the_air_moving_past_the_vehicle(seed_params):
    """The aero force depends on v - w only: a vehicle drifting with the air feels none."""
    x = (300.0, 0.0, -60.0, 12.0, -1.2, 0.0)
    drifting = ph.aero_wrench(x, seed_params, wind_m_s=(x[2], x[3]))
    assert all(abs(c) < 1e-9 for c in drifting)
    shifted = ph.aero_wrench((300.0, 0.0, -50.0, 2.0, -1.2, 0.0), seed_params)
    assert ph.aero_wrench(x, seed_params, wind_m_s=(-10.0, 10.0)) == pytest.approx(shifted)


def test_every_backend_agrees_with_wind_and_a_mass_state(seed_params):
    """Floats, NumPy and CasADi (with the wind as an input) give the same 7-state rhs."""
    p = dataclasses.replace(seed_params, isp_s=330.0)
    x6, u = random_states(40, seed=11)
    rng = np.random.default_rng(12)
    x = np.column_stack([x6, rng.uniform(0.6, 1.0, len(x6)) * p.mass_kg])
    w = rng.normal(size=(len(x6), 2)) * [3.0, 12.0]
    cases = list(zip(x, u, w, strict=True))
    floats = np.array([ph.rhs(tuple(xi), tuple(ui), p, wind_m_s=tuple(wi)) for xi, ui, wi in cases])
    np.testing.assert_allclose(ph.rhs_array(x, u, p, w), floats, rtol=0, atol=1e-12)
    f = ph.casadi_rhs_function(p, with_wind=True)
    symbolic = np.array([np.array(f(xi, ui, wi)).ravel() for xi, ui, wi in cases])
    scale = np.maximum(1.0, np.abs(floats))
    assert np.max(np.abs(symbolic - floats) / scale) <= SYMBOLIC_NUMERIC_TOL
