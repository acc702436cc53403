"""The force callback: the ONE physics' wrench into ``qfrc_applied`` at every RK4 stage.

MuJoCo calls ``mjcb_control`` inside every ``mj_forward`` -- once per RK4 stage -- with ``qpos``,
``qvel`` and ``time`` set to that stage's values, before it sums the applied forces. Writing
:func:`starship_mj.physics.wrench` there makes MuJoCo integrate exactly the project's equations of
motion (gravity comes from the model, set from the scenario).

The callback is process-global. :func:`force_callback` installs it for one ``MjData`` and always
restores the previous callback; calls for any other ``MjData`` are passed on to that previous
callback. Exceptions raised inside are captured (some MuJoCo versions swallow exceptions raised in
Python callbacks) and re-raised by :meth:`CallbackHandle.step` right after ``mj_step``.

The hot path is plain Python floats, generated per flight: the state read, the control (a
:class:`StageControl` inlined, or a call of any control law), the wind value at the stage
(``wind(t, r_up)``), the extra states beyond MuJoCo's (:class:`ExtraStates`: the mass) and
:func:`starship_mj.physics.shifted_cm_wrench` *traced* for one vehicle by
:mod:`starship_mj.codegen` (straight-line code, the coefficients as float literals), so its
results are bit-identical to the physics module (``tests/test_sim.py``,
``tests/test_fast_path.py``). ``docs/architecture.md`` has the costs and the alternatives
measured.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from starship_mj.codegen import compile_function, compile_source, indent, trace, trace_with_params
from starship_mj.fingerprint import ContentCache, IdentityCache, content_hash
from starship_mj.physics import (
    BASE_LAYOUT,
    CALM_WIND_M_S,
    FLOAT_OPS,
    PHI,
    V_NORTH,
    V_UP,
    Ops,
    VehicleParams,
    initial_extra_states,
    mass_and_inertia,
    rhs,
    shifted_cm_wrench,
)
from starship_mj.sim.model import lowest_point_m

# control(time_s, x) -> (throttle, gimbal_rad); x is the seed-ordered state tuple of the stage.
ControlLaw = Callable[[float, tuple[float, ...]], tuple[float, float]]


class StageControl:
    """``control(t, x)`` for the force callback: feedforward per RK4 stage + a held correction.

    ``thr``/``gim`` are the feedforward at the RK4 stages (``replay.stage_feedforward``: rows
    ``3k, 3k+1, 3k+2`` for step k starting at ``t0``, row offset ``base``); the command is
    ``w * feedforward + correction``, saturated if ``sat``. The arithmetic is written once, in
    :data:`_STAGE_CONTROL_LINES`: :meth:`__call__` runs it compiled, and :func:`force_callback`
    inlines the same lines into its generated callback (no call on the hot path).
    """

    __slots__ = ("thr", "gim", "n", "base", "t0", "inv_half", "w", "c_thr", "c_gim", "sat",
                 "lo", "hi", "gmax", "last", "arrays")  # fmt: skip

    def __init__(self, thr: list[float], gim: list[float], dt: float, bounds: tuple[float, ...]):
        self.thr, self.gim, self.n = thr, gim, len(thr)
        self.base, self.t0, self.inv_half = 0, 0.0, 2.0 / dt
        self.w, self.c_thr, self.c_gim, self.sat = 1.0, 0.0, 0.0, False
        self.lo, self.hi, self.gmax = bounds
        self.last = (0.0, 0.0)
        # The tables as float64 arrays, when the caller has them (the native path reads them).
        self.arrays: tuple[np.ndarray, np.ndarray] | None = None

    def __call__(self, t: float, x: Any) -> tuple[float, float]:
        return _stage_control(self, t)


# wind(time_s, r_up_m) -> (w_up, w_north) in m/s: the air velocity at the CM (the world's field).
WindAt = Callable[[float, float], tuple[float, float]]
# Stage times of MuJoCo's RK4 as fractions of the step; its weights.
_RK4_NODES = (0.0, 0.5, 0.5, 1.0)
_RK4_WEIGHTS = (1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 6.0)


class ExtraStates:
    """States beyond MuJoCo's ``qpos``/``qvel`` (e.g. the mass), integrated beside its RK4.

    The callback runs once per RK4 stage (4 per step, ``mj_step``'s own ``mj_forward`` first) or
    once per step (implicit integrators). At stage ``s`` it sees ``z = z_step + a_s dt k_{s-1}``
    (``a = 0, 1/2, 1/2, 1``: the RK4 tableau MuJoCo uses for ``qpos``/``qvel``) and records
    ``k_s``; :meth:`advance` then combines the stages with the RK4 weights, or takes an Euler
    step after a single-stage step. So the whole augmented state is one RK4 integration.
    """

    __slots__ = ("names", "z", "k", "k_prev", "stage", "coef", "dt")

    def __init__(self, names: tuple[str, ...], z0: Sequence[float], dt: float):
        self.names = names
        self.z = [float(v) for v in z0]
        self.dt = dt
        self.coef = tuple(a * dt for a in _RK4_NODES)
        self.k: list[tuple[float, ...]] = [(0.0,) * len(names)] * len(_RK4_NODES)
        self.k_prev = self.k[0]
        self.stage = 0

    def advance(self) -> None:
        """End of a step: ``z`` moves to the next step's start."""
        if self.stage == len(_RK4_NODES):
            dt = self.dt
            for j in range(len(self.z)):
                incr = rk4_increment(*(k[j] for k in self.k))
                self.z[j] = self.z[j] + dt * incr
        elif self.stage == 1:
            for j in range(len(self.z)):
                self.z[j] = self.z[j] + self.dt * self.k[0][j]
        elif self.stage:
            raise RuntimeError(f"{self.stage} force-callback calls in one step (expected 1 or 4)")
        self.stage = 0


def rk4_increment(k0: Any, k1: Any, k2: Any, k3: Any) -> Any:
    """RK4's weighted slope ``sum(w_s k_s)`` of the four stages' derivatives (the step is
    ``z + dt * increment``)."""
    return sum(w * k for w, k in zip(_RK4_WEIGHTS, (k0, k1, k2, k3), strict=True))


def contact_reach_m(v_up: Any, omega: Any, radius_m: Any, dt_s: Any, margin_m: Any) -> Any:
    """How far (m) the outline can move toward the ground within one step: contacts are
    detected when the vehicle is nearer than that (the collision switch of
    :meth:`CallbackHandle.run`)."""
    return (abs(v_up) + abs(omega) * radius_m) * dt_s + margin_m


def settling_energy(
    v_north: Any, v_up: Any, omega: Any, up: Any, radius_sq: Any, g_acc: Any, feet_depth_m: Any
) -> Any:
    """Energy per unit mass (J/kg) above rest on the feet while settling (:class:`SettleLoop`):
    ``(v^2 + radius_sq omega^2) / 2 + g (up - feet_depth)``."""
    kinetic = 0.5 * (v_north * v_north + v_up * v_up + radius_sq * omega * omega)
    return kinetic + g_acc * (up - feet_depth_m)


# What :meth:`CallbackHandle.run` stopped on: the last step asked for, the dry mass, a contact,
# or (a loop that runs the tracking law itself, :meth:`CallbackHandle.take_law`) a control instant
# at which the law's terminal phase is due: the caller runs the law from there.
STEP_DONE, STEP_DRY, STEP_CONTACT, STEP_LAW = 0, 1, 2, 3


@dataclass
class StepLoop:
    """The powered flight's per-step work between two Python events (:meth:`CallbackHandle.run`).

    ``stage`` is the stage control (its row base and time set per step); ``actuators`` the
    :class:`~starship_mj.sim.flight_world.ActuatorControl` flown instead, or None. Collision
    detection uses ``flags_near`` (else ``flags_far``) when the vehicle's outline
    (``hull_points``, bounding radius ``contact_radius_m``) may reach the ground within the step
    plus ``margin_m``. Rows ``k`` of ``states`` (n, 6: north, up, phi, v_north, v_up, omega) and
    ``mass_kg`` (n,) are the state at the start of step ``k``; ``commands`` (n, 2) row ``k`` is
    the flown ``(throttle, gimbal)`` of step ``k`` (its last stage's). A loop that runs the
    world's events itself (:meth:`CallbackHandle.take_world`) records row ``k`` of ``issued``
    (n, 2: the controller's command in effect), ``estimates`` and ``sigmas`` (n, 6: what it saw).
    """

    stage: StageControl
    actuators: Any
    dt_s: float
    contact_radius_m: float
    margin_m: float
    hull_points: tuple[tuple[float, float], ...]
    flags_far: int
    flags_near: int
    dry_mass_kg: float
    states: np.ndarray
    commands: np.ndarray
    mass_kg: np.ndarray
    contact_off: bool = True
    engine_out: bool = False
    issued: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2)))
    estimates: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 6)))
    sigmas: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 6)))


@dataclass
class SettleLoop:
    """The settling phase's per-step work (:meth:`CallbackHandle.settle`): up to ``n_steps``
    steps, each recorded as the powered ones are (the state after it, its flown command); it
    tracks the largest |pitch| and whether a geom with ``is_hull[g]`` touched. With
    ``stop_when_decided`` it stops once the verdict cannot change: a hull contact, the pitch past
    ``tip_over_deg``, or ``n_rest`` steps in a row with the energy per unit mass
    ``(v^2 + radius_sq omega^2) / 2 + g_acc (up - feet_depth_m)`` below ``e_max``."""

    n_steps: int
    stop_when_decided: bool
    is_hull: np.ndarray  # (ngeom,) int64, 1 for a hull geom
    n_rest: int
    tip_over_deg: float
    e_max: float
    g_acc: float
    feet_depth_m: float
    radius_sq: float
    hull_hit: bool
    max_pitch: float = 0.0


class CallbackHandle:
    """What :func:`force_callback` yields: stepping that re-raises the callback's exceptions."""

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        errors: list[BaseException],
        extra: ExtraStates | None = None,
        loop: StepLoop | None = None,
    ):
        self.model = model
        self.data = data
        self.extra = extra
        self.loop = loop
        self._errors = errors

    def take_law(self, controller: Any, foot_points: Any, steps_per_control: int) -> bool:
        """Whether :meth:`run` runs ``controller`` at its control instants itself: never here.

        The reference path: the caller runs the law at each instant (the native loop takes the
        tracking law before its terminal switch, ``starship_mj/sim/native.py``).
        """
        return False

    # The last step at which the loop sampled the sensors itself (take_world); -1: never.
    navigated_k = -1

    def take_world(
        self, controller: Any, foot_points: Any, steps_per_control: int, world: Any
    ) -> bool:
        """Whether :meth:`run` runs the world's events itself (the sensor samples, the filter, the
        law and the commands into the actuators of ``world``, a
        :class:`~starship_mj.sim.flight_world.FlightWorld`): never here (the native loop does,
        for the laws it can, ``starship_mj/sim/native.py``)."""
        return False

    def run(self, k: int, k_stop: int) -> tuple[int, int]:
        """Powered steps ``k .. k_stop - 1`` as :class:`StepLoop` says; ``(status, next k)``.

        Stops early after a step that reaches the dry mass (:data:`STEP_DRY`, unless
        ``loop.engine_out``) or ends with a contact (:data:`STEP_CONTACT`). The reference of the
        native loop (``starship_mj/sim/native.py``).
        """
        loop = self.loop
        assert loop is not None
        model, data, extra = self.model, self.data, self.extra
        qpos, qvel, dt, radius = data.qpos, data.qvel, loop.dt_s, loop.contact_radius_m
        control, actuators = loop.stage, loop.actuators
        status = STEP_DONE
        while k < k_stop:
            t = k * dt
            north, up, phi = qpos.tolist()
            v_north, v_up, omega = qvel.tolist()
            loop.states[k] = (north, up, phi, v_north, v_up, omega)
            if extra is not None:
                loop.mass_kg[k] = extra.z[0]
            if actuators is not None:
                actuators.begin_step(t)
            reach = contact_reach_m(v_up, omega, radius, dt, loop.margin_m)
            far = up - radius > reach or lowest_point_m(up, phi, loop.hull_points) > reach
            if far != loop.contact_off:
                model.opt.disableflags = loop.flags_far if far else loop.flags_near
                loop.contact_off = far
            control.base, control.t0 = 3 * k, t
            self.step()
            data.time = (k + 1) * dt  # no drift of the accumulated time
            loop.commands[k] = control.last if actuators is None else actuators.last
            k += 1
            burning = loop.dry_mass_kg and not loop.engine_out
            if burning and extra is not None and extra.z[0] <= loop.dry_mass_kg:
                status = STEP_DRY
                break
            if data.ncon:
                status = STEP_CONTACT
                break
        return status, k

    def settle(self, k: int, s: SettleLoop) -> int:
        """The settling steps from step ``k`` (:class:`SettleLoop`); the next step's index.

        ``s.hull_hit`` and ``s.max_pitch`` are updated. The reference of the native loop.
        """
        loop = self.loop
        assert loop is not None
        data, extra, dt = self.data, self.extra, loop.dt_s
        qpos, qvel = data.qpos, data.qvel
        control, actuators = loop.stage, loop.actuators
        rest = 0
        for _ in range(s.n_steps):
            if s.stop_when_decided and (
                s.hull_hit or math.degrees(s.max_pitch) >= s.tip_over_deg or rest >= s.n_rest
            ):
                break
            control.base, control.t0 = 3 * k, k * dt
            self.step()
            data.time = (k + 1) * dt
            loop.commands[k] = control.last if actuators is None else actuators.last
            k += 1
            loop.states[k] = (*qpos.tolist(), *qvel.tolist())
            if extra is not None:
                loop.mass_kg[k] = extra.z[0]
            s.max_pitch = max(s.max_pitch, abs(float(qpos[2])))
            if data.ncon and not s.hull_hit:
                s.hull_hit = bool(s.is_hull[data.contact.geom[: data.ncon]].any())
            if s.stop_when_decided:
                v_north, v_up, omega = qvel.tolist()
                energy = settling_energy(
                    v_north, v_up, omega, float(qpos[1]), s.radius_sq, s.g_acc, s.feet_depth_m
                )
                rest = rest + 1 if energy < s.e_max else 0
        return k

    def check(self) -> None:
        """Re-raise the first exception the callback captured (and forget it)."""
        if self._errors:
            exc = self._errors[0]
            self._errors.clear()
            raise exc

    def step(self) -> None:
        """``mj_step`` once, then surface any exception raised inside the callback."""
        mujoco.mj_step(self.model, self.data)
        if self.extra is not None:
            self.extra.advance()
        if self._errors:
            self.check()

    def forward(self) -> None:
        """``mj_forward`` (accelerations at the current state), then surface exceptions."""
        mujoco.mj_forward(self.model, self.data)
        if self.extra is not None:
            self.extra.stage = 0  # an evaluation, not a step: the extra states stay
        self.check()


# (f_up, f_north, moment) = w(v_up, v_north, phi, throttle, gimbal[, w_up, w_north])
FloatWrench = Callable[..., tuple[float, float, float]]

_WRENCH_ARGS = ("v_up", "v_north", "phi", "throttle", "gimbal")
_WIND_ARGS = ("w_up", "w_north")
_WRENCH_OUTS = ("f_up", "f_north", "moment")


def _extra_names(params: VehicleParams) -> tuple[str, ...]:
    return params.layout.names[BASE_LAYOUT.size :]


def parameter_vector(params: VehicleParams, cm_offset_m: float) -> list[float]:
    """The vehicle's numbers in the order :func:`symbolic_params` reads them (``P[i]``)."""
    aero = params.aero
    return [
        *(float(getattr(params, name)) for name in _SCALAR_PARAMS),
        *aero.cos_coeffs.ravel().tolist(),
        *aero.sin_coeffs.ravel().tolist(),
        float(cm_offset_m),
    ]


# The VehicleParams fields the physics reads as numbers (the rest: the aero model).
_SCALAR_PARAMS = ("mass_kg", "pitch_inertia_kg_m2", "cm_to_gimbal_m", "max_thrust_n",
                  "ref_length_m", "ref_diameter_m", "gravity_m_s2", "air_density_kg_m3", "isp_s")  # fmt: skip


def symbolic_params(params: VehicleParams, p: Sequence[Any]) -> tuple[VehicleParams, Any]:
    """``params`` and the CM offset with every number replaced by the traced parameters ``p``
    (:func:`starship_mj.codegen.trace_with_params`, values from :func:`parameter_vector`)."""
    n = len(_SCALAR_PARAMS)
    shape = params.aero.cos_coeffs.shape
    size = params.aero.cos_coeffs.size
    table = np.empty(2 * size, dtype=object)
    table[:] = list(p[n : n + 2 * size])
    aero = dataclasses.replace(
        params.aero, cos_coeffs=table[:size].reshape(shape), sin_coeffs=table[size:].reshape(shape)
    )
    scalars = dict(zip(_SCALAR_PARAMS, p[:n], strict=True))
    return dataclasses.replace(params, aero=aero, **scalars), p[n + 2 * size]


def _generalised_force_lines(
    params: VehicleParams,
    cm_offset_m: float,
    wind: bool,
    extra: bool,
    run_time_params: bool = False,
) -> tuple[list[str], tuple[str, ...], tuple[str, ...]]:
    """Lines computing MuJoCo's applied force and the extra states' derivatives, traced.

    Arguments: :data:`_WRENCH_ARGS`, then ``w_up, w_north`` if ``wind``, then ``z_0, z_1, ...``
    (the states after the base layout) if ``extra``. Outputs ``f_up, f_north, moment`` and
    ``zdot_0, ...``. With a mass state the MuJoCo body keeps the initial mass and inertia, so the
    wrench is scaled by ``m0 / m`` and ``I0 / I``: MuJoCo then integrates ``f / m(t)``.
    ``run_time_params``: the vehicle's numbers are read from ``P[i]`` (:func:`parameter_vector`)
    instead of written as literals (the native callback: one compile serves every vehicle).
    """
    forces, args, outs = force_function(params, cm_offset_m, wind, extra)
    p_values = parameter_vector(params, cm_offset_m) if run_time_params else []
    return trace_with_params(forces, args, outs, p_values), args, outs


def force_function(
    params: VehicleParams, cm_offset_m: float, wind: bool, extra: bool
) -> tuple[Callable[..., Any], tuple[str, ...], tuple[str, ...]]:
    """``(forces, argument names, output names)``: what :func:`_generalised_force_lines` traces,
    ``forces(*args, P, ops)`` (``P``: run-time parameters, or empty for the literal vehicle), for
    a caller that traces it inside a larger function."""
    layout = params.layout
    names = _extra_names(params) if extra else ()
    args = _WRENCH_ARGS + (_WIND_ARGS if wind else ()) + tuple(f"z_{j}" for j in range(len(names)))
    outs = _WRENCH_OUTS + tuple(f"zdot_{j}" for j in range(len(names)))

    def forces(*a: Any) -> Any:
        *values, p_run, ops = a
        params, cm_offset = symbolic_params(vehicle, p_run) if p_run else (vehicle, cm_offset_m)
        v_up, v_north, phi, throttle, gimbal = values[:5]
        w = (values[5], values[6]) if wind else CALM_WIND_M_S
        # The wrench does not depend on position or pitch rate (tests/test_sim.py checks it).
        x: list[Any] = [0.0] * layout.size
        x[V_UP], x[V_NORTH], x[PHI] = v_up, v_north, phi
        for j, name in enumerate(names):
            x[layout.index(name)] = values[len(values) - len(names) + j]
        u = (throttle, gimbal)
        f_up, f_north, moment = shifted_cm_wrench(x, u, params, cm_offset, ops, wind_m_s=w)
        if not names:
            return f_up, f_north, moment
        mass, inertia = mass_and_inertia(x, params)
        f_up, f_north = f_up * (params.mass_kg / mass), f_north * (params.mass_kg / mass)
        moment = moment * (params.pitch_inertia_kg_m2 / inertia)
        derivatives = rhs(x, u, params, ops, wind_m_s=w)
        return (f_up, f_north, moment, *derivatives[BASE_LAYOUT.size :])

    vehicle = params
    return forces, args, outs


def float_wrench(
    params: VehicleParams, cm_offset_m: float = 0.0, wind: bool = False
) -> FloatWrench:
    """:func:`starship_mj.physics.shifted_cm_wrench` (float backend) specialised to one vehicle.

    ``float_wrench(p, offset)(v_up, v_north, phi, throttle, gimbal) -> (f_up, f_north, moment)``
    (with ``wind``: ``w_up, w_north`` after the gimbal) is generated by tracing the physics
    (:mod:`starship_mj.codegen`): the same operations in the same order, so bit-identical
    values, ~3x cheaper per call.
    """

    def make() -> FloatWrench:
        lines, args, outs = _generalised_force_lines(params, cm_offset_m, wind, extra=False)
        fn: FloatWrench = compile_function("float_wrench", args, lines, ", ".join(outs))
        return fn

    def by_content() -> FloatWrench:
        return _FLOAT_WRENCHES.get(content_hash(params, float(cm_offset_m), bool(wind)), make)

    # The tracking law builds one per flight for the same nominal vehicle: ~1 ms of tracing,
    # and ~0.4 ms to hash its content (a campaign's flights share the one params object).
    return _WRENCHES_BY_OBJECT.get((params,), by_content, (float(cm_offset_m), bool(wind)))


_FLOAT_WRENCHES: ContentCache[FloatWrench] = ContentCache(8)
_WRENCHES_BY_OBJECT: IdentityCache[FloatWrench] = IdentityCache(8)


def held_command(w: Any, ff_throttle: Any, ff_gimbal: Any, c_throttle: Any, c_gimbal: Any) -> Any:
    """The stage control's command before saturation: ``w * feedforward + correction``."""
    return w * ff_throttle + c_throttle, w * ff_gimbal + c_gimbal


def saturated_command(
    throttle: Any, gimbal: Any, lo: Any, hi: Any, gmax: Any, ops: Ops = FLOAT_OPS
) -> tuple[Any, Any]:
    """The command held in the throttle range ``[lo, hi]`` and the gimbal limit ``[-gmax, gmax]``
    (each bound replaces a value past it: ``min(max(x, lo), hi)``'s result, NaN included)."""
    throttle = ops.where(throttle < lo, lo, ops.where(throttle > hi, hi, throttle))
    gimbal = ops.where(gimbal < -gmax, -gmax, ops.where(gimbal > gmax, gmax, gimbal))
    return throttle, gimbal


HELD_ARGS = ("w", "ff_throttle", "ff_gimbal", "c_throttle", "c_gimbal")
SATURATION_ARGS = ("throttle", "gimbal", "lo", "hi", "gmax")


def _stage_lines(fn: Callable[..., Any], args: Sequence[str], prefix: str) -> list[str]:
    """``throttle, gimbal = fn(*args)`` traced as Python lines (temporaries named ``prefix``)."""
    lines = trace(fn, args, ("throttle", "gimbal"))
    return [re.sub(r"\b_t(\d+)\b", rf"{prefix}\1", line) for line in lines]


# The stage control, from ``c`` (a StageControl) and ``t`` (the stage time) to ``throttle, gimbal``.
# Row 3k, 3k+1 or 3k+2 of the tables is stage 0, 1/2 or 1 of step k. The arithmetic is
# held_command and saturated_command traced (the native flight's C traces the same functions).
_STAGE_CONTROL_LINES = (
    "i = c.base + int((t - c.t0) * c.inv_half + 0.5)",
    "if i < c.n:",
    "    w, ff_throttle, ff_gimbal, c_throttle, c_gimbal = c.w, c.thr[i], c.gim[i], c.c_thr, c.c_gim",
    *("    " + line for line in _stage_lines(lambda *a: held_command(*a[:-1]), HELD_ARGS, "_h")),
    "else:",
    "    throttle, gimbal = c.c_thr, c.c_gim",
    "if c.sat:",
    "    lo, hi, gmax = c.lo, c.hi, c.gmax",
    *("    " + line for line in _stage_lines(saturated_command, SATURATION_ARGS, "_s")),
    "c.last = (throttle, gimbal)",
)
_stage_control = compile_function(
    "stage_control", ("c", "t"), _STAGE_CONTROL_LINES, "throttle, gimbal"
)


_CALLBACK_HEAD = """\
def make(data, previous, qpos, qvel, qfrc, c, control, wind, ex, errors):
    def callback(m, d):
        if d is not data:
            if previous is not None:
                previous(m, d)
            return
        try:
            north, up, phi = qpos.tolist()
            v_north, v_up, omega = qvel.tolist()
            t = d.time
"""
_GENERIC_CONTROL = ("throttle, gimbal = control(t, (up, north, v_up, v_north, phi, omega))",)
_WIND_LINE = ("w_up, w_north = wind(t, up)",)
_CALLBACK_TAIL = """\
            qfrc[0] = f_north
            qfrc[1] = f_up
            qfrc[2] = moment
        except BaseException as exc:
            errors.append(exc)
    return callback
"""


def _extra_stage_lines(n_extra: int) -> tuple[list[str], list[str]]:
    """Lines before the physics (this stage's extra states) and after it (record the stage)."""
    before = ["s_ = ex.stage", "c_ = ex.coef[s_]", "kp_ = ex.k_prev"]
    before += [f"z_{j} = ex.z[{j}] + c_ * kp_[{j}]" for j in range(n_extra)]
    zdots = ", ".join(f"zdot_{j}" for j in range(n_extra))
    after = [f"kn_ = ({zdots},)", "ex.k[s_] = kn_", "ex.k_prev = kn_", "ex.stage = s_ + 1"]
    return before, after


def _callback_source(
    params: VehicleParams, cm_offset_m: float, stage_control: bool, wind: bool
) -> str:
    """The force callback's source: state read, control, wind, extra states, traced physics."""
    n_extra = len(_extra_names(params))
    physics, _, _ = _generalised_force_lines(params, cm_offset_m, wind, extra=n_extra > 0)
    before, after = _extra_stage_lines(n_extra) if n_extra else ([], [])
    body = [
        *(_STAGE_CONTROL_LINES if stage_control else _GENERIC_CONTROL),
        *(_WIND_LINE if wind else ()),
        *before,
        *physics,
        *after,
    ]
    return _CALLBACK_HEAD + indent(body, 3) + _CALLBACK_TAIL


@contextmanager
def force_callback(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    params: VehicleParams,
    control: ControlLaw,
    cm_offset_m: float = 0.0,
    wind: WindAt | None = None,
    loop: StepLoop | None = None,
) -> Iterator[CallbackHandle]:
    """Install the force callback for ``data`` for the duration of the block.

    Parameters
    ----------
    model, data
        The MuJoCo model (from :func:`starship_mj.sim.model.load_model`) and its data.
    params : VehicleParams
        The flown vehicle's physics (may differ from the reference's: dispersions). States of its
        layout beyond MuJoCo's (the mass when ``isp_s > 0``) are integrated by the handle's
        :class:`ExtraStates`, from :func:`starship_mj.physics.initial_extra_states`.
    control : callable
        ``control(time_s, x) -> (throttle, gimbal_rad)``, called once per stage; a
        :class:`StageControl` is inlined into the generated callback instead.
    cm_offset_m : float
        CM displacement towards the nose (m). ``params.cm_to_gimbal_m`` must already include it;
        the aerodynamic moment, referenced to the nominal CM, is transferred here:
        ``M = M_ref - offset * (F_aero . e_z)``.
    wind : callable, optional
        ``wind(time_s, r_up_m) -> (w_up, w_north)`` (m/s), evaluated at every stage; None is
        still air (and costs nothing).
    loop : StepLoop, optional
        What :meth:`CallbackHandle.run` does per powered step.
    """
    errors: list[BaseException] = []
    previous = mujoco.get_mjcb_control()
    names = _extra_names(params)
    extra = None
    if names:
        extra = ExtraStates(names, initial_extra_states(params), float(model.opt.timestep))
    stage_control = type(control) is StageControl
    source = _callback_source(params, cm_offset_m, stage_control, wind is not None)
    callback = compile_source(source, "make")(
        data, previous, data.qpos, data.qvel, data.qfrc_applied,
        control if stage_control else None, control, wind, extra, errors,
    )  # fmt: skip
    mujoco.set_mjcb_control(callback)
    try:
        yield CallbackHandle(model, data, errors, extra, loop)
    finally:
        mujoco.set_mjcb_control(previous)
