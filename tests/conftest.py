"""Shared fixtures, and the BLAS threads of the whole test session (tests/blas_threads.py)."""

from __future__ import annotations

import os
import shutil

import blas_threads  # noqa: F401  (first: it sets the BLAS threads before anything loads NumPy)

# isort: split
import pytest
from quick_run import QUICK_RUN_KEY, QuickRun

from starship_mj.physics import VehicleParams, params_from_scenario
from starship_mj.scenario import Scenario, default_scenario


def pytest_collection_finish(session: pytest.Session) -> None:
    """Start the session's ``run --quick`` now if a collected test reads it (tests/quick_run.py):
    it runs on the second core while the suite runs on the first."""
    if session.config.option.collectonly:
        return
    if any("quick_run" in getattr(item, "fixturenames", ()) for item in session.items):
        session.config.stash[QUICK_RUN_KEY] = QuickRun.start()


def pytest_sessionfinish(session: pytest.Session) -> None:
    run = session.config.stash.get(QUICK_RUN_KEY, None)
    if run is not None:
        run.close()


# CI (.ci/run) installs a compiler and sets this: there a missing compiler fails the tests of the
# compiled paths instead of skipping them, so they are always checked against their references.
REQUIRE_CC_ENV = "STARSHIP_MJ_REQUIRE_CC"


@pytest.fixture
def c_compiler() -> None:
    """Skip (or, with ``STARSHIP_MJ_REQUIRE_CC=1``, fail) a test of compiled code without cc/gcc."""
    if shutil.which("cc") is None and shutil.which("gcc") is None:
        if os.environ.get(REQUIRE_CC_ENV) == "1":
            pytest.fail(f"{REQUIRE_CC_ENV}=1 but no C compiler (cc or gcc) on PATH")
        pytest.skip("no C compiler")


@pytest.fixture(scope="session")
def seed_scenario() -> Scenario:
    return default_scenario()


@pytest.fixture(scope="session")
def seed_params(seed_scenario: Scenario) -> VehicleParams:
    return params_from_scenario(seed_scenario)


@pytest.fixture(scope="session")
def seed_solution(seed_scenario: Scenario):
    """The default problem solved once per test session (100 nodes, ~0.3 s)."""
    import optimize

    solution = optimize.solve(seed_scenario)
    assert solution.success, solution.status
    return solution


@pytest.fixture(autouse=True)
def _work_in_a_temporary_folder(tmp_path, monkeypatch):
    """Run every test from its own temporary folder: MuJoCo writes warnings of deliberately broken
    flights to ./MUJOCO_LOG.TXT, and nothing a test does may litter the checkout."""
    monkeypatch.chdir(tmp_path)
