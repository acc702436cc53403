"""Independent verification: re-propagate a solution's controls with ``scipy.integrate.solve_ivp``.

The collocated states are a claim; this module checks it by integrating the ONE physics
(:func:`starship_mj.physics.rhs`) from the solution's initial state with DOP853 at tight tolerances,
the controls interpolated one of three ways:

``consistent``
    The transcription's own control polynomials (:class:`~starship_mj.trajectory.Trajectory`),
    integrated segment by segment because controls may jump at segment boundaries.
``linear``
    Piecewise linear through the collocation-point controls (the seed's ODE45 choice); integration
    breaks at every collocation time, where the interpolant has kinks.
``zoh``
    Zero-order hold of each collocation-point control until the next collocation time.

After the last collocation time both ``linear`` and ``zoh`` hold the last control.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.integrate import solve_ivp

from starship_mj.compare import compare_timeseries
from starship_mj.defaults import INTERPOLATIONS
from starship_mj.physics import (
    BASE_LAYOUT,
    MASS,
    MASS_LAYOUT,
    PHI,
    R_NORTH,
    R_UP,
    STATE_NAMES,
    V_NORTH,
    V_UP,
    VehicleParams,
    extended_state,
    rhs,
)
from starship_mj.trajectory import Trajectory
from starship_mj.world.actuators import ActuatorModel, FlownActuators

# wind(t_s, r_up_m) -> (w_up, w_north) in m/s: the air velocity at the CM.
WindAt = Callable[[float, float], tuple[float, float]]
# DOP853 tolerances: relative 1e-11 keeps the integration error (~1e-8 m on 550 m) four orders
# below the 1 mm target, so what verify measures is the transcription, not the integrator.
RTOL = 1e-11
# Absolute tolerances by unit: m, m/s, rad and rad/s (and kg for a mass state).
_ATOL_BY_UNIT = {"m": 1e-9, "m/s": 1e-10, "rad": 1e-12, "rad/s": 1e-12, "kg": 1e-6}
ATOL = np.array([_ATOL_BY_UNIT[unit] for unit in BASE_LAYOUT.units])


@dataclass(frozen=True)
class Propagation:
    """A piecewise dense ``solve_ivp`` solution.

    Attributes
    ----------
    interpolation : str
    breaks_s : ndarray, shape (n_pieces + 1,)
        Piece boundaries; each piece is one ``solve_ivp`` call.
    n_rhs_evaluations : int
    """

    interpolation: str
    breaks_s: np.ndarray
    pieces: tuple[Any, ...]
    n_rhs_evaluations: int

    def __call__(self, t: float | np.ndarray) -> np.ndarray:
        """States at times t (s) inside ``[breaks_s[0], breaks_s[-1]]``.

        Shape (n_states,) for a scalar t, else (n, n_states).
        """
        t = np.asarray(t, dtype=float)
        scalar = t.ndim == 0
        tt = np.atleast_1d(t)
        idx = np.clip(np.searchsorted(self.breaks_s, tt, side="right") - 1, 0, len(self.pieces) - 1)
        out = np.empty((tt.size, self.pieces[0](tt[0]).size))
        for j in np.unique(idx):
            sel = idx == j
            out[sel] = self.pieces[j](tt[sel]).T
        return out[0] if scalar else out


def _control_function(
    trajectory: Trajectory, interpolation: str, piece: int, piece_bounds: np.ndarray
) -> Any:
    tc = trajectory.collocation_time_s
    uc = trajectory.control
    if interpolation == "consistent":
        return lambda t: trajectory.control_at_segment(np.array([t]), piece)[0]
    if interpolation == "linear":
        return lambda t: np.array([np.interp(t, tc, uc[:, 0]), np.interp(t, tc, uc[:, 1])])
    if interpolation == "zoh":
        # On piece k the held value is that of collocation point k (piece bounds are the nodes).
        k = min(piece, len(uc) - 1)
        held = uc[k].copy()
        return lambda t: held
    raise ValueError(f"interpolation must be one of {INTERPOLATIONS}, got {interpolation!r}")


def propagate(
    trajectory: Trajectory,
    params: VehicleParams,
    x0: Sequence[float] | None = None,
    interpolation: str = "consistent",
    t_end: float | None = None,
    rtol: float = RTOL,
    atol: np.ndarray | float | None = None,
    wind: WindAt | None = None,
) -> Propagation:
    """Integrate the physics under the trajectory's controls from ``x0`` (default: its first state).

    ``atol`` defaults to :data:`ATOL` by state unit (``params.layout``). ``wind(t, r_up) ->
    (w_up, w_north)`` (m/s) is the air velocity at the CM, evaluated at every right-hand side call;
    None is still air.

    Raises
    ------
    RuntimeError
        If ``solve_ivp`` fails on any piece (never silently).
    """
    if interpolation not in INTERPOLATIONS:
        raise ValueError(f"interpolation must be one of {INTERPOLATIONS}, got {interpolation!r}")
    t_end = trajectory.t_final_s if t_end is None else float(t_end)
    if not t_end > trajectory.time_s[0]:
        raise ValueError(f"t_end must be after the trajectory's start, got {t_end}")
    if interpolation == "consistent":
        breaks = trajectory.segment_bounds_s.copy()
    else:
        breaks = np.append(trajectory.collocation_time_s, trajectory.t_final_s)
    breaks = breaks[breaks < t_end]
    breaks = np.append(breaks, t_end)
    x = np.array(trajectory.state[0] if x0 is None else x0, dtype=float)
    controls = [
        _control_function(trajectory, interpolation, j, breaks) for j in range(len(breaks) - 1)
    ]
    return _integrate_pieces(interpolation, breaks, controls, params, x, rtol, atol, wind)


def _integrate_pieces(
    label: str,
    breaks: np.ndarray,
    controls: Sequence[Any],
    params: VehicleParams,
    x0: np.ndarray,
    rtol: float,
    atol: np.ndarray | float | None,
    wind: WindAt | None,
) -> Propagation:
    """DOP853 piece by piece: ``controls[j](t)`` on ``[breaks[j], breaks[j + 1]]``."""
    if atol is None:
        atol = np.array([_ATOL_BY_UNIT[unit] for unit in params.layout.units])
    x = np.asarray(x0, dtype=float)
    pieces = []
    n_eval = 0
    for j, control in enumerate(controls):

        def f(t: float, y: np.ndarray, control: Any = control) -> tuple[float, ...]:
            if wind is None:
                return rhs(y, control(t), params)
            return rhs(y, control(t), params, wind_m_s=wind(t, y[R_UP]), t=t)

        sol = solve_ivp(
            f, (breaks[j], breaks[j + 1]), x, method="DOP853", rtol=rtol, atol=atol,
            dense_output=True,
        )  # fmt: skip
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed on piece {j} ({label}): {sol.message}")
        n_eval += sol.nfev
        pieces.append(sol.sol)
        x = sol.y[:, -1]
    return Propagation(label, breaks, tuple(pieces), n_eval)


def propagate_commands(
    command_time_s: np.ndarray,
    commands: np.ndarray,
    actuators: ActuatorModel,
    params: VehicleParams,
    x0: Sequence[float],
    t_end: float,
    initial: Sequence[float] | None = None,
    wind: WindAt | None = None,
    rtol: float = RTOL,
    atol: np.ndarray | float | None = None,
) -> Propagation:
    """Integrate the physics under a controller's recorded commands through the actuators.

    The commands ``(throttle, gimbal_rad)`` (m, 2), issued at ``command_time_s`` (m,), go through
    :class:`~starship_mj.world.actuators.FlownActuators` (delay, rate limits, lags) exactly as a
    flight issued them; the integration breaks where each delayed command takes effect and
    flies the actuators' closed form in between. ``initial`` is the flown value before the first
    command takes effect (default: the first command). ``x0`` in ``params.layout`` (the mass
    too when ``isp_s > 0``).
    """
    start = commands[0] if initial is None else initial
    flown = FlownActuators(actuators, (float(start[0]), float(start[1])), float(command_time_s[0]))
    for t, u in zip(command_time_s, commands, strict=True):
        flown.command(float(t), u)
    segments = [seg for seg in flown.segments() if seg[0] < t_end]
    breaks = np.array([seg[0] for seg in segments] + [t_end])
    keep = np.append(np.diff(breaks) > 0.0, True)  # a piece of zero length flies nothing
    segments = [seg for seg, k in zip(segments, keep[:-1], strict=True) if k]
    breaks = breaks[keep]
    breaks[0] = min(breaks[0], 0.0)

    def piece(start_s: float, at_start: Any, target: Any) -> Any:
        return lambda t: actuators.advance(at_start, target, max(t - start_s, 0.0))

    controls = [piece(*seg) for seg in segments]
    return _integrate_pieces(
        "actuators", breaks, controls, params, np.asarray(x0), rtol, atol, wind
    )


def difference_maxima(difference: np.ndarray) -> dict[str, float]:
    """Largest position (m), velocity (m/s) and pitch (deg) differences; difference (n, n_states)."""
    d = np.asarray(difference, dtype=float)
    return {
        "max_position_difference_m": float(np.max(np.hypot(d[:, R_UP], d[:, R_NORTH]))),
        "max_velocity_difference_m_s": float(np.max(np.hypot(d[:, V_UP], d[:, V_NORTH]))),
        "max_pitch_difference_deg": float(np.degrees(np.max(np.abs(d[:, PHI])))),
    }


def state_errors(trajectory: Trajectory, propagation: Propagation) -> dict[str, Any]:
    """Errors of the propagated states against the collocated ones, at the nodes.

    Returns the ``verify.json`` figures for one interpolation: ``final_state_error`` (keyed by
    state name, propagated minus collocated, SI/rad), ``max_position_error_m``,
    ``max_velocity_error_m_s``, ``max_pitch_error_deg`` (maxima over every node), and with a mass
    state ``max_mass_error_kg``.
    """
    names = MASS_LAYOUT.names if trajectory.state.shape[1] == MASS_LAYOUT.size else STATE_NAMES
    cmp = compare_timeseries((trajectory.time_s, trajectory.state), propagation, names=names)
    final = propagation(trajectory.t_final_s) - trajectory.state[-1]
    maxima = difference_maxima(cmp.difference)
    if len(names) > MASS:
        maxima["max_mass_error_kg"] = float(np.max(np.abs(cmp.difference[:, MASS])))
    return {
        "interpolation": propagation.interpolation,
        "final_state_error": {n: float(final[i]) for i, n in enumerate(names)},
        "final_position_error_m": float(math.hypot(final[R_UP], final[R_NORTH])),
        "final_pitch_error_deg": float(abs(math.degrees(final[PHI]))),
        "max_position_error_m": maxima["max_position_difference_m"],
        "max_velocity_error_m_s": maxima["max_velocity_difference_m_s"],
        "max_pitch_error_deg": maxima["max_pitch_difference_deg"],
        **(
            {"max_mass_error_kg": maxima["max_mass_error_kg"]}
            if "max_mass_error_kg" in maxima
            else {}
        ),
        "rhs_evaluations": propagation.n_rhs_evaluations,
    }


def agreement_with_propagation(
    time_s: np.ndarray,
    states: np.ndarray,
    trajectory: Trajectory,
    params: VehicleParams,
    x0: Sequence[float],
    propagation: Propagation | None = None,
) -> dict[str, Any]:
    """Another engine's flight (e.g. MuJoCo) vs ``solve_ivp`` under the same consistent controls.

    ``states`` (n, n_states) at ``time_s`` (n,), flown from ``x0``; compared at those samples.
    ``propagation`` replaces the plain propagation (e.g. :func:`propagate_commands`, or one
    through the wind).
    """
    if propagation is None:
        propagation = propagate(trajectory, params, x0=x0, t_end=float(time_s[-1]))
    prop = propagation

    def rigid_body(t: np.ndarray) -> np.ndarray:
        return prop(t)[:, : BASE_LAYOUT.size]  # the mass, if a state, is not compared here

    cmp = compare_timeseries((time_s, states), rigid_body, names=STATE_NAMES)
    return {"up_to_s": float(time_s[-1]), "samples": int(time_s.size)} | difference_maxima(
        cmp.difference
    )


def flight_propagation(
    flight: Any,
    trajectory: Trajectory,
    params: VehicleParams,
    x0: Sequence[float],
    world: Any = None,
    control_period_s: float | None = None,
    until_plan_end: bool = True,
) -> tuple[Propagation, np.ndarray]:
    """``solve_ivp`` flying a recorded MuJoCo flight's world; returns it and the compared rows.

    ``flight`` is a :class:`~starship_mj.sim.FlightResult` (``time_s``, ``command``,
    ``timestep_s``, ``touchdown_time_s``, ``engine_out_s``), ``world`` its
    :class:`~starship_mj.world.build.World` (None: still air, ideal actuators). The propagation
    flies the same controls (the plan's, or with non-ideal actuators the flight's recorded
    commands at its control instants, every ``control_period_s``, through the same actuator
    model: :func:`propagate_commands`), the same wind and, with ``isp_s > 0`` in ``params``, the
    mass, from ``x0`` (the base state; the mass is appended). The rows (a boolean mask of
    ``time_s``) are the samples of contact-free, engine-on flight: up to the touchdown state
    (the last sample before the first contact), the engine-out time, and (``until_plan_end``:
    an open-loop flight) at most ``t_f``, where the plan ends with engine cutoff. A tracked
    flight's recorded commands (non-ideal actuators) are flown to touchdown.
    """
    t_end = trajectory.t_final_s if until_plan_end else math.inf
    for t in (flight.touchdown_time_s, getattr(flight, "engine_out_s", None)):
        if t is not None:
            t_end = min(t_end, t)
    sel = flight.time_s <= t_end + 1e-12
    time_s = flight.time_s[sel]
    t_last = float(time_s[-1])
    x_start = extended_state(list(x0)[: BASE_LAYOUT.size], params)
    wind = None if world is None or world.calm else world.wind.value
    if world is None or world.actuators.ideal:
        if not until_plan_end:
            raise ValueError("only commands through actuators are recorded past the plan's end")
        return propagate(trajectory, params, x0=x_start, t_end=t_last, wind=wind), sel
    if control_period_s is None:
        raise ValueError("control_period_s is required with non-ideal actuators")
    rows = np.arange(0, time_s.size, round(control_period_s / float(flight.timestep_s)))
    propagation = propagate_commands(
        time_s[rows], flight.command[rows], world.actuators, params, x_start, t_last,
        initial=trajectory.control_at(0.0).tolist(), wind=wind,
    )  # fmt: skip
    return propagation, sel


def cross_checkable(mode: str, world: Any) -> bool:
    """Whether ``solve_ivp`` can re-fly what a flight's engine was given: the plan's controls in
    open loop, and a tracked flight's recorded commands when they went through actuators (with
    ideal actuators the tracked command is formed per RK4 stage and is not recorded)."""
    return mode == "open-loop" or not world.actuators.ideal


def agreement_with_flight(
    flight: Any,
    trajectory: Trajectory,
    params: VehicleParams,
    x0: Sequence[float],
    world: Any = None,
    control_period_s: float | None = None,
    until_plan_end: bool = True,
) -> dict[str, Any]:
    """A MuJoCo flight vs ``solve_ivp`` flying the same controls in the same world.

    :func:`flight_propagation` (its arguments) compared at every selected sample: the largest
    position, velocity and pitch differences, and with a mass state the mass difference (kg).
    """
    propagation, sel = flight_propagation(
        flight, trajectory, params, x0, world, control_period_s, until_plan_end
    )
    time_s = flight.time_s[sel]
    x_start = extended_state(list(x0)[: BASE_LAYOUT.size], params)
    agreement = agreement_with_propagation(
        time_s, flight.states[sel], trajectory, params, x_start, propagation
    )
    if params.isp_s > 0:
        mass = propagation(time_s)[:, -1]
        agreement["max_mass_difference_kg"] = float(np.max(np.abs(flight.mass_kg[sel] - mass)))
    return agreement


def verify_solution(
    trajectory: Trajectory,
    params: VehicleParams,
    interpolations: Sequence[str] = INTERPOLATIONS,
    wind: WindAt | None = None,
) -> tuple[dict[str, Any], dict[str, Propagation]]:
    """Propagate under each requested interpolation; the first one is the primary.

    ``params`` and ``wind`` are the plan's (``starship_mj.planning.PlanModel``): every state,
    the mass too, is re-propagated in the world the plan was solved in.

    Returns
    -------
    document : dict
        ``verify.json`` content: the primary interpolation's figures at the top level (SPEC keys)
        and every interpolation's under ``by_interpolation``.
    propagations : dict
        The :class:`Propagation` of each interpolation, for plots.
    """
    if not interpolations:
        raise ValueError("at least one interpolation is needed")
    propagations = {}
    by_interp = {}
    for name in interpolations:
        propagations[name] = propagate(trajectory, params, interpolation=name, wind=wind)
        by_interp[name] = state_errors(trajectory, propagations[name])
    primary = by_interp[interpolations[0]]
    document = {**primary, "by_interpolation": by_interp, "nodes": trajectory.n_nodes}
    return document, propagations
