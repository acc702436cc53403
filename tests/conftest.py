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


def _reads_the_quick_run(item: pytest.Item) -> bool:
    return "quick_run" in getattr(item, "fixturenames", ())


def _is_xdist_worker(config: pytest.Config) -> bool:
    return hasattr(config, "workerinput")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """With pytest-xdist (the README's ``-n auto --dist loadgroup``), keep together on one worker
    the tests that share one costly piece of work (:func:`xdist_group`)."""
    if not config.pluginmanager.hasplugin("xdist"):
        return
    for item in items:
        group = xdist_group(item)
        if group is not None:
            item.add_marker(pytest.mark.xdist_group(group))


def pytest_collection_finish(session: pytest.Session) -> None:
    """Start the session's ``run --quick`` now if a collected test reads it (tests/quick_run.py):
    it runs on the second core while the suite runs on the first. An xdist worker does not: every
    worker collects every test, and only the one that gets the quick run's group starts it, when
    its first test asks (tests/test_run.py)."""
    if session.config.option.collectonly or _is_xdist_worker(session.config):
        return
    if any(_reads_the_quick_run(item) for item in session.items):
        session.config.stash[QUICK_RUN_KEY] = QuickRun.start()


def pytest_sessionfinish(session: pytest.Session) -> None:
    run = session.config.stash.get(QUICK_RUN_KEY, None)
    if run is not None:
        run.close()


# Tests that share one costly piece of work, run on one xdist worker (with ``--dist loadgroup``;
# without it the marks do nothing and each worker pays its own share). Every other test is
# scheduled alone. The quick run is the suite's largest piece of work; its group is scheduled
# among the first (xdist sends the largest groups first), so it runs beside the rest of the suite.
QUICK_RUN_GROUP = "quick_run"
# Modules whose module-scoped fixture costs about half a CPU-second or more (measured with
# ``--setup-only --durations``): split over two workers, each would build it.
XDIST_GROUPS = {
    "test_clearance.py": "three plans from a diving start, ~6 CPU-s",
    "test_wind.py": "long turbulence records for the spectra, ~1.6 CPU-s",
    "test_guidance.py": "two MPC flights, ~1 CPU-s",
    "test_faults.py": "a solution folder with verify and Monte Carlo outputs, ~0.7 CPU-s",
    "test_montecarlo.py": "the one-worker reference campaign, ~0.4 CPU-s",
    "test_push.py": "the realistic plan and its tracking design, ~1.5 CPU-s",
}


def xdist_group(item: pytest.Item) -> str | None:
    """The xdist group of a test, or None (scheduled alone)."""
    if _reads_the_quick_run(item):
        return QUICK_RUN_GROUP
    module = item.path.name
    return module if module in XDIST_GROUPS else None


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
