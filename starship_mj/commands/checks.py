"""Consistency checks shared by subcommands, run before any work (docs/reliability.md)."""

from __future__ import annotations

from starship_mj.errors import ScenarioError
from starship_mj.scenario import Scenario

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
    """Raise :class:`ScenarioError` unless the scenario's world can be flown at ``timestep_s``
    (:func:`starship_mj.sim.world_timing.check_world_timing`, imported only when a command
    checks: the simulator's modules stay out of ``--help``)."""
    from starship_mj.sim.world_timing import check_world_timing as check

    check(scenario, timestep_s)
