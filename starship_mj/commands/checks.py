"""Consistency checks shared by subcommands, run before any work (docs/reliability.md)."""

from __future__ import annotations

import dataclasses

from starship_mj.errors import ScenarioError
from starship_mj.scenario import Scenario, Wind

# Relative slack on "the timestep divides the control period" (floating-point division).
DIVIDES_RTOL = 1e-9
# The slowest tracking update accepted (Hz): a layer that corrects less than once a second cannot
# follow a landing that lasts about 20 s (the default is 50 Hz).
MIN_CONTROL_RATE_HZ = 1.0


def check_control_period(scenario: Scenario, timestep_s: float, flag: str) -> None:
    """Raise :class:`ScenarioError` unless ``timestep_s`` divides the tracking control period.

    The tracking layer updates its command every ``1 / tracking.control_rate_hz`` seconds, on a
    MuJoCo step boundary; a period that is not a whole number of steps cannot be flown.
    """
    rate_hz = scenario.tracking.control_rate_hz
    if rate_hz < MIN_CONTROL_RATE_HZ:
        raise ScenarioError(
            f"tracking.control_rate_hz: must be >= {MIN_CONTROL_RATE_HZ:g} Hz, got {rate_hz:g}"
        )
    period_s = 1.0 / rate_hz
    ratio = period_s / timestep_s
    if round(ratio) < 1 or abs(ratio - round(ratio)) > DIVIDES_RTOL * ratio:
        raise ScenarioError(
            f"{flag}: the timestep {timestep_s:g} s does not divide the control period "
            f"{period_s:g} s (tracking.control_rate_hz = {rate_hz:g})"
        )


def check_world_timing(scenario: Scenario, timestep_s: float) -> None:
    """Raise :class:`ScenarioError` unless the scenario's world can be flown at ``timestep_s``.

    Commands through non-ideal actuators take effect on step boundaries, and measurements are
    taken on them (:func:`starship_mj.sim.flight_world.timing_problem`): otherwise every flight
    of a campaign would fail alike after the work. A gyro-bias dispersion makes the runs measure
    even when the nominal sensors are perfect, so it counts as sensing here.
    """
    from starship_mj.sim.flight_world import timing_problem
    from starship_mj.world.actuators import ActuatorModel
    from starship_mj.world.build import World
    from starship_mj.world.sensors import SensorModel
    from starship_mj.world.wind import WindField

    sensors = scenario.sensors
    if scenario.dispersions.gyro_bias_deg_s > 0 and sensors.gyro_bias_deg_s == 0:
        sensors = dataclasses.replace(sensors, gyro_bias_deg_s=scenario.dispersions.gyro_bias_deg_s)
    world = World(
        wind=WindField(Wind()),  # the wind has no timing of its own
        actuators=ActuatorModel.from_section(scenario.actuators),
        sensors=SensorModel.from_section(sensors),
        filter=sensors.filter,
        propellant=scenario.propellant,
    )
    problem = timing_problem(world, timestep_s, 1.0 / scenario.tracking.control_rate_hz)
    if problem is not None:
        raise ScenarioError(f"{problem} (the flights' MuJoCo timestep)")
