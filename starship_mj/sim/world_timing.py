"""Whether a scenario's world can be flown at a MuJoCo timestep, checked before any work.

Shared by the commands that fly many flights of one world (``montecarlo``, ``envelope``, ``run``,
through :func:`starship_mj.commands.checks.check_world_timing`) and the viewer's envelope, so a
world off the step grid is refused with the same line everywhere (docs/reliability.md).
"""

from __future__ import annotations

import dataclasses

from starship_mj.errors import ScenarioError
from starship_mj.scenario import Scenario, Wind
from starship_mj.sim.flight_world import timing_problem
from starship_mj.world.actuators import ActuatorModel
from starship_mj.world.build import World
from starship_mj.world.sensors import SensorModel
from starship_mj.world.wind import WindField


def check_world_timing(scenario: Scenario, timestep_s: float) -> None:
    """Raise :class:`ScenarioError` unless the scenario's world can be flown at ``timestep_s``.

    Commands through non-ideal actuators take effect on step boundaries, and measurements are
    taken on them (:func:`starship_mj.sim.flight_world.timing_problem`): otherwise every flight
    of a campaign would fail alike after the work. A gyro-bias dispersion makes the runs measure
    even when the nominal sensors are perfect, so it counts as sensing here.
    """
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
