"""Shared fixtures."""

from __future__ import annotations

import pytest

from starship_mj.physics import VehicleParams, params_from_scenario
from starship_mj.scenario import Scenario, default_scenario


@pytest.fixture(scope="session")
def seed_scenario() -> Scenario:
    return default_scenario()


@pytest.fixture(scope="session")
def seed_params(seed_scenario: Scenario) -> VehicleParams:
    return params_from_scenario(seed_scenario)
