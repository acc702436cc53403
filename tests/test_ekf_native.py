"""The navigation filter's fused step compiled to C (world/ekf.py through starship_mj/cbuild.py):
bit for bit the CasADi virtual machine's, over a whole tracked flight, and only when it pays."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from starship_mj.scenario import resolve_scenario_arg
from starship_mj.sim import fly
from starship_mj.world import ekf
from starship_mj.world.build import build_world

pytestmark = pytest.mark.usefixtures("c_compiler")  # conftest: skip, or fail in CI


@pytest.fixture(scope="module")
def world(seed_solution):
    """The realistic world (wind, actuators, propellant, sensors) with a gyro bias to estimate."""
    realistic = resolve_scenario_arg("realistic")
    reference, scenario = seed_solution.trajectory, seed_solution.scenario
    sections = {s: getattr(realistic, s) for s in ("wind", "actuators", "propellant", "sensors")}
    sections["sensors"] = dataclasses.replace(realistic.sensors, gyro_bias_deg_s=0.02)
    return build_world(dataclasses.replace(scenario, **sections), reference.time_s, reference.state)


def _fly_with(seed_solution, world, compile_after: int, monkeypatch, folder):
    monkeypatch.setattr(ekf, "COMPILE_AFTER_FILTERS", compile_after)
    monkeypatch.setenv(ekf.CACHE_ENV, str(folder))
    ekf._FILTER_MODELS.clear()  # a fresh process: the model and its native step made anew
    result = fly(seed_solution.trajectory, seed_solution.scenario, "tracking", world=world)
    (model,) = ekf._FILTER_MODELS._items.values()
    return result, model.native


def test_the_compiled_step_flies_the_virtual_machines_estimates_bit_for_bit(
    seed_solution, world, monkeypatch, tmp_path
):
    vm, vm_native = _fly_with(seed_solution, world, 10**9, monkeypatch, tmp_path / "none")
    assert vm_native.call is None  # never compiled: the virtual machine flew
    compiled, native = _fly_with(seed_solution, world, 1, monkeypatch, tmp_path / "ekf")
    assert native.call is not None and len(list((tmp_path / "ekf").glob("ekf_step-*.so"))) == 1
    for name in ("estimate", "estimate_sigma", "qpos", "qvel", "command"):
        assert np.array_equal(getattr(compiled, name), getattr(vm, name)), name
    assert compiled.outcome == vm.outcome


def test_a_library_on_disk_is_used_from_the_first_filter_and_none_is_built_before_it_pays(
    seed_solution, world, monkeypatch, tmp_path
):
    folder = tmp_path / "ekf"
    _, native = _fly_with(seed_solution, world, 3, monkeypatch, folder)
    assert native.call is None and not folder.exists()  # one flight: no compile
    for _ in range(2):  # the third filter of the model compiles
        fly(seed_solution.trajectory, seed_solution.scenario, "tracking", world=world)
    assert native.call is not None and native.filters == 3
    _, again = _fly_with(seed_solution, world, 10**9, monkeypatch, folder)
    assert again.call is not None and again.filters == 1  # found on disk: no waiting


def test_without_a_compiler_or_switched_off_the_filter_keeps_the_virtual_machine(
    seed_solution, world, monkeypatch, tmp_path
):
    from starship_mj import cbuild

    monkeypatch.setattr(cbuild.shutil, "which", lambda _name: None)
    _, native = _fly_with(seed_solution, world, 1, monkeypatch, tmp_path / "ekf")
    assert native.call is None and native.failed
    monkeypatch.undo()
    monkeypatch.setenv(cbuild.DISABLE_ENV, "1")
    _, native = _fly_with(seed_solution, world, 1, monkeypatch, tmp_path / "ekf")
    assert native.call is None and not (tmp_path / "ekf").exists()


def test_a_cache_folder_that_cannot_be_written_keeps_the_virtual_machine(
    seed_solution, world, monkeypatch, tmp_path
):
    """The compiled step is only a faster equal: a cache path that is a file (mkdir fails, an
    OSError) must not stop the flight; the virtual machine flies it, and flies it the same."""
    reference, _ = _fly_with(seed_solution, world, 10**9, monkeypatch, tmp_path / "none")
    taken = tmp_path / "a-file"
    taken.write_text("not a folder")
    flown, native = _fly_with(seed_solution, world, 1, monkeypatch, taken / "ekf")
    assert native.call is None and native.failed
    assert np.array_equal(flown.estimate, reference.estimate)
