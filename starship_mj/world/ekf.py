"""Extended Kalman filter on the ONE physics, with CasADi Jacobians (``docs/world.md``).

The filter takes the dynamics as a ``casadi.Function`` ``(x, u) -> xdot`` (the physics' rhs, e.g.
``physics.casadi_rhs_function(params)``), discretises it by RK4 over the sensor period (the
control held constant), and differentiates the discrete map symbolically (``ca.jacobian``): the
prediction is ``x+ = f_d(x, u)``, ``P+ = F P F^T + Q`` with ``F = d f_d / d x``. The update with a
measurement ``z = h(x) + v``, ``v ~ N(0, R)``, uses ``H = d h / d x`` and the Joseph form of the
covariance update, which keeps ``P`` symmetric positive definite.

:func:`with_gyro_bias` augments the dynamics by a constant pitch-rate gyro bias and
:func:`navigation_measurement` is the matching measurement ``(r_up, r_north, v_up, v_north, phi,
omega + bias)`` of :mod:`starship_mj.world.sensors`.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from starship_mj import cbuild
from starship_mj.errors import EnvironmentFailure
from starship_mj.fingerprint import ContentCache, IdentityCache, content_hash
from starship_mj.layout import N_STATES, OMEGA, PHI, R_NORTH, R_UP, V_NORTH, V_UP
from starship_mj.physics import CALM_WIND_M_S, VehicleParams, casadi_ops, rhs
from starship_mj.scenario import Wind
from starship_mj.world.sensors import N_CHANNELS, PITCH_RATE, SensorModel
from starship_mj.world.wind import steady_wind_north_m_s

# Index of the north-acceleration bias state (m/s^2) in a filter that estimates it: right after
# the rigid-body states, before the gyro bias (planned_navigation_rhs).
NORTH_BIAS_STATE = N_STATES

# Process noise (q_up, q_north in (m/s^2)^2/Hz, q_pitch in (rad/s^2)^2/Hz) for which the filter
# is consistent on the seed plan flown through the realistic world (mean NEES 6.8 for 7 states;
# 10x less is overconfident, NEES 65): bench/ekf_tuning.py, docs/world.md.
DEFAULT_ACCEL_PSD = (1.0, 1.0, 1e-4)


@dataclass(frozen=True)
class NorthBias:
    """How the navigation filter estimates the north-acceleration bias (``docs/world.md``,
    "North-acceleration bias").

    Attributes
    ----------
    prior_sigma_m_s2 : float
        1-sigma of the bias at the start (m/s^2).
    walk_psd_m2_s5 : float
        Density of its random walk ((m/s^2)^2/s): how fast the unmodelled lateral force (a wind
        the plan did not know, turbulence, aero scatter) may change along the flight.
    """

    prior_sigma_m_s2: float
    walk_psd_m2_s5: float


def rk4_map(rhs: Any, dt_s: float, substeps: int = 1) -> Any:
    """``ca.Function('f_d', [x, u], [x_next, F])``: RK4 over ``dt_s`` and its state Jacobian."""
    n, m = rhs.size1_in(0), rhs.size1_in(1)
    x = ca.SX.sym("x", n)
    u = ca.SX.sym("u", m)
    h = dt_s / substeps
    xk = x
    for _ in range(substeps):
        k1 = rhs(xk, u)
        k2 = rhs(xk + 0.5 * h * k1, u)
        k3 = rhs(xk + 0.5 * h * k2, u)
        k4 = rhs(xk + h * k3, u)
        xk = xk + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("f_d", [x, u], [xk, ca.jacobian(xk, x)], ["x", "u"], ["x_next", "F"])


def _packed(f_d: Any) -> Any:
    """``[x; u] -> [x_next; vec(F)]``: one input and one output make the per-step call cheapest.

    The output is dense (structural zeros of ``F`` stored too), so a preallocated buffer
    (:class:`_BufferedCall`) receives it in its natural layout.
    """
    n, m = f_d.size1_in(0), f_d.size1_in(1)
    xu = ca.SX.sym("xu", n + m)
    x_next, F = f_d(xu[:n], xu[n:])
    return ca.Function("f_d_packed", [xu], [ca.densify(ca.vertcat(x_next, ca.vec(F)))])


class _BufferedCall:
    """A one-input, one-output dense ``casadi.Function`` evaluated into preallocated arrays.

    ``Function.buffer()`` skips the per-call conversion to and from ``DM`` that dominates a
    small function's call (~70 us -> ~4 us on the EKF's prediction, the same numbers bit for bit).
    Write the input into :attr:`arg` in place, call, read :attr:`res` (overwritten next call).
    ``arg`` may be given: several functions of one input layout then share it.
    """

    def __init__(self, fn: Any, arg: np.ndarray | None = None) -> None:
        if not (fn.sparsity_in(0).is_dense() and fn.sparsity_out(0).is_dense()):
            raise ValueError(f"{fn.name()}: a buffered call needs dense input and output")
        self.arg = np.zeros(fn.size1_in(0) * fn.size2_in(0)) if arg is None else arg
        self.res = np.zeros(fn.size1_out(0) * fn.size2_out(0))
        self._buffer, self._evaluate = fn.buffer()
        self._buffer.set_arg(0, self.arg.data)
        self._buffer.set_res(0, self.res.data)

    def __call__(self) -> np.ndarray:
        self._evaluate()
        return self.res


@dataclass(frozen=True)
class _FilterModel:
    """The compiled functions of one (dynamics, step, measurement): shared by every filter of them.

    ``step`` and ``update`` share the input layout ``[x (n); vec P (n*n); u (m); z (p); vec Q;
    vec R]`` and the output layout ``[x (n); vec P; vec K (n*p); sigma (n)]`` (its head is the
    next call's: the filter's state lives in the input buffer): ``step`` predicts
    under ``u`` then updates with ``z`` in one call, ``update`` only updates (it ignores ``u`` and
    ``Q``). ``vec`` is column-major (CasADi's). The algebra is the reference's
    (:meth:`ExtendedKalmanFilter.predict` / ``update`` with ``fused = False``), so the two agree
    to round-off.
    """

    n: int
    m: int
    p: int
    predict: Any  # [x; u] -> [x_next; vec F] (_packed)
    step: Any
    update: Any
    measure: Any  # x -> (h(x), H(x))
    linear_h: tuple[np.ndarray, np.ndarray] | None  # (H, h(0)) when h is affine
    native: _NativeStep  # ``step`` compiled to C, when it pays (:data:`COMPILE_AFTER_FILTERS`)


def _symbolic_update(h_H: Any, x: Any, P: Any, z: Any, R: Any) -> Any:
    """The EKF update (Joseph form) in SX: ``[x; vec P; vec K; sigma]`` after measuring ``z``."""
    z_hat, H = h_H(x)
    S = H @ P @ H.T + R
    K = ca.solve(S, H @ P).T  # P H^T S^-1 (S singular: NaN, and the caller falls back)
    x_new = x + K @ (z - z_hat)
    joseph = ca.SX.eye(x.numel()) - K @ H
    P_new = joseph @ P @ joseph.T + K @ R @ K.T
    sigma = ca.sqrt(ca.diag(P_new))
    return ca.densify(ca.vertcat(x_new, ca.vec(P_new), ca.vec(K), sigma))


def _filter_model(rhs: Any, dt_s: float, substeps: int, measurement: Any) -> _FilterModel:
    """Build the filter's CasADi functions (:class:`_FilterModel`); see :func:`filter_model`."""
    n, m = rhs.size1_in(0), rhs.size1_in(1)
    f_d = rk4_map(rhs, dt_s, substeps)
    x = ca.SX.sym("x", n)
    z_of_x = measurement(x)
    jacobian = ca.jacobian(z_of_x, x)
    h_H = ca.Function("h_H", [x], [z_of_x, jacobian])
    p = z_of_x.numel()
    linear_h = None
    if jacobian.is_constant():  # a linear measurement (the navigation channels)
        h0 = np.asarray(ca.DM(ca.substitute(z_of_x, x, ca.DM.zeros(n)))).reshape(-1)
        linear_h = (np.asarray(ca.DM(jacobian)), h0)
    packed = ca.SX.sym("arg", n + m + n * n + p + n * n + p * p)
    parts = ca.vertsplit(packed, np.cumsum([0, n, n * n, m, p, n * n, p * p]).tolist())
    xs, Ps, us, zs, Qs, Rs = parts
    P = ca.reshape(Ps, n, n)
    Q, R = ca.reshape(Qs, n, n), ca.reshape(Rs, p, p)
    x_pred, F = f_d(xs, us)
    step = ca.Function(
        "ekf_step", [packed], [_symbolic_update(h_H, x_pred, F @ P @ F.T + Q, zs, R)]
    )
    update = ca.Function("ekf_update", [packed], [_symbolic_update(h_H, xs, P, zs, R)])
    return _FilterModel(n, m, p, _packed(f_d), step, update, h_H, linear_h, _NativeStep(step))


# One build per (dynamics, step, measurement) per process: a campaign's flights share the
# filter's model, and building it (RK4 map, Jacobians, the fused step) costs milliseconds.
_FILTER_MODELS: ContentCache[_FilterModel] = ContentCache(8)

# The fused step compiled to C (starship_mj/cbuild.py): ~10x cheaper a sample, bit for bit the
# virtual machine's (tests/test_ekf_native.py), so a filter may switch at any flight. Compiling
# costs ~1-2 s once per filter model and machine (the library is cached on disk): a process
# compiles from its COMPILE_AFTER_FILTERS-th filter of one model on (a campaign), and uses a
# library already on disk from the first (a single flight never waits for the compiler).
COMPILE_AFTER_FILTERS = 8
CACHE_ENV = "STARSHIP_MJ_EKF_CACHE"  # default ~/.cache/starship-mj/ekf


class _NativeStep:
    """The fused step's compiled form for one :class:`_FilterModel`, made when it pays."""

    def __init__(self, step: Any) -> None:
        self._step = step
        self.filters = 0  # made in this process
        self._source: str | None = None
        self._path: Path | None = None  # where cbuild keeps (or will keep) the library
        self.call: Any | None = None  # the casadi.external, once built or found
        self.library: Path | None = None  # the compiled library of ``call``
        self.failed = False  # no compiler, or it failed: the virtual machine from then on

    def function(self) -> Any:
        """The step a new filter should call: compiled when it is (or now gets) built."""
        self.filters += 1
        if cbuild.disabled():
            return self._step
        if self.call is None and not self.failed:
            self._find_or_build()
        return self._step if self.call is None else self.call

    def _find_or_build(self) -> None:
        folder = cbuild.cache_folder(CACHE_ENV, "ekf")
        name = self._step.name()
        try:
            if self._source is None or self._path is None or self._path.parent != folder:
                self._source = cbuild.casadi_source(self._step)
                self._path = cbuild.library_path(self._source, name, folder, ("-lm",))
            if self._path.exists() or self.filters >= COMPILE_AFTER_FILTERS:
                library = cbuild.build(self._source, name, folder, ("-lm",))
                self.call = ca.external(name, str(library))
                self.library = library
        except (EnvironmentFailure, OSError, RuntimeError):
            # No compiler, a cache folder that cannot be written, a library that does not load
            # (casadi.external's RuntimeError): the virtual machine, bit for bit the same, flies
            # on (as the native flights fall back to the Python path, sim/native.py).
            self.failed = True


def filter_model(rhs: Any, dt_s: float, substeps: int, measurement: Any) -> _FilterModel:
    """:class:`_FilterModel` of the dynamics, cached by the functions' content (serialised)."""
    key = (_serialized(rhs), float(dt_s), int(substeps), _serialized(measurement))
    return _FILTER_MODELS.get(key, lambda: _filter_model(rhs, dt_s, substeps, measurement))


# A function's serialised text by the function object (immutable): a campaign's filters share
# their functions, and serialising one costs ~0.1 ms.
_SERIALIZED: IdentityCache[str] = IdentityCache(16)


def _serialized(function: Any) -> str:
    return _SERIALIZED.get((function,), function.serialize)


def planned_navigation_rhs(
    params: VehicleParams, wind: Wind | None, north_bias: bool = False
) -> Any:
    """The filter's dynamics in the world the plan knows: ``(x (6,), u) -> xdot (6,)``.

    With ``params.isp_s > 0`` the mass is known, not estimated: ``u = (throttle, gimbal,
    mass_kg)`` (the caller integrates the mass from the thrust it issued), else ``u =
    (throttle, gimbal)`` at the constant mass. ``wind`` is the steady shear, traced at the
    state's altitude (no turbulence, no gust: those stay process noise). Cached by content.

    ``north_bias`` appends a 7th state, :data:`NORTH_BIAS_STATE`: a north-acceleration bias
    ``b`` (m/s^2) added to ``v_north'``, a random walk (``b' = 0``): whatever pushes the vehicle
    sideways that the model does not know (``docs/world.md``, "North-acceleration bias").
    """
    key = content_hash(params, wind, north_bias)
    return _PLANNED_RHS.get(key, lambda: _planned_navigation_rhs(params, wind, north_bias))


# Every navigating flight of a campaign asks for the plan's filter dynamics (~2 ms to trace);
# a casadi.Function is immutable, so one can be shared.
_PLANNED_RHS: ContentCache[Any] = ContentCache(8)


def _planned_navigation_rhs(params: VehicleParams, wind: Wind | None, north_bias: bool) -> Any:
    ops = casadi_ops()
    has_mass = params.isp_s > 0
    x = ca.SX.sym("x", N_STATES + (1 if north_bias else 0))
    u = ca.SX.sym("u", 3 if has_mass else 2)
    xs = [x[i] for i in range(N_STATES)] + ([u[2]] if has_mass else [])
    w = CALM_WIND_M_S if wind is None else (0.0, steady_wind_north_m_s(x[R_UP], wind, ops))
    xdot = list(rhs(xs, [u[0], u[1]], params, ops, wind_m_s=w)[:N_STATES])
    if north_bias:
        xdot[V_NORTH] = xdot[V_NORTH] + x[NORTH_BIAS_STATE]
        xdot.append(0)
    return ca.Function("planned_rhs", [x, u], [ca.vertcat(*xdot)], ["x", "u"], ["xdot"])


def with_gyro_bias(rhs: Any) -> Any:
    """The dynamics ``(x, u) -> xdot`` augmented by a constant gyro bias state (rad/s, last);
    one function per ``rhs`` object (a ``casadi.Function`` is immutable)."""
    return _WITH_GYRO_BIAS.get((rhs,), lambda: _with_gyro_bias(rhs))


_WITH_GYRO_BIAS: IdentityCache[Any] = IdentityCache(8)


def _with_gyro_bias(rhs: Any) -> Any:
    n, m = rhs.size1_in(0), rhs.size1_in(1)
    x = ca.SX.sym("x", n + 1)
    u = ca.SX.sym("u", m)
    xdot = ca.vertcat(rhs(x[:n], u), 0)
    return ca.Function("rhs_with_gyro_bias", [x, u], [xdot], ["x", "u"], ["xdot"])


@functools.lru_cache(maxsize=16)
def navigation_measurement(n_states: int, gyro_bias: bool) -> Any:
    """``h(x)``: the 6 sensor channels of the first 6 states, plus the bias (last state) on omega
    (one function per arguments: a ``casadi.Function`` is immutable)."""
    x = ca.SX.sym("x", n_states)
    z = [x[i] for i in range(N_CHANNELS)]
    if gyro_bias:
        z[PITCH_RATE] = z[PITCH_RATE] + x[n_states - 1]
    return ca.Function("h", [x], [ca.vertcat(*z)], ["x"], ["z"])


def white_acceleration_noise(
    dt_s: float,
    accel_psd: Sequence[float],
    bias_psd: float | None = None,
    north_bias_psd: float | None = None,
) -> np.ndarray:
    """Per-step process covariance of white accelerations on ``(r_up, r_north, v_up, v_north, phi, omega)``.

    ``accel_psd = (q_up, q_north, q_pitch)``: spectral densities ((m/s^2)^2/Hz, (rad/s^2)^2/Hz)
    of unmodelled accelerations (wind, lags) on each position-rate pair; each pair gets
    ``q [[dt^3/3, dt^2/2], [dt^2/2, dt]]``. ``north_bias_psd`` ((m/s^2)^2/s) adds the random-walk
    north-acceleration bias (:data:`NORTH_BIAS_STATE`), ``bias_psd`` a random-walk bias state
    (last).
    """
    n = N_CHANNELS + (0 if north_bias_psd is None else 1) + (0 if bias_psd is None else 1)
    q = np.zeros((n, n))
    block = np.array([[dt_s**3 / 3.0, dt_s**2 / 2.0], [dt_s**2 / 2.0, dt_s]])
    pairs = ((R_UP, V_UP), (R_NORTH, V_NORTH), (PHI, OMEGA))
    for psd, (i, j) in zip(accel_psd, pairs, strict=True):
        q[np.ix_((i, j), (i, j))] = psd * block
    if north_bias_psd is not None:
        q[NORTH_BIAS_STATE, NORTH_BIAS_STATE] = north_bias_psd * dt_s
    if bias_psd is not None:
        q[-1, -1] = bias_psd * dt_s
    return q


class ExtendedKalmanFilter:
    """EKF with a CasADi-discretised model, predicting and updating at the sensor rate.

    Parameters
    ----------
    rhs : casadi.Function
        ``(x (n,), u (m,)) -> xdot (n,)``, the continuous dynamics.
    dt_s : float
        Prediction step (s): the sensor period.
    process_noise : np.ndarray, shape (n, n)
        Per-step covariance ``Q`` of the prediction (e.g. :func:`white_acceleration_noise`).
    measurement_noise : np.ndarray, shape (p, p)
        ``R`` of the measurement (e.g. ``SensorModel.covariance()``).
    x0 : array, shape (n,)
        Initial estimate.
    p0 : np.ndarray, shape (n, n)
        Initial covariance.
    measurement : casadi.Function, optional
        ``x (n,) -> z (p,)``; default :func:`navigation_measurement` without a bias state.
    substeps : int
        RK4 steps per prediction.
    """

    # False: predict and update in NumPy around the packed prediction (the reference the fused
    # CasADi step is tested against, tests/test_navigation.py).
    fused = True

    def __init__(
        self,
        rhs: Any,
        dt_s: float,
        process_noise: np.ndarray,
        measurement_noise: np.ndarray,
        x0: Sequence[float] | np.ndarray,
        p0: np.ndarray,
        measurement: Any | None = None,
        substeps: int = 1,
    ) -> None:
        n = rhs.size1_in(0)
        self.dt_s = float(dt_s)
        self._n = n
        h = measurement if measurement is not None else navigation_measurement(n, False)
        model = filter_model(rhs, dt_s, substeps, h)
        self._model = model
        self.fused = type(self).fused  # the class default when the filter is made
        self._predict = _BufferedCall(model.predict)
        # The fused calls' shared input [x; vec P; u; z; vec Q; vec R]: the state lives in its
        # head, Q and R are written once.
        step = model.native.function() if self.fused else model.step
        self._step = _BufferedCall(step)
        # The compiled step's library when the fused step is compiled (external_step).
        self._library = model.native.library if step is model.native.call else None
        self._update = _BufferedCall(model.update, self._step.arg)
        arg = self._step.arg
        n_state = n + n * n
        self._n_state = n_state
        self._u_slice = slice(n_state, n_state + model.m)
        self._z_slice = slice(self._u_slice.stop, self._u_slice.stop + model.p)
        self.Q = np.array(process_noise, dtype=float)
        self.R = np.array(measurement_noise, dtype=float)
        arg[self._z_slice.stop : self._z_slice.stop + n * n] = self.Q.reshape(-1, order="F")
        arg[self._z_slice.stop + n * n :] = self.R.reshape(-1, order="F")
        arg[:n] = np.asarray(x0, dtype=float).reshape(n)
        arg[n:n_state] = np.asarray(p0, dtype=float).reshape(-1, order="F")
        self._pending = False  # a fused prediction not yet applied (its u is in the buffer)
        # The last fused call's result (its K, and its sigma while the state is unchanged).
        self._last_result: np.ndarray | None = None
        self._sigma_valid = False
        self._gain: np.ndarray | None = None

    @property
    def x(self) -> np.ndarray:
        """The estimate, shape (n,) (a copy)."""
        self._flush()
        return self._step.arg[: self._n].copy()

    @x.setter
    def x(self, value: Sequence[float] | np.ndarray) -> None:
        self._flush()
        self._sigma_valid = False
        self._step.arg[: self._n] = value

    @property
    def P(self) -> np.ndarray:
        """The estimate's covariance, shape (n, n) (a copy)."""
        self._flush()
        n = self._n
        return self._step.arg[n : self._n_state].reshape(n, n, order="F").copy()

    @P.setter
    def P(self, value: np.ndarray) -> None:
        self._flush()
        self._sigma_valid = False
        self._step.arg[self._n : self._n_state] = np.asarray(value, dtype=float).reshape(
            -1, order="F"
        )

    @property
    def gain(self) -> np.ndarray | None:
        """The last update's Kalman gain, shape (n, p); None before the first update."""
        res = self._last_result
        if self._gain is None and res is not None:
            n, p = self._n, self._model.p
            start = self._n_state
            return res[start : start + n * p].reshape(n, p, order="F").copy()
        return self._gain

    @property
    def sigma(self) -> np.ndarray:
        """1-sigma uncertainty of each state, ``sqrt(diag(P))``, shape (n,)."""
        res = self._last_result
        if self._sigma_valid and not self._pending and res is not None:
            return res[-self._n :].copy()
        return np.sqrt(np.diag(self.P))

    def predict(self, u: Sequence[float] | np.ndarray) -> None:
        """Advance the estimate by one step under the control ``u`` held constant.

        Fused: the prediction is applied with the next :meth:`update` (one CasADi call for
        both), or when :attr:`x` or :attr:`P` is read before it.
        """
        self._flush()
        if self.fused:
            self._step.arg[self._u_slice] = u
            self._pending = True
        else:
            self._predict_now(u)

    def _flush(self) -> None:
        """Apply a pending prediction on its own."""
        if self._pending:
            self._pending = False
            self._predict_now(self._step.arg[self._u_slice])

    def _predict_now(self, u: Sequence[float] | np.ndarray) -> None:
        n = self._n
        state = self._step.arg
        call = self._predict
        call.arg[:n] = state[:n]
        call.arg[n:] = u
        packed = call()
        F = packed[n:].reshape(n, n, order="F")  # CasADi stores column-major
        P = state[n : self._n_state].reshape(n, n, order="F")
        state[:n] = packed[:n]
        state[n : self._n_state] = (F @ P @ F.T + self.Q).reshape(-1, order="F")
        self._sigma_valid = False

    def update(self, z: Sequence[float] | np.ndarray) -> None:
        """Correct the estimate with the measurement ``z`` (shape (p,))."""
        if self.fused and self._update_fused(z):
            return
        self._flush()
        self._update_reference(z)

    def _update_fused(self, z: Sequence[float] | np.ndarray) -> bool:
        """One CasADi call: the pending prediction (if any) and the update; False if ``S`` is
        singular (the state is then untouched and the reference update decides)."""
        arg = self._step.arg
        call = self._step if self._pending else self._update
        arg[self._z_slice] = z
        res = call()
        if not np.isfinite(res).all():  # the solve of a singular S gives NaN or inf
            return False
        self._pending = False
        arg[: self._n_state] = res[: self._n_state]
        self._last_result = res  # each fused call has its own result buffer
        self._gain = None
        self._sigma_valid = True
        return True

    def _update_reference(self, z: Sequence[float] | np.ndarray) -> None:
        x, P = self.x, self.P
        linear_h = self._model.linear_h
        if linear_h is not None:
            H, h0 = linear_h
            z_hat = H @ x + h0
        else:
            z_sym, H_dm = self._model.measure(x)
            z_hat, H = np.asarray(z_sym).reshape(-1), np.asarray(H_dm)
        innovation = np.asarray(z, dtype=float) - z_hat
        S = H @ P @ H.T + self.R
        try:
            K = np.linalg.solve(S, H @ P).T  # P H^T S^-1, S and P symmetric
        except np.linalg.LinAlgError:
            # A channel measured perfectly (sigma 0) of a state known exactly (the start state,
            # sigma 0): S is singular there and that direction carries no information; the
            # pseudo-inverse ignores it and corrects the rest (docs/world.md, "EKF").
            K = (np.linalg.pinv(S, hermitian=True) @ (H @ P)).T
        joseph = np.eye(x.size) - K @ H
        self.x = x + K @ innovation
        self.P = joseph @ P @ joseph.T + K @ self.R @ K.T
        self._gain = K
        self._last_result = None

    def external_step(self) -> tuple[Path, str, np.ndarray, np.ndarray, slice, slice] | None:
        """What another engine needs to run :meth:`predict` + :meth:`update` with the same
        compiled code on this filter's own buffers (``starship_mj/sim/native.py``): ``(library,
        symbol, input buffer, output buffer, u slice, z slice)``; None when the fused step is
        not compiled (the virtual machine flies) or a prediction is pending.

        The engine writes ``u`` and ``z`` into the input, calls the symbol (CasADi's calling
        convention), and, when every output is finite, copies the output's head over the
        input's (the state); then :meth:`adopt_external_steps`.
        """
        if self._library is None or self._pending or not self.fused:
            return None
        return (
            self._library,
            self._model.step.name(),
            self._step.arg,
            self._step.res,
            self._u_slice,
            self._z_slice,
        )

    def adopt_external_steps(self) -> None:
        """After fused steps run elsewhere (:meth:`external_step`): the output buffer holds the
        last result, as after :meth:`update`."""
        self._pending = False
        self._last_result = self._step.res
        self._gain = None
        self._sigma_valid = True

    @property
    def state_size(self) -> int:
        """``n``: the filter's state size."""
        return self._n

    def step(self, u: Sequence[float] | np.ndarray, z: Sequence[float] | np.ndarray) -> np.ndarray:
        """Predict under ``u``, update with ``z``; returns the new estimate (shape (n,))."""
        self.predict(u)
        self.update(z)
        return self.x


def navigation_filter(
    rhs: Any,
    sensors: SensorModel,
    x0: Sequence[float] | np.ndarray,
    initial_sigma: Sequence[float],
    accel_psd: Sequence[float] = DEFAULT_ACCEL_PSD,
    gyro_bias_sigma_rad_s: float = 0.0,
    north_bias: NorthBias | None = None,
) -> ExtendedKalmanFilter:
    """The vehicle's navigation EKF at the sensor rate, with a gyro-bias state when it is uncertain.

    Parameters
    ----------
    rhs : casadi.Function
        The physics ``(x (6,), u (2,)) -> xdot (6,)``.
    sensors : SensorModel
        Rate and noise (``R = sensors.covariance()``).
    x0 : array, shape (6,)
        Initial estimate (the plan's start state).
    initial_sigma : sequence of 6 floats
        1-sigma of the initial estimate, SI units and radians.
    accel_psd : sequence of 3 floats
        Process noise, see :func:`white_acceleration_noise`; default :data:`DEFAULT_ACCEL_PSD`.
    gyro_bias_sigma_rad_s : float
        Prior 1-sigma of the gyro bias; > 0 adds the bias as a (constant) state estimated
        from the pitch and pitch-rate channels, the last one.
    north_bias : NorthBias, optional
        When ``rhs`` carries the north-acceleration bias (:func:`planned_navigation_rhs` with
        ``north_bias``): its prior 1-sigma and random-walk density.
    """
    dt = sensors.period_s
    estimate_bias = gyro_bias_sigma_rad_s > 0.0
    sigma0, x_init = list(initial_sigma), list(x0)
    if (north_bias is not None) != (rhs.size1_in(0) == NORTH_BIAS_STATE + 1):
        raise ValueError("the north bias's settings and the dynamics' bias state go together")
    if north_bias is not None:
        sigma0.append(north_bias.prior_sigma_m_s2)
        x_init.append(0.0)
    if estimate_bias:
        sigma0.append(gyro_bias_sigma_rad_s)
        x_init.append(0.0)
    model = with_gyro_bias(rhs) if estimate_bias else rhs
    return ExtendedKalmanFilter(
        model,
        dt,
        white_acceleration_noise(
            dt,
            accel_psd,
            0.0 if estimate_bias else None,
            None if north_bias is None else north_bias.walk_psd_m2_s5,
        ),
        sensors.covariance(),
        x_init,
        np.diag(np.square(sigma0)),
        measurement=navigation_measurement(len(x_init), estimate_bias),
    )
