"""Feedback designed on the plant augmented with the known actuator dynamics (``docs/tracking.md``,
"Actuator-aware tracking").

Between the controller and the engine sit, per channel, a transport delay ``L`` and a first-order
lag ``tau`` (:mod:`starship_mj.world.actuators`). A law designed on the bare plant acts
``L + tau + T/2`` late; one designed on the plant *with* those dynamics does not. The controller
knows its own past commands, so the extra states need no sensor: :class:`ActuatorMemory` replays
the commands through the same closed-form actuator model the flight uses.

The augmented discrete state at control instant ``t_k`` (period ``T``) is
``z_k = [x_k, y_k, c_{k-1}, ..., c_{k-m}]``: the plant state, the flown value of each lagged
channel, and the last ``m`` commands still in the delay line. With ``L = n T + f`` (``0 <= f < T``)
the actuator input over ``[t_k, t_k + f)`` is ``c_{k-n-1}`` and over ``[t_k + f, t_{k+1})`` it is
``c_{k-n}`` (``c_k`` itself when ``n = 0``), so ``m = n + 1`` if ``f > 0`` else ``n``. Over each
piece the continuous system ``[x; y]' = [[A, B_lag], [0, -1/tau]] [x; y] + [B_ideal; 1/tau] d``
is held (zero-order hold, :func:`zoh`), and the
pieces compose exactly.

The feedforward that makes the flown value follow the plan's control ``u(t)``: the lag's discrete
inverse ``c(t_k) = (u(t_k + L + T) - a u(t_k + L)) / (1 - a)``, ``a = exp(-T / tau)``, which gives
``y(t_k + L) = u(t_k + L)`` at every control instant for any delay (induction over ``k``); an ideal
channel gets ``u(t_k + L)``.

Rate limits: the flown lag is ``y' = clip((d - y) / tau, -r, r)``. A command is kept within
``r (tau + T)`` of the flown value where it takes effect: what the actuator can follow within one
period (:meth:`ActuatorMemory.rate_window`). The narrower window ``r tau`` that would keep the lag
linear throughout costs a third to a half of the slew authority when ``tau`` is near ``T`` and was
measured to lose most landings (``docs/tracking.md``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg

from starship_mj.world.actuators import ActuatorModel, FlownActuators

# A delay within this (s) of a whole number of control periods is that whole number.
DELAY_EPS_S = 1e-9


def zoh(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation of (a, b), batched over leading axes.

    ``Ad, Bd`` are blocks of ``expm([[A, B], [0, 0]] dt)`` (:func:`scipy.linalg.expm`, which takes
    the whole stack at once: ~5 ms for a 9 s reference at 50 Hz, against ~1 ms for the 12-term
    Taylor series this replaced; immaterial beside the ~20 ms design).
    """
    n, m = b.shape[-2:]
    aug = np.zeros((*a.shape[:-2], n + m, n + m))
    aug[..., :n, :n] = a
    aug[..., :n, n:] = b
    e = scipy.linalg.expm(aug * dt)
    return e[..., :n, :n], e[..., :n, n:]


def riccati_gains(
    ad: np.ndarray, bd: np.ndarray, q: np.ndarray, r: np.ndarray, p_final: np.ndarray
) -> np.ndarray:
    """Finite-horizon discrete LQR gains by the backward Riccati recursion.

    For ``x_{i+1} = Ad_i x_i + Bd_i u_i`` and cost ``sum(x'Qx + u'Ru) + x_n' P_n x_n``:
    ``K_i = (R + B'P B)^-1 B'P A`` and ``P <- Q + A'P (A - B K_i)``, from ``P_n = p_final`` back.

    Parameters
    ----------
    ad : ndarray, shape (n, nx, nx)
    bd : ndarray, shape (n, nx, nu)
    q : ndarray, shape (nx, nx)
    r : ndarray, shape (nu, nu)
    p_final : ndarray, shape (nx, nx)

    Returns
    -------
    ndarray, shape (n, nu, nx)
        ``K_i``: the optimal input is ``u_i = -K_i x_i``.
    """
    n, nx, nu = bd.shape
    gains = np.empty((n, nu, nx))
    p = p_final
    for i in range(n - 1, -1, -1):
        bt_p = bd[i].T @ p
        k = np.linalg.solve(r + bt_p @ bd[i], bt_p @ ad[i])
        gains[i] = k
        p = q + ad[i].T @ p @ (ad[i] - bd[i] @ k)
        p = 0.5 * (p + p.T)
    return gains


@dataclass(frozen=True)
class ActuatorPlant:
    """The known actuator dynamics of some input channels, at the control period.

    Attributes
    ----------
    lag_s : tuple of float
        Effective lag per channel (s; :attr:`~starship_mj.world.actuators.ActuatorChannel.lag_s`),
        0 for an ideal channel.
    rate_max : tuple of float
        Rate limit per channel (units/s), ``inf`` when unlimited.
    latency_s : float
        Transport delay (s), the same for every channel.
    period_s : float
        Control period ``T`` (s).
    """

    lag_s: tuple[float, ...]
    rate_max: tuple[float, ...]
    latency_s: float
    period_s: float

    @classmethod
    def from_model(cls, model: ActuatorModel, period_s: float) -> ActuatorPlant:
        """Throttle and gimbal channels of the world's actuator model."""
        channels = (model.throttle, model.gimbal)
        return cls(
            lag_s=tuple(c.lag_s for c in channels),
            rate_max=tuple(c.rate_max for c in channels),
            latency_s=float(model.latency_s),
            period_s=float(period_s),
        )

    def channel(self, j: int) -> ActuatorPlant:
        """The plant of input channel ``j`` alone."""
        return ActuatorPlant((self.lag_s[j],), (self.rate_max[j],), self.latency_s, self.period_s)

    @property
    def n_inputs(self) -> int:
        return len(self.lag_s)

    @property
    def lagged(self) -> tuple[int, ...]:
        """Channels with a lag state."""
        return tuple(j for j, tau in enumerate(self.lag_s) if tau > 0.0)

    @property
    def delay_split(self) -> tuple[int, float]:
        """``(n, f)`` with ``latency = n T + f``, ``0 <= f < T``."""
        n = math.floor(self.latency_s / self.period_s + DELAY_EPS_S / self.period_s)
        f = self.latency_s - n * self.period_s
        return n, (0.0 if abs(f) <= DELAY_EPS_S else f)

    @property
    def history(self) -> int:
        """``m``: past commands the augmented state holds (the delay's, and at least the last
        one when a rate is limited: the rate cost needs it)."""
        n, f = self.delay_split
        m = n + 1 if f > 0.0 else n
        return max(m, 1) if self.rate_limited else m

    @property
    def rate_limited(self) -> bool:
        return any(math.isfinite(r) for r in self.rate_max)

    def rate_weight(self) -> np.ndarray:
        """Diagonal weight (n_u,) of the command change per period: Bryson's rule with the
        largest change the rate limit allows, ``1 / (r T)^2`` (0 where unlimited)."""
        return np.array(
            [0.0 if math.isinf(r) else 1.0 / (r * self.period_s) ** 2 for r in self.rate_max]
        )

    def size(self, n_x: int) -> int:
        """Augmented state size for a plant of ``n_x`` states."""
        return n_x + len(self.lagged) + self.history * self.n_inputs


def _continuous(a: np.ndarray, b: np.ndarray, plant: ActuatorPlant) -> tuple[np.ndarray, ...]:
    """``[x; y]' = A_s [x; y] + B_s d`` with the lagged channels' flown values ``y`` as states."""
    lead = a.shape[:-2]
    n_x, n_u = a.shape[-1], plant.n_inputs
    lagged = plant.lagged
    n_s = n_x + len(lagged)
    a_s = np.zeros((*lead, n_s, n_s))
    b_s = np.zeros((*lead, n_s, n_u))
    a_s[..., :n_x, :n_x] = a
    for row, j in enumerate(lagged):
        a_s[..., :n_x, n_x + row] = b[..., :, j]
        a_s[..., n_x + row, n_x + row] = -1.0 / plant.lag_s[j]
        b_s[..., n_x + row, j] = 1.0 / plant.lag_s[j]
    for j in range(n_u):
        if j not in lagged:
            b_s[..., :n_x, j] = b[..., :, j]
    return a_s, b_s


def augmented_discrete(
    a: np.ndarray, b: np.ndarray, plant: ActuatorPlant
) -> tuple[np.ndarray, np.ndarray]:
    """Exact discrete ``z_{k+1} = Ad z_k + Bd c_k`` of the plant behind the actuators.

    Parameters
    ----------
    a : ndarray, shape (..., n_x, n_x)
        Continuous ``df/dx`` (batched over leading axes).
    b : ndarray, shape (..., n_x, n_u)
        Continuous ``df/du`` with respect to the *flown* inputs.
    plant : ActuatorPlant
        The ``n_u`` channels' lags and the delay.

    Returns
    -------
    Ad : ndarray, shape (..., n_z, n_z)
    Bd : ndarray, shape (..., n_z, n_u)
        ``n_z = plant.size(n_x)``; ``z = [x, y_lagged, c_{k-1}, ..., c_{k-m}]``.
    """
    a_s, b_s = _continuous(a, b, plant)
    lead, n_s, n_u = a_s.shape[:-2], a_s.shape[-1], plant.n_inputs
    n, f = plant.delay_split
    m = plant.history
    n_z = n_s + m * n_u
    # The held pieces of one period: (duration, which command: 0 = c_k, i = c_{k-i}).
    pieces = [(f, n + 1), (plant.period_s - f, n)] if f > 0.0 else [(plant.period_s, n)]
    phi = np.broadcast_to(np.eye(n_s), (*lead, n_s, n_s)).copy()
    gamma = {i: np.zeros((*lead, n_s, n_u)) for _, i in pieces}
    for duration, i in pieces:
        ad, bd = zoh(a_s, b_s, duration)
        phi = ad @ phi
        for key in gamma:
            gamma[key] = ad @ gamma[key]
        gamma[i] = gamma[i] + bd
    big_a = np.zeros((*lead, n_z, n_z))
    big_b = np.zeros((*lead, n_z, n_u))
    big_a[..., :n_s, :n_s] = phi
    for i, g in gamma.items():
        if i == 0:
            big_b[..., :n_s, :] += g
        else:
            col = n_s + (i - 1) * n_u
            big_a[..., :n_s, col : col + n_u] += g
    if m:
        big_b[..., n_s : n_s + n_u, :] = np.eye(n_u)  # the newest history slot is c_k
        for i in range(1, m):  # the others shift by one
            dst, src = n_s + i * n_u, n_s + (i - 1) * n_u
            big_a[..., dst : dst + n_u, src : src + n_u] = np.eye(n_u)
    return big_a, big_b


def command_reference(
    control_at: Callable[[np.ndarray], np.ndarray],
    times_s: np.ndarray,
    plant: ActuatorPlant,
    t_final_s: float,
) -> np.ndarray:
    """The commands at ``times_s`` that make the flown value follow ``control_at`` (n, n_u).

    A lagged channel gets the lag's discrete inverse, an ideal one the delayed-ahead control
    (module docstring); times past ``t_final_s`` read the control at ``t_final_s``.
    """
    t = np.asarray(times_s, dtype=float)
    period, latency = plant.period_s, plant.latency_s
    now = control_at(np.minimum(t + latency, t_final_s))
    ahead = control_at(np.minimum(t + latency + period, t_final_s))
    out = np.array(now, dtype=float)
    for j in plant.lagged:
        a = math.exp(-period / plant.lag_s[j])
        out[:, j] = (ahead[:, j] - a * now[:, j]) / (1.0 - a)
    return out


class ActuatorMemory:
    """What the controller knows of its actuators: its own commands, replayed through the model.

    Parameters
    ----------
    model : ActuatorModel
        The scenario's actuators (the flight's are the same unless a world file changes them).
    plant : ActuatorPlant
        The design's view of the same model (which channels are lagged, how many commands the
        delay holds).
    initial : sequence of float
        The flown ``(throttle, gimbal_rad)`` at rest before the flight: the plan's first control,
        also the value the delay line holds before the first command takes effect.
    """

    def __init__(self, model: ActuatorModel, plant: ActuatorPlant, initial: Sequence[float]):
        self.model = model
        self.plant = plant
        self.initial = (float(initial[0]), float(initial[1]))
        self.reset()

    def reset(self) -> None:
        """No command issued yet."""
        self.flown = FlownActuators(self.model, self.initial)
        self.history: list[tuple[float, float]] = [self.initial] * self.plant.history

    def augmentation(self, t_s: float) -> list[float]:
        """``[y_lagged..., c_{k-1}, ..., c_{k-m}]`` at control instant ``t_s`` (before ``c_k``)."""
        y = self.flown.value(t_s)
        out = [y[j] for j in self.plant.lagged]
        for c in self.history:
            out.extend(c)
        return out

    def channel_augmentation(self, t_s: float, j: int) -> list[float]:
        """:meth:`augmentation` of channel ``j`` alone (the single-input designs)."""
        out = [self.flown.value(t_s)[j]] if j in self.plant.lagged else []
        out.extend(c[j] for c in self.history)
        return out

    def rate_window(self, t_s: float, j: int) -> tuple[float, float]:
        """Bounds on channel ``j``'s command at ``t_s``: what its actuator follows in a period.

        ``flown(t + L) -+ rate_max (tau + T)``: the command takes effect at ``t + L``, where the
        flown value is already fixed by the commands issued before.
        """
        rate = self.plant.rate_max[j]
        tau = self.plant.lag_s[j]
        if math.isinf(rate) or tau == 0.0:
            return -math.inf, math.inf
        y = self.flown.value(t_s + self.plant.latency_s)[j]
        return window_bounds(y, rate, tau, self.plant.period_s)

    def issue(self, t_s: float, command: Sequence[float]) -> None:
        """Record the command issued at ``t_s``."""
        c = (float(command[0]), float(command[1]))
        self.flown.command(t_s, c)
        if self.history:
            self.history = [c, *self.history[:-1]]


def window_bounds(flown_ahead: Any, rate_max: Any, lag_s: Any, period_s: Any) -> tuple[Any, Any]:
    """The rate window around ``flown_ahead`` (the flown value where the command takes effect):
    ``y -+ rate_max (tau + T)`` (traced into the native flight's C, ``sm_window_bounds``)."""
    span = rate_max * (lag_s + period_s)
    return flown_ahead - span, flown_ahead + span


def rate_cost(
    n_z: int, plant: ActuatorPlant, scale: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The cost ``(c_k - c_{k-1})' W (c_k - c_{k-1})`` as ``(z' Qw z, c' Rw c, 2 z' N c)`` terms.

    ``W = scale * diag(plant.rate_weight())``; ``c_{k-1}`` is the first history slot of ``z``
    (columns ``n_z - m n_u`` onward). Returns ``(Qw, Rw, N)``, shapes (n_z, n_z), (n_u, n_u),
    (n_z, n_u).
    """
    n_u = plant.n_inputs
    w = scale * np.diag(plant.rate_weight())
    e = np.zeros((n_u, n_z))
    first = n_z - plant.history * n_u
    e[:, first : first + n_u] = np.eye(n_u)
    return e.T @ w @ e, w, -e.T @ w


def riccati_gains_cross(
    ad: np.ndarray,
    bd: np.ndarray,
    q: np.ndarray,
    r: np.ndarray,
    n_cross: np.ndarray,
    p_final: np.ndarray,
) -> np.ndarray:
    """Finite-horizon LQR gains with a cross term ``2 x' N u`` in the stage cost.

    The substitution ``u = v - R^-1 N' x`` removes it: the plain recursion
    (:func:`riccati_gains`) on ``A - B R^-1 N'`` and
    ``Q - N R^-1 N'`` gives ``K_v``, and ``K = K_v + R^-1 N'``.
    """
    shift = np.linalg.solve(r, n_cross.T)  # R^-1 N', (n_u, n_z)
    k_v = riccati_gains(ad - bd @ shift, bd, q - n_cross @ shift, r, p_final)
    return k_v + shift


def plan_reference(
    control_at: Callable[[np.ndarray], np.ndarray],
    times_s: np.ndarray,
    plant: ActuatorPlant,
    t_final_s: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The commands and the actuator part of ``z``'s reference that fly a plan from ``times_s``.

    For a plan that starts mid-flight (a re-plan): the reference command at each time
    (:func:`command_reference`), and the reference of ``[y_lagged..., c_{k-1}, ..., c_{k-m}]``:
    the plan's control for the flown values, the reference commands one, ..., ``m`` periods
    earlier for the history (times before the plan's start read its start).

    Returns
    -------
    c_ref : ndarray, shape (n, n_u)
    aug_ref : ndarray, shape (n, len(plant.lagged) + plant.history * n_u)
    """
    t = np.asarray(times_s, dtype=float)
    m, n_u = plant.history, plant.n_inputs
    back = t[None, :] - plant.period_s * np.arange(m + 1)[:, None]
    c_all = command_reference(control_at, np.maximum(back, 0.0).ravel(), plant, t_final_s)
    c_all = c_all.reshape(m + 1, t.size, n_u)
    u = control_at(np.minimum(t, t_final_s))
    cols = [u[:, j] for j in plant.lagged]
    cols += [c_all[slot + 1][:, j] for slot in range(m) for j in range(n_u)]
    aug = np.column_stack(cols) if cols else np.zeros((t.size, 0))
    return c_all[0], aug
