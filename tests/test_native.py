"""The native (C) flight against the Python reference: the same flights, sample for sample.

Both paths perform the same IEEE operations in the same order (``starship_mj/sim/native.py``),
so the comparison is exact: equality, not a tolerance.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

import optimize
from starship_mj import cbuild
from starship_mj import montecarlo as mc
from starship_mj.campaign_world import draw_world
from starship_mj.errors import EnvironmentFailure
from starship_mj.physics import FLOAT_OPS
from starship_mj.scenario import resolve_scenario_arg
from starship_mj.sim import fly
from starship_mj.sim import native as native_module
from starship_mj.sim.callback import CallbackHandle
from starship_mj.world import actuators as actuator_models
from starship_mj.world import ekf as ekf_module
from starship_mj.world import wind as wind_models
from starship_mj.world.build import build_world

pytestmark = pytest.mark.usefixtures("c_compiler")  # conftest: skip, or fail in CI


ARRAYS = ("time_s", "qpos", "qvel", "throttle", "gimbal_rad")
WORLD_ARRAYS = ("command", "wind_m_s", "mass_kg", "estimate", "estimate_sigma")


@pytest.fixture(scope="module")
def realistic_solution():
    solution = optimize.solve(resolve_scenario_arg("realistic"))
    assert solution.success, solution.status
    return solution


def _assert_same_flight(python, native):
    assert native.outcome == python.outcome
    assert native.n_steps == python.n_steps
    assert native.touchdown_state == python.touchdown_state
    assert native.summary() | {"wall_s": 0, "powered_wall_s": 0} == python.summary() | {
        "wall_s": 0,
        "powered_wall_s": 0,
    }
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(native, name), getattr(python, name), err_msg=name)
    python_world, native_world = python.world_arrays(), native.world_arrays()
    assert python_world.keys() == native_world.keys()
    for name in python_world:
        np.testing.assert_array_equal(native_world[name], python_world[name], err_msg=name)


@pytest.mark.parametrize("mode", ["open-loop", "tracking"])
def test_the_seed_flies_the_same_in_c_and_in_python(seed_solution, mode):
    ref, scenario = seed_solution.trajectory, seed_solution.scenario
    python = fly(ref, scenario, mode, native=False)
    native = fly(ref, scenario, mode, native=True)
    _assert_same_flight(python, native)
    assert python.landed


def test_a_dispersed_realistic_world_flies_the_same_in_c_and_in_python(realistic_solution):
    """Wind (shear, turbulence, gust), actuators (lag, rate limit, delay), propellant and the
    EKF; a dispersed vehicle (mass, thrust, aero columns, CM offset) and world."""
    ref, scenario = realistic_solution.trajectory, realistic_solution.scenario
    ctx = mc._context(mc.make_payload(ref, scenario))
    vehicle = mc.draw_dispersions(scenario.dispersions, 7, 3)
    world_draws = draw_world(scenario.dispersions, 7, 3, mc.TRUNCATION_SIGMA)
    for row, world_row in zip(vehicle, world_draws, strict=True):
        x0, flown, offset = mc.dispersed_case(ctx.nominal_state, ctx.params, row)
        world = ctx.world_for(world_row)
        kw = {"initial_state": x0, "flown_params": flown, "cm_offset_m": offset, "world": world}
        for mode in ("open-loop", "tracking"):
            python = fly(ref, scenario, mode, native=False, **kw)
            native = fly(ref, scenario, mode, native=True, **kw)
            _assert_same_flight(python, native)


def test_engine_out_is_the_same_step_in_c_and_in_python(realistic_solution):
    ref, scenario = realistic_solution.trajectory, realistic_solution.scenario
    ctx = mc._context(mc.make_payload(ref, scenario))
    world = ctx.world_for(draw_world(scenario.dispersions, 3, 1, mc.TRUNCATION_SIGMA)[0])
    # Little propellant: the engine cuts out mid-flight.
    mass_kg = ctx.params.mass_kg
    propellant = dataclasses.replace(world.propellant, dry_mass_kg=0.97 * mass_kg)
    world = dataclasses.replace(world, propellant=propellant)
    python = fly(ref, scenario, "tracking", world=world, native=False)
    native = fly(ref, scenario, "tracking", world=world, native=True)
    assert python.outcome == "engine_out"
    _assert_same_flight(python, native)


def test_the_vehicle_free_text_is_traced_once_per_state_of_its_python(monkeypatch):
    """The laws' and the world models' C (native._vehicle_free_text) is kept per process, and
    an edit of the Python it is traced from, even of a helper the traced function calls (the
    gust inside the wind), traces it again; undone, the first text is back."""
    first = native_module._vehicle_free_text()
    assert native_module._vehicle_free_text() is first  # no second trace
    gust = wind_models.one_minus_cos_gust_m_s

    def sharper_gust(t_s, gust_m_s, start_s, length_s, ops=FLOAT_OPS):
        return gust(t_s, gust_m_s, start_s, 0.5 * length_s, ops)

    with monkeypatch.context() as edit:
        edit.setattr(wind_models, "one_minus_cos_gust_m_s", sharper_gust)
        edited = native_module._vehicle_free_text()
        assert edited != first and "sm_air_velocity" in edited
        assert native_module._vehicle_free_text() is edited
    again = native_module._vehicle_free_text()
    assert again == first and again is not edited


def test_an_edit_of_the_actuator_and_wind_models_reaches_the_native_flight(
    realistic_solution, monkeypatch
):
    """The C of the actuators' lag and of the wind is generated from the Python when the
    flight's text is made: edited models (here a slower lag, a wind 25 % stronger) fly the same
    in C as in Python, and differently from the unedited ones."""
    ref, scenario = realistic_solution.trajectory, realistic_solution.scenario
    ctx = mc._context(mc.make_payload(ref, scenario))
    world = ctx.world_for(draw_world(scenario.dispersions, 5, 1, mc.TRUNCATION_SIGMA)[0])
    unedited = fly(ref, scenario, "open-loop", world=world, native=True)
    lag, air = actuator_models.lag_advance, wind_models.air_velocity_m_s

    def slower_lag(flown, command, dt_s, rate_max, tau_s, ops=FLOAT_OPS):
        return lag(flown, command, dt_s, 0.5 * rate_max, 1.5 * tau_s, ops)

    def stronger_wind(t_s, up, speed, h_ref, exponent, gust, start, length, w, u, ops=FLOAT_OPS):
        w_up, w_north = air(t_s, up, speed, h_ref, exponent, gust, start, length, w, u, ops)
        return w_up, 1.25 * w_north

    monkeypatch.setattr(actuator_models, "lag_advance", slower_lag)
    monkeypatch.setattr(wind_models, "air_velocity_m_s", stronger_wind)
    monkeypatch.setattr(native_module, "_SOURCES", {})  # the texts made before the edit
    python = fly(ref, scenario, "open-loop", world=world, native=False)
    native = fly(ref, scenario, "open-loop", world=world, native=True)
    _assert_same_flight(python, native)
    assert not np.array_equal(native.throttle, unedited.throttle)
    assert not np.array_equal(
        native.world_arrays()["wind_m_s"], unedited.world_arrays()["wind_m_s"]
    )


def _counting_updates(monkeypatch):
    from starship_mj.sim.tracking import TrackingController

    calls = []
    original = TrackingController.update

    def update(self, t, x, height_m=None):
        calls.append(t)
        return original(self, t, x, height_m)

    monkeypatch.setattr(TrackingController, "update", update)
    return calls


def test_the_tracking_law_runs_in_c_and_flies_the_same(
    seed_solution, realistic_solution, monkeypatch
):
    """Dispersed seed vehicles on the true state: the native loop runs the tracking law itself
    (TVLQR, switch, terminal descent), and every array is the Python path's; so is an engine out
    (propellant only, ideal actuators, no sensors)."""
    ref, scenario = seed_solution.trajectory, seed_solution.scenario
    ctx = mc._context(mc.make_payload(ref, scenario))
    calls = _counting_updates(monkeypatch)
    for row in mc.draw_dispersions(scenario.dispersions, 11, 3):
        x0, flown, offset = mc.dispersed_case(ctx.nominal_state, ctx.params, row)
        kw = {"initial_state": x0, "flown_params": flown, "cm_offset_m": offset}
        python = fly(ref, scenario, "tracking", native=False, **kw)
        python_instants = list(calls)
        native = fly(ref, scenario, "tracking", native=True, **kw)
        native_instants = calls[len(python_instants) :]
        calls.clear()
        _assert_same_flight(python, native)
        # Python saw the first instant only: C ran the TVLQR and the terminal descent (the
        # nominal vehicle's own; its switch instant is the summary's, compared above).
        assert python.summary()["terminal_phase_start_s"] is not None
        assert native_instants == [0.0] and len(python_instants) > 100
    # A flight that starts below the switch height: Python's first instant latches it.
    low = ref.state[int(0.93 * len(ref.time_s))]
    python = fly(ref, scenario, "tracking", native=False, initial_state=low)
    native = fly(ref, scenario, "tracking", native=True, initial_state=low)
    calls.clear()
    assert python.summary()["terminal_phase_start_s"] == 0.0
    _assert_same_flight(python, native)
    rref, rscenario = realistic_solution.trajectory, realistic_solution.scenario
    # The realistic plan (a mass state, a steady wind) on the true state, ideal actuators: the
    # TVLQR runs in C, the terminal law (wind trim, planned mass) in Python from its switch on.
    calm = dataclasses.replace(
        rscenario, actuators=scenario.actuators, sensors=scenario.sensors
    )  # fmt: skip
    on_truth = build_world(calm, rref.time_s, rref.state)
    assert on_truth.filter != "ekf" and on_truth.actuators.ideal
    python = fly(rref, calm, "tracking", world=on_truth, native=False)
    python_instants = list(calls)
    native = fly(rref, calm, "tracking", world=on_truth, native=True)
    native_instants = calls[len(python_instants) :]
    calls.clear()
    _assert_same_flight(python, native)
    switch_s = python.summary()["terminal_phase_start_s"]
    assert native_instants == [t for t in python_instants if t == 0.0 or t >= switch_s]
    assert len(native_instants) < len(python_instants)
    world = mc._context(mc.make_payload(rref, rscenario)).world_for(
        draw_world(rscenario.dispersions, 3, 1, mc.TRUNCATION_SIGMA)[0]
    )
    propellant = dataclasses.replace(world.propellant, dry_mass_kg=0.97 * ctx.params.mass_kg)
    ideal = dataclasses.replace(scenario, propellant=propellant)
    only_propellant = build_world(ideal, ref.time_s, ref.state)
    python = fly(ref, scenario, "tracking", world=only_propellant, native=False)
    native = fly(ref, scenario, "tracking", world=only_propellant, native=True)
    assert python.outcome == "engine_out"
    _assert_same_flight(python, native)


def test_a_campaign_is_the_same_in_c_and_in_python(seed_solution):
    ref, scenario = seed_solution.trajectory, seed_solution.scenario
    runs = {}
    for native in (False, True):
        runs[native] = mc.run_campaign(
            ref, scenario, 6, seed=0, workers=1, progress=False,
            flight_options={"native": native},
        )  # fmt: skip
    assert runs[True].touchdowns == runs[False].touchdowns


def test_vehicles_of_equal_signs_share_one_compiled_text(seed_params):
    # The generated text is cached by the parameters' signs; the physics' parameter tests must
    # decide alike for every vehicle of equal signs, else the cache would fly a wrong structure.
    rng = np.random.default_rng(1)
    texts = set()
    for _ in range(4):
        k = 1.0 + 0.2 * rng.random(4)
        vehicle = dataclasses.replace(
            seed_params,
            mass_kg=seed_params.mass_kg * k[0],
            max_thrust_n=seed_params.max_thrust_n * k[1],
            aero=seed_params.aero.scaled(k[2], k[3], k[2]),
        )
        texts.add(native_module._build_source(vehicle, 0.1 + rng.random(), wind=True))
    assert len(texts) == 1
    assert native_module._build_source(seed_params, 0.0, wind=True) not in texts


def test_without_a_compiler_flights_fall_back_to_python(seed_solution, monkeypatch):
    ref, scenario = seed_solution.trajectory, seed_solution.scenario
    monkeypatch.setattr(native_module, "_LIBS", {})
    monkeypatch.setattr(native_module, "_UNAVAILABLE", [])
    monkeypatch.setattr(cbuild.shutil, "which", lambda name: None)
    seen = []
    original = native_module.force_callback

    def spy(*args, **kwargs):
        seen.append("python")
        return original(*args, **kwargs)

    monkeypatch.setattr(native_module, "force_callback", spy)
    result = fly(ref, scenario, "tracking", record=False)
    assert seen == ["python"] and result.landed
    assert not native_module.available()
    with pytest.raises(EnvironmentFailure, match="needs a C compiler"):
        fly(ref, scenario, "tracking", record=False, native=True)
    assert mujoco.get_mjcb_control() is None


def test_the_switch_off_variable_flies_python(seed_params, monkeypatch):
    monkeypatch.setenv(native_module.DISABLE_ENV, "1")
    model = mujoco.MjModel.from_xml_string("<mujoco/>")
    data = mujoco.MjData(model)
    control = native_module.StageControl([0.0], [0.0], 0.01, (0.0, 1.0, 0.1))
    with native_module.flight_callback(model, data, seed_params, control) as handle:
        assert isinstance(handle, CallbackHandle)


def test_a_compiled_text_is_loaded_from_the_disk_cache(seed_params, monkeypatch, tmp_path):
    monkeypatch.setenv(native_module.CACHE_ENV, str(tmp_path / "native-cache"))
    source = native_module._build_source(seed_params, 0.25, wind=False)
    monkeypatch.setattr(native_module, "_LIBS", {})
    native_module.library(source)  # compiles into this test's empty cache folder
    files = list((tmp_path / "native-cache").glob("flight-*.so"))
    assert len(files) == 1

    def no_compiler(*args, **kwargs):
        raise AssertionError("compiled again")

    monkeypatch.setattr(native_module, "_LIBS", {})  # a new process: only the disk remains
    monkeypatch.setattr(cbuild, "_compile", no_compiler)
    lib = native_module.library(source)
    assert hasattr(lib, "sm_run")


@pytest.fixture
def compiled_filter(monkeypatch, tmp_path):
    """The navigation filter's fused step compiled from the first filter on (own cache), so the
    native loop can run the sensors and the filter itself (``NativeHandle.take_world``)."""
    monkeypatch.setattr(ekf_module, "COMPILE_AFTER_FILTERS", 1)
    monkeypatch.setenv(ekf_module.CACHE_ENV, str(tmp_path / "ekf"))
    ekf_module._FILTER_MODELS.clear()
    yield
    ekf_module._FILTER_MODELS.clear()


def _counting(monkeypatch, owner, name):
    calls = []
    original = getattr(owner, name)

    def counted(*args, **kwargs):
        calls.append(args)
        return original(*args, **kwargs)

    monkeypatch.setattr(owner, name, counted)
    return calls


def test_the_worlds_events_run_in_c_and_fly_the_same(
    seed_solution, realistic_solution, compiled_filter, monkeypatch
):
    """Dispersed realistic cases: the native loop samples the sensors, runs the compiled EKF
    step, the tracking law behind the actuators with its memory, its terminal descent (wind
    trim, planned mass, rate window) and the commands into the actuators (open loop: the
    commands alone) to touchdown; every array and the summary are the Python path's, and
    Python saw only the first instant."""
    from starship_mj.sim import replay
    from starship_mj.sim.flight_world import Navigation

    ref, scenario = realistic_solution.trajectory, realistic_solution.scenario
    ctx = mc._context(mc.make_payload(ref, scenario))
    updates = _counting_updates(monkeypatch)
    issues = _counting(monkeypatch, replay, "_issue_command")
    samples = _counting(monkeypatch, Navigation, "sample")
    vehicle = mc.draw_dispersions(scenario.dispersions, 5, 2)
    world_draws = draw_world(scenario.dispersions, 5, 2, mc.TRUNCATION_SIGMA)
    for row, world_row in zip(vehicle, world_draws, strict=True):
        x0, flown, offset = mc.dispersed_case(ctx.nominal_state, ctx.params, row)
        kw = {"initial_state": x0, "flown_params": flown, "cm_offset_m": offset}
        kw["world"] = ctx.world_for(world_row)
        python = fly(ref, scenario, "open-loop", native=False, **kw)
        issues.clear()
        native = fly(ref, scenario, "open-loop", native=True, **kw)
        _assert_same_flight(python, native)
        assert len(issues) == 1  # t = 0; C issued every later command
        python = fly(ref, scenario, "tracking", native=False, **kw)
        python_instants, python_samples = list(updates), len(samples)
        updates.clear()
        native = fly(ref, scenario, "tracking", native=True, **kw)
        native_samples = len(samples) - python_samples
        _assert_same_flight(python, native)
        assert python.summary()["terminal_phase_start_s"] is not None
        assert python_instants[0] == 0.0 and len(python_instants) > 100
        assert updates == [0.0] and native_samples == 1
        updates.clear()
        samples.clear()
    # Behind the same actuators on the true state (no sensors): the law sees the truth in C too.
    on_truth = dataclasses.replace(scenario, sensors=seed_solution.scenario.sensors)
    world = build_world(on_truth, ref.time_s, ref.state)
    assert not world.navigating and not world.actuators.ideal
    python = fly(ref, on_truth, "tracking", world=world, native=False)
    updates.clear()
    native = fly(ref, on_truth, "tracking", world=world, native=True)
    _assert_same_flight(python, native)
    assert updates == [0.0] and python.summary()["terminal_phase_start_s"] is not None


def test_the_loop_hands_the_worlds_events_back_where_it_cannot_go_on(
    realistic_solution, compiled_filter, monkeypatch
):
    """The C loop stops running the world's events at an engine out and where the pre-drawn
    sensor noise ends; Python carries on from the same state: the same flights."""
    from starship_mj.world import sensors

    ref, scenario = realistic_solution.trajectory, realistic_solution.scenario
    ctx = mc._context(mc.make_payload(ref, scenario))
    world = ctx.world_for(draw_world(scenario.dispersions, 3, 1, mc.TRUNCATION_SIGMA)[0])
    propellant = dataclasses.replace(world.propellant, dry_mass_kg=0.97 * ctx.params.mass_kg)
    engine_out = dataclasses.replace(world, propellant=propellant)
    updates = _counting_updates(monkeypatch)
    python = fly(ref, scenario, "tracking", world=engine_out, native=False)
    python_instants = list(updates)
    updates.clear()
    native = fly(ref, scenario, "tracking", world=engine_out, native=True)
    assert python.outcome == "engine_out"
    # Out of propellant before the terminal switch: the law ran in C up to it, none after.
    assert python_instants[-1] < python.engine_out_s and len(python_instants) > 100
    assert updates == [0.0]
    _assert_same_flight(python, native)
    # Blocks of 64 samples (1.28 s at 50 Hz): C has the first block only and hands back there.
    monkeypatch.setattr(sensors, "NOISE_BLOCK", 64)
    python = fly(ref, scenario, "tracking", world=world, native=False)
    updates.clear()
    native = fly(ref, scenario, "tracking", world=world, native=True)
    _assert_same_flight(python, native)
    period = 1.0 / scenario.tracking.control_rate_hz
    assert updates[0] == 0.0 and updates[1] == pytest.approx(64 * period)
