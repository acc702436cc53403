"""One MuJoCo flight of a reference trajectory, open loop or tracked, to touchdown and settling.

:func:`fly` is the library entry point (the ``replay`` command and the Monte Carlo study call it).
The flown vehicle (parameters, initial state, CM offset) may differ from the reference's; tracking
gains always come from the nominal design (:func:`starship_mj.sim.tracking.design_tracking`).

Flight sequence
---------------
1. Powered flight, stepped with RK4. Open loop: the solution's control polynomials at every RK4
   stage time, precomputed (:func:`stage_feedforward`: exact at segment boundaries); at ``t_f`` the
   program ends with engine cutoff -- the plan's touchdown. Tracking: feedforward as in open loop
   plus the tracking layer's correction, recomputed at the control rate and held in between,
   saturated to the scenario's bounds; terminal descent law near the ground and past ``t_f``.
2. Touchdown: the first step after which MuJoCo reports a contact between the ground and a
   ``leg_foot_*`` geom (a ``hull*`` geom first is a hull strike). The touchdown state is the last
   contact-free sample, at the start of that step (at most one timestep before the contact: the
   end-of-step state already carries part of the contact impulse, e.g. 19 -> 16 m/s in a hard
   landing); the SPEC's criteria (scenario ``[touchdown]``) are checked on it.
3. Engine cut, :data:`SETTLE_S` seconds of settling (implicitfast integrator, same timestep: RK4
   gains nothing through stiff contacts and costs four callback calls a step); the vehicle
   "stays upright" if no hull geom touches the ground and the pitch stays below the flown
   vehicle's static tip-over angle (:attr:`~starship_mj.sim.model.VehicleOutline.tip_over_deg`).
   Unrecorded flights (``stop_when_decided``) end it as soon as that verdict cannot change.

The tracking layer's terminal law gets the height a radar altimeter would measure: the flown
vehicle's lowest foot above the ground, from its MuJoCo geometry at the current pitch.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from starship_mj.fingerprint import ContentCache, content_hash
from starship_mj.physics import (
    OMEGA,
    PHI,
    R_NORTH,
    R_UP,
    V_NORTH,
    V_UP,
    VehicleParams,
    params_key,
    scenario_params,
)
from starship_mj.planning import plan_model
from starship_mj.scenario import Scenario
from starship_mj.sim.callback import (
    STEP_CONTACT,
    STEP_DONE,
    STEP_DRY,
    STEP_LAW,
    SettleLoop,
    StageControl,
    StepLoop,
    WindAt,
)
from starship_mj.sim.controller import SIM_MODES, Controller, needs_gains, sim_controller
from starship_mj.sim.flight_world import (
    ActuatorControl,
    FlightWorld,
    Navigation,
    command_feedforward,
    estimation_summary,
    timing_problem,
    wind_function,
    with_propellant,
)
from starship_mj.sim.model import (
    DEFAULT_TIMESTEP_S,
    VehicleOutline,
    flight_model,
    fresh_data,
    geom_index,
    lowest_point_m,
    qpos_qvel_to_state,
    state_to_qpos_qvel,
    timestep_divides,
    vehicle_outline,
)
from starship_mj.sim.native import flight_callback
from starship_mj.sim.tracking import TrackingGains, design_tracking
from starship_mj.trajectory import Trajectory
from starship_mj.world.actuators import FlownActuators
from starship_mj.world.build import World, build_world

# The modes fly builds itself; ``mpc`` comes as a controller from starship_mj.guidance.
MODES = SIM_MODES
OUTCOMES = ("landed", "hard_landing", "tipped_over", "hull_strike", "no_touchdown", "engine_out")
# Seconds simulated after touchdown with the engine off.
SETTLE_S = 3.0
# Flight time allowed after the reference's t_f before "no touchdown" (s).
EXTRA_TIME_S = 15.0
# Early end of settling (``stop_when_decided``). Engine off, the vehicle's mechanical energy
# (kinetic + potential above resting on its feet, per unit mass) cannot grow: once it stays below
# SETTLED_ENERGY_FRACTION of the energy needed to lift the CM over the outermost foot (tip over)
# for SETTLED_HOLD_S, neither a tip-over nor a hull contact can follow. (A landed vehicle may
# keep rocking a few tenths of a degree on its soft contacts for seconds: "at rest" would wait.)
SETTLED_ENERGY_FRACTION = 0.25
SETTLED_HOLD_S = 0.5
# Collision detection is switched on when a geometric lower bound of the hull's clearance falls
# below this margin (m) plus one step of travel.
CONTACT_MARGIN_M = 0.1
_DSBL = mujoco.mjtDisableBit
# Stages this model never needs (no springs, dampers or sensors; NOT actuation: mjcb_control, the
# force callback, runs in the actuation stage): skipped throughout, which changes nothing.
_DISABLE_ALWAYS = int(_DSBL.mjDSBL_SPRING) | int(_DSBL.mjDSBL_DAMPER) | int(_DSBL.mjDSBL_SENSOR)
# Far from the ground nothing can touch: no collision detection and no constraint stage at all
# (the scene has no joint limits, equality constraints or friction loss).
_DISABLE_CONTACT = _DISABLE_ALWAYS | int(_DSBL.mjDSBL_CONTACT) | int(_DSBL.mjDSBL_CONSTRAINT)
# MuJoCo answers a NaN/inf/huge state or acceleration by resetting mjData and carrying on (with a
# warning in MUJOCO_LOG.TXT): a flight would silently restart at qpos = 0, on the ground.
_INSTABILITY_WARNINGS = tuple(
    int(w)
    for w in (
        mujoco.mjtWarning.mjWARN_BADQPOS,
        mujoco.mjtWarning.mjWARN_BADQVEL,
        mujoco.mjtWarning.mjWARN_BADQACC,
    )
)


def _check_stable(data: mujoco.MjData) -> None:
    """Raise if MuJoCo flagged (and reset) a non-finite or huge state during the flight."""
    counts = [int(data.warning[w].number) for w in _INSTABILITY_WARNINGS]
    if any(counts) or not np.all(np.isfinite(data.qpos)) or not np.all(np.isfinite(data.qvel)):
        raise RuntimeError(
            f"MuJoCo flagged an unstable simulation at t = {data.time:.4f} s "
            "(non-finite or huge state/acceleration: check the flown parameters)"
        )


@dataclass(frozen=True)
class TouchdownState:
    """The state at the first ground contact (SI units except the angles in degrees)."""

    time_s: float
    altitude_m: float
    north_m: float
    v_up_m_s: float
    v_north_m_s: float
    pitch_deg: float
    pitch_rate_deg_s: float

    def as_dict(self) -> dict[str, float]:
        """The ``replay_<mode>.json`` ``touchdown_state`` object (SPEC section 3), plus extras."""
        return {k: v for k, v in dataclasses.asdict(self).items() if k != "time_s"}


@dataclass(frozen=True)
class FlightResult:
    """Verdict and (optionally) the sampled trajectory of one flight.

    Arrays are sampled at every MuJoCo step, from t = 0 to the end of settling:
    ``time_s`` (n,), ``qpos``/``qvel`` (n, 3) as (north, up, pitch), ``throttle``/``gimbal_rad``
    (n,) the flown engine values of each step (with ideal actuators the command; the last row
    repeats), ``command`` (n, 2) the controller's throttle and gimbal before the actuators,
    ``wind_m_s`` (n, 2) the air velocity (up, north) at the CM at each sample, ``mass_kg`` (n,)
    the flown mass, and with sensors ``estimate`` / ``estimate_sigma`` (n, 6) what the
    controller saw and the filter's 1-sigma (seed order, SI/rad).
    ``touchdown_index`` is the row of the touchdown state: the last contact-free sample before
    the first ground contact (None if there was none).
    """

    mode: str
    outcome: str
    detail: str
    touchdown: bool
    contact_kind: str | None  # "leg", "hull" or None
    touchdown_time_s: float | None
    touchdown_state: TouchdownState | None
    criteria: dict[str, bool]
    landed: bool
    upright_after_settling: bool | None
    max_position_deviation_m: float
    terminal_phase_start_s: float | None
    timestep_s: float
    n_steps: int
    wall_s: float
    powered_wall_s: float  # wall time of the powered flight alone (to first contact)
    touchdown_index: int | None
    time_s: np.ndarray | None = field(default=None, repr=False)
    qpos: np.ndarray | None = field(default=None, repr=False)
    qvel: np.ndarray | None = field(default=None, repr=False)
    throttle: np.ndarray | None = field(default=None, repr=False)
    gimbal_rad: np.ndarray | None = field(default=None, repr=False)
    mass_kg: np.ndarray | None = field(default=None, repr=False)
    command: np.ndarray | None = field(default=None, repr=False)
    wind_m_s: np.ndarray | None = field(default=None, repr=False)
    estimate: np.ndarray | None = field(default=None, repr=False)
    estimate_sigma: np.ndarray | None = field(default=None, repr=False)
    # What the world did to the flight (also for unrecorded flights).
    propellant_used_kg: float = 0.0
    max_gimbal_rate_deg_s: float = 0.0  # of the flown gimbal, over the powered flight
    engine_out_s: float | None = None  # when the flown mass reached the dry mass
    gyro_bias_estimate_rad_s: float | None = None
    # The filter's last north-acceleration bias and its 1-sigma (m/s^2), when it estimates one
    # (Navigation.north_bias_m_s2).
    north_bias_estimate_m_s2: float | None = None
    north_bias_sigma_m_s2: float | None = None
    # With sensors: estimate - true per channel at the sensor instants of the powered flight
    # (:func:`~starship_mj.sim.flight_world.estimation_summary`).
    estimation: dict[str, Any] | None = None
    # The controller's own summary keys (Controller.summary(): e.g. the MPC's "replan").
    controller_summary: dict[str, Any] = field(default_factory=dict, repr=False)

    def arrays(self) -> dict[str, np.ndarray]:
        """Recorded arrays by name: time_s, qpos, qvel, throttle, gimbal_rad.

        Raises ValueError for a flight flown with ``record=False``.
        """
        out = {n: getattr(self, n) for n in ("time_s", "qpos", "qvel", "throttle", "gimbal_rad")}
        if any(v is None for v in out.values()):
            raise ValueError("flight was not recorded (record=False)")
        return out

    @property
    def states(self) -> np.ndarray:
        """Seed-ordered states (n, 6) of the recorded samples."""
        a = self.arrays()
        return qpos_qvel_to_state(a["qpos"], a["qvel"])

    def summary(self) -> dict[str, Any]:
        """The JSON-ready verdict (``replay_<mode>.json`` keys, less the solve_ivp agreement)."""
        return {
            "mode": self.mode,
            "outcome": self.outcome,
            "outcome_detail": self.detail,
            "touchdown": self.touchdown,
            "first_contact": self.contact_kind,
            "touchdown_time_s": self.touchdown_time_s,
            "touchdown_state": None
            if self.touchdown_state is None
            else self.touchdown_state.as_dict(),
            "criteria": self.criteria,
            "landed": self.landed,
            "upright_after_settling": self.upright_after_settling,
            "max_position_deviation_m": self.max_position_deviation_m,
            "terminal_phase_start_s": self.terminal_phase_start_s,
            "timestep_s": self.timestep_s,
            "steps": self.n_steps,
            "wall_s": self.wall_s,
            "powered_wall_s": self.powered_wall_s,
            "propellant_used_kg": self.propellant_used_kg,
            "max_gimbal_rate_deg_s": self.max_gimbal_rate_deg_s,
            "engine_out_s": self.engine_out_s,
            "estimation": self.estimation,
            **self.controller_summary,
        }

    def world_arrays(self) -> dict[str, np.ndarray]:
        """The world's recorded arrays by name: command, wind_m_s, mass_kg (and with sensors
        estimate, estimate_sigma). Raises ValueError for an unrecorded flight."""
        out = {n: getattr(self, n) for n in ("command", "wind_m_s", "mass_kg")}
        if any(v is None for v in out.values()):
            raise ValueError("flight was not recorded (record=False)")
        for name in ("estimate", "estimate_sigma"):
            value = getattr(self, name)
            if value is not None:
                out[name] = value
        return out


def stage_feedforward(reference: Trajectory, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The reference's controls at the RK4 stage times ``t_k, t_k + dt/2, t_k + dt``.

    Returns ``(throttle, gimbal)`` each of shape (3 * n_steps,) for the steps that start before
    ``t_f`` (rows ``3k, 3k+1, 3k+2``: stage times ``t_k``, ``t_k + dt/2``, ``t_k + dt``).

    Inside a segment a stage gets the segment's control polynomial at its time. Controls may jump
    at segment boundaries, which need not fall on step boundaries; sampling a jump at three
    points makes an O(jump * dt) velocity error per straddling step (~3 mm of position over the
    flight at 1/300 s). A straddling step instead gets the three stage values whose RK4 weights
    (1/6, 2/3, 1/6 at tau = 0, 1/2, 1) reproduce the moments ``int tau^j u dtau``, j = 0, 1, 2, of
    the piecewise control over the step: for a pure forcing term RK4 then advances the velocity
    (moment 0) and the position (moments 0 and 1) exactly across the jump. After ``t_f`` the
    control is 0 (the plan ends with engine cutoff), handled the same way.
    """
    t_f = reference.t_final_s
    n_seg = len(reference.segment_sizes)
    n_steps = max(1, math.ceil(t_f / dt - 1e-9))
    t_step = np.arange(n_steps) * dt
    stage_t = (t_step[:, None] + np.array([0.0, 0.5, 1.0])[None, :] * dt).ravel()
    # Segment index at each step's start and end; n_seg stands for "after t_f" (control 0).
    bounds = np.append(reference.segment_bounds_s[:-1], t_f)
    seg_a = np.clip(np.searchsorted(bounds, t_step, side="right") - 1, 0, n_seg)
    seg_b = np.clip(np.searchsorted(bounds, t_step + dt, side="left") - 1, 0, n_seg)
    seg3 = np.repeat(seg_a, 3)
    u = np.zeros((stage_t.size, 2))
    for j in np.unique(seg3):
        if j < n_seg:
            sel = seg3 == j
            u[sel] = reference.control_at_segment(stage_t[sel], int(j))
    gauss_x, gauss_w = np.polynomial.legendre.leggauss(6)  # exact for degree <= 11
    for k in np.nonzero(seg_b > seg_a)[0]:
        m = np.zeros((3, 2))  # moments j = 0, 1, 2 of u(tau), tau in [0, 1]
        edges = [0.0, *((bounds[seg_a[k] + 1 : seg_b[k] + 1] - t_step[k]) / dt), 1.0]
        for piece, (lo, hi) in enumerate(zip(edges[:-1], edges[1:], strict=True)):
            j = int(seg_a[k]) + piece
            if j >= n_seg or hi <= lo:
                continue
            tau = lo + (hi - lo) * 0.5 * (gauss_x + 1.0)
            w = (hi - lo) * 0.5 * gauss_w
            val = reference.control_at_segment(t_step[k] + tau * dt, j)
            for order in range(3):
                m[order] += (w * tau**order) @ val
        u_mid = 6.0 * (m[1] - m[2])
        u_end = 12.0 * m[2] - 6.0 * m[1]
        u[3 * k] = 6.0 * m[0] - 4.0 * u_mid - u_end
        u[3 * k + 1] = u_mid
        u[3 * k + 2] = u_end
    return u[:, 0].copy(), u[:, 1].copy()


# Monte Carlo flies one reference thousands of times: build its tables and gains once. Keyed by
# content (the reference's arrays, the scenario, the nominal vehicle), never by identity.
_FEEDFORWARD: ContentCache[tuple[Any, Any, Any, Any]] = ContentCache(8)
_GAINS: ContentCache[TrackingGains] = ContentCache(8)


def _stage_feedforward_tables(reference: Trajectory, dt: float) -> tuple[Any, Any, Any, Any]:
    """:func:`stage_feedforward` as float lists and as read-only arrays, cached by content."""

    def make() -> tuple[Any, Any, Any, Any]:
        thr, gim = stage_feedforward(reference, dt)
        thr.flags.writeable = gim.flags.writeable = False
        return thr.tolist(), gim.tolist(), thr, gim

    return _FEEDFORWARD.get(content_hash(reference, dt), make)


_COMMANDS: ContentCache[tuple[list[float], list[float]]] = ContentCache(8)


def _command_feedforward_lists(
    reference: Trajectory, period_s: float
) -> tuple[list[float], list[float]]:
    """:func:`~starship_mj.sim.flight_world.command_feedforward`, cached by content."""
    key = ("commands", content_hash(reference, period_s))
    return _COMMANDS.get(key, lambda: command_feedforward(reference, period_s))


def tracking_gains(
    reference: Trajectory, scenario: Scenario, nominal: VehicleParams
) -> TrackingGains:
    """:func:`design_tracking` on the nominal vehicle, cached by content (the scenario by value:
    its folder matters only through the aero table, which ``nominal`` carries). A plan's extra
    states (its mass) are left out, as :func:`fly` leaves them out: the gains are the base
    layout's."""
    reference = reference.base()
    key = (content_hash(reference), scenario, params_key(nominal))
    return _GAINS.get(key, lambda: design_tracking(reference, scenario, nominal))


def nominal_params(scenario: Scenario) -> VehicleParams:
    """The scenario's vehicle, cached by content (:func:`starship_mj.physics.scenario_params`)."""
    return scenario_params(scenario)


def _criteria(state: TouchdownState, scenario: Scenario) -> dict[str, bool]:
    c = scenario.touchdown
    north_target = scenario.final.north_m
    return {
        "v_up": abs(state.v_up_m_s) <= c.max_v_up_m_s,
        "v_north": abs(state.v_north_m_s) <= c.max_v_north_m_s,
        "pitch": abs(state.pitch_deg) <= c.max_pitch_deg,
        "pitch_rate": abs(state.pitch_rate_deg_s) <= c.max_pitch_rate_deg_s,
        "north_miss": abs(state.north_m - north_target) <= c.max_north_miss_m,
    }


def _criteria_detail(state: TouchdownState, scenario: Scenario, ok: dict[str, bool]) -> str:
    c = scenario.touchdown
    parts = {
        "v_up": f"|v_up| {abs(state.v_up_m_s):.2f} > {c.max_v_up_m_s} m/s",
        "v_north": f"|v_north| {abs(state.v_north_m_s):.2f} > {c.max_v_north_m_s} m/s",
        "pitch": f"|pitch| {abs(state.pitch_deg):.2f} > {c.max_pitch_deg} deg",
        "pitch_rate": f"|pitch rate| {abs(state.pitch_rate_deg_s):.2f} > "
        f"{c.max_pitch_rate_deg_s} deg/s",
        "north_miss": f"north miss {abs(state.north_m - scenario.final.north_m):.2f} > "
        f"{c.max_north_miss_m} m",
    }
    return ", ".join(parts[k] for k, good in ok.items() if not good)


@dataclass(frozen=True)
class _Vehicle:
    """Stage 1's product: the flown vehicle in its MuJoCo world, ready to fly."""

    model: mujoco.MjModel
    data: mujoco.MjData
    geoms: Any  # sim.model.GeomIndex
    flown: VehicleParams  # cm_to_gimbal_m includes the CM offset
    cm_offset_m: float
    dt: float
    # The flown vehicle's geometry: its feet (the radar altimeter's leg-plane height, for the
    # terminal law), its whole collision outline (when to switch collision detection on) and its
    # tip-over angle.
    outline: VehicleOutline


@dataclass
class _Record:
    """Samples ``(north, up, phi, v_north, v_up, omega)`` at every step (rows of ``states``, the
    first ``n_states``), the flown controls of each step (rows of ``commands``, the first
    ``n_commands``), and the world's values: with a mass state the mass at each sample, the
    controller's command of each step, and with sensors the estimate it saw and its 1-sigma.
    The arrays are allocated for the longest flight (:meth:`allocate`) and filled by the
    stepping loop (:class:`~starship_mj.sim.callback.StepLoop`) and the settling phase."""

    states: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))
    commands: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    mass_kg: np.ndarray = field(default_factory=lambda: np.zeros(0))
    n_states: int = 0
    n_commands: int = 0
    has_mass: bool = False
    # With actuators: the controller's command of each step (the first n_issued rows); with
    # sensors: the estimate it saw and its 1-sigma (the first n_estimates rows).
    issued: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    estimates: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))
    sigmas: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))
    n_issued: int = 0
    n_estimates: int = 0

    @classmethod
    def allocate(cls, n_steps: int, has_mass: bool) -> _Record:
        """Room for ``n_steps`` steps (and the final sample)."""
        n = n_steps + 2
        zeros = np.zeros
        return cls(zeros((n, 6)), zeros((n, 2)), zeros(n), has_mass=has_mass,
                   issued=zeros((n, 2)), estimates=zeros((n, 6)), sigmas=zeros((n, 6)))  # fmt: skip

    def issue_rows(self) -> np.ndarray:
        return self.issued[: self.n_issued]

    def estimate_rows(self) -> tuple[np.ndarray, np.ndarray]:
        return self.estimates[: self.n_estimates], self.sigmas[: self.n_estimates]

    def sample(self, vehicle: _Vehicle, extra: Any) -> None:
        self.states[self.n_states] = (*vehicle.data.qpos.tolist(), *vehicle.data.qvel.tolist())
        if extra is not None:
            self.mass_kg[self.n_states] = extra.z[0]
        self.n_states += 1

    def command(self, flown: tuple[float, float]) -> None:
        self.commands[self.n_commands] = flown
        self.n_commands += 1

    def state_rows(self) -> np.ndarray:
        return self.states[: self.n_states]

    def command_rows(self) -> np.ndarray:
        return self.commands[: self.n_commands]

    def mass_rows(self) -> np.ndarray | None:
        return self.mass_kg[: self.n_states] if self.has_mass else None


@dataclass(frozen=True)
class _Flight:
    """What every stage of one flight may read: the request, resolved once."""

    reference: Trajectory
    scenario: Scenario
    mode: str
    record: bool
    t_limit_s: float
    n_sub: int  # RK4 steps per control period
    wall0: float  # perf_counter at the start
    world: FlightWorld


@dataclass
class _Powered:
    """Stage 3's product: where the powered flight ended."""

    steps: int
    contact_kind: str | None
    k_contact: int | None
    wall_s: float
    engine_out_s: float | None = None


def fly(
    reference: Trajectory,
    scenario: Scenario,
    mode: str,
    *,
    initial_state: Sequence[float] | np.ndarray | None = None,
    flown_params: VehicleParams | None = None,
    cm_offset_m: float = 0.0,
    gains: TrackingGains | None = None,
    timestep_s: float = DEFAULT_TIMESTEP_S,
    settle_s: float = SETTLE_S,
    time_limit_s: float | None = None,
    record: bool = True,
    stop_when_decided: bool | None = None,
    world: World | None = None,
    wind: WindAt | None = None,
    controller: Controller | None = None,
    native: bool | None = None,
) -> FlightResult:
    """Fly ``reference`` in MuJoCo and judge the touchdown.

    Five stages, each a function called once: build the world and vehicle
    (:func:`_build_vehicle`), design the controller (:func:`_design_controller`), fly the
    powered phase (:func:`_fly_powered`), settle (:func:`_settle`), classify the touchdown
    (:func:`_classify`).

    Parameters
    ----------
    reference : Trajectory
        The optimal trajectory (its controls are the feedforward, its states the tracking target).
    scenario : Scenario
        Nominal scenario: bounds, touchdown criteria, control rate, nominal vehicle.
    mode : str
        The mode's name (:data:`MODES` when ``controller`` is None; any label otherwise).
    initial_state : sequence of 6, optional
        Flown initial state (seed order, SI/rad); default the reference's first state.
    flown_params : VehicleParams, optional
        The flown vehicle's physics (default: the scenario's). With ``isp_s > 0`` its mass is a
        state, starting at ``mass_kg``.
    cm_offset_m : float
        CM displacement towards the nose (m): longer gimbal arm, aero moment transferred, feet
        further below the CM.
    gains : TrackingGains, optional
        Tracking design (default: designed here on the nominal vehicle, cached by content).
    timestep_s : float
        RK4 step (s); must divide the control period ``1 / control_rate_hz``.
    settle_s : float
        Seconds simulated after touchdown, engine off.
    time_limit_s : float, optional
        Give up ("no_touchdown") at this time; default ``t_f + EXTRA_TIME_S``.
    record : bool
        Keep the sampled arrays in the result (False saves memory in large studies).
    stop_when_decided : bool, optional
        End the settling phase as soon as its verdict cannot change: the hull touched the ground
        or the pitch passed the static tip-over angle (tipped over), or the vehicle has lacked
        the energy to tip over for :data:`SETTLED_HOLD_S` (upright; see
        :data:`SETTLED_ENERGY_FRACTION`).
        Default: ``not record`` (campaign runs stop early; recorded replays keep the full settling
        for the video).
    world : World, optional
        The world the flight meets (wind, actuators, propellant, sensors and filter;
        :mod:`starship_mj.sim.flight_world`). Default: :func:`~starship_mj.world.build.build_world`
        of the scenario's own sections along the reference (the seed's is calm and ideal, and
        flies exactly as the first stage). A Monte Carlo run passes its dispersed world. Its
        ``isp_s > 0`` replaces the flown vehicle's.
    wind : callable, optional
        ``wind(time_s, r_up_m) -> (w_up, w_north)`` (m/s), evaluated at every RK4 stage, in place
        of the world's wind field (for studies of a wind the world models do not make).
    controller : Controller, optional
        The control law (:mod:`starship_mj.sim.controller`; a fresh object per flight: it is
        reset here). Default: the :data:`MODES` law of ``mode`` on the nominal design.
    native : bool, optional
        Fly the C force callback and stepping loop (:mod:`starship_mj.sim.native`; the same
        results as the Python path, bit for bit). None: where a C compiler is available; False:
        the Python reference.
    """
    if controller is None and mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    # A plan's extra states (its mass) are the plan's: the flown world brings its own.
    reference = reference.base()
    wall0 = time.perf_counter()
    dt = float(timestep_s)
    period = 1.0 / scenario.tracking.control_rate_hz
    if mode != "open-loop" and not timestep_divides(period, dt):
        raise ValueError(f"timestep {dt} s does not divide the control period {period} s")
    world = flight_world_of(reference, scenario) if world is None else world
    # Every closed-loop law sees what the navigation makes of the sensors; open loop sees nothing.
    navigating = world.navigating and mode != "open-loop"
    designed = controller is None and needs_gains(mode)
    need_nominal = flown_params is None or designed or navigating
    nominal = nominal_params(scenario) if need_nominal else None
    flown = flown_params if flown_params is not None else nominal
    assert flown is not None
    if controller is None:
        controller = _design_controller(reference, scenario, mode, gains, nominal)
    controller.reset(reference)
    vehicle = _build_vehicle(scenario, with_propellant(flown, world), dt, cm_offset_m)
    x0 = np.asarray(reference.state[0] if initial_state is None else initial_state, dtype=float)
    vehicle.data.qpos[:], vehicle.data.qvel[:] = state_to_qpos_qvel(x0.tolist())
    control = _stage_control(reference, scenario, dt, saturate=controller.saturate)
    flight_world = _build_flight_world(
        world, reference, scenario, vehicle, x0, nominal if navigating else None, wind
    )
    flight = _Flight(
        reference=reference,
        scenario=scenario,
        mode=mode,
        record=record,
        t_limit_s=reference.t_final_s + EXTRA_TIME_S if time_limit_s is None else time_limit_s,
        n_sub=max(1, round(period / dt)),
        wall0=wall0,
        world=flight_world,
    )
    n_steps = _steps_in(flight.t_limit_s, dt) + _steps_in(settle_s, dt)
    rec = _Record.allocate(n_steps, has_mass=vehicle.flown.isp_s > 0)
    upright: bool | None = None
    callback_control = control if flight_world.actuators is None else flight_world.actuators
    with flight_callback(
        vehicle.model, vehicle.data, vehicle.flown, callback_control, cm_offset_m,
        flight_world.wind, _step_loop(vehicle, control, flight_world, rec), native,
    ) as sim:  # fmt: skip
        powered = _fly_powered(flight, vehicle, sim, control, controller, rec)
        k = powered.steps
        if powered.k_contact is not None:
            decided = not record if stop_when_decided is None else stop_when_decided
            k, upright = _settle(flight, vehicle, sim, control, powered, settle_s, decided, rec)
    rec.command(tuple(rec.commands[rec.n_commands - 1]) if rec.n_commands else (0.0, 0.0))
    if flight_world.actuators is not None:
        n = rec.n_issued
        rec.issued[n] = rec.issued[n - 1] if n else (0.0, 0.0)
        rec.n_issued = n + 1
    return _classify(flight, vehicle, controller, rec, powered, k, upright)


# Worlds of (reference, scenario) pairs: a campaign flies one reference thousands of times.
_WORLDS: ContentCache[World] = ContentCache(8)


def flight_world_of(reference: Trajectory, scenario: Scenario) -> World:
    """:func:`~starship_mj.world.build.build_world` of the scenario's sections along the
    reference, cached by content."""
    key = (content_hash(reference), scenario)
    return _WORLDS.get(key, lambda: build_world(scenario, reference.time_s, reference.state))


def _build_flight_world(
    world: World,
    reference: Trajectory,
    scenario: Scenario,
    vehicle: _Vehicle,
    x0: np.ndarray,
    nominal: VehicleParams | None,
    wind: WindAt | None,
) -> FlightWorld:
    """Stage 1 (the world half): the world's models wired for this flight's loop.

    ``nominal`` (the filter's vehicle) is given when the controller navigates on measurements.
    """
    period = 1.0 / scenario.tracking.control_rate_hz
    problem = timing_problem(world, vehicle.dt, period)
    if problem is not None:
        raise ValueError(problem)
    actuators = commands = None
    if not world.actuators.ideal:
        thr, gim = _command_feedforward_lists(reference, period)
        v = scenario.vehicle
        commands = StageControl(thr, gim, period, (v.throttle_min, v.throttle_max,
                                                   math.radians(v.gimbal_max_deg)))  # fmt: skip
        actuators = ActuatorControl(FlownActuators(world.actuators, (thr[0], gim[0])))
    navigation = None
    if nominal is not None:
        outline = vehicle.outline
        planned = plan_model(scenario, nominal)
        navigation = Navigation(world, nominal, x0, vehicle.dt, outline.foot_points, planned)
    isp = vehicle.flown.isp_s
    return FlightWorld(
        world=world,
        wind=wind if wind is not None else wind_function(world),
        actuators=actuators,
        commands=commands,
        navigation=navigation,
        dry_mass_kg=world.propellant.dry_mass_kg if isp > 0 else 0.0,
    )


def _design_controller(
    reference: Trajectory,
    scenario: Scenario,
    mode: str,
    gains: TrackingGains | None,
    nominal: VehicleParams | None,
) -> Controller:
    """Stage 2: the mode's law (:func:`~starship_mj.sim.controller.sim_controller`), its gains
    designed on the nominal vehicle."""
    if needs_gains(mode) and gains is None:
        assert nominal is not None
        gains = tracking_gains(reference, scenario, nominal)
    return sim_controller(mode, reference, scenario, gains)


def _build_vehicle(
    scenario: Scenario, flown: VehicleParams, dt: float, cm_offset_m: float
) -> _Vehicle:
    """Stage 1: the flown vehicle's MuJoCo model, built from the scenario's geometry (lent to
    this flight, its options set afresh: the flight toggles them)."""
    if cm_offset_m:
        flown = dataclasses.replace(flown, cm_to_gimbal_m=flown.cm_to_gimbal_m + cm_offset_m)
    model = flight_model(scenario.vehicle.geometry, flown, dt, cm_offset_m)
    return _Vehicle(
        model=model,
        data=fresh_data(model),
        geoms=geom_index(model),
        flown=flown,
        cm_offset_m=cm_offset_m,
        dt=dt,
        outline=vehicle_outline(model),
    )


def _stage_control(
    reference: Trajectory, scenario: Scenario, dt: float, saturate: bool
) -> StageControl:
    """The feedforward at every RK4 stage, with the scenario's bounds (applied if ``saturate``)."""
    thr_ff, gim_ff, thr_array, gim_array = _stage_feedforward_tables(reference, dt)
    v = scenario.vehicle
    bounds = (v.throttle_min, v.throttle_max, math.radians(v.gimbal_max_deg))
    control = StageControl(thr_ff, gim_ff, dt, bounds)
    control.sat = saturate
    control.arrays = None if thr_array is None else (thr_array, gim_array)
    return control


def _steps_in(duration_s: float, dt: float) -> int:
    return int(math.ceil(duration_s / dt - 1e-9))


def _step_loop(
    vehicle: _Vehicle, control: StageControl, world: FlightWorld, rec: _Record
) -> StepLoop:
    """What the stepping loop does per powered step, recording into ``rec``'s arrays."""
    outline = vehicle.outline
    return StepLoop(
        stage=control,
        actuators=world.actuators,
        dt_s=vehicle.dt,
        contact_radius_m=outline.contact_radius_m,
        margin_m=CONTACT_MARGIN_M,
        hull_points=outline.hull_points,
        flags_far=_DISABLE_CONTACT,
        flags_near=_DISABLE_ALWAYS,
        dry_mass_kg=world.dry_mass_kg,
        states=rec.states,
        commands=rec.commands,
        mass_kg=rec.mass_kg,
        issued=rec.issued,
        estimates=rec.estimates,
        sigmas=rec.sigmas,
    )


def _fly_powered(
    flight: _Flight,
    vehicle: _Vehicle,
    sim: Any,
    control: StageControl,
    controller: Controller,
    rec: _Record,
) -> _Powered:
    """Stage 3: RK4 steps until the first ground contact or the time limit.

    Python runs at the events (sensor samples, control instants); the steps between them are
    the handle's stepping loop (:meth:`~starship_mj.sim.callback.CallbackHandle.run`: in C on
    the native path). Collision detection is on only where a contact is possible within the
    step: first the vehicle's bounding sphere, then its outline at the current pitch.
    """
    model, data, dt = vehicle.model, vehicle.data, vehicle.dt
    qpos, qvel = data.qpos, data.qvel
    n_powered = _steps_in(flight.t_limit_s, dt)
    n_sub = flight.n_sub
    outline = vehicle.outline
    contact_kind: str | None = None
    k_contact: int | None = None
    model.opt.disableflags = _DISABLE_CONTACT
    world = flight.world
    nav, actuators = world.navigation, world.actuators
    loop = sim.loop
    issued = control.last if actuators is None else actuators.last
    engine_out_s: float | None = None
    # Nothing for Python to do between control instants (the law answers the same at each).
    constant = getattr(controller, "constant_command", False) and nav is None and actuators is None
    # The stepping loop may run the law itself (native: tracking before its terminal switch),
    # and in a world the sensors, the filter and the commands into the actuators too: from the
    # first instant on, until it hands the events back (status other than STEP_DONE).
    if nav is None and actuators is None:
        in_loop, world_in_c = sim.take_law(controller, outline.foot_points, n_sub), False
    else:
        world_in_c = sim.take_world(controller, outline.foot_points, n_sub, world)
        in_loop = world_in_c
    k = 0
    while k < n_powered:
        t = k * dt
        north, up, phi = qpos.tolist()
        v_north, v_up, omega = qvel.tolist()
        x_true = (up, north, v_up, v_north, phi, omega)
        if nav is not None and k % nav.period_steps == 0 and k != sim.navigated_k:
            nav.sample(k, x_true, lowest_point_m(up, phi, outline.foot_points), issued)
        if k % n_sub == 0 and engine_out_s is None:
            _track(t, x_true, outline, nav, controller, control)
            if actuators is not None:
                issued = _issue_command(t, k // n_sub, control, world)
        k_next = min(n_powered, (k // n_sub + 1) * n_sub)
        if constant or in_loop:
            k_next = n_powered
        if nav is not None and not world_in_c:
            k_next = min(k_next, (k // nav.period_steps + 1) * nav.period_steps)
        status, k_end = sim.run(k, k_next)
        if world_in_c:  # the loop recorded the rows, and issued commands
            issued = sim.issued_command
        else:
            if nav is not None:
                rec.estimates[k:k_end] = nav.estimate
                rec.sigmas[k:k_end] = nav.sigma
            if actuators is not None:  # else the command is the flown value (rec.commands)
                rec.issued[k:k_end] = issued
        if nav is not None:
            rec.n_estimates = k_end
        if actuators is not None:
            rec.n_issued = k_end
        rec.n_states = rec.n_commands = k = k_end
        if world_in_c and status != STEP_DONE:
            in_loop = world_in_c = False  # the loop handed every event at k back
        if status == STEP_LAW:
            in_loop = False  # the terminal law is due at k: Python's from here on
        elif status == STEP_DRY:
            engine_out_s = k * dt  # the propellant ran out during the step just flown
            loop.engine_out = True
            _cut_engine(control, actuators)
        elif status == STEP_CONTACT:
            _check_stable(data)
            contact_kind = _contact_kind(data, vehicle.geoms)
            if contact_kind is not None:
                k_contact = k
                break
    wall = time.perf_counter() - flight.wall0
    rec.sample(vehicle, sim.extra)
    _check_stable(data)
    return _Powered(
        steps=k, contact_kind=contact_kind, k_contact=k_contact, wall_s=wall,
        engine_out_s=engine_out_s,
    )  # fmt: skip


def _track(
    t: float,
    x_true: tuple[float, ...],
    outline: VehicleOutline,
    nav: Navigation | None,
    controller: Controller,
    control: StageControl,
) -> None:
    """A control instant of the controller: its command from what it sees of the state.

    Without sensors it sees the true state and the radar altimeter's exact leg height;
    otherwise the navigation's estimate (raw measurements or the filter's) and its leg height.
    """
    height: float | None
    if nav is None:
        x_seen = x_true
        height = lowest_point_m(x_true[R_UP], x_true[PHI], outline.foot_points)
    else:
        x_seen, height = nav.estimate, nav.leg_height_m
        if nav.north_bias_m_s2 is not None:
            observe = getattr(controller, "observe_north_bias", None)
            if observe is not None:  # a law that uses the bias estimate (Controller)
                observe(nav.north_bias_m_s2)
    control.w, control.c_thr, control.c_gim = controller.update(t, x_seen, height)


def _issue_command(
    t: float, j: int, control: StageControl, world: FlightWorld
) -> tuple[float, float]:
    """The controller's command at control instant ``j`` (time ``t``) into the actuators.

    The command is the plan's control at ``t`` weighted as the stage control weights it, plus
    the correction, saturated as it saturates (the same arithmetic, at the control instant).
    """
    commands, actuators = world.commands, world.actuators
    assert commands is not None and actuators is not None
    commands.w, commands.c_thr, commands.c_gim = control.w, control.c_thr, control.c_gim
    commands.sat = control.sat
    commands.base, commands.t0 = j, t  # row j of the tables: the plan at the control instant
    command = commands(t, None)
    actuators.flown.command(t, command)
    return command


def _cut_engine(control: StageControl, actuators: ActuatorControl | None) -> None:
    """Engine off from now on (engine out, touchdown): no thrust whatever was commanded."""
    control.w, control.c_thr, control.c_gim, control.sat = 0.0, 0.0, 0.0, False
    if actuators is not None:
        actuators.cut = True


def _settle(
    flight: _Flight,
    vehicle: _Vehicle,
    sim: Any,
    control: StageControl,
    powered: _Powered,
    settle_s: float,
    stop_when_decided: bool,
    rec: _Record,
) -> tuple[int, bool]:
    """Stage 4: engine cut, contacts on, settle; returns (steps so far, stayed upright).

    RK4 buys nothing through stiff contacts and costs four force-callback calls per step: settle
    with MuJoCo's implicitfast integrator.
    """
    model, data, dt = vehicle.model, vehicle.data, vehicle.dt
    model.opt.disableflags = _DISABLE_ALWAYS
    model.opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    _cut_engine(control, flight.world.actuators)
    is_hull = np.zeros(model.ngeom, dtype=np.int64)
    is_hull[list(vehicle.geoms.hull)] = 1
    # Tipping onto the pivot edge lifts the CM from the feet depth l to sqrt(l^2 + r^2).
    outline = vehicle.outline
    g_acc = float(-model.opt.gravity[2])
    state = SettleLoop(
        n_steps=_steps_in(settle_s, dt),
        stop_when_decided=stop_when_decided,
        is_hull=is_hull,
        n_rest=_steps_in(SETTLED_HOLD_S, dt),
        tip_over_deg=outline.tip_over_deg,
        e_max=SETTLED_ENERGY_FRACTION * (g_acc * outline.tip_over_lift_m),
        g_acc=g_acc,
        feet_depth_m=outline.feet_depth_m,
        radius_sq=vehicle.flown.pitch_inertia_kg_m2 / vehicle.flown.mass_kg,
        hull_hit=powered.contact_kind == "hull",
    )
    k0 = powered.steps
    k = sim.settle(k0, state)
    rec.n_states, rec.n_commands = k + 1, k
    if flight.world.actuators is not None:
        rec.issued[k0:k] = rec.commands[k0:k]
        rec.n_issued = k
    hull_hit, max_pitch = state.hull_hit, state.max_pitch
    _check_stable(data)
    return k, (not hull_hit) and math.degrees(max_pitch) < outline.tip_over_deg


def _touchdown_state(time_s: float, s: np.ndarray) -> TouchdownState:
    return TouchdownState(
        time_s=time_s,
        altitude_m=float(s[R_UP]),
        north_m=float(s[R_NORTH]),
        v_up_m_s=float(s[V_UP]),
        v_north_m_s=float(s[V_NORTH]),
        pitch_deg=math.degrees(s[PHI]),
        pitch_rate_deg_s=math.degrees(s[OMEGA]),
    )


def _classify(
    flight: _Flight,
    vehicle: _Vehicle,
    controller: Controller,
    rec: _Record,
    powered: _Powered,
    k: int,
    upright: bool | None,
) -> FlightResult:
    """Stage 5: the touchdown state, the criteria, the verdict, and the result object."""
    reference, scenario, record = flight.reference, flight.scenario, flight.record
    n = k + 1
    times = np.arange(n) * vehicle.dt
    samples = rec.state_rows()
    controls = rec.command_rows()
    states = qpos_qvel_to_state(samples[:, :3], samples[:, 3:])
    k_contact = powered.k_contact
    end = n if k_contact is None else k_contact
    deviation = _max_position_deviation(reference, vehicle.dt, states[:end])

    td_state = None
    criteria: dict[str, bool] = {}
    k_touch = None if k_contact is None else k_contact - 1
    if k_touch is not None:
        td_state = _touchdown_state(float(times[k_touch]), states[k_touch])
        criteria = _criteria(td_state, scenario)
    contact_kind = powered.contact_kind
    outcome, detail = _verdict(
        contact_kind, td_state, criteria, upright, scenario, flight.t_limit_s
    )
    if powered.engine_out_s is not None:
        outcome, detail = (
            "engine_out",
            (
                f"the propellant ran out at t = {powered.engine_out_s:.3f} s "
                f"(dry mass {flight.world.dry_mass_kg:g} kg), then {detail}"
            ),
        )
    return FlightResult(
        mode=flight.mode,
        outcome=outcome,
        detail=detail,
        touchdown=contact_kind == "leg",
        contact_kind=contact_kind,
        touchdown_time_s=None if td_state is None else td_state.time_s,
        touchdown_state=td_state,
        criteria=criteria,
        landed=outcome == "landed",
        upright_after_settling=upright,
        max_position_deviation_m=deviation,
        terminal_phase_start_s=controller.terminal_since_s,
        timestep_s=vehicle.dt,
        n_steps=k,
        wall_s=time.perf_counter() - flight.wall0,
        powered_wall_s=powered.wall_s,
        touchdown_index=k_touch,
        time_s=times if record else None,
        qpos=samples[:, :3].copy() if record else None,
        qvel=samples[:, 3:].copy() if record else None,
        throttle=controls[:, 0].copy() if record else None,
        gimbal_rad=controls[:, 1].copy() if record else None,
        **_world_outputs(flight, vehicle, rec, powered, times[:end], controls[:end]),
        controller_summary=controller.summary(),
    )


def _world_outputs(
    flight: _Flight,
    vehicle: _Vehicle,
    rec: _Record,
    powered: _Powered,
    powered_times: np.ndarray,
    powered_controls: np.ndarray,
) -> dict[str, Any]:
    """Stage 5's world part: the recorded world arrays and what the world did to the flight.

    ``max_gimbal_rate_deg_s`` is the largest step-to-step rate of the flown gimbal over the
    powered flight while the engine burns (with ideal actuators, a jump of the commanded
    control shows as a jump / timestep); ``propellant_used_kg`` the initial minus the last mass.
    """
    recorded = rec.mass_rows()
    mass = np.full(rec.n_states, vehicle.flown.mass_kg) if recorded is None else recorded.copy()
    # While the engine burns: the gimbal's return to 0 at engine cutoff is not a slew.
    burning = (powered_controls[1:, 0] > 0.0) & (powered_controls[:-1, 0] > 0.0)
    rate = np.abs(np.diff(powered_controls[:, 1]))[burning] / vehicle.dt
    rate = rate if rate.size else np.zeros(1)
    nav = flight.world.navigation
    out: dict[str, Any] = {
        "propellant_used_kg": float(mass[0] - mass[-1]),
        "max_gimbal_rate_deg_s": float(np.degrees(np.max(rate))),
        "engine_out_s": powered.engine_out_s,
        "gyro_bias_estimate_rad_s": None if nav is None else nav.gyro_bias_estimate_rad_s,
        "north_bias_estimate_m_s2": None if nav is None else nav.north_bias_m_s2,
        "north_bias_sigma_m_s2": None if nav is None else nav.north_bias_sigma_m_s2,
    }
    if nav is not None:
        # At the sensor instants, where the estimate is fresh (it is held between them).
        rows = slice(0, rec.n_estimates, nav.period_steps)
        true = qpos_qvel_to_state(*np.hsplit(rec.state_rows()[rows], 2))
        est, sig = rec.estimate_rows()
        out["estimation"] = estimation_summary(true, est[rows], sig[rows])
    if not flight.record:
        return out
    wind = flight.world.wind
    times = np.arange(rec.n_states) * vehicle.dt
    out["mass_kg"] = mass
    ideal = flight.world.actuators is None
    out["command"] = (rec.command_rows() if ideal else rec.issue_rows()).copy()
    out["wind_m_s"] = (
        np.zeros((times.size, 2))
        if wind is None
        else np.array(
            [wind(float(t), float(s[1])) for t, s in zip(times, rec.state_rows(), strict=True)]
        )
    )
    if rec.n_estimates:
        n = rec.n_estimates
        est, sig = rec.estimate_rows()
        # Settling is not navigated: the estimate holds its last value (the engine is off).
        out["estimate"] = np.vstack([est, np.repeat(est[-1:], times.size - n, axis=0)])
        out["estimate_sigma"] = np.vstack([sig, np.repeat(sig[-1:], times.size - n, axis=0)])
    return out


def _contact_kind(data: mujoco.MjData, geoms: Any) -> str | None:
    pairs = data.contact.geom[: data.ncon]
    kinds = set()
    for g1, g2 in pairs:
        for g in (int(g1), int(g2)):
            if g in geoms.hull:
                kinds.add("hull")
            elif g in geoms.feet:
                kinds.add("leg")
    if "hull" in kinds:
        return "hull"
    return "leg" if kinds else None


def _max_position_deviation(reference: Trajectory, dt: float, x: np.ndarray) -> float:
    """Largest distance (m) between the flown CM and the reference's at equal times: rows of
    ``x`` are the samples ``k dt``. Past ``t_f`` the reference is its final state."""
    ref = _reference_on_grid(reference, dt, x.shape[0])
    return float(np.max(np.hypot(x[:, 0] - ref[:, 0], x[:, 1] - ref[:, 1])))


_GRIDS: ContentCache[np.ndarray] = ContentCache(8)


def _reference_on_grid(reference: Trajectory, dt: float, n: int) -> np.ndarray:
    """The reference's ``(r_up, r_north)`` at ``k dt``, ``k < n`` (held past ``t_f``), cached by
    content: every flight of a campaign samples the same grid (each point is evaluated on its
    own, so a longer grid's first rows are the shorter grid's)."""

    def make(rows: int) -> np.ndarray:
        t = np.arange(rows) * dt
        return reference.state_at(np.minimum(t, reference.t_final_s))[:, :2].copy()

    default_rows = _steps_in(reference.t_final_s + EXTRA_TIME_S + SETTLE_S, dt) + 2
    grid = _GRIDS.get(content_hash(reference, dt), lambda: make(default_rows))
    return grid[:n] if grid.shape[0] >= n else make(n)  # a longer time limit than the default


def _verdict(
    contact_kind: str | None,
    td: TouchdownState | None,
    criteria: dict[str, bool],
    upright: bool | None,
    scenario: Scenario,
    t_limit: float,
) -> tuple[str, str]:
    if contact_kind is None or td is None:
        return "no_touchdown", f"no ground contact by t = {t_limit:.2f} s"
    if contact_kind == "hull":
        return "hull_strike", f"the hull hit the ground first at t = {td.time_s:.3f} s"
    outside = "" if all(criteria.values()) else _criteria_detail(td, scenario, criteria)
    if not upright:
        why = f" ({outside})" if outside else ""
        return "tipped_over", f"touched down at t = {td.time_s:.3f} s{why}, then tipped over"
    if not outside:
        return "landed", (
            f"landed at t = {td.time_s:.3f} s, v_up {td.v_up_m_s:.2f} m/s, "
            f"v_north {td.v_north_m_s:.2f} m/s, pitch {td.pitch_deg:.2f} deg"
        )
    return "hard_landing", (
        f"touched down at t = {td.time_s:.3f} s outside the criteria: {outside}"
    )
