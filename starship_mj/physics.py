"""The ONE definition of the vehicle's physics: thrust, gimbal, aerodynamics, equations of motion.

Every engine calls these functions: CasADi traces them symbolically (the optimizer, the costate
audit), NumPy/``solve_ivp`` evaluate them on floats or arrays, and the MuJoCo force callback writes
:func:`wrench` into ``qfrc_applied``. The code is written once against a tiny math backend
(:class:`Ops`) so it never branches on the state: no Python ``if``, no clipping.

Conventions (SPEC section 1, ``docs/conventions.md``)
------------------------------------------------------
State ``x = (r_up, r_north, v_up, v_north, phi, omega)`` (m, m/s, rad, rad/s; :data:`BASE_LAYOUT`,
with the mass appended when it is a state: :class:`StateLayout`), control
``u = (throttle, gimbal_rad)``. The nose points along ``e_x = (cos phi, sin phi)`` in (up, north);
``e_z = (-sin phi, cos phi)``. Angle of attack: ``(cos alpha, sin alpha) = (v.e_x, v.e_z) / |v|``.
Thrust acts ``l_cm`` aft of the CM along ``phi + delta``; its torque is ``-l_cm F sin(delta)``.
Aero force ``q L D (cx e_x + cz e_z)``, moment ``q L pi (D/2)^2 cm``, with ``q`` and ``alpha``
taken from the air-relative velocity ``v - w`` (``w`` the wind at the CM). The forces are a sum
of pure terms (:data:`FORCE_TERMS`); ``docs/architecture.md`` shows how to add one.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeAlias

import numpy as np

from starship_mj.aero import AeroModel, load_aero_model
from starship_mj.fingerprint import ContentCache, content_hash
from starship_mj.geometry import feet_half_span_m

# The state layout (its own module: the trajectory needs it without the physics), re-exported.
from starship_mj.layout import BASE_LAYOUT as BASE_LAYOUT
from starship_mj.layout import BASE_SLICE as BASE_SLICE
from starship_mj.layout import CONTROL_NAMES as CONTROL_NAMES
from starship_mj.layout import MASS as MASS
from starship_mj.layout import MASS_LAYOUT as MASS_LAYOUT
from starship_mj.layout import N_CONTROLS as N_CONTROLS
from starship_mj.layout import N_STATES as N_STATES
from starship_mj.layout import OMEGA as OMEGA
from starship_mj.layout import PHI as PHI
from starship_mj.layout import R_NORTH as R_NORTH
from starship_mj.layout import R_UP as R_UP
from starship_mj.layout import STATE_NAMES as STATE_NAMES
from starship_mj.layout import STATE_UNITS as STATE_UNITS
from starship_mj.layout import V_NORTH as V_NORTH
from starship_mj.layout import V_UP as V_UP
from starship_mj.layout import StateLayout as StateLayout
from starship_mj.scenario import Scenario

# A state or control: a sequence of floats, an array (components along axis 0) or CasADi scalars.
Vector: TypeAlias = Sequence[Any] | np.ndarray
# (f_up_n, f_north_n, moment_pitch_n_m): a force at the CM in world axes and the pitch moment.
Wrench: TypeAlias = tuple[Any, Any, Any]

# Standard gravity (m/s^2): the Isp convention, whatever the scenario's local gravity.
G0_M_S2 = 9.80665
# Still air: the wind value (w_up, w_north) in m/s that reproduces the first stage exactly.
CALM_WIND_M_S: tuple[float, float] = (0.0, 0.0)


# Below this airspeed (m/s) the flow direction is blended toward "none": (cos a, sin a) =
# v_body / sqrt(|v|^2 + V_EPS^2). It keeps the aero derivatives finite at |v| = 0 (the final
# state) while changing forces by < 1e-4 relative above 1 m/s, where q itself is < 1 Pa.
V_EPS_M_S = 1e-2


def _float_where(condition: Any, if_true: Any, if_false: Any) -> Any:
    return if_true if condition else if_false


@dataclass(frozen=True)
class Ops:
    """The math functions the physics needs, for one backend.

    ``fmin``/``fmax``/``where`` are the saturations and switches: the physics never tests the
    state with a Python ``if`` (a CasADi or traced value has no truth value). ``where(c, a, b)``
    is ``a`` where the comparison ``c`` holds, else ``b``; both branches are evaluated. NaN
    handling of ``fmin``/``fmax`` follows each backend (floats: Python's ``min``/``max``).
    Powers use the ``**`` operator, which every backend supports.
    """

    sin: Callable[[Any], Any]
    cos: Callable[[Any], Any]
    sqrt: Callable[[Any], Any]
    exp: Callable[[Any], Any]
    log: Callable[[Any], Any]
    fmin: Callable[[Any, Any], Any]
    fmax: Callable[[Any, Any], Any]
    where: Callable[[Any, Any, Any], Any]


# Python floats: fastest single-point calls.
FLOAT_OPS = Ops(math.sin, math.cos, math.sqrt, math.exp, math.log, min, max, _float_where)
# Arrays: many states at once.
NUMPY_OPS = Ops(np.sin, np.cos, np.sqrt, np.exp, np.log, np.minimum, np.maximum, np.where)


def _casadi_ops() -> Ops:
    import casadi as ca

    return Ops(ca.sin, ca.cos, ca.sqrt, ca.exp, ca.log, ca.fmin, ca.fmax, ca.if_else)


@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters of one vehicle, SI units (built from a scenario, or dispersed).

    ``isp_s`` is the engine's specific impulse (s); 0 means constant mass (the seed) and the
    state is :data:`BASE_LAYOUT`; above 0 the mass is a 7th state (:data:`MASS_LAYOUT`),
    ``m' = -F / (isp_s g0)``, ``mass_kg`` is its initial value and the pitch inertia scales as
    ``I0 m / m0``.
    """

    mass_kg: float
    pitch_inertia_kg_m2: float
    cm_to_gimbal_m: float
    max_thrust_n: float
    ref_length_m: float
    ref_diameter_m: float
    gravity_m_s2: float
    air_density_kg_m3: float
    aero: AeroModel
    isp_s: float = 0.0

    @property
    def force_ref_m2(self) -> float:
        """Reference area of the force coefficients, ``L_ref * D_ref`` (m^2)."""
        return self.ref_length_m * self.ref_diameter_m

    @property
    def moment_ref_m3(self) -> float:
        """Reference volume of the moment coefficient, ``L_ref * pi * (D_ref/2)^2`` (m^3)."""
        return self.ref_length_m * math.pi * (self.ref_diameter_m / 2.0) ** 2

    @property
    def layout(self) -> StateLayout:
        """The state layout of this vehicle's equations of motion."""
        return MASS_LAYOUT if self.isp_s > 0 else BASE_LAYOUT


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


# scenario_params' cache (a flight asks for its scenario's vehicle each time it is flown).
_PARAMS_CACHE: ContentCache[VehicleParams] = ContentCache(16)


def _table_digest(scenario: Scenario) -> str | None:
    path = scenario.aero_table_path()
    if path is None:
        return None
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None  # params_from_scenario reports the unreadable table


def scenario_params(scenario: Scenario) -> VehicleParams:
    """:func:`params_from_scenario`, cached by content (loading the aero table is not free).

    The key is the scenario's value, its folder (which takes no part in its equality) and a hash
    of the aero table file's bytes: two scenarios that compare equal but read different tables
    (same name, other folder, or an edited file) never share parameters.
    """
    key = (scenario, scenario.base_dir, _table_digest(scenario))
    return _PARAMS_CACHE.get(key, lambda: params_from_scenario(scenario))


def params_key(p: VehicleParams) -> str:
    """A content fingerprint of the physics: every field's value, the aero coefficients included
    (derived from the fields, so a new field can never be left out)."""
    return content_hash(p)


def aero_coefficients(cos_a: Any, sin_a: Any, aero: AeroModel) -> tuple[Any, Any, Any]:
    """``(cx, cz, cm)`` from the flow direction cosines, by the table's Fourier series.

    ``cos(k a) + i sin(k a) = (cos a + i sin a)^k`` is built by recursion, so the only operations
    are products and sums: valid for floats, arrays and CasADi symbols alike.
    """
    # Python floats from the tables (tolist; no NumPy scalars enter CasADi), or the tracer's
    # run-time parameters when the tables hold them (starship_mj/sim/native.py).
    cc, sc = aero.cos_coeffs.tolist(), aero.sin_coeffs.tolist()
    coeffs = [cc[j][0] for j in range(3)]  # cx, cz, cm
    ck, sk = 1.0, 0.0
    for k in range(1, aero.harmonics + 1):
        ck, sk = ck * cos_a - sk * sin_a, sk * cos_a + ck * sin_a
        # Skip exact zeros: the default table has a single harmonic per column.
        for j in range(3):
            if cc[j][k]:
                coeffs[j] = coeffs[j] + cc[j][k] * ck
            if sc[j][k]:
                coeffs[j] = coeffs[j] + sc[j][k] * sk
    return coeffs[0], coeffs[1], coeffs[2]


# -- Force terms --------------------------------------------------------------------------------
# Each term is a pure function ``term(t, x, u, p, wind_m_s, ops) -> Wrench``: time (s), state (any
# layout; terms read the components they need by name), control, parameters, the air velocity at
# the CM (m/s, (up, north), evaluated by the caller from the world at (t, r_up)), and the backend.
# :data:`FORCE_TERMS` lists them; :func:`wrench` sums them in that order. docs/architecture.md
# walks through adding one.
ForceTerm: TypeAlias = Callable[[Any, Vector, Vector, VehicleParams, Any, Ops], Wrench]


def thrust_n(u: Vector, p: VehicleParams) -> Any:
    """Engine thrust (N): ``F_max * throttle``."""
    return p.max_thrust_n * u[0]


def thrust_term(t: Any, x: Vector, u: Vector, p: VehicleParams, wind_m_s: Any, ops: Ops) -> Wrench:
    """Engine force (N, world up/north) and its pitch moment about the CM (N m).

    Thrust ``F_max * throttle`` acts at the gimbal, ``l_cm`` aft of the CM, along ``phi + delta``.
    """
    phi = x[PHI]
    gimbal = u[1]
    thrust = thrust_n(u, p)
    thrust_angle = phi + gimbal
    f_up = thrust * ops.cos(thrust_angle)
    f_north = thrust * ops.sin(thrust_angle)
    moment = -p.cm_to_gimbal_m * thrust * ops.sin(gimbal)
    return f_up, f_north, moment


def aero_term(t: Any, x: Vector, u: Vector, p: VehicleParams, wind_m_s: Any, ops: Ops) -> Wrench:
    """Aerodynamic force (N, world up/north) and pitch moment about the CM (N m).

    Dynamic pressure, angle of attack and force directions all come from the air-relative
    velocity ``v - w`` (``wind_m_s`` = w, the air's velocity at the CM).
    """
    v_up = x[V_UP] - wind_m_s[0]
    v_north = x[V_NORTH] - wind_m_s[1]
    phi = x[PHI]
    sin_phi, cos_phi = ops.sin(phi), ops.cos(phi)
    # Body-frame air velocity along e_x (nose) and e_z.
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


# The forces on the vehicle besides gravity, summed in this order by :func:`wrench`.
FORCE_TERMS: tuple[ForceTerm, ...] = (thrust_term, aero_term)


def thrust_wrench(x: Vector, u: Vector, p: VehicleParams, ops: Ops = FLOAT_OPS) -> Wrench:
    """:func:`thrust_term` at t = 0 (it depends on neither time nor wind)."""
    return thrust_term(0.0, x, u, p, CALM_WIND_M_S, ops)


def aero_wrench(
    x: Vector, p: VehicleParams, ops: Ops = FLOAT_OPS, wind_m_s: Any = CALM_WIND_M_S
) -> Wrench:
    """:func:`aero_term` (it depends on neither time nor control)."""
    return aero_term(0.0, x, (0.0, 0.0), p, wind_m_s, ops)


def wrench(
    x: Vector,
    u: Vector,
    p: VehicleParams,
    ops: Ops = FLOAT_OPS,
    *,
    wind_m_s: Any = CALM_WIND_M_S,
    t: Any = 0.0,
) -> Wrench:
    """The sum of :data:`FORCE_TERMS`: every force on the vehicle but gravity.

    Parameters
    ----------
    x : sequence of ``p.layout.size``
        State ``(r_up, r_north, v_up, v_north, phi, omega[, mass])``; floats, arrays of equal
        shape, or CasADi scalars (index a CasADi vector as ``x[i]``).
    u : sequence of 2
        ``(throttle, gimbal_rad)``.
    p : VehicleParams
    ops : Ops
        Backend: :data:`FLOAT_OPS`, :data:`NUMPY_OPS`, :func:`casadi_ops`, or the tracer of
        :mod:`starship_mj.codegen`.
    wind_m_s : pair
        Air velocity at the CM ``(w_up, w_north)`` (m/s); the aerodynamics see ``v - w``.
    t : float
        Time (s), for terms that depend on it.

    Returns
    -------
    (f_up_n, f_north_n, moment_pitch_n_m)
        World-frame force (N) at the CM and the pitch moment (N m, positive increases ``phi``).
    """
    f_up, f_north, moment = FORCE_TERMS[0](t, x, u, p, wind_m_s, ops)
    for term in FORCE_TERMS[1:]:
        d_up, d_north, d_moment = term(t, x, u, p, wind_m_s, ops)
        f_up, f_north, moment = f_up + d_up, f_north + d_north, moment + d_moment
    return f_up, f_north, moment


def shifted_cm_wrench(
    x: Vector,
    u: Vector,
    p: VehicleParams,
    cm_offset_m: float,
    ops: Ops = FLOAT_OPS,
    *,
    wind_m_s: Any = CALM_WIND_M_S,
    t: Any = 0.0,
) -> Wrench:
    """:func:`wrench` of a vehicle whose CM sits ``cm_offset_m`` toward the nose of the nominal one.

    ``p.cm_to_gimbal_m`` must already include the offset (the engine arm is longer). The aero
    table is referenced to the nominal CM, so its moment is transferred to the shifted CM:
    ``M = M_ref - offset * (F_aero . e_z)``.
    """
    f_up, f_north, moment = wrench(x, u, p, ops, wind_m_s=wind_m_s, t=t)
    if cm_offset_m:  # a parameter, not the state
        a_up, a_north, _ = aero_wrench(x, p, ops, wind_m_s)
        moment = moment - cm_offset_m * (a_north * ops.cos(x[PHI]) - a_up * ops.sin(x[PHI]))
    return f_up, f_north, moment


def mass_flow_kg_s(u: Vector, p: VehicleParams) -> Any:
    """Propellant mass flow ``m' = -F / (isp_s g0)`` (kg/s); requires ``p.isp_s > 0``."""
    return -thrust_n(u, p) / (p.isp_s * G0_M_S2)


def mass_and_inertia(x: Vector, p: VehicleParams) -> tuple[Any, Any]:
    """Mass (kg) and pitch inertia (kg m^2): constant, or from the mass state (``I0 m / m0``)."""
    if p.isp_s > 0:  # a parameter, not the state
        mass = x[MASS]
        return mass, p.pitch_inertia_kg_m2 * (mass / p.mass_kg)
    return p.mass_kg, p.pitch_inertia_kg_m2


def initial_extra_states(p: VehicleParams) -> tuple[float, ...]:
    """Initial values of the states after the base layout in ``p.layout`` (mass: ``p.mass_kg``)."""
    start = {"mass": p.mass_kg}
    return tuple(start[name] for name in p.layout.names[BASE_LAYOUT.size :])


def extended_state(x_base: Sequence[float], p: VehicleParams) -> tuple[float, ...]:
    """A base-layout state completed to ``p.layout`` with :func:`initial_extra_states`."""
    return (*(float(v) for v in x_base), *initial_extra_states(p))


def rhs(
    x: Vector,
    u: Vector,
    p: VehicleParams,
    ops: Ops = FLOAT_OPS,
    *,
    wind_m_s: Any = CALM_WIND_M_S,
    t: Any = 0.0,
) -> tuple[Any, ...]:
    """State derivative ``x' = f(t, x, u)`` in ``p.layout``; arguments as for :func:`wrench`.

    Gravity is the one body force that acts per unit mass (MuJoCo applies it from the model,
    which is why it is not in the wrench): ``v_up' = -g + f_up / m``.
    """
    f_up, f_north, moment = wrench(x, u, p, ops, wind_m_s=wind_m_s, t=t)
    mass, inertia = mass_and_inertia(x, p)
    base = (
        x[V_UP],
        x[V_NORTH],
        -p.gravity_m_s2 + f_up / mass,
        f_north / mass,
        x[OMEGA],
        moment / inertia,
    )
    if p.isp_s > 0:
        return (*base, mass_flow_kg_s(u, p))
    return base


def hull_corner_heights(
    x: Vector, p: VehicleParams, ops: Ops = FLOAT_OPS
) -> tuple[Any, Any, Any, Any]:
    """Heights above ground (m) of the vehicle outline's four corners in the pitch plane.

    The outline is the quadrilateral whose aft side (the feet plane) sits ``cm_to_gimbal_m``
    behind the CM along ``-e_x`` and reaches out to the feet's edge
    (:func:`starship_mj.geometry.feet_half_span_m`, wider than the hull), and whose forward side
    is the nose tip, one radius either side of the axis (``docs/optimize.md``, "Path
    constraints"). A corner at body ``(b, a)`` (across, along the axis) is at height
    ``r_up + a cos(phi) + b sin(phi)``.
    """
    r_up, phi = x[R_UP], x[PHI]
    cos_phi, sin_phi = ops.cos(phi), ops.sin(phi)
    aft, nose = -p.cm_to_gimbal_m, p.ref_length_m - p.cm_to_gimbal_m
    feet, half = feet_half_span_m(p.ref_diameter_m), p.ref_diameter_m / 2.0
    return (
        r_up + aft * cos_phi + feet * sin_phi,
        r_up + aft * cos_phi - feet * sin_phi,
        r_up + nose * cos_phi + half * sin_phi,
        r_up + nose * cos_phi - half * sin_phi,
    )


def angle_of_attack(x: np.ndarray, wind_m_s: Any = CALM_WIND_M_S) -> np.ndarray:
    """Angle of attack (rad, in [0, 2 pi)) for diagnostics and plots; x has shape (..., n_states).

    Not used by the dynamics (which never needs the angle itself).
    """
    x = np.asarray(x, dtype=float)
    phi = x[..., PHI]
    v_up = x[..., V_UP] - np.asarray(wind_m_s[0])
    v_north = x[..., V_NORTH] - np.asarray(wind_m_s[1])
    v_bx = v_up * np.cos(phi) + v_north * np.sin(phi)
    v_bz = -v_up * np.sin(phi) + v_north * np.cos(phi)
    return np.mod(np.arctan2(v_bz, v_bx), 2 * np.pi)


def casadi_ops() -> Ops:
    """The CasADi backend (imports CasADi on first use)."""
    return _casadi_ops()


# Traced rhs functions by content: every navigating flight of a campaign asks for the nominal
# vehicle's (~2 ms to trace); a casadi.Function is immutable, so one can be shared.
_RHS_FUNCTIONS: ContentCache[Any] = ContentCache(16)


def casadi_rhs_function(p: VehicleParams, name: str = "rhs", with_wind: bool = False) -> Any:
    """``ca.Function(name, [x(n), u(2)(, w(2))], [xdot(n)])`` from SX symbols, n = p.layout.size.

    With ``with_wind`` the air velocity ``w = (w_up, w_north)`` is a third input; without, still air.
    Cached by the parameters' content.
    """
    key = (params_key(p), name, with_wind)
    return _RHS_FUNCTIONS.get(key, lambda: _traced_rhs_function(p, name, with_wind))


def _traced_rhs_function(p: VehicleParams, name: str, with_wind: bool) -> Any:
    import casadi as ca

    n = p.layout.size
    x = ca.SX.sym("x", n)
    u = ca.SX.sym("u", N_CONTROLS)
    w = ca.SX.sym("w", 2)
    wind = (w[0], w[1]) if with_wind else CALM_WIND_M_S
    xs = [x[i] for i in range(n)]
    xdot = ca.vertcat(*rhs(xs, [u[0], u[1]], p, casadi_ops(), wind_m_s=wind))
    if with_wind:
        return ca.Function(name, [x, u, w], [xdot], ["x", "u", "w"], ["xdot"])
    return ca.Function(name, [x, u], [xdot], ["x", "u"], ["xdot"])


def rhs_array(
    x: np.ndarray, u: np.ndarray, p: VehicleParams, wind_m_s: np.ndarray | None = None
) -> np.ndarray:
    """Vectorised state derivative: x (n, n_states), u (n, 2), wind (n, 2) or None -> (n, n_states)."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    wind = CALM_WIND_M_S if wind_m_s is None else np.asarray(wind_m_s, dtype=float).T
    out = rhs(x.T, u.T, p, NUMPY_OPS, wind_m_s=wind)
    return np.stack([np.broadcast_to(np.asarray(c, dtype=float), x.shape[:-1]) for c in out], -1)
