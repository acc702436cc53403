"""The ONE definition of the vehicle's physics: thrust, gimbal, aerodynamics, equations of motion.

Every engine calls these functions: CasADi traces them symbolically (the optimizer, the costate
audit), NumPy/``solve_ivp`` evaluate them on floats or arrays, and the MuJoCo force callback writes
:func:`wrench` into ``qfrc_applied``. The code is written once against a tiny math backend
(:class:`Ops`) so it never branches on the state: no Python ``if``, no clipping.

Conventions (SPEC section 1, ``docs/conventions.md``)
------------------------------------------------------
State ``x = (r_up, r_north, v_up, v_north, phi, omega)`` (m, m/s, rad, rad/s), control
``u = (throttle, gimbal_rad)``. The nose points along ``e_x = (cos phi, sin phi)`` in (up, north);
``e_z = (-sin phi, cos phi)``. Angle of attack: ``(cos alpha, sin alpha) = (v.e_x, v.e_z) / |v|``.
Thrust acts ``l_cm`` aft of the CM along ``phi + delta``; its torque is ``-l_cm F sin(delta)``.
Aero force ``q L D (cx e_x + cz e_z)``, moment ``q L pi (D/2)^2 cm``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeAlias

import numpy as np

from starship_mj.aero import AeroModel, load_aero_model
from starship_mj.scenario import Scenario

# A state or control: a sequence of floats, an array (components along axis 0) or CasADi scalars.
Vector: TypeAlias = Sequence[Any] | np.ndarray

STATE_NAMES = ("r_up", "r_north", "v_up", "v_north", "phi", "omega")
STATE_UNITS = ("m", "m", "m/s", "m/s", "rad", "rad/s")
CONTROL_NAMES = ("throttle", "gimbal")
N_STATES = 6
N_CONTROLS = 2

# Below this airspeed (m/s) the flow direction is blended toward "none": (cos a, sin a) =
# v_body / sqrt(|v|^2 + V_EPS^2). It keeps the aero derivatives finite at |v| = 0 (the final
# state) while changing forces by < 1e-4 relative above 1 m/s, where q itself is < 1 Pa.
V_EPS_M_S = 1e-2


@dataclass(frozen=True)
class Ops:
    """The math functions the physics needs, for one backend."""

    sin: Callable[[Any], Any]
    cos: Callable[[Any], Any]
    sqrt: Callable[[Any], Any]


FLOAT_OPS = Ops(math.sin, math.cos, math.sqrt)  # Python floats: fastest single-point calls
NUMPY_OPS = Ops(np.sin, np.cos, np.sqrt)  # arrays: many states at once


def _casadi_ops() -> Ops:
    import casadi as ca

    return Ops(ca.sin, ca.cos, ca.sqrt)


@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters of one vehicle, SI units (built from a scenario, or dispersed)."""

    mass_kg: float
    pitch_inertia_kg_m2: float
    cm_to_gimbal_m: float
    max_thrust_n: float
    ref_length_m: float
    ref_diameter_m: float
    gravity_m_s2: float
    air_density_kg_m3: float
    aero: AeroModel

    @property
    def force_ref_m2(self) -> float:
        """Reference area of the force coefficients, ``L_ref * D_ref`` (m^2)."""
        return self.ref_length_m * self.ref_diameter_m

    @property
    def moment_ref_m3(self) -> float:
        """Reference volume of the moment coefficient, ``L_ref * pi * (D_ref/2)^2`` (m^3)."""
        return self.ref_length_m * math.pi * (self.ref_diameter_m / 2.0) ** 2


def params_from_scenario(scenario: Scenario, aero: AeroModel | None = None) -> VehicleParams:
    """Vehicle parameters of a scenario; loads (and validates) its aero table unless given."""
    v, e = scenario.vehicle, scenario.environment
    if aero is None:
        aero = load_aero_model(scenario.aero_table_path())
    return VehicleParams(
        mass_kg=v.mass_kg,
        pitch_inertia_kg_m2=v.pitch_inertia_kg_m2,
        cm_to_gimbal_m=v.cm_to_gimbal_m,
        max_thrust_n=v.max_thrust_n,
        ref_length_m=v.length_m,
        ref_diameter_m=v.diameter_m,
        gravity_m_s2=e.gravity_m_s2,
        air_density_kg_m3=e.air_density_kg_m3,
        aero=aero,
    )


def aero_coefficients(cos_a: Any, sin_a: Any, aero: AeroModel) -> tuple[Any, Any, Any]:
    """``(cx, cz, cm)`` from the flow direction cosines, by the table's Fourier series.

    ``cos(k a) + i sin(k a) = (cos a + i sin a)^k`` is built by recursion, so the only operations
    are products and sums: valid for floats, arrays and CasADi symbols alike.
    """
    cc, sc = aero.cos_coeffs, aero.sin_coeffs
    cx = float(cc[0, 0])
    cz = float(cc[1, 0])
    cm = float(cc[2, 0])
    ck, sk = 1.0, 0.0
    for k in range(1, aero.harmonics + 1):
        ck, sk = ck * cos_a - sk * sin_a, sk * cos_a + ck * sin_a
        # Skip exact zeros: the default table has a single harmonic per column.
        if cc[0, k]:
            cx = cx + float(cc[0, k]) * ck
        if sc[0, k]:
            cx = cx + float(sc[0, k]) * sk
        if cc[1, k]:
            cz = cz + float(cc[1, k]) * ck
        if sc[1, k]:
            cz = cz + float(sc[1, k]) * sk
        if cc[2, k]:
            cm = cm + float(cc[2, k]) * ck
        if sc[2, k]:
            cm = cm + float(sc[2, k]) * sk
    return cx, cz, cm


def thrust_wrench(
    x: Vector, u: Vector, p: VehicleParams, ops: Ops = FLOAT_OPS
) -> tuple[Any, Any, Any]:
    """Engine force (N, world up/north) and its pitch moment about the CM (N m).

    Thrust ``F_max * throttle`` acts at the gimbal, ``l_cm`` aft of the CM, along ``phi + delta``.
    """
    phi = x[4]
    throttle, gimbal = u[0], u[1]
    thrust = p.max_thrust_n * throttle
    thrust_angle = phi + gimbal
    f_up = thrust * ops.cos(thrust_angle)
    f_north = thrust * ops.sin(thrust_angle)
    moment = -p.cm_to_gimbal_m * thrust * ops.sin(gimbal)
    return f_up, f_north, moment


def aero_wrench(x: Vector, p: VehicleParams, ops: Ops = FLOAT_OPS) -> tuple[Any, Any, Any]:
    """Aerodynamic force (N, world up/north) and pitch moment about the CM (N m)."""
    v_up, v_north, phi = x[2], x[3], x[4]
    sin_phi, cos_phi = ops.sin(phi), ops.cos(phi)
    # Body-frame velocity along e_x (nose) and e_z.
    v_bx = v_up * cos_phi + v_north * sin_phi
    v_bz = -v_up * sin_phi + v_north * cos_phi
    speed_sq = v_up * v_up + v_north * v_north
    inv_speed = 1.0 / ops.sqrt(speed_sq + V_EPS_M_S * V_EPS_M_S)
    cx, cz, cm = aero_coefficients(v_bx * inv_speed, v_bz * inv_speed, p.aero)
    q = 0.5 * p.air_density_kg_m3 * speed_sq
    force_scale = q * p.force_ref_m2
    # Body (cx, cz) mapped with the same rotation as the thrust (SPEC erratum 1).
    f_up = force_scale * (cx * cos_phi - cz * sin_phi)
    f_north = force_scale * (cx * sin_phi + cz * cos_phi)
    moment = q * p.moment_ref_m3 * cm
    return f_up, f_north, moment


def wrench(x: Vector, u: Vector, p: VehicleParams, ops: Ops = FLOAT_OPS) -> tuple[Any, Any, Any]:
    """Thrust + aerodynamic wrench on the vehicle, gravity excluded.

    Parameters
    ----------
    x : sequence of 6
        State ``(r_up, r_north, v_up, v_north, phi, omega)``; floats, arrays of equal shape, or
        CasADi scalars (index a CasADi vector as ``x[i]``).
    u : sequence of 2
        ``(throttle, gimbal_rad)``.
    p : VehicleParams
    ops : Ops
        Backend: :data:`FLOAT_OPS`, :data:`NUMPY_OPS`, :func:`casadi_ops`, or the tracer of
        :mod:`starship_mj.codegen`.

    Returns
    -------
    (f_up_n, f_north_n, moment_pitch_n_m)
        World-frame force (N) at the CM and the pitch moment (N m, positive increases ``phi``).
    """
    t_up, t_north, t_moment = thrust_wrench(x, u, p, ops)
    a_up, a_north, a_moment = aero_wrench(x, p, ops)
    return t_up + a_up, t_north + a_north, t_moment + a_moment


def shifted_cm_wrench(
    x: Vector, u: Vector, p: VehicleParams, cm_offset_m: float, ops: Ops = FLOAT_OPS
) -> tuple[Any, Any, Any]:
    """:func:`wrench` of a vehicle whose CM sits ``cm_offset_m`` toward the nose of the nominal one.

    ``p.cm_to_gimbal_m`` must already include the offset (the engine arm is longer). The aero
    table is referenced to the nominal CM, so its moment is transferred to the shifted CM:
    ``M = M_ref - offset * (F_aero . e_z)``.
    """
    f_up, f_north, moment = wrench(x, u, p, ops)
    if cm_offset_m:  # a parameter, not the state
        a_up, a_north, _ = aero_wrench(x, p, ops)
        moment = moment - cm_offset_m * (a_north * ops.cos(x[4]) - a_up * ops.sin(x[4]))
    return f_up, f_north, moment


def rhs(
    x: Vector, u: Vector, p: VehicleParams, ops: Ops = FLOAT_OPS
) -> tuple[Any, Any, Any, Any, Any, Any]:
    """State derivative ``x' = f(x, u)``; same argument conventions as :func:`wrench`."""
    f_up, f_north, moment = wrench(x, u, p, ops)
    return (
        x[2],
        x[3],
        -p.gravity_m_s2 + f_up / p.mass_kg,
        f_north / p.mass_kg,
        x[5],
        moment / p.pitch_inertia_kg_m2,
    )


def hull_corner_heights(
    x: Vector, p: VehicleParams, ops: Ops = FLOAT_OPS
) -> tuple[Any, Any, Any, Any]:
    """Heights above ground (m) of the hull's four corners in the pitch plane.

    The hull is the ``length x diameter`` rectangle whose aft end (the leg plane) sits
    ``cm_to_gimbal_m`` behind the CM along ``-e_x``.
    """
    r_up, phi = x[0], x[4]
    cos_phi, sin_phi = ops.cos(phi), ops.sin(phi)
    aft, nose = -p.cm_to_gimbal_m, p.ref_length_m - p.cm_to_gimbal_m
    half = p.ref_diameter_m / 2.0
    return (
        r_up + aft * cos_phi + half * sin_phi,
        r_up + aft * cos_phi - half * sin_phi,
        r_up + nose * cos_phi + half * sin_phi,
        r_up + nose * cos_phi - half * sin_phi,
    )


def angle_of_attack(x: np.ndarray) -> np.ndarray:
    """Angle of attack (rad, in [0, 2 pi)) for diagnostics and plots; x has shape (..., 6).

    Not used by the dynamics (which never needs the angle itself).
    """
    x = np.asarray(x, dtype=float)
    phi = x[..., 4]
    v_bx = x[..., 2] * np.cos(phi) + x[..., 3] * np.sin(phi)
    v_bz = -x[..., 2] * np.sin(phi) + x[..., 3] * np.cos(phi)
    return np.mod(np.arctan2(v_bz, v_bx), 2 * np.pi)


def casadi_ops() -> Ops:
    """The CasADi backend (imports CasADi on first use)."""
    return _casadi_ops()


def casadi_rhs_function(p: VehicleParams, name: str = "rhs") -> Any:
    """``ca.Function(name, [x(6), u(2)], [xdot(6)])`` built from SX symbols."""
    import casadi as ca

    x = ca.SX.sym("x", N_STATES)
    u = ca.SX.sym("u", N_CONTROLS)
    xdot = ca.vertcat(*rhs([x[i] for i in range(N_STATES)], [u[0], u[1]], p, casadi_ops()))
    return ca.Function(name, [x, u], [xdot], ["x", "u"], ["xdot"])


def rhs_array(x: np.ndarray, u: np.ndarray, p: VehicleParams) -> np.ndarray:
    """Vectorised state derivative: x shape (n, 6), u shape (n, 2) -> shape (n, 6)."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    out = rhs(x.T, u.T, p, NUMPY_OPS)
    return np.stack([np.broadcast_to(np.asarray(c, dtype=float), x.shape[:-1]) for c in out], -1)
