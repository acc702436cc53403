"""The force callback: the ONE physics' wrench into ``qfrc_applied`` at every RK4 stage.

MuJoCo calls ``mjcb_control`` inside every ``mj_forward`` -- once per RK4 stage -- with ``qpos``,
``qvel`` and ``time`` set to that stage's values, before it sums the applied forces. Writing
:func:`starship_mj.physics.wrench` there makes MuJoCo integrate exactly the project's equations of
motion (gravity comes from the model, set from the scenario).

The callback is process-global. :func:`force_callback` installs it for one ``MjData`` and always
restores the previous callback; calls for any other ``MjData`` are passed on to that previous
callback. Exceptions raised inside are captured (some MuJoCo versions swallow exceptions raised in
Python callbacks) and re-raised by :meth:`CallbackHandle.step` right after ``mj_step``.

The hot path is plain Python floats: :func:`float_wrench` is
:func:`starship_mj.physics.shifted_cm_wrench` *traced* for one vehicle by
:mod:`starship_mj.codegen` (straight-line code generated from the one physics, its coefficients as
float literals), so its results are bit-identical to the physics module (``tests/test_sim.py``);
~2 us per stage all told.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import mujoco

from starship_mj.codegen import compile_function, compile_source, indent, trace
from starship_mj.physics import VehicleParams, shifted_cm_wrench

# control(time_s, x) -> (throttle, gimbal_rad); x is the seed-ordered state tuple of the stage.
ControlLaw = Callable[[float, tuple[float, ...]], tuple[float, float]]


class StageControl:
    """``control(t, x)`` for the force callback: feedforward per RK4 stage + a held correction.

    ``thr``/``gim`` are the feedforward at the RK4 stages (``replay.stage_feedforward``: rows
    ``3k, 3k+1, 3k+2`` for step k starting at ``t0``, row offset ``base``); the command is
    ``w * feedforward + correction``, saturated if ``sat``. :func:`force_callback` evaluates it
    inline (the same arithmetic as :meth:`__call__`, without the call).
    """

    __slots__ = ("thr", "gim", "n", "base", "t0", "inv_half", "w", "c_thr", "c_gim", "sat",
                 "lo", "hi", "gmax", "last")  # fmt: skip

    def __init__(self, thr: list[float], gim: list[float], dt: float, bounds: tuple[float, ...]):
        self.thr, self.gim, self.n = thr, gim, len(thr)
        self.base, self.t0, self.inv_half = 0, 0.0, 2.0 / dt
        self.w, self.c_thr, self.c_gim, self.sat = 1.0, 0.0, 0.0, False
        self.lo, self.hi, self.gmax = bounds
        self.last = (0.0, 0.0)

    def __call__(self, t: float, x: Any) -> tuple[float, float]:
        # Stage 0, 1/2 or 1 of the current step (rows 3k, 3k+1, 3k+2 of the tables).
        i = self.base + int((t - self.t0) * self.inv_half + 0.5)
        if i < self.n:
            thr = self.w * self.thr[i] + self.c_thr
            gim = self.w * self.gim[i] + self.c_gim
        else:
            thr, gim = self.c_thr, self.c_gim
        if self.sat:
            thr = min(max(thr, self.lo), self.hi)
            gim = min(max(gim, -self.gmax), self.gmax)
        self.last = (thr, gim)
        return thr, gim


class CallbackHandle:
    """What :func:`force_callback` yields: stepping that re-raises the callback's exceptions."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, errors: list[BaseException]):
        self.model = model
        self.data = data
        self._errors = errors

    def check(self) -> None:
        """Re-raise the first exception the callback captured (and forget it)."""
        if self._errors:
            exc = self._errors[0]
            self._errors.clear()
            raise exc

    def step(self) -> None:
        """``mj_step`` once, then surface any exception raised inside the callback."""
        mujoco.mj_step(self.model, self.data)
        if self._errors:
            self.check()

    def forward(self) -> None:
        """``mj_forward`` (accelerations at the current state), then surface exceptions."""
        mujoco.mj_forward(self.model, self.data)
        self.check()


# (f_up, f_north, moment) = w(v_up, v_north, phi, throttle, gimbal)
FloatWrench = Callable[[float, float, float, float, float], tuple[float, float, float]]


_WRENCH_ARGS = ("v_up", "v_north", "phi", "throttle", "gimbal")
_WRENCH_OUTS = ("f_up", "f_north", "moment")


def _wrench_lines(params: VehicleParams, cm_offset_m: float) -> list[str]:
    """Lines computing ``f_up, f_north, moment`` from ``v_up, v_north, phi, throttle, gimbal``:
    :func:`starship_mj.physics.shifted_cm_wrench` traced for this vehicle (:mod:`codegen`)."""

    def wrench_of(v_up: Any, v_north: Any, phi: Any, throttle: Any, gimbal: Any, ops: Any) -> Any:
        x = (0.0, 0.0, v_up, v_north, phi, 0.0)  # the wrench does not depend on position/rate
        return shifted_cm_wrench(x, (throttle, gimbal), params, cm_offset_m, ops)

    return trace(wrench_of, _WRENCH_ARGS, _WRENCH_OUTS)


def float_wrench(params: VehicleParams, cm_offset_m: float = 0.0) -> FloatWrench:
    """:func:`starship_mj.physics.shifted_cm_wrench` (float backend) specialised to one vehicle.

    ``float_wrench(p, offset)(v_up, v_north, phi, throttle, gimbal) -> (f_up, f_north, moment)``
    is generated by tracing the physics (:mod:`starship_mj.codegen`): the same operations in the
    same order, so bit-identical values, ~3x cheaper per call.
    """
    fn: FloatWrench = compile_function(
        "float_wrench", _WRENCH_ARGS, _wrench_lines(params, cm_offset_m), ", ".join(_WRENCH_OUTS)
    )
    return fn


_STAGE_CALLBACK_HEAD = """\
def make(data, previous, qpos, qvel, qfrc, c, errors):
    def callback(m, d):
        if d is not data:
            if previous is not None:
                previous(m, d)
            return
        try:
            north, up, phi = qpos.tolist()
            v_north, v_up, omega = qvel.tolist()
            i = c.base + int((d.time - c.t0) * c.inv_half + 0.5)
            if i < c.n:
                throttle = c.w * c.thr[i] + c.c_thr
                gimbal = c.w * c.gim[i] + c.c_gim
            else:
                throttle, gimbal = c.c_thr, c.c_gim
            if c.sat:
                # min(max(x, lo), hi), written out (the same result, NaN included).
                if throttle < c.lo:
                    throttle = c.lo
                elif throttle > c.hi:
                    throttle = c.hi
                if gimbal < -c.gmax:
                    gimbal = -c.gmax
                elif gimbal > c.gmax:
                    gimbal = c.gmax
            c.last = (throttle, gimbal)
"""
_STAGE_CALLBACK_TAIL = """\
            qfrc[0] = f_north
            qfrc[1] = f_up
            qfrc[2] = moment
        except BaseException as exc:
            errors.append(exc)
    return callback
"""


@contextmanager
def force_callback(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    params: VehicleParams,
    control: ControlLaw,
    cm_offset_m: float = 0.0,
) -> Iterator[CallbackHandle]:
    """Install the force callback for ``data`` for the duration of the block.

    Parameters
    ----------
    model, data
        The MuJoCo model (from :func:`starship_mj.sim.model.load_model`) and its data.
    params : VehicleParams
        The flown vehicle's physics (may differ from the reference's: dispersions).
    control : callable
        ``control(time_s, x) -> (throttle, gimbal_rad)``, called once per stage.
    cm_offset_m : float
        CM displacement towards the nose (m). ``params.cm_to_gimbal_m`` must already include it;
        the aerodynamic moment, referenced to the nominal CM, is transferred here:
        ``M = M_ref - offset * (F_aero . e_z)``.
    """
    errors: list[BaseException] = []
    previous = mujoco.get_mjcb_control()
    qpos, qvel, qfrc = data.qpos, data.qvel, data.qfrc_applied
    physics = float_wrench(params, cm_offset_m)

    def callback(m: Any, d: Any) -> None:
        if d is not data:  # another simulation in this process: not ours
            if previous is not None:
                previous(m, d)
            return
        try:
            north, up, phi = qpos.tolist()
            v_north, v_up, omega = qvel.tolist()
            throttle, gimbal = control(d.time, (up, north, v_up, v_north, phi, omega))
            f_up, f_north, moment = physics(v_up, v_north, phi, throttle, gimbal)
            qfrc[0] = f_north
            qfrc[1] = f_up
            qfrc[2] = moment
        except BaseException as exc:  # noqa: BLE001 -- re-raised after mj_step
            errors.append(exc)

    if type(control) is StageControl:
        # The same, generated: stage control (StageControl.__call__'s arithmetic) and the
        # wrench inlined in one function, no calls on the hot path.
        source = (
            _STAGE_CALLBACK_HEAD
            + indent(_wrench_lines(params, cm_offset_m), 3)
            + _STAGE_CALLBACK_TAIL
        )
        callback = compile_source(source, "make")(  # noqa: F811
            data, previous, qpos, qvel, qfrc, control, errors
        )

    mujoco.set_mjcb_control(callback)
    try:
        yield CallbackHandle(model, data, errors)
    finally:
        mujoco.set_mjcb_control(previous)
