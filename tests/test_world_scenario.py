"""The world's scenario sections, presets and ``--world`` files (SPEC section 4)."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from starship_mj.cli import main
from starship_mj.errors import ScenarioError
from starship_mj.scenario import (
    PRESETS,
    WORLD_SECTIONS,
    default_scenario,
    load_scenario,
    preset_path,
    resolve_scenario_arg,
    scenario_to_dict,
    scenario_to_toml,
    with_world,
    world_to_dict,
)
from starship_mj.world.build import build_world

WORLD_TOML = """
[wind]
speed_m_s = -6.0
reference_height_m = 20.0
shear_exponent = 0.2
turbulence = "severe"
gust_m_s = 4.0
gust_start_s = 3.0
gust_length_s = 1.5
seed = 7
[actuators]
gimbal_rate_max_deg_s = 10.0
gimbal_time_constant_s = 0.1
throttle_rate_max_per_s = 0.5
throttle_time_constant_s = 0.2
latency_s = 0.04
[propellant]
isp_s = 300.0
dry_mass_kg = 100000.0
[sensors]
rate_hz = 25.0
altitude_m = 1.0
north_m = 2.0
velocity_m_s = 0.3
pitch_deg = 0.5
pitch_rate_deg_s = 0.2
gyro_bias_deg_s = -0.05
filter = "ekf"
"""


def test_defaults_are_the_ideal_calm_world():
    s = default_scenario()
    assert s.wind.speed_m_s == 0 and s.wind.turbulence == "none" and s.wind.gust_m_s == 0
    assert all(getattr(s.actuators, f.name) == 0 for f in dataclasses.fields(s.actuators))
    assert s.propellant.isp_s == 0 and s.propellant.dry_mass_kg == 0
    noise = ("altitude_m", "north_m", "velocity_m_s", "pitch_deg", "pitch_rate_deg_s")
    assert all(getattr(s.sensors, k) == 0 for k in noise) and s.sensors.filter == "none"
    assert s.plan.knows_wind and s.plan.knows_propellant and s.plan.knows_rate_limits
    d = s.dispersions
    assert (d.wind_speed_m_s, d.gyro_bias_deg_s, d.isp_fraction) == (0, 0, 0)


def test_every_world_key_loads_and_round_trips(tmp_path: Path):
    path = tmp_path / "w.toml"
    path.write_text(WORLD_TOML + "[plan]\nknows_wind = false\n")
    s = load_scenario(path)
    assert s.wind.speed_m_s == -6.0 and s.wind.turbulence == "severe" and s.wind.seed == 7
    assert s.actuators.latency_s == 0.04 and s.propellant.dry_mass_kg == 100000.0
    assert s.sensors.filter == "ekf" and s.sensors.gyro_bias_deg_s == -0.05
    assert s.plan.knows_wind is False
    again = tmp_path / "again.toml"
    again.write_text(scenario_to_toml(s))
    assert scenario_to_dict(load_scenario(again)) == scenario_to_dict(s)


@pytest.mark.parametrize(
    ("toml", "key"),
    [
        ("[wind]\ngusts = 1.0", "wind.gusts"),
        ('[wind]\nturbulence = "hurricane"', "wind.turbulence"),
        ("[wind]\nturbulence = 2", "wind.turbulence"),
        ("[wind]\ngust_length_s = 0.0", "wind.gust_length_s"),
        ("[wind]\ngust_start_s = -1.0", "wind.gust_start_s"),
        ("[wind]\nreference_height_m = 0.0", "wind.reference_height_m"),
        ("[wind]\nshear_exponent = -0.1", "wind.shear_exponent"),
        ("[wind]\nseed = -1", "wind.seed"),
        ("[wind]\nspeed_m_s = nan", "wind.speed_m_s"),
        # Beyond any wind on Earth (1e6 m/s blew the MuJoCo flight up: a traceback).
        ("[wind]\nspeed_m_s = 1e6", "wind.speed_m_s"),
        ("[wind]\ngust_m_s = -200.0", "wind.gust_m_s"),
        ("[actuators]\ngimbal_time_constant_s = -0.05", "actuators.gimbal_time_constant_s"),
        ("[actuators]\nthrottle_rate_max_per_s = -1.0", "actuators.throttle_rate_max_per_s"),
        ("[actuators]\nlatency_s = -0.01", "actuators.latency_s"),
        ("[propellant]\nisp_s = -1.0", "propellant.isp_s"),
        ("[propellant]\ndry_mass_kg = 181000.0", "propellant.dry_mass_kg"),
        ("[propellant]\ndry_mass_kg = -1.0", "propellant.dry_mass_kg"),
        ("[sensors]\naltitude_m = 0.5\nrate_hz = 0.0", "sensors.rate_hz"),
        ("[sensors]\nrate_hz = -50.0", "sensors.rate_hz"),
        ("[sensors]\npitch_deg = -0.2", "sensors.pitch_deg"),
        ('[sensors]\nfilter = "ukf"', "sensors.filter"),
        ("[plan]\nknows_wind = 1", "plan.knows_wind"),
        ("[plan]\nknows_gusts = true", "plan.knows_gusts"),
        ("[dispersions]\nisp_fraction = 0.5", "dispersions.isp_fraction"),
        ("[dispersions]\nwind_speed_m_s = -1.0", "dispersions.wind_speed_m_s"),
    ],
)
def test_bad_world_input_names_the_key(tmp_path: Path, toml: str, key: str):
    _assert_one_line_naming(key, load_scenario, tmp_path, toml)


def _assert_one_line_naming(key: str, load: Callable[[Path], object], tmp: Path, toml: str) -> None:
    path = tmp / "input.toml"
    path.write_text(toml + "\n")
    with pytest.raises(ScenarioError) as info:
        load(path)
    message = str(info.value)
    assert message.startswith(key + ":") and "\n" not in message, message


def test_seed_preset_is_the_default_and_realistic_has_the_spec_values():
    assert set(PRESETS) == {"seed", "realistic"}
    assert scenario_to_dict(resolve_scenario_arg("seed")) == scenario_to_dict(default_scenario())
    assert resolve_scenario_arg(None) == default_scenario()
    r = resolve_scenario_arg("realistic")
    assert r.name == "realistic"
    assert (r.wind.speed_m_s, r.wind.reference_height_m, r.wind.turbulence) == (
        8.0,
        10.0,
        "moderate",
    )
    a = r.actuators
    assert (a.gimbal_rate_max_deg_s, a.gimbal_time_constant_s) == (15.0, 0.05)
    assert (a.throttle_rate_max_per_s, a.throttle_time_constant_s, a.latency_s) == (1.0, 0.1, 0.02)
    assert r.propellant.isp_s == 330.0
    se = r.sensors
    assert (se.altitude_m, se.north_m, se.velocity_m_s) == (0.5, 1.0, 0.1)
    assert (se.pitch_deg, se.pitch_rate_deg_s, se.filter) == (0.2, 0.1, "ekf")
    d = r.dispersions
    assert d.wind_speed_m_s > 0 and d.gyro_bias_deg_s > 0 and d.isp_fraction > 0
    # The first stage's dispersions are kept, not replaced.
    assert d.altitude_m == default_scenario().dispersions.altitude_m
    # The vehicle and the problem are the seed's.
    assert r.vehicle == default_scenario().vehicle and r.initial == default_scenario().initial


def test_presets_ship_inside_the_package():
    for name in PRESETS:
        assert preset_path(name).is_file()


def test_scenario_arg_takes_a_file_and_rejects_neither(tmp_path: Path):
    path = tmp_path / "mine.toml"
    path.write_text('name = "mine"\n[wind]\nspeed_m_s = 3.0\n')
    assert resolve_scenario_arg(str(path)).wind.speed_m_s == 3.0
    assert resolve_scenario_arg(path).name == "mine"
    with pytest.raises(ScenarioError, match=r"neither a scenario file nor a preset.*realistic"):
        resolve_scenario_arg("windy")
    with pytest.raises(ScenarioError, match="cannot read"):
        resolve_scenario_arg(str(tmp_path / "missing.toml"))


def test_with_world_replaces_only_the_world_sections(tmp_path: Path):
    path = tmp_path / "world.toml"
    path.write_text(WORLD_TOML)
    base = resolve_scenario_arg("realistic")
    s = with_world(base, path)
    assert s.wind.speed_m_s == -6.0 and s.sensors.rate_hz == 25.0
    assert s.vehicle == base.vehicle and s.dispersions == base.dispersions and s.plan == base.plan
    # A section the file holds is replaced whole: keys it omits take their defaults.
    partial = tmp_path / "partial.toml"
    partial.write_text("[wind]\ngust_m_s = 5.0\n")
    p = with_world(base, partial)
    assert p.wind.gust_m_s == 5.0 and p.wind.speed_m_s == 0.0 and p.wind.turbulence == "none"
    assert p.actuators == base.actuators and p.sensors == base.sensors
    assert set(world_to_dict(p)) == set(WORLD_SECTIONS)


@pytest.mark.parametrize(
    ("toml", "key"),
    [
        ("[vehicle]\nmass_kg = 1.0", "vehicle"),
        ("[plan]\nknows_wind = false", "plan"),
        ("[actuators]\nlatency_s = -1.0", "actuators.latency_s"),
        ('[wind]\nturbulence = "gale"', "wind.turbulence"),
        ("[sensors]\nrate_hz = 0", "sensors.rate_hz"),
        ("[sensors]\nnoise = 1.0", "sensors.noise"),
        ("wind = 3", "wind"),
    ],
)
def test_bad_world_file_names_the_key(tmp_path: Path, toml: str, key: str):
    _assert_one_line_naming(key, lambda path: with_world(default_scenario(), path), tmp_path, toml)


def test_bad_world_file_unreadable(tmp_path: Path):
    with pytest.raises(ScenarioError, match="cannot read"):
        with_world(default_scenario(), tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[wind\n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        with_world(default_scenario(), bad)


def test_cli_unknown_preset_is_one_line_exit_2(tmp_path: Path):
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "starship_mj", "solve", "--scenario", "windy", "--out", str(out)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "presets: seed, realistic" in lines[0], proc.stderr
    assert not out.exists()


def _reference() -> tuple[np.ndarray, np.ndarray]:
    t = np.linspace(0.0, 9.0, 10)
    state = np.zeros((10, 6))
    state[:, 0] = np.linspace(550.0, 20.0, 10)
    state[:, 2] = np.linspace(-123.0, 0.0, 10)
    return t, state


def test_seed_world_is_ideal_and_realistic_is_not():
    t, state = _reference()
    seed = build_world(default_scenario(), t, state)
    assert seed.ideal and seed.calm and seed.wind.value(3.0, 200.0) == (0.0, 0.0)
    real = build_world(resolve_scenario_arg("realistic"), t, state)
    assert not real.ideal and not real.calm and not real.actuators.ideal
    assert real.filter == "ekf" and not real.sensors.perfect
    again = build_world(resolve_scenario_arg("realistic"), t, state)
    assert real.wind.value(4.2, 150.0) == again.wind.value(4.2, 150.0)  # the same gusts
    assert real.wind.value(4.2, 150.0)[0] != 0.0  # vertical turbulence


def test_cli_solve_takes_a_preset(tmp_path: Path):
    out = tmp_path / "out"
    assert main(["solve", "--scenario", "realistic", "--out", str(out), "--no-plots"]) == 0
    doc = json.loads((out / "solution.json").read_text())
    assert doc["scenario"]["name"] == "realistic"
    assert doc["scenario"]["wind"]["turbulence"] == "moderate"
