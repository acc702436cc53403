"""One flight's world, built once from the scenario and the reference path (``docs/world.md``).

The flight code's "build world" stage: :func:`build_world` turns the scenario's world sections into
the models the engines call, so no engine reads ``[wind]``, ``[actuators]`` or ``[sensors]`` itself.
A Monte Carlo run disperses the scenario first (wind speed, turbulence seed, gyro bias, ...), then
builds its world.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from starship_mj.layout import R_UP, V_NORTH, V_UP
from starship_mj.scenario import Propellant, Scenario
from starship_mj.world.actuators import ActuatorModel
from starship_mj.world.ekf import NorthBias
from starship_mj.world.sensors import SensorModel
from starship_mj.world.wind import AirspeedProfile, WindField

# The north-acceleration bias's prior 1-sigma (m/s^2) and random-walk density ((m/s^2)^2/s),
# tuned on realistic campaigns (seeds 11 and 12, 200 runs each; density 1.0 landed the same as
# 0.2): docs/world.md, "North-acceleration bias".
NORTH_BIAS = NorthBias(prior_sigma_m_s2=0.5, walk_psd_m2_s5=0.2)


@dataclass(frozen=True)
class World:
    """The world models of one flight.

    Attributes
    ----------
    wind : WindField
        ``wind.value(t, r_up) -> (w_up, w_north)`` for the aero term.
    actuators : ActuatorModel
        Feed it commands through :class:`~starship_mj.world.actuators.FlownActuators`.
    sensors : SensorModel
        Draw measurements with :class:`~starship_mj.world.sensors.SensorSuite`.
    filter : str
        ``"none"`` (the controller sees the measurements) or ``"ekf"``.
    propellant : Propellant
        ``isp_s > 0`` makes the flown mass a state; ``dry_mass_kg > 0`` ends a flight that
        reaches it with the engine out.
    sensor_seed : int
        Seed of the sensor noise (:class:`~starship_mj.world.sensors.SensorSuite`); Monte Carlo
        gives each run its own.
    gyro_bias_prior_rad_s : float
        The navigation filter's prior 1-sigma of the gyro bias (rad/s); > 0 makes the bias a
        filter state.
    north_bias : NorthBias or None
        How the navigation filter estimates a north-acceleration bias (a filter state); None:
        it does not.
    """

    wind: WindField
    actuators: ActuatorModel
    sensors: SensorModel
    filter: str
    propellant: Propellant = Propellant()
    sensor_seed: int = 0
    gyro_bias_prior_rad_s: float = 0.0
    north_bias: NorthBias | None = None

    @property
    def calm(self) -> bool:
        """True when the air is still everywhere (the seed's world)."""
        w = self.wind.wind
        return w.speed_m_s == 0.0 and w.turbulence == "none" and w.gust_m_s == 0.0

    @property
    def ideal(self) -> bool:
        """True when nothing differs from the first stage: calm, ideal actuators, exact state."""
        return (
            self.calm
            and self.actuators.ideal
            and self.sensors.perfect
            and self.filter == "none"
            and self.propellant.isp_s == 0.0
        )

    @property
    def navigating(self) -> bool:
        """True when the controller sees measurements or an estimate rather than the true state."""
        return not self.sensors.perfect or self.filter != "none"


def build_world(
    scenario: Scenario,
    reference_time_s: np.ndarray,
    reference_state: np.ndarray,
    sensor_seed: int | None = None,
) -> World:
    """The world of a flight of ``scenario`` along a reference path (usually the plan).

    Parameters
    ----------
    scenario : Scenario
        Its ``[wind] [actuators] [sensors]`` sections (the flight's, e.g. after ``--world``).
    reference_time_s : np.ndarray, shape (n,)
        Times of the reference path (s).
    reference_state : np.ndarray, shape (n, n_states)
        States on it (:mod:`starship_mj.layout`): the turbulence's frozen field follows it.
    sensor_seed : int, optional
        Seed of the sensor noise; default the scenario's only seed, ``[wind] seed``.

    The filter's gyro-bias prior is the scenario's gyro-bias dispersion (``[dispersions]
    gyro_bias_deg_s``) or, without one, the size of the fixed bias ``[sensors] gyro_bias_deg_s``.
    The EKF estimates a north-acceleration bias when the wind is uncertain (:func:`north_bias`).
    """
    state = np.asarray(reference_state, dtype=float)
    profile = AirspeedProfile.from_path(
        np.asarray(reference_time_s, dtype=float),
        state[:, R_UP],
        state[:, V_UP],
        state[:, V_NORTH],
        scenario.wind,
    )
    return World(
        wind=WindField(scenario.wind, profile),
        actuators=ActuatorModel.from_section(scenario.actuators),
        sensors=SensorModel.from_section(scenario.sensors),
        filter=scenario.sensors.filter,
        propellant=scenario.propellant,
        sensor_seed=scenario.wind.seed if sensor_seed is None else int(sensor_seed),
        gyro_bias_prior_rad_s=math.radians(
            scenario.dispersions.gyro_bias_deg_s or abs(scenario.sensors.gyro_bias_deg_s)
        ),
        north_bias=north_bias(scenario),
    )


def north_bias(scenario: Scenario) -> NorthBias | None:
    """The EKF's north-acceleration bias (:data:`NORTH_BIAS`) when the wind is uncertain, else None.

    Uncertain: a filter ``"ekf"`` and a dispersed wind speed, turbulence, or a wind the plan does
    not know. The bias stands for every unmodelled sideways push (the wind error, the aero
    scatter it cannot be told apart from: ``docs/world.md``, "North-acceleration bias"). A
    discrete gust alone does not switch it on: measured, the bias then loses landings
    (``docs/world.md``, "A gust alone").
    """
    w = scenario.wind
    unknown_wind = w.speed_m_s != 0.0 and not scenario.plan.knows_wind
    uncertain = scenario.dispersions.wind_speed_m_s > 0 or w.turbulence != "none" or unknown_wind
    return NORTH_BIAS if scenario.sensors.filter == "ekf" and uncertain else None
