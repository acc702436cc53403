"""The world side of a campaign, without flying: world draws, dispersion scaling, one effect alone.

The flown side (determinism across workers, the by-effect table, scale 0 = nominal) is in
``tests/test_campaign_flights.py``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from starship_mj import campaign_world as cw
from starship_mj import montecarlo as mc
from starship_mj.errors import ScenarioError
from starship_mj.scenario import (
    Actuators,
    Plan,
    Propellant,
    Sensors,
    Wind,
    resolve_scenario_arg,
)

# Draws for the statistical checks: the sample std of 4000 truncated normals is within ~2.5 % of
# its expectation (0.9866 sigma for 3-sigma truncation) at 99.9 % confidence.
N_STAT_DRAWS = 4000
TRUNCATED_STD_FACTOR = 0.9866  # std of N(0,1) truncated at +-3 (Johnson & Kotz, ch. 13)
STD_REL_TOL = 0.03
GAUSSIAN = cw.WORLD_DRAW_NAMES[:4]


@pytest.fixture(scope="module")
def realistic():  # type: ignore[no-untyped-def]
    r = resolve_scenario_arg("realistic")
    # A gust too, so that every effect of the list is present.
    wind = dataclasses.replace(r.wind, gust_m_s=4.0, gust_start_s=3.0)
    return dataclasses.replace(
        r, wind=wind, dispersions=dataclasses.replace(r.dispersions, gust_start_s=0.5)
    )


def test_world_draws_have_the_scenario_sigmas_and_their_own_stream(realistic) -> None:
    d = realistic.dispersions
    draws = cw.draw_world(d, seed=7, runs=N_STAT_DRAWS, truncation_sigma=mc.TRUNCATION_SIGMA)
    assert draws.shape == (N_STAT_DRAWS, len(cw.WORLD_DRAW_NAMES))
    sigma = np.array([getattr(d, n) for n in GAUSSIAN])
    gauss = draws[:, : len(GAUSSIAN)]
    assert np.all(np.abs(gauss) <= mc.TRUNCATION_SIGMA * sigma + 1e-12)
    np.testing.assert_allclose(gauss.std(axis=0) / sigma, TRUNCATED_STD_FACTOR, rtol=STD_REL_TOL)
    seeds = draws[:, len(GAUSSIAN) :]
    assert np.all(seeds == np.round(seeds)) and np.all((seeds >= 0) & (seeds < cw.SEED_LIMIT))
    assert len(np.unique(seeds)) == seeds.size  # 8000 draws from 2**31: no repeat expected
    # Run i depends on (seed, i) only.
    np.testing.assert_array_equal(cw.draw_world(d, 7, 5, mc.TRUNCATION_SIGMA), draws[:5])
    assert not np.array_equal(cw.draw_world(d, 8, 5, mc.TRUNCATION_SIGMA), draws[:5])
    # Fixed seeds (--dispersion-scale 0) replace the seed columns only.
    fixed = cw.draw_world(d, 7, 5, mc.TRUNCATION_SIGMA, fixed_seed=42)
    np.testing.assert_array_equal(fixed[:, :4], draws[:5, :4])
    assert np.all(fixed[:, 4:] == 42)


def test_world_dispersions_leave_the_vehicle_draws_unchanged(seed_scenario, realistic) -> None:
    # The vehicle draws use SeedSequence(seed).spawn(runs)[i]; the world's stream is apart, so a
    # world (and its dispersions) added to a scenario moves no vehicle draw of any run.
    assert realistic.dispersions.wind_speed_m_s > 0
    calm = mc.draw_dispersions(seed_scenario.dispersions, seed=3, runs=50)
    worldly = mc.draw_dispersions(realistic.dispersions, seed=3, runs=50)
    np.testing.assert_array_equal(worldly, calm)
    # And the first run's vehicle draws are those of the stage-one rule, computed here afresh.
    child = np.random.SeedSequence(3).spawn(1)[0]
    first = mc._truncated_normal(np.random.default_rng(child), len(mc.DRAW_NAMES))
    np.testing.assert_array_equal(calm[0], first * mc.sigma_vector(seed_scenario.dispersions))


def test_a_run_world_applies_every_draw(realistic) -> None:
    row = np.array([-1.5, 0.25, 0.02, 0.01, 1234.0, 5678.0])
    run, sensor_seed = cw.run_world_scenario(realistic, row)
    w = realistic.wind
    assert run.wind.speed_m_s == w.speed_m_s - 1.5
    assert run.wind.gust_start_s == w.gust_start_s + 0.25
    assert run.wind.seed == 1234 and sensor_seed == 5678
    assert run.propellant.isp_s == pytest.approx(330.0 * 1.02)
    assert run.sensors.gyro_bias_deg_s == realistic.sensors.gyro_bias_deg_s + 0.01
    # Everything else is the scenario's.
    same = ("vehicle", "initial", "actuators", "dispersions", "touchdown", "tracking")
    assert all(getattr(run, k) == getattr(realistic, k) for k in same)
    assert run.wind.turbulence == w.turbulence and run.sensors.filter == "ekf"
    # A draw beyond the speed reverses the wind; the gust never starts before t = 0.
    reverse, _ = cw.run_world_scenario(realistic, np.array([-10.0, -9.0, 0, 0, 0, 0]))
    assert reverse.wind.speed_m_s == -2.0 and reverse.wind.gust_start_s == 0.0


def test_dispersion_scale_multiplies_every_sigma(realistic) -> None:
    half = cw.scaled_dispersions(realistic, 0.5)
    for f in dataclasses.fields(realistic.dispersions):
        assert getattr(half.dispersions, f.name) == 0.5 * getattr(realistic.dispersions, f.name)
    zero = cw.scaled_dispersions(realistic, 0.0)
    assert all(getattr(zero.dispersions, f.name) == 0 for f in dataclasses.fields(zero.dispersions))
    assert zero.wind == realistic.wind and zero.vehicle == realistic.vehicle


@pytest.mark.parametrize(
    ("scale", "message"),
    [
        (-1.0, "--dispersion-scale: must be a finite number >= 0"),
        (float("nan"), "--dispersion-scale: must be a finite number >= 0"),
        (float("inf"), "--dispersion-scale: must be a finite number >= 0"),
        # aero_fraction 0.1 * 4 = 0.4: a 3-sigma draw would flip a coefficient's sign.
        (4.0, "--dispersion-scale 4: dispersions.aero_fraction: must be < 1/3"),
    ],
)
def test_bad_dispersion_scales_are_one_line(realistic, scale, message) -> None:
    with pytest.raises(ScenarioError) as info:
        cw.scaled_dispersions(realistic, scale)
    assert str(info.value).startswith(message) and "\n" not in str(info.value)


def test_the_planned_world_is_what_the_plan_flags_know(realistic) -> None:
    none = cw.effect_scenario(realistic, ())
    assert none == cw.planned_world(realistic)
    a = realistic.actuators
    # The realistic plan knows the steady wind, the propellant and the rate limits, no more.
    assert none.wind.speed_m_s == realistic.wind.speed_m_s
    assert none.wind.turbulence == "none" and none.wind.gust_m_s == 0
    assert none.actuators == Actuators(
        gimbal_rate_max_deg_s=a.gimbal_rate_max_deg_s,
        throttle_rate_max_per_s=a.throttle_rate_max_per_s,
    )
    assert none.propellant == realistic.propellant and none.sensors == Sensors()
    d = none.dispersions
    assert d.wind_speed_m_s == d.isp_fraction == d.gyro_bias_deg_s == d.gust_start_s == 0
    # A plan that knows nothing assumed the first stage's world.
    blind = dataclasses.replace(
        realistic,
        plan=Plan(knows_wind=False, knows_propellant=False, knows_rate_limits=False),
    )
    first = cw.effect_scenario(blind, ())
    assert not any(cw.effects_present(first).values())
    assert (first.actuators, first.propellant, first.sensors) == (
        Actuators(),
        Propellant(),
        Sensors(),
    )
    assert first.wind.speed_m_s == 0 and first.wind.turbulence == "none"


def test_each_effect_alone_adds_its_part_to_the_planned_world(realistic) -> None:
    assert cw.effect_scenario(realistic, cw.EFFECTS) is realistic
    none = cw.effect_scenario(realistic, ())
    parts = {
        "wind": lambda s: (s.wind.speed_m_s, s.dispersions.wind_speed_m_s),
        "turbulence": lambda s: (s.wind.turbulence, s.wind.seed),
        "gust": lambda s: (s.wind.gust_m_s, s.dispersions.gust_start_s),
        "actuators": lambda s: s.actuators,
        "propellant": lambda s: (s.propellant, s.dispersions.isp_fraction),
        "sensors": lambda s: (s.sensors, s.dispersions.gyro_bias_deg_s),
    }
    for effect in cw.EFFECTS:
        alone = cw.effect_scenario(realistic, (effect,))
        for other, part in parts.items():
            expected = realistic if other == effect else none
            assert part(alone) == part(expected), (effect, other)
        # The vehicle and its dispersions stay.
        assert alone.vehicle == realistic.vehicle and alone.touchdown == realistic.touchdown
        assert alone.dispersions.altitude_m == realistic.dispersions.altitude_m
    w = realistic.wind
    turb = cw.effect_scenario(realistic, ("turbulence",)).wind
    assert turb == Wind(
        speed_m_s=w.speed_m_s,  # the plan's steady wind
        turbulence=w.turbulence,
        seed=w.seed,
        reference_height_m=w.reference_height_m,
        shear_exponent=w.shear_exponent,
    )
    with pytest.raises(ScenarioError, match="unknown world effect"):
        cw.effect_scenario(realistic, ("rain",))
