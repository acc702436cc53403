"""Vehicles other than the seed's fly their own plan: MuJoCo's vehicle is built from the scenario.

Before the model was built from the scenario, MuJoCo flew the seed's 50 m hull whatever the plan:
the 40 m vehicle below touched down 1.1 s early at 9.9 m/s and the 60 m one 0.9 s late at
8.8 m/s, both open loop ("hard_landing"); docs/vehicle.md has the table.
"""

from __future__ import annotations

import pytest

import optimize
from starship_mj.scenario import scenario_from_dict
from starship_mj.sim import fly

# The acceptance limit: open loop, the legs touch the ground within 0.05 s of the plan's t_f.
TOUCHDOWN_TIMING_S = 0.05
SEED_MASS_KG, SEED_INERTIA_KG_M2 = 181000.0, 3.7708e7


def variant(name: str, length_m: float, cm_to_gimbal_m: float, **final: float) -> dict:
    """The seed vehicle stretched to ``length_m``: mass with the length, inertia with m L^2."""
    k = length_m / 50.0
    return {
        "name": name,
        "vehicle": {
            "length_m": length_m,
            "cm_to_gimbal_m": cm_to_gimbal_m,
            "mass_kg": SEED_MASS_KG * k,
            "pitch_inertia_kg_m2": SEED_INERTIA_KG_M2 * k**3,
        },
        "final": dict(final),
    }


VARIANTS = {
    "short": variant("short", 40.0, 15.0, altitude_m=15.0),
    "long": variant("long", 60.0, 24.0),
}


@pytest.fixture(scope="module", params=sorted(VARIANTS))
def planned(request):
    scenario = scenario_from_dict(VARIANTS[request.param])
    solution = optimize.solve(scenario)
    assert solution.success, solution.status
    return solution.trajectory, solution.scenario


def test_open_loop_touches_down_at_the_plans_final_time_and_lands(planned):
    reference, scenario = planned
    flight = fly(reference, scenario, "open-loop", record=False)
    assert flight.landed, flight.detail
    assert abs(flight.touchdown_time_s - reference.t_final_s) < TOUCHDOWN_TIMING_S


def test_tracking_lands(planned):
    reference, scenario = planned
    flight = fly(reference, scenario, "tracking", record=False)
    assert flight.landed, flight.detail
