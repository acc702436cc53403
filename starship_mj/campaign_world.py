"""The world side of a Monte Carlo campaign: per-run world draws, dispersion scaling, and the
world with one effect alone (``docs/montecarlo.md``, "The world").

Pure functions of the scenario and the run seed; no engine is called here. A campaign
(:mod:`starship_mj.montecarlo`) draws the world of every run on the driver with
:func:`draw_world`, ships the rows to the workers beside the vehicle draws, and each worker turns
a row into that run's world sections with :func:`run_world_scenario`.

Determinism: run ``i``'s world draws come from their own stream,
``numpy.random.SeedSequence(seed, spawn_key=(i, WORLD_STREAM))``, apart from the vehicle's
``SeedSequence(seed).spawn(runs)[i]`` (spawn key ``(i,)``): adding or changing world draws never
moves a vehicle draw, so campaigns of a calm scenario stay bit-identical.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable

import numpy as np

from starship_mj.errors import ScenarioError
from starship_mj.scenario import (
    Actuators,
    Dispersions,
    Propellant,
    Scenario,
    Sensors,
    Wind,
    validate_scenario,
)
from starship_mj.stats import truncated_standard_normal

# World draws of one run, in this order (columns ``world_*`` of the run table). The four values are
# standard-normal draws truncated like the vehicle's; the two seeds are integers in [0, SEED_LIMIT).
WORLD_DRAW_NAMES = (
    "wind_speed_m_s",
    "gust_start_s",
    "isp_fraction",
    "gyro_bias_deg_s",
    "turbulence_seed",
    "sensor_seed",
)
_GAUSSIAN_DRAWS = WORLD_DRAW_NAMES[:4]
_SEED_DRAWS = WORLD_DRAW_NAMES[4:]
# The spawn-key element that separates the world stream from the vehicle's (ASCII "WO").
WORLD_STREAM = 0x574F
# Drawn seeds are below this (they are stored as floats in the run table: exact below 2**53).
SEED_LIMIT = 2**31
# The world effects, each a part of the world sections that can be switched on alone.
EFFECTS = ("wind", "turbulence", "gust", "actuators", "propellant", "sensors")
# Each effect's own dispersion (1-sigma field of Dispersions), zeroed when the effect is off.
_EFFECT_DISPERSION = {
    "wind": "wind_speed_m_s",
    "gust": "gust_start_s",
    "propellant": "isp_fraction",
    "sensors": "gyro_bias_deg_s",
}


def draw_world(
    dispersions: Dispersions,
    seed: int,
    runs: int,
    truncation_sigma: float,
    fixed_seed: int | None = None,
) -> np.ndarray:
    """The world draws of every run; shape (runs, 6), :data:`WORLD_DRAW_NAMES`.

    The four Gaussian columns are in physical units (the 1-sigma value of ``[dispersions]`` times
    a standard normal truncated at ``truncation_sigma``); the two seed columns are integers,
    drawn, or all ``fixed_seed`` when given (a seed has no size to scale: ``--dispersion-scale 0``
    keeps the scenario's own, as the nominal flight does). Run ``i`` uses its own stream (see the
    module docstring) and nothing else.
    """
    sigma = np.array([getattr(dispersions, n) for n in _GAUSSIAN_DRAWS], dtype=float)
    out = np.empty((runs, len(WORLD_DRAW_NAMES)))
    for i in range(runs):
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(i, WORLD_STREAM)))
        out[i, : len(sigma)] = truncated_standard_normal(rng, len(sigma), truncation_sigma) * sigma
        out[i, len(sigma) :] = rng.integers(0, SEED_LIMIT, size=len(_SEED_DRAWS))
    if fixed_seed is not None:
        out[:, len(sigma) :] = fixed_seed
    return out


def scaled_dispersions(scenario: Scenario, scale: float) -> Scenario:
    """``scenario`` with every 1-sigma value of ``[dispersions]`` multiplied by ``scale``.

    ``scale = 0`` is the nominal flight in every run: the vehicle draws and the world's Gaussian
    draws are all zero, and the campaign keeps the scenario's seeds (:func:`draw_world`).

    Raises
    ------
    ScenarioError
        ``scale`` negative or not finite, or a scaled value out of its range (the message names
        the dispersion and the scale).
    """
    if not (math.isfinite(scale) and scale >= 0):
        raise ScenarioError(f"--dispersion-scale: must be a finite number >= 0, got {scale}")
    d = scenario.dispersions
    scaled = Dispersions(**{f.name: getattr(d, f.name) * scale for f in dataclasses.fields(d)})
    out = dataclasses.replace(scenario, dispersions=scaled)
    try:
        validate_scenario(out)
    except ScenarioError as exc:
        raise ScenarioError(f"--dispersion-scale {scale:g}: {exc}") from None
    return out


def effects_present(scenario: Scenario) -> dict[str, bool]:
    """Which :data:`EFFECTS` the scenario's world has at all (at its own level)."""
    w, s = scenario.wind, scenario.sensors
    return {
        "wind": w.speed_m_s != 0.0 or scenario.dispersions.wind_speed_m_s > 0,
        "turbulence": w.turbulence != "none",
        "gust": w.gust_m_s != 0.0,
        "actuators": scenario.actuators != Actuators(),
        "propellant": scenario.propellant.isp_s > 0,
        "sensors": dataclasses.replace(s, rate_hz=Sensors.rate_hz) != Sensors()
        or scenario.dispersions.gyro_bias_deg_s > 0,
    }


def planned_world(scenario: Scenario) -> Scenario:
    """``scenario`` with its world reduced to the one its plan assumed (``[plan]`` flags).

    The steady shear at its nominal speed when the plan knows the wind, the propellant at its
    nominal Isp when it knows the propellant, the rate limits (no lags, no latency) when it
    knows them; no turbulence, gust or sensors, and none of the world's own dispersions. With
    a plan that knows nothing (or a world without effects) this is the first stage's world.
    """
    plan, w, a = scenario.plan, scenario.wind, scenario.actuators
    wind = Wind(reference_height_m=w.reference_height_m, shear_exponent=w.shear_exponent)
    if plan.knows_wind:
        wind = dataclasses.replace(wind, speed_m_s=w.speed_m_s)
    actuators = Actuators()
    if plan.knows_rate_limits:
        actuators = Actuators(
            gimbal_rate_max_deg_s=a.gimbal_rate_max_deg_s,
            throttle_rate_max_per_s=a.throttle_rate_max_per_s,
        )
    return dataclasses.replace(
        scenario,
        wind=wind,
        actuators=actuators,
        propellant=scenario.propellant if plan.knows_propellant else Propellant(),
        sensors=Sensors(),
        dispersions=dataclasses.replace(
            scenario.dispersions, **{field: 0.0 for field in _EFFECT_DISPERSION.values()}
        ),
    )


def effect_scenario(scenario: Scenario, active: Iterable[str]) -> Scenario:
    """``scenario``'s planned world (:func:`planned_world`) plus the effects in ``active``.

    "wind" is the steady shear (speed and profile) with its speed dispersion, "turbulence" the
    Dryden field (level and seed), "gust" the discrete gust with its timing dispersion;
    "actuators", "propellant" and "sensors" their whole sections, with the Isp and gyro-bias
    dispersions. The vehicle, its dispersions and the criteria stay. ``active = EFFECTS`` gives
    ``scenario`` back unchanged; ``active = ()`` is the planned world itself.
    """
    on = set(active)
    unknown = on - set(EFFECTS)
    if unknown:
        raise ScenarioError(f"unknown world effect(s) {sorted(unknown)} (known: {EFFECTS})")
    if on == set(EFFECTS):
        return scenario
    base = planned_world(scenario)
    w = scenario.wind
    wind = base.wind
    if "wind" in on:
        wind = dataclasses.replace(wind, speed_m_s=w.speed_m_s)
    if "turbulence" in on:
        wind = dataclasses.replace(wind, turbulence=w.turbulence, seed=w.seed)
    if "gust" in on:
        wind = dataclasses.replace(
            wind, gust_m_s=w.gust_m_s, gust_start_s=w.gust_start_s, gust_length_s=w.gust_length_s
        )
    dispersions = dataclasses.replace(
        scenario.dispersions,
        **{field: 0.0 for effect, field in _EFFECT_DISPERSION.items() if effect not in on},
    )
    return dataclasses.replace(
        base,
        wind=wind,
        actuators=scenario.actuators if "actuators" in on else base.actuators,
        propellant=scenario.propellant if "propellant" in on else base.propellant,
        sensors=scenario.sensors if "sensors" in on else base.sensors,
        dispersions=dispersions,
    )


def run_world_scenario(scenario: Scenario, world_draw: np.ndarray) -> tuple[Scenario, int]:
    """One run's world: ``scenario`` with its world sections dispersed by one row of draws.

    Parameters
    ----------
    scenario : Scenario
        The campaign's scenario (its world sections are the nominal world).
    world_draw : np.ndarray, shape (6,)
        A row of :func:`draw_world`.

    Returns
    -------
    (scenario, sensor_seed)
        Wind speed plus its draw (a draw beyond the speed reverses the wind: a calm scenario gets
        both signs equally), gust start plus its draw (held at >= 0), the turbulence seed, Isp
        times ``1 + draw``, gyro bias plus its draw; and the sensor-noise seed of the run.
    """
    d = dict(zip(WORLD_DRAW_NAMES, (float(v) for v in world_draw), strict=True))
    w, p, s = scenario.wind, scenario.propellant, scenario.sensors
    turbulence_seed, sensor_seed = int(d["turbulence_seed"]), int(d["sensor_seed"])
    wind = dataclasses.replace(
        w,
        speed_m_s=w.speed_m_s + d["wind_speed_m_s"],
        gust_start_s=max(0.0, w.gust_start_s + d["gust_start_s"]),
        seed=turbulence_seed,
    )
    out = dataclasses.replace(
        scenario,
        wind=wind,
        propellant=dataclasses.replace(p, isp_s=p.isp_s * (1.0 + d["isp_fraction"])),
        sensors=dataclasses.replace(s, gyro_bias_deg_s=s.gyro_bias_deg_s + d["gyro_bias_deg_s"]),
    )
    return out, sensor_seed
