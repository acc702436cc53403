"""Wind at the vehicle's CM: steady power-law shear, Dryden turbulence and a discrete 1-cos gust.

The aerodynamics sees the air velocity ``w = (w_up, w_north)`` (m/s) as a *value*: callers evaluate
:meth:`WindField.value` at ``(t, r_up)`` and hand the result to the physics, which uses ``v - w``.
Models, equations and sources: ``docs/world.md``.

- Steady shear, ``w_north(h) = speed (max(h, 1 m) / h_ref)^a``: :func:`steady_wind_north_m_s`,
  written against the physics' backend (:class:`~starship_mj.physics.Ops`) so CasADi can trace it
  for the plan.
- Dryden turbulence, MIL-F-8785C / MIL-HDBK-1797 (:func:`dryden_scales`), longitudinal
  component along north and vertical component along up. A realisation is a deterministic function
  of ``(seed, t)`` for a given airspeed profile (:class:`AirspeedProfile`, the frozen-field time
  scale ``L / V``): seeded white noise through the exactly discretised shaping filters on a uniform
  grid (:func:`turbulence_samples`), evaluated at any ``t`` by a C2 cubic spline.
- The discrete gust along north, ``(A / 2)(1 - cos(2 pi (t - t0) / T))`` on ``[t0, t0 + T]``:
  :func:`gust_north_m_s`.
"""

from __future__ import annotations

import ctypes
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.interpolate import CubicSpline

from starship_mj import cbuild
from starship_mj.codegen import c_function
from starship_mj.errors import EnvironmentFailure
from starship_mj.physics import FLOAT_OPS, NUMPY_OPS, Ops
from starship_mj.scenario import Wind

FT_M = 0.3048  # one foot (m)
KNOT_M_S = 1852.0 / 3600.0  # one knot (m/s)
# Wind speed at 20 ft (kt) of each turbulence level, MIL-F-8785C section 3.7.2 / MIL-HDBK-1797.
W20_KT = {"light": 15.0, "moderate": 30.0, "severe": 45.0}
# The low-altitude model holds for 10 ft <= h <= 1000 ft (held at 10 ft below); from 2000 ft up the
# medium/high-altitude model; linear interpolation between the two models' values in between
# (MIL-F-8785C 3.7.2, MIL-HDBK-1797; docs/world.md, "Dryden turbulence").
LOW_ALTITUDE_MIN_FT = 10.0
LOW_ALTITUDE_MAX_FT = 1000.0
HIGH_ALTITUDE_MIN_FT = 2000.0
HIGH_ALTITUDE_LENGTH_FT = 1750.0  # L_u = L_w above 2000 ft
# Medium/high-altitude intensities sigma_u = sigma_w (ft/s) against altitude (ft): MIL-F-8785C
# Figure 7, the curves of exceedance probability 1e-2 (light), 1e-3 (moderate), 1e-5 (severe).
HIGH_ALTITUDE_FT = (500, 1750, 3750, 7500, 15000, 25000, 35000, 45000, 55000, 65000, 75000, 80000)
HIGH_ALTITUDE_SIGMA_FT_S = {
    "light": (6.6, 6.9, 7.4, 6.7, 4.6, 2.7, 0.4, 0.0, 0.0, 0.0, 0.0, 0.0),
    "moderate": (8.6, 9.6, 10.6, 10.1, 8.0, 6.6, 5.0, 4.2, 2.7, 0.0, 0.0, 0.0),
    "severe": (15.6, 17.6, 23.0, 23.6, 22.1, 20.0, 16.0, 15.1, 12.1, 7.9, 6.2, 5.1),
}
# Floor on the frozen-field airspeed (m/s): as the vehicle comes to rest the time scale L / V would
# grow without bound; below this speed the field drifts past at the floor (docs/world.md).
AIRSPEED_FLOOR_M_S = 5.0
# Grid of the turbulence realisation (s): 100 Hz, twice the control rate and ~180x finer than the
# shortest filter time scale L_w / V along the seed plan (1.8 s); the spectrum it resolves reaches
# 50 Hz.
TURBULENCE_DT_S = 0.01
# How long past the profile's end the realisation runs (s): flights may outlast the plan.
TURBULENCE_MARGIN_S = 30.0
# The steady shear's altitude clamp (m): the power law is singular at h = 0.
SHEAR_MIN_ALTITUDE_M = 1.0


def steady_wind_north_m_s(r_up_m: Any, wind: Wind, ops: Ops = FLOAT_OPS) -> Any:
    """Steady power-law wind (m/s, + toward north) at CM altitude ``r_up_m`` (m).

    ``w = speed (max(h, 1 m) / h_ref)^a``, written against the physics' backend: floats, arrays
    (``NUMPY_OPS``) and CasADi symbols (``casadi_ops()``) alike; no branch on the state.
    """
    h = ops.fmax(r_up_m, SHEAR_MIN_ALTITUDE_M)
    return wind.speed_m_s * (h / wind.reference_height_m) ** wind.shear_exponent


def gust_north_m_s(t_s: Any, wind: Wind, ops: Ops = FLOAT_OPS) -> Any:
    """Discrete 1-cos gust (m/s, + toward north) at time ``t_s``: C1, zero outside its window."""
    return one_minus_cos_gust_m_s(t_s, wind.gust_m_s, wind.gust_start_s, wind.gust_length_s, ops)


def one_minus_cos_gust_m_s(
    t_s: Any, gust_m_s: Any, start_s: Any, length_s: Any, ops: Ops = FLOAT_OPS
) -> Any:
    """``(A / 2)(1 - cos(2 pi (t - t0) / T))`` on ``t0 < t < t0 + T``, else 0 (and 0 for
    ``A = 0``), on the physics' backend (the native flight's C is this function traced)."""
    tau = (t_s - start_s) / length_s
    bump = 0.5 * gust_m_s * (1.0 - ops.cos(2.0 * math.pi * tau))
    inside = ops.where(tau <= 0.0, 0.0, ops.where(tau >= 1.0, 0.0, bump))
    return ops.where(abs(gust_m_s) > 0.0, inside, 0.0)


def air_velocity_m_s(
    t_s: Any,
    r_up_m: Any,
    speed_m_s: Any,
    reference_height_m: Any,
    shear_exponent: Any,
    gust_m_s: Any,
    gust_start_s: Any,
    gust_length_s: Any,
    turbulence_up_m_s: Any,
    turbulence_north_m_s: Any,
    ops: Ops = FLOAT_OPS,
) -> tuple[Any, Any]:
    """The air velocity ``(w_up, w_north)`` (m/s) of :meth:`WindField.value` from the field's
    numbers and the turbulence at ``t_s`` (0 without): the steady shear at ``r_up_m`` (held at
    :data:`SHEAR_MIN_ALTITUDE_M`; 0 for a zero speed), plus the turbulence, plus the gust.

    On the physics' backend: floats in the Python flight, traced for the native flight's C
    (``starship_mj/sim/native.py``), so both read this one definition.
    """
    h = ops.where(r_up_m > SHEAR_MIN_ALTITUDE_M, r_up_m, SHEAR_MIN_ALTITUDE_M)
    steady = ops.where(
        abs(speed_m_s) > 0.0, speed_m_s * (h / reference_height_m) ** shear_exponent, 0.0
    )
    gust = one_minus_cos_gust_m_s(t_s, gust_m_s, gust_start_s, gust_length_s, ops)
    return turbulence_up_m_s, steady + turbulence_north_m_s + gust


def cubic_piece(s: Any, c3: Any, c2: Any, c1: Any, c0: Any) -> Any:
    """One spline piece, ``((c3 s + c2) s + c1) s + c0`` at ``s`` (s) into its interval."""
    return ((c3 * s + c2) * s + c1) * s + c0


@dataclass(frozen=True)
class DrydenScales:
    """Dryden intensities (m/s) and length scales (m) at one altitude."""

    sigma_u_m_s: Any  # longitudinal (flown along north); float or array
    sigma_w_m_s: Any  # vertical (flown along up)
    length_u_m: Any
    length_w_m: Any


def dryden_scales(altitude_m: Any, level: str) -> DrydenScales:
    """MIL-F-8785C Dryden scales at CM altitude ``altitude_m`` (m) for a turbulence level.

    ``altitude_m`` is a float or an array (the fields are then arrays of its shape). With ``h`` in
    ft (held at >= 10 ft) and ``W20`` the level's 20-ft wind, below 1000 ft (low altitude):
    ``L_w = h``, ``L_u = h / (0.177 + 0.000823 h)^1.2``, ``sigma_w = 0.1 W20``,
    ``sigma_u = sigma_w / (0.177 + 0.000823 h)^0.4``. From 2000 ft: ``L_u = L_w = 1750 ft`` and
    ``sigma_u = sigma_w`` from the exceedance-probability table (:data:`HIGH_ALTITUDE_SIGMA_FT_S`).
    In between, each scale is interpolated linearly in ``h`` between the two models' values at
    1000 ft and 2000 ft. ``level = "none"`` gives zero intensities.
    """
    h_ft = np.maximum(np.asarray(altitude_m, dtype=float) / FT_M, LOW_ALTITUDE_MIN_FT)
    sigma_20_ft_s = 0.1 * W20_KT.get(level, 0.0) * KNOT_M_S / FT_M  # low-altitude sigma_w
    high = HIGH_ALTITUDE_SIGMA_FT_S.get(level, (0.0,) * len(HIGH_ALTITUDE_FT))
    # Low-altitude model, evaluated at min(h, 1000 ft).
    h_low = np.minimum(h_ft, LOW_ALTITUDE_MAX_FT)
    base = 0.177 + 0.000823 * h_low
    low_u, low_w = sigma_20_ft_s / base**0.4, np.full_like(h_low, sigma_20_ft_s)
    low_lu, low_lw = h_low / base**1.2, h_low
    # Medium/high-altitude model, evaluated at max(h, 2000 ft).
    high_sigma = np.interp(np.maximum(h_ft, HIGH_ALTITUDE_MIN_FT), HIGH_ALTITUDE_FT, high)
    # Blend weight: 0 up to 1000 ft, 1 from 2000 ft.
    f = np.clip((h_ft - LOW_ALTITUDE_MAX_FT) / (HIGH_ALTITUDE_MIN_FT - LOW_ALTITUDE_MAX_FT), 0, 1)

    def blend(low: np.ndarray, high_value: Any) -> Any:
        out = (1.0 - f) * low + f * high_value
        return float(out) if out.ndim == 0 else out

    return DrydenScales(
        sigma_u_m_s=blend(low_u, high_sigma) * FT_M,
        sigma_w_m_s=blend(low_w, high_sigma) * FT_M,
        length_u_m=blend(low_lu, HIGH_ALTITUDE_LENGTH_FT) * FT_M,
        length_w_m=blend(low_lw, HIGH_ALTITUDE_LENGTH_FT) * FT_M,
    )


def dryden_psd_u(omega_rad_s: np.ndarray, sigma_m_s: float, time_scale_s: float) -> np.ndarray:
    """One-sided longitudinal PSD ((m/s)^2 per rad/s), ``T = L / V``; integrates to sigma^2."""
    x = time_scale_s * np.asarray(omega_rad_s)
    return sigma_m_s**2 * (2.0 * time_scale_s / math.pi) / (1.0 + x**2)


def dryden_psd_w(omega_rad_s: np.ndarray, sigma_m_s: float, time_scale_s: float) -> np.ndarray:
    """One-sided vertical PSD ((m/s)^2 per rad/s), ``T = L / V``; integrates to sigma^2."""
    x = time_scale_s * np.asarray(omega_rad_s)
    return sigma_m_s**2 * (time_scale_s / math.pi) * (1.0 + 3.0 * x**2) / (1.0 + x**2) ** 2


@dataclass(frozen=True)
class AirspeedProfile:
    """Altitude and airspeed along the path the turbulence is generated for (the frozen field).

    Arrays of shape ``(n,)`` on increasing ``time_s``; held constant beyond both ends.
    """

    time_s: np.ndarray
    altitude_m: np.ndarray
    airspeed_m_s: np.ndarray

    @classmethod
    def constant(cls, altitude_m: float, airspeed_m_s: float) -> AirspeedProfile:
        """A fixed altitude and airspeed (a stationary field: the model's own PSD)."""
        return cls(np.zeros(1), np.full(1, altitude_m), np.full(1, airspeed_m_s))

    @classmethod
    def from_path(
        cls,
        time_s: np.ndarray,
        r_up_m: np.ndarray,
        v_up_m_s: np.ndarray,
        v_north_m_s: np.ndarray,
        wind: Wind,
    ) -> AirspeedProfile:
        """The profile of a reference path (e.g. the plan): airspeed relative to the steady wind."""
        w_north = steady_wind_north_m_s(np.asarray(r_up_m), wind, NUMPY_OPS)
        airspeed = np.hypot(np.asarray(v_up_m_s), np.asarray(v_north_m_s) - w_north)
        return cls(np.asarray(time_s, float), np.asarray(r_up_m, float), airspeed)

    def at(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Altitude (m) and frozen-field airspeed (m/s, floored) at times ``t_s``."""
        h = np.interp(t_s, self.time_s, self.altitude_m)
        v = np.interp(t_s, self.time_s, self.airspeed_m_s)
        return h, np.maximum(v, AIRSPEED_FLOOR_M_S)


def first_order_step(y: Any, a: Any, bn: Any) -> Any:
    """One exact step of the longitudinal filter: ``y' = a y + b n``."""
    return a * y + bn


def second_order_step(
    x1: Any, x2: Any, a11: Any, a12: Any, a21: Any, a22: Any, n1: Any, n2: Any
) -> tuple[Any, Any]:
    """One exact step of the vertical filter's scaled state: ``xi' = Phi xi + w``."""
    return a11 * x1 + a12 * x2 + n1, a21 * x1 + a22 * x2 + n2


def second_order_output(x1: Any, x2: Any) -> Any:
    """The vertical filter's unit-variance output ``xi_1 / 2 + sqrt(3) xi_2 / 2``."""
    return 0.5 * x1 + HALF_ROOT3 * x2


HALF_ROOT3 = 0.5 * math.sqrt(3.0)


def _unit_first_order(time_scale_s: np.ndarray, dt_s: float, noise: np.ndarray) -> np.ndarray:
    """Unit-variance Gauss-Markov samples (the longitudinal filter ``1 / (1 + T s)``), exact steps."""
    a = np.exp(-dt_s / time_scale_s)
    b = np.sqrt(1.0 - a**2)
    bn = b * noise[:, 1]
    y0 = float(noise[0, 0])  # start in the stationary distribution
    compiled = turbulence_recursions()
    if compiled is not None:
        return compiled.first_order(a, bn, y0)
    # Python floats in the recursion: indexing NumPy arrays per step costs more than the step.
    out = [0.0] * a.size
    y = y0
    for k, (ak, bnk) in enumerate(zip(a.tolist(), bn.tolist(), strict=True)):
        out[k] = y
        y = first_order_step(y, ak, bnk)
    return np.array(out)


def _unit_second_order(time_scale_s: np.ndarray, dt_s: float, noise: np.ndarray) -> np.ndarray:
    """Unit-variance samples of the vertical filter ``(1 + sqrt(3) T s) / (1 + T s)^2``, exact steps.

    State ``x' = A x + B n`` in controllable form (double pole ``-1/T``), scaled by the Cholesky
    factor of its stationary covariance ``diag(T^3/4, T/4)`` so the scaled state has identity
    covariance for every ``T``: a time-varying ``T`` keeps the variance exactly 1. Transition
    ``e^{A dt} = e^{-dt/T} (I + dt (A + I/T))`` (the Jordan block), noise covariance
    ``I - Phi Phi^T``; output ``xi_1 / 2 + sqrt(3) xi_2 / 2``.
    """
    n = noise.shape[0]
    T = time_scale_s
    e = np.exp(-dt_s / T)
    # Phi = e (I + dt N), N = [[1/T, 1], [-1/T^2, -1/T]], in scaled coordinates
    # xi = diag(2 T^-1.5, 2 T^-0.5) x: Phi_s = S Phi S^-1.
    p11 = e * (1.0 + dt_s / T)
    p12 = e * dt_s / T
    p21 = -e * dt_s / T
    p22 = e * (1.0 - dt_s / T)
    # Cholesky of Q = I - Phi Phi^T.
    q11 = 1.0 - p11**2 - p12**2
    q12 = -(p11 * p21 + p12 * p22)
    q22 = 1.0 - p21**2 - p22**2
    l11 = np.sqrt(q11)
    l21 = q12 / l11
    l22 = np.sqrt(np.maximum(q22 - l21**2, 0.0))
    # Process noise of each step, precomputed; the recursion runs in C or on Python floats.
    w1 = l11 * noise[:, 2]
    w2 = l21 * noise[:, 2] + l22 * noise[:, 3]
    x1, x2 = float(noise[0, 0]), float(noise[0, 1])
    compiled = turbulence_recursions()
    if compiled is not None:
        return compiled.second_order(np.column_stack([p11, p12, p21, p22, w1, w2]), x1, x2)
    columns = (p11, p12, p21, p22, w1, w2)
    rows = zip(*(c.tolist() for c in columns), strict=True)
    out = [0.0] * n
    for k, row in enumerate(rows):
        out[k] = second_order_output(x1, x2)
        x1, x2 = second_order_step(x1, x2, *row)
    return np.array(out)


class _Recursions:
    """The turbulence filters' recursions compiled: the loops over the steps in C, each step
    :func:`first_order_step`, :func:`second_order_step` and :func:`second_order_output` traced
    (:func:`~starship_mj.codegen.c_function`), so the floats are the Python loops' bit for bit
    (``tests/test_wind.py``) at ~1/50 of their cost."""

    def __init__(self, library: ctypes.CDLL) -> None:
        double_p = np.ctypeslib.ndpointer(np.float64, flags="C_CONTIGUOUS")
        self._first = library.sm_first_order_run
        self._first.argtypes = [double_p, double_p, ctypes.c_long, ctypes.c_double, double_p]
        self._second = library.sm_second_order_run
        self._second.argtypes = [
            double_p,
            ctypes.c_long,
            ctypes.c_double,
            ctypes.c_double,
            double_p,
        ]
        self._first.restype = self._second.restype = None

    def first_order(self, a: np.ndarray, bn: np.ndarray, y0: float) -> np.ndarray:
        a, bn = np.ascontiguousarray(a, float), np.ascontiguousarray(bn, float)
        out = np.empty(a.size)
        self._first(a, bn, a.size, y0, out)
        return out

    def second_order(self, rows: np.ndarray, x1: float, x2: float) -> np.ndarray:
        rows = np.ascontiguousarray(rows, float)
        out = np.empty(rows.shape[0])
        self._second(rows, rows.shape[0], x1, x2, out)
        return out


def recursion_source() -> str:
    """The C of :class:`_Recursions`: the traced steps and the loops that call them."""
    steps = (
        c_function("sm_first_order_step", lambda *a: first_order_step(*a[:-1]),
                   ("y", "a", "bn"), ("y_next",)),
        c_function("sm_second_order_step", lambda *a: second_order_step(*a[:-1]),
                   ("x1", "x2", "a11", "a12", "a21", "a22", "n1", "n2"), ("y1", "y2")),
        c_function("sm_second_order_output", lambda *a: second_order_output(*a[:-1]),
                   ("x1", "x2"), ("y",)),
    )  # fmt: skip
    return "#include <math.h>\n" + "".join(steps) + _RECURSION_LOOPS


# The loops (bookkeeping: which row feeds which step), in the Python loops' order.
_RECURSION_LOOPS = r"""
void sm_first_order_run(const double* a, const double* bn, long n, double y, double* out) {
    for (long k = 0; k < n; k++) {
        out[k] = y;
        y = sm_first_order_step(y, a[k], bn[k]);
    }
}

void sm_second_order_run(const double* rows, long n, double x1, double x2, double* out) {
    double next[2];
    for (long k = 0; k < n; k++) {
        const double* r = rows + 6 * k;
        out[k] = sm_second_order_output(x1, x2);
        sm_second_order_step(x1, x2, r[0], r[1], r[2], r[3], r[4], r[5], next);
        x1 = next[0];
        x2 = next[1];
    }
}
"""
# Where the compiled recursions are cached (default ~/.cache/starship-mj/native: the flights').
CACHE_ENV = "STARSHIP_MJ_NATIVE_CACHE"
_COMPILED: list[_Recursions | None] = []


def turbulence_recursions() -> _Recursions | None:
    """The compiled recursions, or None where no compiled code runs (no compiler,
    ``STARSHIP_MJ_NO_NATIVE``): the Python loops then compute the same floats."""
    if cbuild.disabled():
        return None
    if not _COMPILED:
        compiled = None
        if cbuild.can_compile():
            try:
                folder = cbuild.cache_folder(CACHE_ENV, "native")
                path = cbuild.build(recursion_source(), "turbulence", folder, ("-lm",))
                compiled = _Recursions(ctypes.CDLL(str(path)))
            except (OSError, EnvironmentFailure):
                compiled = None
        _COMPILED.append(compiled)
    return _COMPILED[0]


def turbulence_samples(
    level: str,
    seed: int,
    profile: AirspeedProfile,
    duration_s: float,
    dt_s: float = TURBULENCE_DT_S,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One Dryden realisation on the grid ``t_k = k dt_s``, ``0 <= t_k <= duration_s``.

    Returns
    -------
    time_s, u_north_m_s, w_up_m_s : np.ndarray, each shape (n,)
        The grid and the longitudinal (north) and vertical (up) turbulence on it. A deterministic
        function of ``(level, seed, profile, duration_s, dt_s)``; zero for ``level = "none"``.
    """
    n = int(math.floor(duration_s / dt_s + 1e-9)) + 1
    time_s = np.arange(n) * dt_s
    h, v = profile.at(time_s)
    scales = dryden_scales(h, level)
    t_u = scales.length_u_m / v
    t_w = scales.length_w_m / v
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x57_1D]))
    noise = rng.standard_normal((n, 6))
    u = scales.sigma_u_m_s * _unit_first_order(t_u, dt_s, noise[:, 0:2])
    w = scales.sigma_w_m_s * _unit_second_order(t_w, dt_s, noise[:, 2:6])
    return time_s, u, w


class UniformSpline:
    """C2 cubic spline through samples on a uniform grid, evaluated in O(1) on Python floats.

    The MuJoCo callback calls it at every RK4 stage: the interval is ``int(t / dt)``, no search.
    Held at the end values outside the grid.
    """

    def __init__(self, dt_s: float, values: np.ndarray) -> None:
        self.dt_s = float(dt_s)
        t = np.arange(values.shape[0]) * dt_s
        spline = CubicSpline(t, values, bc_type="natural")
        # Rows (c3, c2, c1, c0) of each interval; as Python floats (no NumPy scalar overhead)
        # on the first Python evaluation: the native flight reads the array.
        self._array = np.ascontiguousarray(spline.c.T)
        self._coeffs: list[list[float]] | None = None
        self._last = float(values[-1])
        self._first = float(values[0])
        self._n = self._array.shape[0]

    @property
    def coefficients(self) -> np.ndarray:
        """Rows ``(c3, c2, c1, c0)`` of each interval, shape (n, 4) (the native callback's)."""
        return self._array

    @property
    def first(self) -> float:
        """The value held before the grid."""
        return self._first

    @property
    def last(self) -> float:
        """The value held past the grid."""
        return self._last

    def __call__(self, t_s: float) -> float:
        if t_s <= 0.0:
            return self._first
        k = int(t_s / self.dt_s)
        if k >= self._n:
            return self._last
        if self._coeffs is None:
            self._coeffs = self._array.tolist()
        return cubic_piece(t_s - k * self.dt_s, *self._coeffs[k])


class WindField:
    """The air velocity ``(w_up, w_north)`` (m/s) at the CM, from a scenario's ``[wind]``.

    Parameters
    ----------
    wind : Wind
        The scenario's ``[wind]`` section (speed, shear, turbulence level and seed, gust).
    profile : AirspeedProfile, optional
        Path the turbulence's frozen field is generated for (usually the plan:
        :meth:`AirspeedProfile.from_path`). Required unless ``wind.turbulence == "none"``.
    duration_s : float, optional
        Length of the turbulence realisation (s); default the profile's end plus
        :data:`TURBULENCE_MARGIN_S`. Beyond it the turbulence holds its last value.
    """

    def __init__(
        self,
        wind: Wind,
        profile: AirspeedProfile | None = None,
        duration_s: float | None = None,
    ) -> None:
        self.wind = wind
        self._speed = wind.speed_m_s
        self._h_ref = wind.reference_height_m
        self._exponent = wind.shear_exponent
        self._turbulent = wind.turbulence != "none"
        self._u: UniformSpline | None = None
        self._w: UniformSpline | None = None
        if self._turbulent:
            if profile is None:
                raise ValueError("WindField: a turbulent wind needs an AirspeedProfile")
            if duration_s is None:
                duration_s = float(profile.time_s[-1]) + TURBULENCE_MARGIN_S
            _, u, w = turbulence_samples(wind.turbulence, wind.seed, profile, duration_s)
            self._u = UniformSpline(TURBULENCE_DT_S, u)
            self._w = UniformSpline(TURBULENCE_DT_S, w)

    def steady_north(self, r_up_m: Any, ops: Ops = FLOAT_OPS) -> Any:
        """The steady shear alone (m/s) at ``r_up_m``: traceable (see :func:`steady_wind_north_m_s`)."""
        return steady_wind_north_m_s(r_up_m, self.wind, ops)

    def splines(self) -> tuple[UniformSpline | None, UniformSpline | None]:
        """The turbulence splines ``(u_north, w_up)``; None without turbulence."""
        return self._u, self._w

    def turbulence(self, t_s: float) -> tuple[float, float]:
        """Turbulence ``(w_up, u_north)`` (m/s) at time ``t_s``; zeros when there is none."""
        if self._u is None or self._w is None:
            return 0.0, 0.0
        return self._w(t_s), self._u(t_s)

    def value(self, t_s: float, r_up_m: float) -> tuple[float, float]:
        """Air velocity ``(w_up, w_north)`` (m/s) at time ``t_s`` and CM altitude ``r_up_m`` (m).

        Floats in, floats out: the fast path the force callbacks call at every stage.
        """
        w = self.wind
        w_up = w_north = 0.0
        if self._u is not None and self._w is not None:
            w_up, w_north = self._w(t_s), self._u(t_s)
        return air_velocity_m_s(
            t_s, r_up_m, self._speed, self._h_ref, self._exponent,
            w.gust_m_s, w.gust_start_s, w.gust_length_s, w_up, w_north,
        )  # fmt: skip
