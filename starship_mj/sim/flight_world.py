"""The world inside a MuJoCo flight: actuators, propellant, sensors and navigation.

:func:`~starship_mj.sim.replay.fly` builds a :class:`FlightWorld` once per flight (its "build the
world" stage) from a :class:`~starship_mj.world.build.World`; the powered-flight loop then asks it
what the controller sees and what the engine flies. The models themselves live in
:mod:`starship_mj.world` (pure, engine-free); this module only wires them into the MuJoCo loop
(``docs/world.md``, "In the flights").

- **Actuators.** With ideal actuators the force callback applies the controller's command at
  every RK4 stage exactly as in the first stage (bit-identical). Otherwise the controller issues
  one command per control period (a digital flight computer's zero-order hold: in open loop, the
  plan's control at the control instant), :class:`~starship_mj.world.actuators.FlownActuators`
  delays and lags it, and the callback applies the *flown* value, evaluated in closed form at each
  stage time (:class:`ActuatorControl`). Piecewise-constant commands make the flown path exact, so
  ``solve_ivp`` can fly the same recorded commands bit for bit.
- **Propellant.** The world's ``isp_s`` becomes the flown vehicle's, which makes the mass a state
  integrated beside MuJoCo's RK4 (:class:`~starship_mj.sim.callback.ExtraStates`; MuJoCo's body
  keeps the initial mass and the callback scales the wrench by ``m0 / m`` and ``I0 / I``).
  Reaching ``dry_mass_kg`` cuts the engine: the outcome is ``engine_out``.
- **Sensors and navigation.** :class:`Navigation` samples the true state at the sensor rate
  (:class:`~starship_mj.world.sensors.SensorSuite`) and either hands the raw measurements to the
  controller (``filter = "none"``; the leg height is the radar reading) or runs the EKF on the ONE
  physics (``filter = "ekf"``; the leg height is computed from the estimate's altitude and pitch).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from starship_mj.layout import BASE_LAYOUT, BASE_SLICE, PHI, R_UP
from starship_mj.physics import G0_M_S2, VehicleParams, casadi_rhs_function
from starship_mj.planning import PlanModel
from starship_mj.sim.callback import StageControl, WindAt
from starship_mj.sim.model import lowest_point_m
from starship_mj.world.actuators import FlownActuators
from starship_mj.world.build import World
from starship_mj.world.ekf import (
    NORTH_BIAS_STATE,
    ExtendedKalmanFilter,
    navigation_filter,
    planned_navigation_rhs,
)
from starship_mj.world.sensors import SensorSuite

# Two rates "divide" when their ratio is an integer to this relative precision.
_RATIO_EPS = 1e-9


def steps_per_period(period_s: float, dt_s: float, what: str) -> int:
    """Whole RK4 steps in ``period_s``; ValueError naming ``what`` if ``dt_s`` does not divide it."""
    ratio = period_s / dt_s
    n = round(ratio)
    if n < 1 or abs(ratio - n) > _RATIO_EPS * ratio:
        raise ValueError(f"timestep {dt_s} s does not divide the {what} period {period_s} s")
    return n


def timing_problem(world: World, dt_s: float, control_period_s: float) -> str | None:
    """What in the world's timing a flight at RK4 step ``dt_s`` cannot fly, or None.

    Commands must take effect at step boundaries (:class:`ActuatorControl`): with non-ideal
    actuators the step must divide the control period and the latency; with sensors it must
    divide the sensor period.
    """
    checks = []
    if not world.actuators.ideal:
        checks.append((control_period_s, "control"))
        if world.actuators.latency_s > 0.0:
            checks.append((world.actuators.latency_s, "actuators.latency_s"))
    if world.navigating:
        checks.append((world.sensors.period_s, "sensor (1 / sensors.rate_hz)"))
    for period, what in checks:
        try:
            steps_per_period(period, dt_s, what)
        except ValueError as exc:
            return str(exc)
    return None


class ActuatorControl:
    """``control(t, x)`` for the force callback: the flown ``(throttle, gimbal_rad)`` at ``t``.

    :meth:`begin_step` fixes the actuators' piece in effect over the coming step (commands take
    effect at step boundaries: the control period and the latency are whole steps), so every RK4
    stage of the step, its end included, evaluates that piece's closed form -- exactly what an
    integrator that breaks at the effect times (``solve_ivp``) flies. ``cut`` switches the engine
    off (engine out, touchdown). ``last`` is the value of the latest call.
    """

    __slots__ = ("flown", "model", "cut", "last", "start_s", "at_start", "target")

    def __init__(self, flown: FlownActuators) -> None:
        self.flown = flown
        self.model = flown.model
        self.cut = False
        self.begin_step(0.0)
        self.last = self.at_start

    def begin_step(self, t_s: float) -> None:
        """The step starting at ``t_s`` flies the piece in effect at ``t_s``."""
        self.start_s, self.at_start, self.target = self.flown.segment_at(t_s)

    def __call__(self, t: float, x: Any) -> tuple[float, float]:
        if self.cut:
            out = (0.0, 0.0)
        else:
            out = self.model.advance(self.at_start, self.target, max(t - self.start_s, 0.0))
        self.last = out
        return out


class Navigation:
    """What the controller sees of the flown state: measurements at the sensor rate, raw or filtered.

    Parameters
    ----------
    world : World
        Its sensors, filter choice, sensor seed and gyro-bias prior.
    nominal : VehicleParams
        The vehicle the filter's model flies (the plan's: constant mass, still air).
    x0 : sequence of 6 floats
        The flown initial state (seed order, SI/rad): the filter starts on it (SPEC section 4:
        the start state is exact), with the sensor sigmas as its initial 1-sigma.
    dt_s : float
        The flight's RK4 step (s); it must divide the sensor period.
    foot_points : sequence of (x, z)
        The flown vehicle's feet (body frame), for the leg height of the estimated pose.
    planned : PlanModel, optional
        What the plan knows of the world: with its mass state the filter flies the mass the
        issued thrust leaves (``m' = -F_max throttle / (isp g0)``, integrated over each sensor
        period with the command held), and with its wind the steady shear
        (:func:`~starship_mj.world.ekf.planned_navigation_rhs`). None, or a plan that knows
        neither: ``nominal`` in still air.
    """

    def __init__(
        self,
        world: World,
        nominal: VehicleParams,
        x0: Any,
        dt_s: float,
        foot_points: Any,
        planned: PlanModel | None = None,
    ) -> None:
        model = world.sensors
        self.period_steps = steps_per_period(model.period_s, dt_s, "sensor")
        self.suite = SensorSuite(model, world.sensor_seed)
        self.foot_points = foot_points
        x_start = [float(v) for v in np.asarray(x0, dtype=float)[BASE_SLICE]]
        self.ekf: ExtendedKalmanFilter | None = None
        # The mass the filter flies (kg) and its flow per unit throttle (kg/s); None: constant.
        self.mass_kg: float | None = None
        self._mass_flow_kg_s = 0.0
        # The filter's north-acceleration bias (m/s^2) and its 1-sigma when it estimates one
        # (world.north_bias); None otherwise.
        self.north_bias_m_s2: float | None = None
        self.north_bias_sigma_m_s2: float | None = None
        if world.filter == "ekf":
            bias = world.north_bias
            if bias is not None or (
                planned is not None and (planned.has_mass or planned.wind is not None)
            ):
                params = nominal if planned is None else planned.params
                wind = None if planned is None else planned.wind
                rhs = planned_navigation_rhs(params, wind, bias is not None)
                if params.isp_s > 0:
                    self.mass_kg = params.mass_kg
                    self._mass_flow_kg_s = params.max_thrust_n / (params.isp_s * G0_M_S2)
            else:
                rhs = casadi_rhs_function(nominal)
            self.ekf = navigation_filter(
                rhs,
                model,
                x_start,
                model.sigma,
                gyro_bias_sigma_rad_s=world.gyro_bias_prior_rad_s,
                north_bias=bias,
            )
            if bias is not None:
                self.north_bias_m_s2 = 0.0
                self.north_bias_sigma_m_s2 = bias.prior_sigma_m_s2
        self.estimate: tuple[float, ...] = tuple(x_start)
        self.sigma: tuple[float, ...] = tuple(model.sigma)
        self.leg_height_m: float | None = None

    def sample(
        self, k_step: int, state: tuple[float, ...], leg_height_m: float, command: Any
    ) -> None:
        """Measure the true ``state`` (seed order) at step ``k_step`` (a sensor instant).

        ``command`` is the controller's last command ``(throttle, gimbal_rad)``, the control the
        filter predicts with over the past sensor period.
        """
        j = k_step // self.period_steps
        m = self.suite.measure(j, np.asarray(state), leg_height_m)
        ekf = self.ekf
        if ekf is None:
            self.estimate = tuple(m.z.tolist())
            self.leg_height_m = m.leg_height_m
            return
        if j > 0:
            if self.mass_kg is None:
                ekf.predict(command)
            else:
                ekf.predict((command[0], command[1], self.mass_kg))
                self.mass_kg = planned_mass_after(
                    self.mass_kg, self._mass_flow_kg_s, command[0], self.suite.model.period_s
                )
        ekf.update(m.z)
        full = ekf.x.tolist()
        x = full[BASE_SLICE]
        self.estimate = tuple(x)
        sigma = ekf.sigma.tolist()
        self.sigma = tuple(sigma[BASE_SLICE])
        if self.north_bias_m_s2 is not None:
            self.north_bias_m_s2 = full[NORTH_BIAS_STATE]
            self.north_bias_sigma_m_s2 = sigma[NORTH_BIAS_STATE]
        self.leg_height_m = lowest_point_m(x[R_UP], x[PHI], self.foot_points)

    @property
    def gyro_bias_estimate_rad_s(self) -> float | None:
        """The filter's gyro-bias estimate (rad/s), when the bias is one of its states."""
        ekf = self.ekf
        extra = 0 if self.north_bias_m_s2 is None else 1
        if ekf is None or ekf.x.size <= len(self.estimate) + extra:
            return None
        return float(ekf.x[-1])


def planned_mass_after(mass_kg: Any, flow_kg_s: Any, throttle: Any, period_s: Any) -> Any:
    """The filter's planned mass one sensor period on, the throttle held: ``m - m' T`` (traced
    into the native flight's C, ``sm_mass_after``)."""
    return mass_kg - flow_kg_s * throttle * period_s


@dataclass
class FlightWorld:
    """One flight's world, wired for the MuJoCo loop (the product of the "build world" stage).

    Attributes
    ----------
    world : World
        The models (the flight's, possibly dispersed).
    wind : callable or None
        ``wind(t, r_up) -> (w_up, w_north)`` for the callback; None in still air (no cost).
    actuators : ActuatorControl or None
        The callback's control law when the actuators are not ideal; None: the stage control.
    commands : StageControl or None
        The command former at control instants (the plan's control at each instant, plus the
        controller's correction, saturated) when ``actuators`` is set.
    navigation : Navigation or None
        None when the controller sees the true state (perfect sensors, no filter).
    dry_mass_kg : float
        The engine cuts out when the flown mass reaches it (0: never).
    """

    world: World
    wind: WindAt | None
    actuators: ActuatorControl | None
    commands: StageControl | None
    navigation: Navigation | None
    dry_mass_kg: float


def with_propellant(flown: VehicleParams, world: World) -> VehicleParams:
    """The flown vehicle with the world's Isp (a mass state) when the world has one."""
    isp_s = world.propellant.isp_s
    return dataclasses.replace(flown, isp_s=isp_s) if isp_s > 0 else flown


def wind_function(world: World) -> WindAt | None:
    """The world's wind as the callback's function; None in still air."""
    return None if world.calm else world.wind.value


def command_feedforward(reference: Any, period_s: float) -> tuple[list[float], list[float]]:
    """The plan's ``(throttle, gimbal)`` at the control instants ``j * period_s`` before ``t_f``.

    What a digital controller commands in open loop; past the plan's end the command is 0.
    """
    n = max(1, math.ceil(reference.t_final_s / period_s - 1e-9))
    u = reference.control_at(np.arange(n) * period_s)
    return u[:, 0].tolist(), u[:, 1].tolist()


def estimation_summary(
    true_states: np.ndarray, estimates: np.ndarray, sigmas: np.ndarray
) -> dict[str, Any]:
    """Estimation error (estimate - true) per channel: RMS and max |.|, and the mean 1-sigma.

    Arrays (n, 6) in seed order, SI/rad; the angles are reported in degrees.
    """
    err = np.asarray(estimates, dtype=float) - np.asarray(true_states, dtype=float)[:, BASE_SLICE]
    out: dict[str, Any] = {"samples": int(err.shape[0]), "channels": {}}
    for i, (name, unit) in enumerate(zip(BASE_LAYOUT.names, BASE_LAYOUT.units, strict=True)):
        f, shown = (180.0 / math.pi, unit.replace("rad", "deg")) if "rad" in unit else (1.0, unit)
        e = err[:, i] * f
        out["channels"][name] = {
            "unit": shown,
            "rms_error": float(np.sqrt(np.mean(e * e))),
            "max_abs_error": float(np.max(np.abs(e))),
            "mean_sigma": float(np.mean(sigmas[:, i]) * f),
        }
    return out
