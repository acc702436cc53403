"""The native loop's hand-over at the first instant (``starship_mj/sim/native.py``,
``_WorldInC.begin``): a flight that starts below the terminal switch height latches the switch
in Python's first instant; C must fly on from that latch, as Python does."""

from __future__ import annotations

import dataclasses

import pytest
from test_native import _assert_same_flight, _counting_updates, compiled_filter  # noqa: F401

import optimize
from starship_mj.scenario import resolve_scenario_arg
from starship_mj.sim import fly
from starship_mj.sim.tracking import SWITCH_HEIGHT_M

pytestmark = pytest.mark.usefixtures("c_compiler")  # conftest: skip, or fail in CI

# A realistic start upright, low and slow: the legs (about 20 m below the CM) begin under the
# switch height, so the terminal descent is due at t = 0.
LOW_START = {"altitude_m": 30.0, "v_up_m_s": -4.0, "pitch_deg": 0.0}


@pytest.mark.usefixtures("compiled_filter")  # the loop may run the filter from the first flight
def test_a_flight_that_starts_in_the_terminal_phase_flies_the_same_in_c(monkeypatch):
    realistic = resolve_scenario_arg("realistic")
    scenario = dataclasses.replace(
        realistic, initial=dataclasses.replace(realistic.initial, **LOW_START)
    )
    plan = optimize.solve(scenario)
    assert plan.success, plan.status
    assert plan.scenario.initial.altitude_m - plan.scenario.vehicle.cm_to_gimbal_m < SWITCH_HEIGHT_M
    python = fly(plan.trajectory, plan.scenario, "tracking", native=False)
    updates = _counting_updates(monkeypatch)
    native = fly(plan.trajectory, plan.scenario, "tracking", native=True)
    assert python.summary()["terminal_phase_start_s"] == 0.0
    assert updates == [0.0]  # Python's first instant; C flew the rest of the terminal phase
    _assert_same_flight(python, native)
