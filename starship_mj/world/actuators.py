"""Actuator dynamics between the controller's command and the engine (``docs/world.md``).

Each channel (throttle, gimbal) is, in this order:

1. a transport delay of ``latency_s`` (the command the actuator sees at ``t`` is the one the
   controller issued at ``t - latency_s``);
2. a first-order lag whose *derivative* is rate-limited:
   ``y' = clip((c - y) / tau, -rate_max, rate_max)``.

A large step therefore slews at ``rate_max`` until it is within ``rate_max * tau`` of the command,
then settles exponentially; a small one is a plain lag. A channel with a rate limit but no lag of
its own settles with :data:`RATE_LIMIT_LAG_S`, so its state equation stays continuous. The flown
value stays between its past and present commands, so the command's bounds (throttle range,
gimbal limit) hold for the flown value too.

Two forms of the same model:

- continuous time, for integrators that carry the flown values as states (``solve_ivp``, or RK4
  stages beside MuJoCo): :meth:`ActuatorModel.derivative` with the delayed command of a
  :class:`DelayLine`;
- exact, for piecewise-constant commands (a controller at a fixed rate): :class:`FlownActuators`
  gives the flown value at any ``t`` in closed form, so two engines that issue the same commands
  fly the same actuators bit for bit, with no extra states to integrate.
"""

from __future__ import annotations

import bisect
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from starship_mj.physics import FLOAT_OPS, Ops
from starship_mj.scenario import Actuators

# The lag (s) a rate-limited channel without a time constant of its own settles with: 3x the
# MuJoCo RK4 step (1/150 s), so RK4 integrates it stably (its limit is 2.8 steps).
RATE_LIMIT_LAG_S = 0.02
# Two event times closer than this (s) are the same instant: a command issued at t_k and delayed
# by one control period takes effect at the next control instant despite rounding.
TIME_EPS_S = 1e-9


@dataclass(frozen=True)
class ActuatorChannel:
    """One rate-limited first-order lag.

    Parameters
    ----------
    rate_max : float
        Slew-rate limit (units of the channel per s: rad/s for the gimbal, fraction of max thrust
        per s for the throttle); ``math.inf`` = unlimited.
    time_constant_s : float
        Lag time constant (s); 0 = none.
    """

    rate_max: float = math.inf
    time_constant_s: float = 0.0

    # Cached: evaluated at every actuator evaluation (the fields are frozen).
    @functools.cached_property
    def ideal(self) -> bool:
        """True when the flown value is the (delayed) command itself."""
        return math.isinf(self.rate_max) and self.time_constant_s == 0.0

    @functools.cached_property
    def lag_s(self) -> float:
        """Effective lag (s): the time constant, or :data:`RATE_LIMIT_LAG_S` for a pure rate limit."""
        if self.time_constant_s > 0.0 or math.isinf(self.rate_max):
            return self.time_constant_s
        return RATE_LIMIT_LAG_S

    def derivative(self, flown: float, command: float) -> float:
        """``y' = clip((c - y) / tau, -rate_max, rate_max)`` (units/s); 0 for an ideal channel."""
        if self.ideal:
            return 0.0
        rate = (command - flown) / self.lag_s
        return min(max(rate, -self.rate_max), self.rate_max)

    def advance(self, flown: float, command: float, dt_s: float) -> float:
        """The flown value ``dt_s`` (s, >= 0) later under a constant command: exact solution
        (:func:`lag_advance`; an ideal channel flies the command)."""
        if self.ideal:
            return command
        return lag_advance(flown, command, dt_s, self.rate_max, self.lag_s)


def lag_advance(
    flown: Any, command: Any, dt_s: Any, rate_max: Any, tau_s: Any, ops: Ops = FLOAT_OPS
) -> Any:
    """The flown value of a rate-limited lag (``rate_max``, ``tau_s`` > 0) ``dt_s`` (s, >= 0)
    after ``flown``, under a constant ``command``: the exact solution.

    Slew at ``rate_max`` while ``|c - y| > rate_max * tau``, then ``c - e exp(-t / tau)``.
    Written on the physics' backend (:class:`~starship_mj.physics.Ops`, both branches of each
    switch evaluated): the native flight's C is this function traced
    (``starship_mj/sim/native.py``), so the two engines fly one model.
    """
    error = command - flown
    direction = ops.where(error > 0.0, 1.0, -1.0)
    band = rate_max * tau_s  # inf for an unlimited rate: no slewing phase
    slewing = abs(error) > band
    rate = ops.where(slewing, rate_max, 1.0)  # finite where it slews (1.0: any finite value)
    slew_s = (abs(error) - band) / rate
    on_slope = flown + direction * rate * dt_s
    # The lag after the slew; held at 0 s where the slope is flown (so exp cannot overflow).
    after_s = ops.where(slewing, ops.fmax(dt_s - slew_s, 0.0), dt_s)
    settled = command - ops.where(slewing, direction * band, error) * ops.exp(-after_s / tau_s)
    return ops.where(slewing, ops.where(dt_s <= slew_s, on_slope, settled), settled)


@dataclass(frozen=True)
class ActuatorModel:
    """Throttle and gimbal channels behind one transport delay (the scenario's ``[actuators]``)."""

    throttle: ActuatorChannel = ActuatorChannel()
    gimbal: ActuatorChannel = ActuatorChannel()
    latency_s: float = 0.0

    @classmethod
    def from_section(cls, actuators: Actuators) -> ActuatorModel:
        """From ``[actuators]``: degrees become radians, a 0 rate limit becomes unlimited."""

        def rate(value: float) -> float:
            return math.inf if value == 0.0 else value

        return cls(
            throttle=ActuatorChannel(
                rate(actuators.throttle_rate_max_per_s), actuators.throttle_time_constant_s
            ),
            gimbal=ActuatorChannel(
                rate(math.radians(actuators.gimbal_rate_max_deg_s)),
                actuators.gimbal_time_constant_s,
            ),
            latency_s=actuators.latency_s,
        )

    @property
    def ideal(self) -> bool:
        """True when the engine flies the command unchanged and at once (the seed's world)."""
        return self.throttle.ideal and self.gimbal.ideal and self.latency_s == 0.0

    def derivative(
        self, flown: Sequence[float], delayed_command: Sequence[float]
    ) -> tuple[float, float]:
        """``d(throttle, gimbal_rad)/dt`` of the flown values toward the delayed command."""
        return (
            self.throttle.derivative(flown[0], delayed_command[0]),
            self.gimbal.derivative(flown[1], delayed_command[1]),
        )

    def advance(
        self, flown: Sequence[float], command: Sequence[float], dt_s: float
    ) -> tuple[float, float]:
        """The flown ``(throttle, gimbal_rad)`` ``dt_s`` later under a constant delayed command."""
        return (
            self.throttle.advance(flown[0], command[0], dt_s),
            self.gimbal.advance(flown[1], command[1], dt_s),
        )


class DelayLine:
    """Transport delay of a command sampled at the control rate (a zero-order hold, shifted).

    Parameters
    ----------
    latency_s : float
        Delay (s) from the controller's output to the actuator's input.
    initial : sequence of float
        What the actuator sees before the first command takes effect.
    """

    def __init__(self, latency_s: float, initial: Sequence[float]) -> None:
        self.latency_s = float(latency_s)
        self._effect_s: list[float] = []
        self._values: list[tuple[float, ...]] = []
        self._initial = tuple(float(v) for v in initial)

    def push(self, t_s: float, command: Sequence[float]) -> None:
        """Record the command issued at ``t_s`` (s); times must not decrease."""
        effect = t_s + self.latency_s
        if self._effect_s and effect < self._effect_s[-1]:
            raise ValueError(f"DelayLine.push: time {t_s} s is before the previous command")
        self._effect_s.append(effect)
        self._values.append(tuple(float(v) for v in command))

    def value(self, t_s: float) -> tuple[float, ...]:
        """The command in effect at the actuator input at ``t_s``: issued at or before ``t_s - latency_s``."""
        k = bisect.bisect_right(self._effect_s, t_s + TIME_EPS_S)
        return self._initial if k == 0 else self._values[k - 1]

    def next_change_s(self, t_s: float) -> float:
        """Time (s) of the first change of :meth:`value` after ``t_s``; ``inf`` if none is queued."""
        k = bisect.bisect_right(self._effect_s, t_s + TIME_EPS_S)
        return self._effect_s[k] if k < len(self._effect_s) else math.inf


class FlownActuators:
    """The flown ``(throttle, gimbal_rad)`` of a model driven by piecewise-constant commands, exact.

    The controller calls :meth:`command` at each of its updates; the engine's force callback calls
    :meth:`value` at any time (RK4 stages, ``solve_ivp`` steps), forward or backward within the
    flight so far. The flown path is the closed form of :meth:`ActuatorChannel.advance` between
    the instants the delayed commands take effect.

    Parameters
    ----------
    model : ActuatorModel
    initial : sequence of float
        ``(throttle, gimbal_rad)`` flown before the first command takes effect (usually the plan's
        control at ``t0_s``, the actuator at rest on it).
    t0_s : float
        Start time of the flight (s).
    """

    def __init__(self, model: ActuatorModel, initial: Sequence[float], t0_s: float = 0.0) -> None:
        self.model = model
        start = (float(initial[0]), float(initial[1]))
        # Segments: the time each delayed command takes effect, the flown value then, the command.
        self._start_s: list[float] = [t0_s]
        self._flown: list[tuple[float, float]] = [start]
        self._command: list[tuple[float, float]] = [start]
        # The last value() asked for: (t_s, pieces then, value). A control instant asks for the
        # same time two or three times (the law's replay, its rate window, the next command).
        self._last: tuple[float, int, tuple[float, float]] = (math.nan, 0, start)

    def command(self, t_s: float, command: Sequence[float]) -> None:
        """The controller's command ``(throttle, gimbal_rad)`` issued at ``t_s`` (non-decreasing)."""
        effect = t_s + self.model.latency_s
        if effect < self._start_s[-1] - TIME_EPS_S:
            raise ValueError(f"FlownActuators.command: time {t_s} s is before the previous command")
        flown = self.value(effect)
        self._start_s.append(effect)
        self._flown.append(flown)
        self._command.append((float(command[0]), float(command[1])))

    def value(self, t_s: float) -> tuple[float, float]:
        """Flown ``(throttle, gimbal_rad)`` at ``t_s`` (s)."""
        n = len(self._start_s)
        last_t, last_n, last = self._last
        if t_s == last_t and n == last_n:  # no piece added since: the same value
            return last
        k = bisect.bisect_right(self._start_s, t_s + TIME_EPS_S) - 1
        k = max(k, 0)
        dt = max(t_s - self._start_s[k], 0.0)
        value = self.model.advance(self._flown[k], self._command[k], dt)
        self._last = (t_s, n, value)
        return value

    def segment_at(self, t_s: float) -> tuple[float, tuple[float, float], tuple[float, float]]:
        """The piece in effect at ``t_s``: ``(start_s, flown at start, command)``.

        Until the next command takes effect the flown value is
        ``model.advance(flown, command, t - start_s)``.
        """
        k = max(bisect.bisect_right(self._start_s, t_s + TIME_EPS_S) - 1, 0)
        return self._start_s[k], self._flown[k], self._command[k]

    def segments(self) -> list[tuple[float, tuple[float, float], tuple[float, float]]]:
        """Every piece so far, as :meth:`segment_at` gives them, in time order."""
        return list(zip(self._start_s, self._flown, self._command, strict=True))

    def segments_since(
        self, first: int
    ) -> list[tuple[float, tuple[float, float], tuple[float, float]]]:
        """The pieces from index ``first`` on (:meth:`segments` without copying the older ones)."""
        return list(
            zip(self._start_s[first:], self._flown[first:], self._command[first:], strict=True)
        )

    def adopt(
        self,
        starts_s: Sequence[float],
        flown: Sequence[Sequence[float]],
        commands: Sequence[Sequence[float]],
    ) -> None:
        """Append pieces that another engine computed with :meth:`command`'s arithmetic (the C
        stepping loop, ``starship_mj/sim/native.py``): their start times, flown values at the
        start and commands, in time order after the last piece."""
        self._start_s.extend(float(t) for t in starts_s)
        self._flown.extend((float(a), float(b)) for a, b in flown)
        self._command.extend((float(a), float(b)) for a, b in commands)

    def commanded(self, t_s: float) -> tuple[float, float]:
        """The delayed command the actuators are moving toward at ``t_s``."""
        k = max(bisect.bisect_right(self._start_s, t_s + TIME_EPS_S) - 1, 0)
        return self._command[k]
