"""The tracking layer: gain design (offline) and the 50 Hz control law (online).

Two phases (``docs/tracking.md`` has the reasoning and the measurements):

1. **Reference tracking** -- a time-varying discrete LQR along the optimal trajectory. At every
   control instant ``t_i = i * T_c`` the ONE physics is linearised about the reference
   (``A_i = df/dx``, ``B_i = df/du``, exact CasADi Jacobians of :func:`starship_mj.physics.rhs`),
   discretised with a zero-order hold (matrix exponential) and a backward Riccati recursion gives
   ``K_i``. The command is ``u = sat(u_ref(t) - K_i (x(t_i) - x_ref(t_i)))``: the feedforward is the
   solution's control polynomial at each RK4 stage, the correction is held for one control period.
2. **Terminal descent** -- the optimum reaches the ground at exactly zero speed (SPEC's knife-edge
   ending), so following its *clock* turns a small altitude error into a hard or early touchdown.
   Below :data:`SWITCH_HEIGHT_M` of leg height (or at the reference's final time, whichever comes
   first) the law switches to a descent-rate profile tied to the measured height ``h`` (a radar
   altimeter: the flown vehicle's lowest foot above the ground, which ``fly`` passes in):
   ``v_up_cmd = -max(v_td, k h)``, flown with a throttle law that inverts the vertical dynamics, and
   a hover LQR on ``(north, v_north, phi, omega)`` that steers the gimbal. It keeps flying until the
   legs touch, past ``t_f`` if need be.

Gains are designed on the nominal vehicle (the reference's scenario); the flown vehicle may differ.
:class:`TrackingGains` is plain arrays and floats: picklable, cheap to ship to worker processes.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import scipy.linalg

from starship_mj.fingerprint import ContentCache, IdentityCache, content_hash
from starship_mj.physics import (
    BASE_SLICE,
    CONTROL_NAMES,
    FLOAT_OPS,
    G0_M_S2,
    N_CONTROLS,
    N_STATES,
    PHI,
    R_NORTH,
    R_UP,
    V_NORTH,
    V_UP,
    Ops,
    VehicleParams,
    casadi_rhs_function,
    params_from_scenario,
)
from starship_mj.planning import PlanModel, plan_model
from starship_mj.scenario import Scenario, Wind
from starship_mj.sim.actuator_aware import (
    ActuatorMemory,
    ActuatorPlant,
    augmented_discrete,
    command_reference,
    rate_cost,
    riccati_gains,
    riccati_gains_cross,
)
from starship_mj.sim.actuator_aware import zoh as _zoh
from starship_mj.trajectory import Trajectory
from starship_mj.world.actuators import ActuatorModel
from starship_mj.world.build import north_bias
from starship_mj.world.wind import steady_wind_north_m_s

# Bryson's rule: the largest acceptable excursion of each state / control sets its weight 1/max^2.
# Positions to 2 m, velocities to 1 m/s, pitch to 2 deg, pitch rate to 4 deg/s.
STATE_SCALE = np.array([2.0, 2.0, 1.0, 1.0, math.radians(2.0), math.radians(4.0)])
# A throttle correction of 0.1 (0.67 MN, 0.37 g) and a gimbal correction of 3 deg cost as much.
CONTROL_SCALE = np.array([0.1, math.radians(3.0)])
# Terminal weight of the finite-horizon Riccati recursion (times Q).
TERMINAL_WEIGHT = 10.0
# Weight of the command change per period behind rate-limited actuators, times Bryson's
# 1 / (rate_max T)^2 (docs/tracking.md, "Actuator-aware tracking").
RATE_COST_SCALE = 1.0
# Throttle for authority behind the actuators: a gimbal command beyond its bound raises the
# throttle by |delta| / delta_max, the moment it asks for, up to this factor (the TV-LQR's
# commands in lost flips reach 2-4 times the bound; docs/tracking.md).
AUTHORITY_MAX_FACTOR = 4.0
# Points of the trapezoidal integral of the plan's throttle that predicts its mass.
MASS_GRID_POINTS = 4001

# Terminal phase. Switch when the legs are this high above the ground (m): low enough that the
# reference has done the flip and most of the braking, high enough to leave ~2 s for the profile.
SWITCH_HEIGHT_M = 12.0
# Touchdown descent rate of the profile (m/s): well inside the 2 m/s criterion, with margin for a
# thrust/mass dispersion of a few percent.
TOUCHDOWN_SPEED_M_S = 0.75
# Bounds of the profile's gain k (1/s); k itself is matched to the reference at the switch so that a
# vehicle exactly on the reference sees no transient.
DESCENT_GAIN_RANGE_1_S = (0.4, 1.5)
# Bandwidth of the descent-rate loop (1/s).
SPEED_LOOP_GAIN_1_S = 2.5
# Hover LQR weights on (north, v_north, phi, omega) and the gimbal (Bryson maxima): the touchdown
# criteria care about v_north, pitch and pitch rate more than about the miss distance.
LATERAL_STATE_SCALE = np.array([8.0, 0.4, math.radians(1.5), math.radians(1.5)])
LATERAL_CONTROL_SCALE = math.radians(4.0)
# The terminal law's own estimate of the sideways push its model does not know (docs/
# tracking.md, "The push at touchdown"): a Kalman filter on (v_north, push) started at the
# switch. Prior 1-sigma of the push (m/s^2): the RMS of the pushes traced in the terminal
# phase of realistic flights (0.28; 0.1-0.6).
PUSH_PRIOR_SIGMA_M_S2 = 0.25
# Its random-walk density ((m/s^2)^2/s): the push fades as the descent slows; 0.01-0.05 track
# it within ~1 s on traced flights (0.2 follows the sensor noise).
PUSH_WALK_PSD = 0.01
# 1-sigma of the seen v_north against the model (m/s): twice the filter's estimate error
# measured in the terminal phase (0.067-0.084, nearly white between control instants), since
# the model's acceleration errs too in the hand-over's braking transient (at 0.075 the push
# read 0.2-0.5 m/s^2 there in flights whose true push was under 0.1; docs/tracking.md).
PUSH_VELOCITY_SIGMA_M_S = 0.15


@dataclass(frozen=True)
class TrackingGains:
    """Everything the online law needs (nominal-vehicle design; arrays and floats only).

    Attributes
    ----------
    control_period_s : float
    sample_time_s : ndarray, shape (n,)
        Control instants ``i * T_c`` inside ``[0, t_f)``.
    reference_state : ndarray, shape (n, n_states)
        Reference state at each control instant (the nominal vehicle's layout).
    gain : ndarray, shape (n, 2, n_states)
        LQR gains ``K_i``: correction ``du = -K_i (x - x_ref)``.
    """

    control_period_s: float
    sample_time_s: np.ndarray
    reference_state: np.ndarray
    gain: np.ndarray
    t_final_s: float
    throttle_bounds: tuple[float, float]
    gimbal_max_rad: float
    ground_altitude_m: float  # CM altitude with the legs on the ground (the reference's final r_up)
    final_north_m: float
    switch_height_m: float
    descent_gain_1_s: float
    touchdown_speed_m_s: float
    speed_loop_gain_1_s: float
    lateral_gain: np.ndarray  # shape (4,): gimbal = -K (north - north_f, v_north, phi, omega)
    nominal: VehicleParams

    def saturated(
        self, throttle: float, gimbal_rad: float, ops: Ops = FLOAT_OPS
    ) -> tuple[float, float]:
        """The command clamped to the scenario's throttle and gimbal bounds (``ops``: the
        arithmetic backend; floats: Python's ``min``/``max``)."""
        lo, hi = self.throttle_bounds
        g_max = self.gimbal_max_rad
        return ops.fmin(ops.fmax(throttle, lo), hi), ops.fmin(ops.fmax(gimbal_rad, -g_max), g_max)

    # The design on the plant behind the scenario's actuators; None with ideal actuators.
    actuator_aware: ActuatorAwareGains | None = None
    # What the plan knows (docs/tracking.md, "The planned world"): the mass it predicts at each
    # control instant (None: constant nominal mass), the propellant flow per unit throttle
    # (kg/s) that the terminal law integrates its own commands with, the steady wind.
    planned_mass_kg: np.ndarray | None = None
    mass_flow_kg_s: float = 0.0
    wind: Wind | None = None
    # (phi_eq, delta_eq) = -lateral_trim @ (dv_north', domega') cancels a steady lateral
    # disturbance at hover (2 x 2, from the hover linearisation); None in still air.
    lateral_trim: tuple[tuple[float, float], tuple[float, float]] | None = None
    # With a navigation filter that estimates a north-acceleration bias b (m/s^2; docs/
    # tracking.md, "The estimated lateral push"): the TVLQR's gain on it, shape (n, 2); the
    # correction adds -bias_gain[i] * b. None: no bias estimate.
    bias_gain: np.ndarray | None = None
    # The terminal law estimates and cancels the lateral push its model does not know
    # (:func:`push_update`): where the filter estimates a north bias behind known actuators.
    push_observer: bool = False


@dataclass(frozen=True)
class ActuatorAwareGains:
    """The tracking law on the plant augmented with the actuators (``docs/tracking.md``).

    Attributes
    ----------
    model : ActuatorModel
        The scenario's actuators, replayed by the controller's :class:`ActuatorMemory`.
    plant : ActuatorPlant
        Its lags, rate limits and delay at the control period.
    initial_command : tuple of float
        The plan's first control: the actuators' rest value before the flight.
    gain : ndarray, shape (n, 2, n_z)
        ``K_i`` on ``z = [x, y_lagged, c_{k-1}, ..., c_{k-m}]`` minus its reference.
    command_reference : ndarray, shape (n, 2)
        Commands that make the flown controls follow the plan's
        (:func:`~starship_mj.sim.actuator_aware.command_reference`).
    augmentation_reference : ndarray, shape (n, n_z - n_x)
        Reference of the actuator part of ``z``: the plan's control for the flown values, the
        reference commands for the history.
    lateral_gain : ndarray, shape (4 + n_lat,)
        The hover LQR on ``(north, v_north, phi, omega, y_gimbal?, gimbal history...)``.
    rate_window : bool
        Clip each command to what the rate-limited lag follows linearly.
    bias_gain : ndarray, shape (n, 2), optional
        The gain on the estimated north-acceleration bias (:attr:`TrackingGains.bias_gain`).
    """

    model: ActuatorModel
    plant: ActuatorPlant
    initial_command: tuple[float, float]
    gain: np.ndarray
    command_reference: np.ndarray
    augmentation_reference: np.ndarray
    lateral_gain: np.ndarray
    rate_window: bool = True
    bias_gain: np.ndarray | None = None


# The Jacobian functions by vehicle: building one costs ~20 ms, which a design for a new reference
# on the same vehicle (the viewer's slider, re-plans) need not pay again. Same function, same gains.
_JACOBIANS: ContentCache[Any] = ContentCache(8)


def _jacobian_function(params: VehicleParams) -> Any:
    """``ca.Function`` of ``(x, u) -> (df/dx, df/du)`` of the one rhs, cached by content."""

    def make() -> Any:
        import casadi as ca

        f = casadi_rhs_function(params)
        xs = ca.SX.sym("x", params.layout.size)
        us = ca.SX.sym("u", N_CONTROLS)
        xdot = f(xs, us)
        outputs = [ca.jacobian(xdot, xs), ca.jacobian(xdot, us)]
        return ca.Function("rhs_jacobians", [xs, us], outputs)

    return _JACOBIANS.get(content_hash(params), make)


def _jacobians(params: VehicleParams, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, ...]:
    """Exact ``df/dx`` (n, n_x, n_x) and ``df/du`` (n, n_x, 2) of the one rhs at n points."""
    n_x = params.layout.size
    jm = _jacobian_function(params).map(x.shape[0])
    a, b = jm(x.T, u.T)
    a = np.asarray(a).reshape(n_x, x.shape[0], n_x).transpose(1, 0, 2)
    b = np.asarray(b).reshape(n_x, x.shape[0], N_CONTROLS).transpose(1, 0, 2)
    return a, b


def design_tracking(
    reference: Trajectory, scenario: Scenario, params: VehicleParams | None = None
) -> TrackingGains:
    """Design the tracking layer for a reference trajectory on the scenario's nominal vehicle.

    The law tracks the rigid-body states: a plan's mass state is dropped (the mass the plan
    predicts comes from its thrust, :func:`planned_mass_kg`).
    """
    params = params_from_scenario(scenario) if params is None else params
    reference = reference.base()
    period = 1.0 / scenario.tracking.control_rate_hz
    t_f = reference.t_final_s
    n = max(1, math.ceil(t_f / period - 1e-9))
    times = np.arange(n) * period
    x_ref = reference.state_at(times)
    u_ref = reference.control_at(times)
    n_x = params.layout.size
    if x_ref.shape[1] != n_x:
        raise ValueError(
            f"the reference has {x_ref.shape[1]} states, the vehicle's layout {params.layout.names}"
        )
    planned = plan_model(scenario, params)
    mass = planned_mass_kg(reference, planned, times)
    if mass is None and planned.wind is None:
        a_all, b_all = _jacobians(params, x_ref, u_ref)
    else:
        a_all, b_all = _planned_jacobians(planned, x_ref, u_ref, mass)

    bias = north_bias(scenario) is not None

    q = np.diag(1.0 / STATE_SCALE**2)
    r = np.diag(1.0 / CONTROL_SCALE**2)
    a_b, b_b, q_b = with_north_bias(a_all, b_all, q, bias)
    ad_all, bd_all = _zoh(a_b, b_b, period)
    gains, bias_gain = split_bias_gain(
        riccati_gains(ad_all, bd_all, q_b, r, TERMINAL_WEIGHT * q_b), bias
    )

    # Terminal descent gain k matched to the reference where its legs pass SWITCH_HEIGHT_M.
    ground = float(reference.state[-1, R_UP])
    dense_t = np.linspace(0.0, t_f, 2001)
    dense_x = reference.state_at(dense_t)
    h = dense_x[:, R_UP] - ground
    above = np.nonzero(h > SWITCH_HEIGHT_M)[0]
    if above.size and above[-1] + 1 < dense_t.size:
        j = above[-1] + 1
        k_descent = -dense_x[j, V_UP] / max(h[j], 1e-6)
    else:
        k_descent = DESCENT_GAIN_RANGE_1_S[0]
    k_descent = float(np.clip(k_descent, *DESCENT_GAIN_RANGE_1_S))

    v = scenario.vehicle
    aware = _actuator_aware_design(scenario, reference, params, (a_all, b_all, times, bias), (q, r))
    push = bias and aware is not None
    return TrackingGains(
        control_period_s=period,
        sample_time_s=times,
        reference_state=x_ref,
        gain=gains,
        t_final_s=t_f,
        throttle_bounds=(v.throttle_min, v.throttle_max),
        gimbal_max_rad=math.radians(v.gimbal_max_deg),
        ground_altitude_m=ground,
        final_north_m=float(reference.state[-1, R_NORTH]),
        switch_height_m=SWITCH_HEIGHT_M,
        descent_gain_1_s=k_descent,
        touchdown_speed_m_s=terminal_touchdown_speed_m_s(scenario),
        speed_loop_gain_1_s=SPEED_LOOP_GAIN_1_S,
        lateral_gain=_hover_lqr(params, period),
        nominal=params,
        actuator_aware=aware,
        planned_mass_kg=mass,
        mass_flow_kg_s=params.max_thrust_n / (planned.params.isp_s * G0_M_S2)
        if mass is not None
        else 0.0,
        wind=planned.wind,
        lateral_trim=_lateral_trim(params) if planned.wind is not None or push else None,
        bias_gain=bias_gain,
        push_observer=push,
    )


def with_north_bias(
    a: np.ndarray, b: np.ndarray, q: np.ndarray, bias: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The plant with a north-acceleration bias as a constant, unweighted last state.

    ``a`` (n, n_x, n_x), ``b`` (n, n_x, n_u), ``q`` (n_x, n_x); unchanged when ``bias`` is
    False. The bias enters ``v_north'`` with unit weight. The state is uncontrollable, so it
    needs no weight and leaves the other states' gains as they were (to round-off); the
    finite-horizon recursion gives the optimal answer to a bias held over the remaining flight.
    """
    if not bias:
        return a, b, q
    n, n_x, n_u = b.shape
    a_b = np.zeros((n, n_x + 1, n_x + 1))
    a_b[:, :n_x, :n_x] = a
    a_b[:, V_NORTH, n_x] = 1.0
    b_b = np.zeros((n, n_x + 1, n_u))
    b_b[:, :n_x, :] = b
    q_b = np.zeros((n_x + 1, n_x + 1))
    q_b[:n_x, :n_x] = q
    return a_b, b_b, q_b


def split_bias_gain(gains: np.ndarray, bias: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """``(K without the bias column, K's bias column (n, n_u))`` of gains on ``[x, b, ...]``
    (the bias right after the :data:`N_STATES` plant states); ``(gains, None)`` without it."""
    if not bias:
        return gains, None
    rest = np.concatenate([gains[:, :, :N_STATES], gains[:, :, N_STATES + 1 :]], axis=2)
    return np.ascontiguousarray(rest), np.ascontiguousarray(gains[:, :, N_STATES])


def _lateral_trim(params: VehicleParams) -> tuple[tuple[float, float], tuple[float, float]]:
    """The inverse of ``d(v_north', omega') / d(phi, gimbal)`` at hover (hover linearisation)."""
    a, b = hover_linearisation(params)
    v_n, om = LATERAL_STATES.index("v_north"), LATERAL_STATES.index("omega")
    ph = LATERAL_STATES.index("phi")
    m = np.array([[a[v_n, ph], b[v_n, 0]], [a[om, ph], b[om, 0]]])
    inv = np.linalg.inv(m)
    return (float(inv[0, 0]), float(inv[0, 1])), (float(inv[1, 0]), float(inv[1, 1]))


def planned_mass_kg(
    reference: Trajectory, planned: PlanModel, times_s: np.ndarray
) -> np.ndarray | None:
    """The mass the plan predicts at ``times_s`` (kg), from its thrust; None at constant mass.

    ``m(t) = m0 - F_max / (isp g0) * integral of the plan's throttle`` (the trapezoidal rule on
    :data:`MASS_GRID_POINTS` points: the plan's own mass state agrees to ~1e-6 relative).
    """
    if not planned.has_mass:
        return None
    p = planned.params
    grid = np.linspace(0.0, reference.t_final_s, MASS_GRID_POINTS)
    thr = reference.control_at(grid)[:, 0]
    burned = np.concatenate([[0.0], np.cumsum(0.5 * (thr[1:] + thr[:-1]) * np.diff(grid))])
    flow = p.max_thrust_n / (p.isp_s * G0_M_S2)
    return p.mass_kg - flow * np.interp(np.asarray(times_s, dtype=float), grid, burned)


_PLANNED_JACOBIANS: ContentCache[Any] = ContentCache(8)


def _planned_jacobians(
    planned: PlanModel, x: np.ndarray, u: np.ndarray, mass_kg: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """``df/dx`` (n, 6, 6) and ``df/du`` (n, 6, 2) of the rigid-body states in the plan's
    world: at the planned mass and in the planned steady wind (exact CasADi Jacobians)."""
    p = planned.params

    def make() -> Any:
        import casadi as ca

        f = casadi_rhs_function(p, with_wind=True)
        xs = ca.SX.sym("x", p.layout.size)
        us = ca.SX.sym("u", N_CONTROLS)
        ws = ca.SX.sym("w", 2)
        xdot = f(xs, us, ws)
        return ca.Function(
            "planned_jacobians", [xs, us, ws], [ca.jacobian(xdot, xs), ca.jacobian(xdot, us)]
        )

    fn = _PLANNED_JACOBIANS.get(content_hash(p), make)
    n, n_b = x.shape[0], x.shape[1]
    x_full = x if mass_kg is None else np.column_stack([x, mass_kg])
    wind = np.array([planned.wind_at(0.0, float(h)) for h in x[:, R_UP]])
    a, b = fn.map(n)(x_full.T, u.T, wind.T)
    n_full = x_full.shape[1]
    a = np.asarray(a).reshape(n_full, n, n_full).transpose(1, 0, 2)[:, :n_b, :n_b]
    b = np.asarray(b).reshape(n_full, n, N_CONTROLS).transpose(1, 0, 2)[:, :n_b, :]
    return np.ascontiguousarray(a), np.ascontiguousarray(b)


def _actuator_aware_design(
    scenario: Scenario,
    reference: Trajectory,
    params: VehicleParams,
    linearisation: tuple[np.ndarray, np.ndarray, np.ndarray, bool],
    weights: tuple[np.ndarray, np.ndarray],
) -> ActuatorAwareGains | None:
    """The TVLQR and the hover LQR on the plant behind the scenario's actuators; None if ideal.

    Same weights as the ideal design on the plant state, none on the actuator states (they are
    the controller's own), the same terminal weight. ``linearisation`` is ``(A, B, times,
    bias)``: ``bias`` adds the north-acceleration bias state (:func:`with_north_bias`).
    """
    model = ActuatorModel.from_section(scenario.actuators)
    if model.ideal:
        return None
    a_all, b_all, times, bias = linearisation
    a_all, b_all, q = with_north_bias(a_all, b_all, weights[0], bias)
    r = weights[1]
    period = 1.0 / scenario.tracking.control_rate_hz
    plant = ActuatorPlant.from_model(model, period)
    ad, bd = augmented_discrete(a_all, b_all, plant)
    n_x, n_z = q.shape[0], ad.shape[-1]
    q_z = np.zeros((n_z, n_z))
    q_z[:n_x, :n_x] = q
    if plant.rate_limited:
        q_w, r_w, cross = rate_cost(n_z, plant, RATE_COST_SCALE)
        r_all = r + r_w
        gains = riccati_gains_cross(ad, bd, q_z + q_w, r_all, cross, TERMINAL_WEIGHT * q_z)
    else:
        gains = riccati_gains(ad, bd, q_z, r, TERMINAL_WEIGHT * q_z)
    gains, bias_gain = split_bias_gain(gains, bias)
    if bias:  # the actuator part of z, as the online law forms it (without the bias)
        n_x, n_z = n_x - 1, n_z - 1
    t_f = reference.t_final_s
    c_ref = command_reference(reference.control_at, times, plant, t_f)
    u0 = reference.control_at(np.array([0.0]))[0]
    aug_ref = np.zeros((times.size, n_z - n_x))
    u_ref = reference.control_at(times)
    for col, j in enumerate(plant.lagged):
        aug_ref[:, col] = u_ref[:, j]
    base = len(plant.lagged)
    for slot in range(plant.history):  # slot l holds c_{k-1-l}
        past = np.vstack([np.tile(u0, (slot + 1, 1)), c_ref])[: times.size]
        aug_ref[:, base + 2 * slot : base + 2 * slot + 2] = past
    return ActuatorAwareGains(
        model=model,
        plant=plant,
        initial_command=(float(u0[0]), float(u0[1])),
        gain=gains,
        command_reference=c_ref,
        augmentation_reference=aug_ref,
        lateral_gain=_hover_lqr(params, period, plant.channel(_GIMBAL)),
        bias_gain=bias_gain,
    )


def terminal_touchdown_speed_m_s(scenario: Scenario) -> float:
    """The profile's touchdown descent rate: the scenario's ``[final] v_up_m_s`` when it asks for
    a non-zero touchdown speed (SPEC: the knife-edge ending), else :data:`TOUCHDOWN_SPEED_M_S`."""
    requested = -scenario.final.v_up_m_s
    return requested if requested > 0 else TOUCHDOWN_SPEED_M_S


# The hover LQR's states, by name, and its input (the gimbal: throttle holds the descent rate).
LATERAL_STATES = ("r_north", "v_north", "phi", "omega")
_GIMBAL = CONTROL_NAMES.index("gimbal")


def hover_linearisation(params: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """``(A, B)`` of the lateral states (:data:`LATERAL_STATES`) and the gimbal at hover.

    The exact CasADi Jacobians of the ONE :func:`starship_mj.physics.rhs` at rest, upright, with
    the thrust equal to the weight (``T = m g``), restricted to the lateral subsystem: shapes
    (4, 4) and (4, 1).
    """
    layout = params.layout
    x = np.zeros((1, layout.size))
    if layout.has("mass"):
        x[0, layout.index("mass")] = params.mass_kg
    u = np.zeros((1, N_CONTROLS))
    u[0, CONTROL_NAMES.index("throttle")] = (
        params.mass_kg * params.gravity_m_s2 / params.max_thrust_n
    )
    a_full, b_full = _jacobians(params, x, u)
    rows = [layout.index(name) for name in LATERAL_STATES]
    return a_full[0][np.ix_(rows, rows)], b_full[0][rows][:, [_GIMBAL]]


def _hover_lqr(
    params: VehicleParams, period: float, plant: ActuatorPlant | None = None
) -> np.ndarray:
    """Discrete LQR gain of the hover linearisation (:func:`hover_linearisation`): shape (4,),
    or with ``plant`` (the gimbal's lag and delay) on the augmented lateral state
    ``(north, v_north, phi, omega, y?, history...)``, the actuator part unweighted."""
    a, b = hover_linearisation(params)
    q = np.diag(1.0 / LATERAL_STATE_SCALE**2)
    r = np.array([[1.0 / LATERAL_CONTROL_SCALE**2]])
    if plant is None:
        ad, bd = _zoh(a, b, period)
        p = scipy.linalg.solve_discrete_are(ad, bd, q, r)
        k = np.linalg.solve(r + bd.T @ p @ bd, bd.T @ p @ ad)
        return k[0]
    ad, bd = augmented_discrete(a, b, plant)
    n_z = ad.shape[0]
    q = scipy.linalg.block_diag(q, np.zeros((n_z - 4, n_z - 4)))
    cross = np.zeros((n_z, 1))
    if plant.rate_limited:
        q_w, r_w, cross = rate_cost(n_z, plant, RATE_COST_SCALE)
        q, r = q + q_w, r + r_w
    p = scipy.linalg.solve_discrete_are(ad, bd, q, r, s=cross)
    k = np.linalg.solve(r + bd.T @ p @ bd, bd.T @ p @ ad + cross.T)
    return k[0]


def correction(
    k_thr: list[float], k_gim: list[float], x_ref: list[float], x: tuple[float, ...]
) -> tuple[float, float]:
    """``-K (x - x_ref)`` for the two rows of K, summed left to right in plain floats."""
    e = [xi - ri for xi, ri in zip(x, x_ref, strict=True)]
    d_thr = k_thr[0] * e[0]
    d_gim = k_gim[0] * e[0]
    for j in range(1, len(e)):
        d_thr = d_thr + k_thr[j] * e[j]
        d_gim = d_gim + k_gim[j] * e[j]
    return -d_thr, -d_gim


class TerminalDescent:
    """The terminal descent law, shared by every closed-loop mode (``docs/tracking.md``, phase 2).

    Below the switch height (or from the last control instant before the plan's end, whichever
    comes first) it flies, for good, a descent-rate profile of the measured leg height through
    the nominal vertical dynamics and a hover LQR on ``(north, v_north, phi, omega)``.
    :meth:`due` latches the switch; :meth:`command` is the law itself. With
    :attr:`TrackingGains.push_observer` it also runs the push filter from the switch
    (:func:`push_update`, state :attr:`push`) and trims on the push it reads.
    """

    def __init__(self, gains: TrackingGains):
        self.g = gains
        self.since_s: float | None = None
        # The nominal wrench, specialised (bit-identical to physics.wrench, ~4x cheaper).
        from starship_mj.sim.callback import float_wrench

        self._wrench = float_wrench(gains.nominal)
        self._wind_wrench = float_wrench(gains.nominal, wind=True) if gains.wind else None
        # The mass the law flies with (kg): the plan's at the switch, then less what its own
        # commands burn (None: the nominal mass).
        self.mass_kg: float | None = None
        # The controller's replay of its own commands (set by a law designed behind the
        # actuators); with it the gimbal comes from the hover LQR on the augmented plant.
        self.memory: ActuatorMemory | None = None
        self.law = DescentLaw.from_gains(gains)
        # Plain-float gains of the hover LQR (ideal and behind the actuators).
        self._k_lat = gains.lateral_gain.tolist()
        aware = gains.actuator_aware
        self._k_aware = None if aware is None else aware.lateral_gain.tolist()
        # The push filter's state (:func:`push_update`; used with gains.push_observer).
        self.push = PUSH_START

    def reset(self) -> None:
        """Back to the phase before the switch."""
        self.since_s = None
        self.mass_kg = None
        self.push = PUSH_START

    def due(self, t: float, height: float, t_end_s: float | None = None) -> bool:
        """True from the first control instant at which the law takes over (latched).

        ``t_end_s`` is the end of the plan being flown (default: the design reference's t_f).
        """
        if self.since_s is None:
            g = self.g
            end = g.t_final_s if t_end_s is None else t_end_s
            if height <= g.switch_height_m or t > end - g.control_period_s - 1e-9:
                self.since_s = t
                if g.planned_mass_kg is not None:
                    i = min(int(t / g.control_period_s + 1e-6), g.planned_mass_kg.size - 1)
                    self.mass_kg = float(g.planned_mass_kg[i])
        return self.since_s is not None

    def command(
        self, x: tuple[float, ...], height: float, t_s: float | None = None, ops: Ops = FLOAT_OPS
    ) -> tuple[float, float]:
        """``(throttle, gimbal_rad)`` for the measured state ``x`` and leg height (m).

        With :attr:`memory` set and the control instant ``t_s`` (s) given, the gimbal is the
        hover LQR behind the actuators and the command is recorded in the memory. ``ops``: the
        arithmetic backend (the native loop traces this method, ``starship_mj/sim/native.py``).
        """
        g = self.g
        memory = self.memory if g.actuator_aware is not None and t_s is not None else None
        mass = g.nominal.mass_kg if self.mass_kg is None else self.mass_kg
        push = 0.0
        if g.push_observer and memory is not None:
            flown = memory.flown.value(t_s)  # type: ignore[arg-type]
            accel = self._wind_force(x, flown[0], flown[1], ops)[1] / mass
            self.push = push_update(self.push, x[V_NORTH], accel, g.control_period_s, ops)
            push = self.push.push_m_s2
        aero_up, lateral, k_lat, delta_eq, window = self._lateral(x, memory, t_s, ops, push)
        throttle, gimbal = terminal_law(
            lateral, k_lat, delta_eq, window, x[V_UP], x[PHI], height, aero_up, mass, self.law,
            ops,
        )  # fmt: skip
        if self.mass_kg is not None:
            self.mass_kg -= g.mass_flow_kg_s * throttle * g.control_period_s
        if memory is not None:
            memory.issue(t_s, (throttle, gimbal))  # type: ignore[arg-type]
        return throttle, gimbal

    def _wind_force(self, x: tuple[float, ...], throttle: Any, gimbal: Any, ops: Ops) -> Any:
        """The nominal wrench ``(f_up, f_north, moment)`` at ``x`` and the controls, in the
        plan's steady wind where it has one."""
        g = self.g
        up, _, v_up, v_north, phi, _ = x[BASE_SLICE]
        if self._wind_wrench is not None and g.wind is not None:
            w_north = steady_wind_north_m_s(up, g.wind, ops)
            return self._wind_wrench(v_up, v_north, phi, throttle, gimbal, 0.0, w_north)
        return self._wrench(v_up, v_north, phi, throttle, gimbal)

    def _lateral(
        self,
        x: tuple[float, ...],
        memory: ActuatorMemory | None,
        t_s: float | None,
        ops: Ops = FLOAT_OPS,
        push: Any = 0.0,
    ) -> tuple[float, list[float], Any, float, tuple[float, float] | None]:
        """``(aero f_up (N), lateral state, its gain, delta_eq, rate window)`` of the hover LQR
        about the steady-wind trim (the inputs of :func:`terminal_law`).

        Without wind the trim is upright with the gimbal centred. In the plan's steady wind the
        aero force and moment it adds are cancelled by a pitch ``phi_eq`` and a gimbal
        ``delta_eq`` (:attr:`TrackingGains.lateral_trim` on the hover linearisation), and the
        LQR acts on the deviations from them; with the push filter (``push``, m/s^2, of
        :func:`push_update`) the trim cancels that north acceleration too. With ``memory``
        (behind the actuators) the gain is the augmented one, the actuator states are measured
        from ``delta_eq`` too, and the gimbal is kept inside what the rate-limited lag follows
        (the window; None without).
        """
        g = self.g
        up, north, v_up, v_north, phi, omega = x[BASE_SLICE]
        phi_eq = delta_eq = 0.0
        if g.lateral_trim is not None and (g.push_observer or self._wind_wrench is not None):
            f_up, f_north, moment = self._wind_force(x, 0.0, 0.0, ops)
            _, f_north0, moment0 = self._wrench(v_up, v_north, phi, 0.0, 0.0)
            p = g.nominal
            mass = p.mass_kg if self.mass_kg is None else self.mass_kg
            inertia = p.pitch_inertia_kg_m2 * mass / p.mass_kg
            d_vn, d_om = (f_north - f_north0) / mass, (moment - moment0) / inertia
            if g.push_observer:
                d_vn = d_vn + push
            trim = g.lateral_trim
            phi_eq = -(trim[0][0] * d_vn + trim[0][1] * d_om)
            delta_eq = -(trim[1][0] * d_vn + trim[1][1] * d_om)
        else:
            f_up = self._wrench(v_up, v_north, phi, 0.0, 0.0)[0]  # = wrench(x, (0, 0), p)[0]
        lateral = [north - g.final_north_m, v_north, phi - phi_eq, omega]
        aware = g.actuator_aware
        window = None
        if memory is not None and aware is not None:
            lateral.extend(v - delta_eq for v in memory.channel_augmentation(t_s, _GIMBAL))  # type: ignore[arg-type]
            if aware.rate_window:
                window = memory.rate_window(t_s, _GIMBAL)  # type: ignore[arg-type]
            return f_up, lateral, self._k_aware, delta_eq, window
        return f_up, lateral, self._k_lat, delta_eq, window


class DescentLaw(NamedTuple):
    """The terminal law's constants (:func:`terminal_law`; the nominal vehicle's numbers)."""

    gimbal_max_rad: float
    descent_gain_1_s: float
    touchdown_speed_m_s: float
    speed_loop_gain_1_s: float
    gravity_m_s2: float
    max_thrust_n: float
    throttle_min: float
    throttle_max: float

    @classmethod
    def from_gains(cls, g: TrackingGains) -> DescentLaw:
        """The constants of the design ``g``."""
        p = g.nominal
        lo, hi = g.throttle_bounds
        return cls(
            g.gimbal_max_rad,
            g.descent_gain_1_s,
            g.touchdown_speed_m_s,
            g.speed_loop_gain_1_s,
            p.gravity_m_s2,
            p.max_thrust_n,
            lo,
            hi,
        )


def terminal_law(
    lateral: Sequence[Any],
    k_lat: Sequence[Any],
    delta_eq: Any,
    window: tuple[Any, Any] | None,
    v_up: Any,
    phi: Any,
    height_m: Any,
    aero_up_n: Any,
    mass_kg: Any,
    law: DescentLaw,
    ops: Ops = FLOAT_OPS,
) -> tuple[Any, Any]:
    """``(throttle, gimbal_rad)`` of the terminal descent (``docs/tracking.md``, phase 2).

    The gimbal is the hover LQR ``delta_eq - k_lat . lateral``, kept inside the rate ``window``
    (None: none) and the gimbal bound. The throttle flies the descent-rate profile
    ``v_up_cmd = -max(v_td, k h)`` (``h`` the leg height, m) with the loop gain
    ``speed_loop_gain_1_s`` through the nominal vertical dynamics: the thrust that gives the
    commanded acceleration at ``mass_kg`` against gravity and the aero force ``aero_up_n`` (N),
    saturated. Written with ``ops`` only (arithmetic, ``fmin``/``fmax``/``where``), so
    :mod:`starship_mj.codegen` traces it: the native C law is generated from it.
    """
    gimbal = delta_eq - k_lat[0] * lateral[0]
    for j in range(1, len(lateral)):
        gimbal = gimbal - k_lat[j] * lateral[j]
    if window is not None:
        gimbal = ops.fmin(ops.fmax(gimbal, window[0]), window[1])
    gimbal = ops.fmin(ops.fmax(gimbal, -law.gimbal_max_rad), law.gimbal_max_rad)
    h = ops.fmax(height_m, 0.0)
    k = law.descent_gain_1_s
    profile = k * h
    above = profile > law.touchdown_speed_m_s
    v_cmd = ops.where(above, -profile, -law.touchdown_speed_m_s)
    a_ff = ops.where(above, -k * v_up, 0.0)  # d/dt(-k h) = -k v_up on the profile
    a_cmd = a_ff + law.speed_loop_gain_1_s * (v_cmd - v_up)
    need = mass_kg * (law.gravity_m_s2 + a_cmd) - aero_up_n
    cos_t = ops.fmax(ops.cos(phi + gimbal), 0.2)
    throttle = need / (law.max_thrust_n * cos_t)
    return ops.fmin(ops.fmax(throttle, law.throttle_min), law.throttle_max), gimbal


class PushState(NamedTuple):
    """The terminal law's push filter (:func:`push_update`): 0/1 started, its ``v_north``
    (m/s), the push (m/s^2), the covariance ``(p_vv, p_vd, p_dd)``, and the model's north
    acceleration at the last instant (m/s^2)."""

    started: Any
    v_north_m_s: Any
    push_m_s2: Any
    p_vv: Any
    p_vd: Any
    p_dd: Any
    accel_m_s2: Any


# Before the switch: nothing seen yet.
PUSH_START = PushState(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def push_update(
    state: PushState, v_north_m_s: Any, accel_m_s2: Any, dt_s: float, ops: Ops = FLOAT_OPS
) -> PushState:
    """One control instant of the push filter (``docs/tracking.md``, "The push at touchdown").

    A Kalman filter on ``(v, d)``: ``v' = a + d`` with ``a`` the model's north acceleration
    (the trapezoid of its values at the last and this instant, ``accel_m_s2``), ``d`` the push
    the model does not know (a random walk, :data:`PUSH_WALK_PSD`), measured through the seen
    ``v_north_m_s`` (1-sigma :data:`PUSH_VELOCITY_SIGMA_M_S`). The first instant only starts it
    there, with the prior :data:`PUSH_PRIOR_SIGMA_M_S2` on a zero push. Arithmetic and
    ``ops.where`` only: traced into the native terminal law.
    """
    r_vv = PUSH_VELOCITY_SIGMA_M_S**2
    v = state.v_north_m_s + dt_s * (0.5 * (state.accel_m_s2 + accel_m_s2) + state.push_m_s2)
    p_vv = state.p_vv + dt_s * (2.0 * state.p_vd + dt_s * state.p_dd)
    p_vd = state.p_vd + dt_s * state.p_dd
    p_dd = state.p_dd + PUSH_WALK_PSD * dt_s
    innovation = v_north_m_s - v
    k_v = p_vv / (p_vv + r_vv)
    k_d = p_vd / (p_vv + r_vv)
    started = state.started > 0.5
    return PushState(
        1.0,
        ops.where(started, v + k_v * innovation, v_north_m_s),
        ops.where(started, state.push_m_s2 + k_d * innovation, 0.0),
        ops.where(started, p_vv - k_v * p_vv, r_vv),
        ops.where(started, p_vd - k_v * p_vd, 0.0),
        ops.where(started, p_dd - k_d * p_vd, PUSH_PRIOR_SIGMA_M_S2**2),
        accel_m_s2,
    )


def leg_height_m(gains: TrackingGains, x: tuple[float, ...], height_m: float | None) -> float:
    """The measured leg height, or (without one) ``r_up - ground_altitude_m``: the nominal
    CM-to-feet distance of an upright vehicle."""
    return x[R_UP] - gains.ground_altitude_m if height_m is None else height_m


class HandoverController:
    """What every closed-loop law of :mod:`starship_mj.sim` shares: the hand-over to the
    terminal descent law and, behind known actuators, the replay of its own commands.

    Subclasses set :attr:`g` and implement ``update`` (:class:`~starship_mj.sim.controller.
    Controller`); ``gains`` here is the nominal tracking design the terminal law flies.
    """

    saturate = True

    def __init__(self, gains: TrackingGains):
        self.terminal = TerminalDescent(gains)
        aware = gains.actuator_aware
        self.memory: ActuatorMemory | None = None
        if aware is not None:
            self.memory = ActuatorMemory(aware.model, aware.plant, aware.initial_command)
            self.terminal.memory = self.memory

    @property
    def terminal_since_s(self) -> float | None:
        """Time (s) the terminal law took over, or None."""
        return self.terminal.since_s

    def reset(self, reference: Trajectory | None = None) -> None:
        """Ready for a new flight of the designed reference (the gains hold it)."""
        self.terminal.reset()
        if self.memory is not None:
            self.memory.reset()

    def summary(self) -> dict[str, object]:
        """No extra summary keys."""
        return {}


class TrackingController(HandoverController):
    """The online law: call :meth:`update` at each control instant with the measured state.

    :meth:`update` returns ``(feedforward_weight, throttle, gimbal_rad)``: with weight 1 the
    command is the reference's control plus this correction; with weight 0 (terminal phase) it is
    the command itself. Saturation to the scenario's bounds happens where the sum is formed
    (:attr:`saturate`). It is a :class:`starship_mj.sim.controller.Controller`.
    """

    def __init__(self, gains: TrackingGains):
        super().__init__(gains)
        self.g = gains
        self._n = gains.sample_time_s.size
        aware = gains.actuator_aware
        bias_gain = gains.bias_gain if aware is None else aware.bias_gain
        self._bias_gain = None if bias_gain is None else bias_gain.tolist()
        # The navigation's latest north-acceleration bias (m/s^2, :meth:`observe_north_bias`).
        self.north_bias_m_s2 = 0.0

    # Plain-float copies of the gain tables (a 2 x n_x product in Python is ~5x cheaper than
    # through NumPy), made when Python first runs the TVLQR and shared by the flights of one
    # design (_float_tables): the native loop may run it all (starship_mj/sim/native.py).
    @functools.cached_property
    def _gain_thr(self) -> list[list[float]]:
        return _float_tables(self.g)[0]

    @functools.cached_property
    def _gain_gim(self) -> list[list[float]]:
        return _float_tables(self.g)[1]

    @functools.cached_property
    def _ref(self) -> list[list[float]]:
        return _float_tables(self.g)[2]

    @functools.cached_property
    def _aware_rows(self) -> tuple[list[Any], list[Any], list[Any], list[Any]]:
        """``(K_thr, K_gim, z_ref, c_ref)`` rows of the design behind the actuators."""
        rows = _float_tables(self.g)[3]
        assert rows is not None
        return rows

    def observe_north_bias(self, bias_m_s2: float) -> None:
        """The navigation filter's latest north-acceleration bias (m/s^2,
        :attr:`~starship_mj.sim.flight_world.Navigation.north_bias_m_s2`): the TVLQR adds
        ``-bias_gain[i] * b``. The terminal law ignores it (``docs/tracking.md``)."""
        self.north_bias_m_s2 = float(bias_m_s2)

    def reset(self, reference: Trajectory | None = None) -> None:
        """Ready for a new flight of the designed reference (the gains hold it)."""
        super().reset(reference)
        self.north_bias_m_s2 = 0.0

    def update(
        self, t: float, x: tuple[float, ...], height_m: float | None = None
    ) -> tuple[float, float, float]:
        """The command at control instant ``t`` for the measured state ``x``.

        ``height_m`` is the measured height of the legs above the ground (m: the radar
        altimeter, the lowest foot of the *flown* vehicle; ``starship_mj.sim.fly`` passes it).
        Without it the height is estimated as ``r_up - ground_altitude_m``, which assumes the
        nominal CM-to-feet distance and an upright vehicle.
        """
        g = self.g
        height = leg_height_m(g, x, height_m)
        if not self.terminal.due(t, height):
            i = min(int(t / g.control_period_s + 1e-6), self._n - 1)
            if self.memory is not None:
                return 0.0, *self._behind_actuators(t, i, x)
            d_thr, d_gim = correction(self._gain_thr[i], self._gain_gim[i], self._ref[i], x)
            if self._bias_gain is not None:
                d_thr, d_gim = self._with_bias(i, d_thr, d_gim)
            return 1.0, d_thr, d_gim
        return (0.0, *self.terminal.command(x, height, t))

    def _with_bias(self, i: int, d_thr: float, d_gim: float) -> tuple[float, float]:
        """The correction plus ``-bias_gain[i] * b``, the answer to the estimated bias."""
        assert self._bias_gain is not None
        k_thr, k_gim = self._bias_gain[i]
        b = self.north_bias_m_s2
        return d_thr - k_thr * b, d_gim - k_gim * b

    def _behind_actuators(
        self, t: float, i: int, x: tuple[float, ...], ops: Ops = FLOAT_OPS
    ) -> tuple[float, float]:
        """The whole command at instant ``i``: the reference command minus ``K_i (z - z_ref)``,
        kept where the actuators follow it, saturated, and recorded in the memory (``ops``: the
        arithmetic backend; the native loop traces this method, ``starship_mj/sim/native.py``)."""
        assert self.memory is not None
        k_thr, k_gim, z_ref, c_ref = self._aware_rows
        rows = (k_thr[i], k_gim[i], z_ref[i], c_ref[i])
        extra = None
        if self._bias_gain is not None:
            extra = self._with_bias(i, 0.0, 0.0)
        return command_behind_actuators(self.g, self.memory, rows, t, x, extra, ops)


# The float tables of the designs flown last: a campaign flies one design object thousands of
# times (read-only lists).
_TABLES: IdentityCache[tuple[Any, ...]] = IdentityCache(8)


def _float_tables(g: TrackingGains) -> tuple[Any, ...]:
    """``(K_thr, K_gim, x_ref, aware rows or None)`` of design ``g`` as nested float lists."""

    def make() -> tuple[Any, ...]:
        aware = g.actuator_aware
        aware_rows = None
        if aware is not None:
            z_ref = np.hstack([g.reference_state, aware.augmentation_reference])
            aware_rows = (
                aware.gain[:, 0, :].tolist(),
                aware.gain[:, 1, :].tolist(),
                z_ref.tolist(),
                aware.command_reference.tolist(),
            )
        return (
            g.gain[:, 0, :].tolist(),
            g.gain[:, 1, :].tolist(),
            g.reference_state.tolist(),
            aware_rows,
        )

    return _TABLES.get((g,), make)


def command_behind_actuators(
    gains: TrackingGains,
    memory: ActuatorMemory,
    rows: tuple[list[float], list[float], list[float], list[float]],
    t: float,
    x: tuple[float, ...],
    extra: tuple[float, float] | None = None,
    ops: Ops = FLOAT_OPS,
) -> tuple[float, float]:
    """The actuator-aware law at control instant ``t`` (every mode that tracks a plan uses it).

    ``rows = (K_thr, K_gim, z_ref, c_ref)``: the two gain rows on ``z = [x, y_lagged, c_{k-1},
    ..., c_{k-m}]``, that state's reference and the reference command at ``t``. The command is
    ``c_ref - K (z - z_ref)`` (``z``'s actuator part from ``memory``), kept where the actuators
    follow it (:meth:`ActuatorMemory.rate_window`), saturated and recorded in ``memory``.
    ``extra`` ``(throttle, gimbal_rad)`` is added to the correction: the answer to the estimated
    north-acceleration bias, ``-bias_gain[i] * b`` (:attr:`TrackingGains.bias_gain`).
    """
    k_thr, k_gim, z_ref, c_ref = rows
    aware = gains.actuator_aware
    assert aware is not None
    aug = memory.augmentation(t)
    z = (*x[: len(z_ref) - len(aug)], *aug)
    d_thr, d_gim = correction(k_thr, k_gim, z_ref, z)
    if extra is not None:
        d_thr, d_gim = d_thr + extra[0], d_gim + extra[1]
    command = [c_ref[0] + d_thr, c_ref[1] + d_gim]
    command[0] = throttle_for_authority(command[0], command[1], gains.gimbal_max_rad, ops)
    if aware.rate_window:
        for j in range(2):
            lo_rate, hi_rate = memory.rate_window(t, j)
            command[j] = ops.fmin(ops.fmax(command[j], lo_rate), hi_rate)
    out = gains.saturated(command[0], command[1], ops)
    memory.issue(t, out)
    return out


def throttle_for_authority(
    throttle: Any, gimbal_rad: Any, gimbal_max_rad: float, ops: Ops = FLOAT_OPS
) -> Any:
    """The throttle command raised by the pitch moment a gimbal command beyond its bound asks for.

    The gimbal's moment is ``T l sin(delta)``: where the law commands ``|delta| > delta_max``,
    the moment it asks for comes, at the bound, from the thrust ``T |delta| / delta_max``
    (small angles), up to :data:`AUTHORITY_MAX_FACTOR` times the commanded thrust. A command
    inside the bound is returned as it is (``docs/tracking.md``, "Throttle for authority").
    Written with ``ops`` (the native loop traces it with the rest of the law).
    """
    ratio = ops.fmax(gimbal_rad, -gimbal_rad) / gimbal_max_rad
    raised = throttle * ops.fmin(ratio, AUTHORITY_MAX_FACTOR)
    return ops.where(ratio > 1.0, raised, throttle)
