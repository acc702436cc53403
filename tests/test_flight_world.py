"""The world inside the flights: actuators, propellant, sensors and the EKF in MuJoCo's loop, and
``solve_ivp`` flying the same deterministic world (``docs/world.md``, "In the flights")."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from flight_tolerances import AGREEMENT_MASS_KG, AGREEMENT_PITCH_DEG, AGREEMENT_POSITION_M, ISP_S

from starship_mj.layout import OMEGA, R_UP
from starship_mj.physics import G0_M_S2
from starship_mj.scenario import Actuators, Propellant, Sensors, resolve_scenario_arg
from starship_mj.sim import fly
from starship_mj.sim.replay import OUTCOMES
from starship_mj.world.build import build_world
from starship_mj.world.sensors import SensorSuite

# Propellant burned vs the plan's throttle integrated by Gauss-Legendre: RK4's stage feedforward
# reproduces the control's moments over each step (tests/test_sim.py), so only rounding is left.
PROPELLANT_REL = 1e-12  # measured 5e-15


@pytest.fixture(scope="module")
def reference(seed_solution):
    return seed_solution.trajectory


@pytest.fixture(scope="module")
def realistic():
    return resolve_scenario_arg("realistic")


def _world(scenario, reference, **sections):
    return build_world(dataclasses.replace(scenario, **sections), reference.time_s, reference.state)


def test_the_seed_world_flies_the_first_stage_bit_for_bit(reference, seed_scenario):
    implicit = fly(reference, seed_scenario, "tracking")
    explicit = fly(reference, seed_scenario, "tracking", world=_world(seed_scenario, reference))
    for name, value in implicit.arrays().items():
        assert np.array_equal(value, explicit.arrays()[name]), name
    assert np.array_equal(
        implicit.command, np.column_stack([implicit.throttle, implicit.gimbal_rad])
    )
    assert np.all(implicit.wind_m_s == 0.0) and implicit.estimate is None
    assert implicit.propellant_used_kg == 0.0 and "engine_out" in OUTCOMES


def test_mujoco_and_solve_ivp_fly_the_same_deterministic_world(
    reference, seed_scenario, seed_params, realistic
):
    from starship_mj.commands.replay import solve_ivp_agreement
    from starship_mj.sim.flight_world import with_propellant

    wind = dataclasses.replace(realistic.wind, seed=3, gust_m_s=5.0, gust_start_s=2.0)
    world = _world(
        seed_scenario, reference, wind=wind, actuators=realistic.actuators,
        propellant=realistic.propellant,
    )  # fmt: skip
    flight = fly(reference, seed_scenario, "open-loop", world=world)
    params = with_propellant(seed_params, world)
    period = 1.0 / seed_scenario.tracking.control_rate_hz
    agreement = solve_ivp_agreement(flight, reference, params, flight.states[0], world, period)
    assert agreement["up_to_s"] > 0.6 * reference.t_final_s
    assert agreement["max_position_difference_m"] <= AGREEMENT_POSITION_M
    assert agreement["max_pitch_difference_deg"] <= AGREEMENT_PITCH_DEG
    assert agreement["max_mass_difference_kg"] <= AGREEMENT_MASS_KG
    assert flight.propellant_used_kg > 1000.0  # the mass did follow the burn
    assert not flight.landed  # and this world has an effect on a plan flown blind


def _burned_kg(reference, params, t_end_s):
    """The plan's propellant over [0, t_end]: F_max / (Isp g0) * integral of the throttle."""
    x, w = np.polynomial.legendre.leggauss(8)
    bounds = np.append(reference.segment_bounds_s[:-1], reference.t_final_s)
    total = 0.0
    for j, (a, b) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
        b = min(b, t_end_s)
        if b <= a:
            break
        t = a + (b - a) * 0.5 * (x + 1.0)
        total += 0.5 * (b - a) * float(w @ reference.control_at_segment(t, j)[:, 0])
    return params.max_thrust_n / (ISP_S * G0_M_S2) * total


def test_propellant_burned_is_the_plans_thrust_integral(reference, seed_scenario, seed_params):
    world = _world(seed_scenario, reference, propellant=Propellant(isp_s=ISP_S))
    flight = fly(reference, seed_scenario, "open-loop", world=world)
    k = flight.touchdown_index  # (the lighter vehicle, thrusting as planned, lands hard)
    expected = _burned_kg(reference, seed_params, flight.time_s[k])
    used = flight.mass_kg[0] - flight.mass_kg[k]
    assert used == pytest.approx(expected, rel=PROPELLANT_REL)


def test_reaching_the_dry_mass_cuts_the_engine(reference, seed_scenario, seed_params):
    budget_kg = 3000.0
    dry = seed_scenario.vehicle.mass_kg - budget_kg
    world = _world(seed_scenario, reference, propellant=Propellant(isp_s=ISP_S, dry_mass_kg=dry))
    flight = fly(reference, seed_scenario, "tracking", world=world)
    assert flight.outcome == "engine_out" and not flight.landed
    k = round(flight.engine_out_s / flight.timestep_s)
    assert flight.mass_kg[k - 1] > dry >= flight.mass_kg[k]
    assert np.all(flight.throttle[k:] == 0.0)  # no thrust after: the mass stays
    assert np.all(flight.mass_kg[k:] == flight.mass_kg[k])
    # The plan's own burn reaches the budget within the tracking corrections of the same time.
    t = np.linspace(0.0, reference.t_final_s, 2001)
    burned = np.array([_burned_kg(reference, seed_params, s) for s in t[1:]])
    t_plan = float(np.interp(budget_kg, burned, t[1:]))
    assert abs(flight.engine_out_s - t_plan) < 0.1 * t_plan


def test_the_flown_gimbal_is_the_command_delayed_lagged_and_rate_limited(reference, seed_scenario):
    steps = 3  # latency 0.02 s at 1/150 s
    delayed = _world(seed_scenario, reference, actuators=Actuators(latency_s=0.02))
    flight = fly(reference, seed_scenario, "open-loop", world=delayed)
    n = flight.touchdown_index
    # An ideal channel behind a delay: each step flies the command issued 3 steps before.
    assert np.array_equal(flight.gimbal_rad[steps:n], flight.command[: n - steps, 1])
    assert np.array_equal(flight.throttle[steps:n], flight.command[: n - steps, 0])

    tau = 0.1
    lagged = _world(seed_scenario, reference, actuators=Actuators(gimbal_time_constant_s=tau))
    flight = fly(reference, seed_scenario, "open-loop", world=lagged)
    n = flight.touchdown_index
    commanded, flown = flight.command[:n, 1], flight.gimbal_rad[:n]
    # A first-order lag on a slowly turning (held) command trails it by tau.
    shifts = np.arange(0, 60)
    misfit = [np.sum((flown[60:] - commanded[60 - s : n - s]) ** 2) for s in shifts]
    lag_s = shifts[int(np.argmin(misfit))] * flight.timestep_s
    assert lag_s == pytest.approx(tau, abs=flight.timestep_s)

    plan = fly(reference, seed_scenario, "open-loop")
    limit = 10.0
    limited = _world(seed_scenario, reference, actuators=Actuators(gimbal_rate_max_deg_s=limit))
    flight = fly(reference, seed_scenario, "open-loop", world=limited)
    assert plan.max_gimbal_rate_deg_s > 2 * limit
    assert flight.max_gimbal_rate_deg_s <= limit * (1 + 1e-9)


def test_the_controller_sees_the_measurements(reference, seed_scenario):
    sensors = Sensors(altitude_m=0.5, north_m=1.0, velocity_m_s=0.1, pitch_deg=0.2,
                      pitch_rate_deg_s=0.1, gyro_bias_deg_s=0.5)  # fmt: skip
    world = _world(seed_scenario, reference, sensors=sensors)
    flight = fly(reference, seed_scenario, "tracking", world=world)
    suite = SensorSuite(world.sensors, world.sensor_seed)
    k = np.arange(0, flight.touchdown_index, 3)  # the 50 Hz sensor instants
    expected = np.array([suite.measure(int(j), flight.states[i]).z for j, i in enumerate(k)])
    assert np.array_equal(flight.estimate[k], expected)
    assert np.mean(flight.estimate[k, OMEGA] - flight.states[k, OMEGA]) == pytest.approx(
        math.radians(0.5), rel=0.1
    )
    # What it sees is what it flies on: the same world with exact sensors flies otherwise.
    exact = fly(reference, seed_scenario, "tracking")
    assert not np.array_equal(flight.command[: k[-1]], exact.command[: k[-1]])


def test_tracking_on_the_ekf_lands_in_the_realistic_world_and_open_loop_does_not(
    reference, seed_scenario, realistic
):
    sections = {s: getattr(realistic, s) for s in ("wind", "actuators", "propellant", "sensors")}
    world = _world(seed_scenario, reference, **sections)
    tracked = fly(reference, seed_scenario, "tracking", world=world)
    blind = fly(reference, seed_scenario, "open-loop", world=world)
    assert tracked.landed, tracked.detail
    assert not blind.landed
    est = tracked.estimation["channels"]
    # The filter beats the raw channels it is fed, and knows its own uncertainty (within 2x).
    assert est["r_up"]["rms_error"] < 0.5 * realistic.sensors.altitude_m
    assert est["r_north"]["rms_error"] < 0.5 * realistic.sensors.north_m
    for channel in est.values():
        assert 0.5 < channel["rms_error"] / channel["mean_sigma"] < 2.0
    # The controller flew on the estimate: the navigated altitude is not the true one.
    k = np.arange(0, tracked.touchdown_index, 3)
    assert np.all(tracked.estimate[k[1:], R_UP] != tracked.states[k[1:], R_UP])


def test_solve_ivp_re_flies_a_tracked_flight_from_its_recorded_commands(
    reference, seed_scenario, seed_params, realistic
):
    from starship_mj.commands.replay import solve_ivp_agreement
    from starship_mj.sim.flight_world import with_propellant

    sections = {s: getattr(realistic, s) for s in ("wind", "actuators", "propellant", "sensors")}
    world = _world(seed_scenario, reference, **sections)
    tracked = fly(reference, seed_scenario, "tracking", world=world)
    params = with_propellant(seed_params, world)
    period = 1.0 / seed_scenario.tracking.control_rate_hz
    agreement = solve_ivp_agreement(
        tracked, reference, params, tracked.states[0], world, period, until_plan_end=False
    )
    assert agreement["up_to_s"] == pytest.approx(tracked.touchdown_time_s)  # past t_f
    assert agreement["max_position_difference_m"] <= AGREEMENT_POSITION_M
    assert agreement["max_pitch_difference_deg"] <= AGREEMENT_PITCH_DEG


def test_a_timestep_that_splits_the_latency_is_refused(reference, seed_scenario):
    world = _world(seed_scenario, reference, actuators=Actuators(latency_s=0.015))
    with pytest.raises(ValueError, match="latency"):
        fly(reference, seed_scenario, "open-loop", world=world)


# --- command line --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def solution_dir(tmp_path_factory, reference, seed_scenario):
    from starship_mj.results import save_solution
    from starship_mj.scenario import scenario_to_dict

    folder = tmp_path_factory.mktemp("solution")
    doc = {"status": "optimal", "scenario": scenario_to_dict(seed_scenario)}
    save_solution(folder, reference, doc)
    return folder


def test_replay_in_a_world_file_writes_the_world_keys(solution_dir, tmp_path):
    from starship_mj.cli import main

    world = tmp_path / "world.toml"
    world.write_text(
        "[wind]\nspeed_m_s = 5.0\n[actuators]\ngimbal_time_constant_s = 0.05\n"
        "[propellant]\nisp_s = 330.0\n"
    )
    args = ["replay", str(solution_dir), "--mode", "open-loop", "--no-plots", "--world", str(world)]
    assert main(args) == 0
    doc = json.loads((solution_dir / "replay_open-loop.json").read_text())
    assert doc["world"]["wind"]["speed_m_s"] == 5.0
    assert doc["world"]["sensors"] == dataclasses.asdict(Sensors())
    assert doc["propellant_used_kg"] > 0 and doc["max_gimbal_rate_deg_s"] > 0
    assert doc["agreement_with_solve_ivp"]["max_position_difference_m"] <= AGREEMENT_POSITION_M
    with np.load(solution_dir / "replay_open-loop.npz", allow_pickle=False) as npz:
        n = npz["time_s"].size
        assert npz["wind_m_s"].shape == (n, 2) and npz["command"].shape == (n, 2)
        assert npz["mass_kg"].shape == (n,) and npz["mass_kg"][-1] < npz["mass_kg"][0]
        k = (
            doc["steps"]
            if doc["touchdown_time_s"] is None
            else int(round(doc["touchdown_time_s"] / doc["timestep_s"]))
        )
        assert np.all(npz["wind_m_s"][:k, 1] > 5.0)  # shear: the CM flies above 10 m
        assert "estimate" not in npz.files


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("[wind]\nspeed = 3.0\n", "speed"),
        ("[actuators]\ngimbal_time_constant_s = -0.1\n", "actuators.gimbal_time_constant_s"),
        ('[wind]\nturbulence = "storm"\n', "wind.turbulence"),
        ("[sensors]\nrate_hz = 0.0\naltitude_m = 0.5\n", "sensors.rate_hz"),
        ("[tracking]\ncontrol_rate_hz = 10.0\n", "tracking"),
        ("[actuators]\nlatency_s = 0.015\n", "latency"),
    ],
)
def test_bad_world_file_is_one_line_exit_2(solution_dir, tmp_path, capsys, text, key):
    from starship_mj.cli import main

    world = tmp_path / "bad.toml"
    world.write_text(text)
    before = sorted(p.name for p in solution_dir.iterdir())
    assert main(["replay", str(solution_dir), "--world", str(world)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and key in err, err
    assert sorted(p.name for p in solution_dir.iterdir()) == before  # before any work


def test_the_fused_filter_flies_the_reference_filters_estimates(
    reference, seed_scenario, realistic, monkeypatch
):
    """A tracked flight on the EKF through the realistic world (gyro bias estimated): the fused
    CasADi step against the NumPy reference, estimate and sigma arrays over the whole flight."""
    from starship_mj.world.ekf import ExtendedKalmanFilter

    sections = {s: getattr(realistic, s) for s in ("wind", "actuators", "propellant", "sensors")}
    sensors = dataclasses.replace(realistic.sensors, gyro_bias_deg_s=0.02)
    world = _world(seed_scenario, reference, **(sections | {"sensors": sensors}))
    assert world.gyro_bias_prior_rad_s > 0.0
    fused = fly(reference, seed_scenario, "tracking", world=world)
    monkeypatch.setattr(ExtendedKalmanFilter, "fused", False)
    numpy_filter = fly(reference, seed_scenario, "tracking", world=world)
    # Round-off of the filter's algebra, carried through the closed loop for a whole flight.
    limit = 1e-12
    for name in ("estimate", "estimate_sigma"):
        a, b = getattr(fused, name), getattr(numpy_filter, name)
        scale = np.abs(b).max(axis=0)
        assert np.all(np.abs(a - b).max(axis=0) <= limit * scale), name
    assert fused.outcome == numpy_filter.outcome
