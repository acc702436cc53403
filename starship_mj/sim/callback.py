"""The force callback: the ONE physics' wrench into ``qfrc_applied`` at every RK4 stage.

MuJoCo calls ``mjcb_control`` inside every ``mj_forward`` -- once per RK4 stage -- with ``qpos``,
``qvel`` and ``time`` set to that stage's values, before it sums the applied forces. Writing
:func:`starship_mj.physics.wrench` there makes MuJoCo integrate exactly the project's equations of
motion (gravity comes from the model, set from the scenario).

The callback is process-global. :func:`force_callback` installs it for one ``MjData`` and always
restores the previous callback; calls for any other ``MjData`` are passed on to that previous
callback. Exceptions raised inside are captured (some MuJoCo versions swallow exceptions raised in
Python callbacks) and re-raised by :meth:`CallbackHandle.step` right after ``mj_step``.

The hot path is plain Python floats: :func:`float_wrench` specialises :func:`physics.wrench` (and
the aero transfer of a CM offset) to one vehicle -- its coefficients baked in as float literals, the
table's zero harmonics dropped -- with the same operations in the same order, so its results are
bit-identical to ``physics.wrench`` (``tests/test_sim.py``); ~2 us per stage all told.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import mujoco

from starship_mj.physics import VehicleParams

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


def _wrench_lines(params: VehicleParams, cm_offset_m: float) -> tuple[list[str], dict[str, float]]:
    """Statements computing ``f_up, f_north, moment`` from ``v_up, v_north, phi, throttle,
    gimbal``: exactly the operations of ``physics.wrench`` / ``physics.aero_coefficients``, in
    the same order, with the vehicle's numbers as names ``K_*`` (bound as closure constants).

    Returns the lines and the values of the names. The lines depend only on the table's
    non-zero Fourier terms and on whether there is a CM offset, so one compiled code object
    serves every dispersed vehicle of a campaign (:func:`_code`).
    """
    from starship_mj.physics import V_EPS_M_S

    cc, sc = params.aero.cos_coeffs, params.aero.sin_coeffs
    values = {
        "K_thrust": float(params.max_thrust_n),
        "K_lcm": float(params.cm_to_gimbal_m),
        "K_eps": float(V_EPS_M_S),
        "K_cx0": float(cc[0, 0]),
        "K_cz0": float(cc[1, 0]),
        "K_cm0": float(cc[2, 0]),
        "K_rho": float(params.air_density_kg_m3),
        "K_force_ref": float(params.force_ref_m2),
        "K_moment_ref": float(params.moment_ref_m3),
        "K_offset": float(cm_offset_m),
    }
    lines = [
        "sin_phi, cos_phi = sin(phi), cos(phi)",
        "thrust = K_thrust * throttle",
        "thrust_angle = phi + gimbal",
        "f_up = thrust * cos(thrust_angle)",
        "f_north = thrust * sin(thrust_angle)",
        "moment = -K_lcm * thrust * sin(gimbal)",
        "v_bx = v_up * cos_phi + v_north * sin_phi",
        "v_bz = -v_up * sin_phi + v_north * cos_phi",
        "speed_sq = v_up * v_up + v_north * v_north",
        "inv_speed = 1.0 / sqrt(speed_sq + K_eps * K_eps)",
        "cos_a = v_bx * inv_speed",
        "sin_a = v_bz * inv_speed",
        "cx = K_cx0",
        "cz = K_cz0",
        "cm = K_cm0",
        "ck, sk = 1.0, 0.0",
    ]
    for k in range(1, params.aero.harmonics + 1):
        lines.append("ck, sk = ck * cos_a - sk * sin_a, sk * cos_a + ck * sin_a")
        for row, name in enumerate(("cx", "cz", "cm")):
            for kind, table, basis in (("c", cc, "ck"), ("s", sc, "sk")):
                if table[row, k]:
                    key = f"K_{name}_{kind}{k}"
                    values[key] = float(table[row, k])
                    lines.append(f"{name} = {name} + {key} * {basis}")
    lines += [
        "q = 0.5 * K_rho * speed_sq",
        "force_scale = q * K_force_ref",
        "a_up = force_scale * (cx * cos_phi - cz * sin_phi)",
        "a_north = force_scale * (cx * sin_phi + cz * cos_phi)",
        "f_up = f_up + a_up",
        "f_north = f_north + a_north",
        "moment = moment + q * K_moment_ref * cm",
    ]
    if cm_offset_m:
        lines.append("moment -= K_offset * (a_north * cos_phi - a_up * sin_phi)")
    return lines, values


@functools.lru_cache(maxsize=32)
def _code(source: str, label: str) -> Any:
    return compile(source, f"<{label}>", "exec")


def _generated(source: str, name: str, label: str) -> Any:
    """The function ``name`` defined by ``source`` (compiled once per distinct source)."""
    namespace: dict[str, Any] = {"sin": math.sin, "cos": math.cos, "sqrt": math.sqrt}
    exec(_code(source, label), namespace)  # noqa: S102
    return namespace[name]


def _indent(lines: list[str], depth: int) -> str:
    return "".join(" " * (4 * depth) + line + "\n" for line in lines)


def float_wrench(params: VehicleParams, cm_offset_m: float = 0.0) -> FloatWrench:
    """:func:`starship_mj.physics.wrench` (FLOAT_OPS) specialised to one vehicle.

    The generated function performs exactly the operations of ``physics.wrench`` and
    ``physics.aero_coefficients`` in the same order (only the table's non-zero Fourier terms;
    the vehicle's numbers bound as closure constants), so it returns bit-identical values; with a
    CM offset it also applies the transfer of the aero moment, ``M -= offset * (F_aero . e_z)``,
    with ``F_aero`` the aero part alone (what ``wrench`` gives at zero thrust). Removing the
    per-call parameter look-ups and NumPy scalar reads makes it ~4x cheaper than the generic
    function.
    """
    lines, values = _wrench_lines(params, cm_offset_m)
    names = sorted(values)
    source = (
        f"def make({', '.join(names)}):\n"
        "    def w(v_up, v_north, phi, throttle, gimbal):\n"
        + _indent(lines, 2)
        + "        return f_up, f_north, moment\n"
        "    return w\n"
    )
    fn: FloatWrench = _generated(source, "make", "float_wrench")(*(values[n] for n in names))
    return fn


_STAGE_CALLBACK_HEAD = """\
def make(data, previous, qpos, qvel, qfrc, c, errors, {constants}):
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
        lines, values = _wrench_lines(params, cm_offset_m)
        names = sorted(values)
        source = (
            _STAGE_CALLBACK_HEAD.replace("{constants}", ", ".join(names))
            + _indent(lines, 3)
            + _STAGE_CALLBACK_TAIL
        )
        make = _generated(source, "make", "stage force callback")
        callback = make(  # noqa: F811
            data, previous, qpos, qvel, qfrc, control, errors, *(values[n] for n in names)
        )

    mujoco.set_mjcb_control(callback)
    try:
        yield CallbackHandle(model, data, errors)
    finally:
        mujoco.set_mjcb_control(previous)
