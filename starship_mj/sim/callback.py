"""The force callback: the ONE physics' wrench into ``qfrc_applied`` at every RK4 stage.

MuJoCo calls ``mjcb_control`` inside every ``mj_forward`` -- once per RK4 stage -- with ``qpos``,
``qvel`` and ``time`` set to that stage's values, before it sums the applied forces. Writing
:func:`starship_mj.physics.wrench` there makes MuJoCo integrate exactly the project's equations of
motion (gravity comes from the model, set from the scenario).

The callback is process-global. :func:`force_callback` installs it for one ``MjData`` and always
restores the previous callback; calls for any other ``MjData`` are passed on to that previous
callback. Exceptions raised inside are captured (some MuJoCo versions swallow exceptions raised in
Python callbacks) and re-raised by :meth:`CallbackHandle.step` right after ``mj_step``.

The hot path is plain Python floats (``physics.FLOAT_OPS``): ~5 us per stage all told.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import mujoco

from starship_mj.physics import FLOAT_OPS, VehicleParams, wrench

# control(time_s, x) -> (throttle, gimbal_rad); x is the seed-ordered state tuple of the stage.
ControlLaw = Callable[[float, tuple[float, ...]], tuple[float, float]]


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
    offset = float(cm_offset_m)
    ops = FLOAT_OPS
    no_thrust = (0.0, 0.0)

    def callback(m: Any, d: Any) -> None:
        if d is not data:  # another simulation in this process: not ours
            if previous is not None:
                previous(m, d)
            return
        try:
            north, up, phi = qpos.tolist()
            v_north, v_up, omega = qvel.tolist()
            x = (up, north, v_up, v_north, phi, omega)
            f_up, f_north, moment = wrench(x, control(d.time, x), params, ops)
            if offset:
                a_up, a_north, _ = wrench(x, no_thrust, params, ops)
                moment -= offset * (a_north * math.cos(phi) - a_up * math.sin(phi))
            qfrc[0] = f_north
            qfrc[1] = f_up
            qfrc[2] = moment
        except BaseException as exc:  # noqa: BLE001 -- re-raised after mj_step
            errors.append(exc)

    mujoco.set_mjcb_control(callback)
    try:
        yield CallbackHandle(model, data, errors)
    finally:
        mujoco.set_mjcb_control(previous)
