"""Scenario loading and validation: every malformed input names its key."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest

from starship_mj.errors import ScenarioError
from starship_mj.scenario import (
    default_scenario,
    load_scenario,
    scenario_from_dict,
    scenario_to_dict,
    scenario_to_toml,
)


def test_default_is_the_seed_problem():
    s = default_scenario()
    assert s.initial_state() == pytest.approx((550.0, 0.0, -123.0, 0.0, -math.pi / 2, 0.0))
    assert s.final_state() == pytest.approx((20.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    v = s.vehicle
    assert (v.mass_kg, v.pitch_inertia_kg_m2, v.max_thrust_n) == (181e3, 3.7708e7, 6.7e6)
    assert (v.throttle_min, v.throttle_max) == (0.15, 1.0)
    assert math.radians(v.gimbal_max_deg) == pytest.approx(0.2094, abs=1e-4)
    assert s.solver.nodes == 100


def test_every_spec_key_loads(tmp_path: Path):
    text = """
name = "custom"
[vehicle]
mass_kg = 150000.0
pitch_inertia_kg_m2 = 3.0e7
length_m = 50.0
diameter_m = 9.0
cm_to_gimbal_m = 19.0
max_thrust_n = 6.5e6
throttle_min = 0.2
throttle_max = 0.95
gimbal_max_deg = 10.0
[environment]
gravity_m_s2 = 9.8
air_density_kg_m3 = 1.2
[aero]
table = "default"
[initial]
altitude_m = 600.0
north_m = 10
v_up_m_s = -100.0
v_north_m_s = 1.0
pitch_deg = -85.0
pitch_rate_deg_s = 0.5
[final]
north_m = 5.0
[cost]
throttle_weight = 1.0
gimbal_weight = 2.0
[solver]
nodes = 60
[constraints]
ground_clearance = true
glide_slope_deg = 10.0
"""
    path = tmp_path / "s.toml"
    path.write_text(text)
    s = load_scenario(path)
    assert s.name == "custom" and s.vehicle.mass_kg == 150000.0
    assert s.initial.north_m == 10.0 and isinstance(s.initial.north_m, float)
    assert s.final_altitude_m == 19.0  # defaults to cm_to_gimbal_m
    assert s.final.north_m == 5.0
    assert s.solver.nodes == 60 and s.constraints.ground_clearance is True


def test_round_trip_through_toml_and_dict(tmp_path: Path):
    s = default_scenario()
    path = tmp_path / "rt.toml"
    path.write_text(scenario_to_toml(s))
    s2 = load_scenario(path)
    assert scenario_to_dict(s2) == scenario_to_dict(s)
    assert scenario_to_dict(scenario_from_dict(scenario_to_dict(s))) == scenario_to_dict(s)


@pytest.mark.parametrize(
    ("toml", "key"),
    [
        ("[vehicle]\nmass_kg = 0.0", "vehicle.mass_kg"),
        ("[vehicle]\nmass_kg = -5.0", "vehicle.mass_kg"),
        ("[vehicle]\nmass_kg = nan", "vehicle.mass_kg"),
        ("[vehicle]\nmax_thrust_n = inf", "vehicle.max_thrust_n"),
        # Finite but absurd: these overflowed floats (tracebacks) before any bound on magnitude.
        ("[initial]\naltitude_m = 1e308", "initial.altitude_m"),
        ("[vehicle]\nlength_m = 1e300\ndiameter_m = 1e299", "vehicle.length_m"),
        ("[initial]\nv_up_m_s = -1e200", "initial.v_up_m_s"),
        ('[vehicle]\nmass_kg = "heavy"', "vehicle.mass_kg"),
        ("[vehicle]\nthrottle_min = 0.9\nthrottle_max = 0.5", "vehicle.throttle_min"),
        ("[vehicle]\nthrottle_min = -0.1", "vehicle.throttle_min"),
        ("[vehicle]\nthrottle_max = 1.5", "vehicle.throttle_max"),
        ("[vehicle]\ngimbal_max_deg = 0.0", "vehicle.gimbal_max_deg"),
        ("[vehicle]\ngimbal_max_deg = 90.0", "vehicle.gimbal_max_deg"),
        ("[vehicle]\ncm_to_gimbal_m = 0.0", "vehicle.cm_to_gimbal_m"),
        ("[vehicle]\ncm_to_gimbal_m = 50.0", "vehicle.cm_to_gimbal_m"),
        ("[vehicle]\npitch_inertia_kg_m2 = 0", "vehicle.pitch_inertia_kg_m2"),
        # Impossible geometry: the CM outside the hull, a hull too short for its nose and engine
        # section (or wider than long), more inertia than the mass can have inside the hull.
        ("[vehicle]\ncm_to_gimbal_m = -3.0", "vehicle.cm_to_gimbal_m"),
        ("[vehicle]\ncm_to_gimbal_m = 60.0", "vehicle.cm_to_gimbal_m"),
        ("[vehicle]\ndiameter_m = 60.0", "vehicle.diameter_m"),
        ("[vehicle]\ndiameter_m = 35.0", "vehicle.length_m"),
        ("[vehicle]\nlength_m = 14.0\ncm_to_gimbal_m = 5.0", "vehicle.length_m"),
        ("[vehicle]\npitch_inertia_kg_m2 = 2e8", "vehicle.pitch_inertia_kg_m2"),
        ("[final]\naltitude_m = 12.0", "final.altitude_m"),
        ("[initial]\naltitude_m = 30.0\npitch_deg = 180.0", "initial.altitude_m"),
        ("[vehicle]\nwings = 2", "vehicle.wings"),
        ("[initial]\naltitude_m = 10.0", "initial.altitude_m"),
        ("[initial]\npitch_deg = 400.0", "initial.pitch_deg"),
        ("[solver]\nnodes = 3", "solver.nodes"),
        ("[solver]\nnodes = 10.5", "solver.nodes"),
        ("[solver]\nnodes = true", "solver.nodes"),
        ("[constraints]\nground_clearance = 1", "constraints.ground_clearance"),
        ("[constraints]\nglide_slope_deg = 95.0", "constraints.glide_slope_deg"),
        ("[environment]\nair_density_kg_m3 = -1.0", "environment.air_density_kg_m3"),
        ("[touchdown]\nmax_v_up_m_s = 0.0", "touchdown.max_v_up_m_s"),
        ("[dispersions]\nmass_fraction = -0.1", "dispersions.mass_fraction"),
        ("[tracking]\ncontrol_rate_hz = 0.0", "tracking.control_rate_hz"),
        ("[pd]\nattitude_bandwidth_rad_s = 0.0", "pd.attitude_bandwidth_rad_s"),
        ("[pd]\nlateral_damping = -1.0", "pd.lateral_damping"),
        ("[pd]\nmax_pitch_command_deg = 95.0", "pd.max_pitch_command_deg"),
        ("[pd]\ngain = 1.0", "pd.gain"),
        ("[mpc]\nreplan_hz = 0.0", "mpc.replan_hz"),
        ('[mpc]\nlatency = "wall"', "mpc.latency"),
        ("[mpc]\nbudget_ms = 0.0", "mpc.budget_ms"),
        ("[mpc]\nnodes = 3", "mpc.nodes"),
        ("[mpc]\ntolerance = 0.0", "mpc.tolerance"),
        ("[final]\nv_up_m_s = 1.0", "final.v_up_m_s"),
        ("[weather]\nwind = 3.0", "weather"),
        ("vehicle = 3", "vehicle"),
        ("name = 5", "name"),
        ('name = "../evil"', "name"),
    ],
)
def test_malformed_scenarios_name_the_key(tmp_path: Path, toml: str, key: str):
    path = tmp_path / "bad.toml"
    path.write_text(toml + "\n")
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert message.startswith(key + ":"), message
    assert "\n" not in message


def test_not_toml_and_missing_file(tmp_path: Path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[vehicle\nmass_kg = 1")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(bad)
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(tmp_path / "nope.toml")
    latin = tmp_path / "latin.toml"
    latin.write_bytes(b'name = "caf\xe9"\n')
    with pytest.raises(ScenarioError, match="not UTF-8"):
        load_scenario(latin)


def test_cli_turns_scenario_error_into_one_line_and_exit_2(tmp_path: Path):
    path = tmp_path / "bad.toml"
    path.write_text("[vehicle]\nmass_kg = -1.0\n")
    proc = subprocess.run(
        [sys.executable, "-m", "starship_mj", "solve", "--scenario", str(path), "--out",
         str(tmp_path / "out")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "vehicle.mass_kg" in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "out" / "solution.json").exists()


def test_cli_missing_solution_folder_is_one_line_exit_2(tmp_path: Path):
    proc = subprocess.run(
        [sys.executable, "-m", "starship_mj", "verify", str(tmp_path / "nothing")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "no such solution folder" in proc.stderr


def test_documented_example_file_is_the_default():
    example = Path(__file__).parent.parent / "docs" / "scenario_example.toml"
    assert scenario_to_dict(load_scenario(example)) == scenario_to_dict(default_scenario())
