"""Cost of the world models on the flight's hot paths (docs/world.md).

Run: ``python bench/world_speed.py``. Prints medians over repeats: microseconds per call of what a
force callback calls at every RK4 stage (wind, flown actuators), what a controller calls at the
sensor rate (measurement, EKF step), and milliseconds to build one flight's turbulence.
"""

from __future__ import annotations

import math
import statistics
import time

import numpy as np

from starship_mj.physics import casadi_rhs_function, params_from_scenario
from starship_mj.scenario import resolve_scenario_arg
from starship_mj.world.actuators import ActuatorModel, FlownActuators
from starship_mj.world.ekf import navigation_filter
from starship_mj.world.sensors import SensorModel, SensorSuite
from starship_mj.world.wind import AirspeedProfile, WindField

FLIGHT_S = 20.0  # a seed-like flight: the realisation covers it plus the margin


def median_us(fn, calls: int, repeats: int = 7) -> float:
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for i in range(calls):
            fn(i)
        samples.append((time.perf_counter() - t0) / calls * 1e6)
    return statistics.median(samples)


def main() -> None:
    s = resolve_scenario_arg("realistic")
    t = np.linspace(0.0, FLIGHT_S, 101)
    profile = AirspeedProfile.from_path(
        t, np.linspace(550.0, 20.0, 101), np.linspace(-123.0, 0.0, 101), np.zeros(101), s.wind
    )
    build_ms = median_us(lambda i: WindField(s.wind, profile), 3, repeats=5) / 1e3
    calm = WindField(resolve_scenario_arg("seed").wind)
    windy = WindField(s.wind, profile)
    dt = 1.0 / 600.0  # RK4 stage spacing at the 1/150 s MuJoCo step
    calm_us = median_us(lambda i: calm.value(i * dt, 300.0), 50000)
    windy_us = median_us(lambda i: windy.value((i % 12000) * dt, 300.0), 50000)

    flown = FlownActuators(ActuatorModel.from_section(s.actuators), (0.6, 0.0))
    for k in range(1000):
        flown.command(k * 0.02, (0.6 + 0.2 * math.sin(k * 0.1), 0.1 * math.cos(k * 0.07)))
    actuator_us = median_us(lambda i: flown.value((i % 12000) * dt), 50000)

    model = SensorModel.from_section(s.sensors)
    suite = SensorSuite(model, 0)
    x = np.array(s.initial_state())
    measure_us = median_us(lambda i: suite.measure(i, x, 100.0), 5000)
    rhs = casadi_rhs_function(params_from_scenario(s))
    sigma0 = (2.0, 2.0, 0.5, 0.5, 0.02, 0.01)
    ekf = navigation_filter(rhs, model, x, sigma0, (0.5, 0.5, 1e-6), math.radians(0.02))
    z = suite.measure(1, x).z
    ekf_us = median_us(lambda i: ekf.step((0.6, 0.0), z), 500)

    print("world model cost (median of repeats; single process)")
    print(f"  WindField build, moderate, {FLIGHT_S:.0f} s + margin  {build_ms:8.2f} ms/flight")
    print(f"  WindField.value, calm                 {calm_us:8.2f} us/call")
    print(f"  WindField.value, shear + turbulence   {windy_us:8.2f} us/call")
    print(f"  FlownActuators.value (1000 commands)  {actuator_us:8.2f} us/call")
    print(f"  SensorSuite.measure                   {measure_us:8.2f} us/call")
    print(f"  EKF step (7 states, predict + update) {ekf_us:8.2f} us/call")


if __name__ == "__main__":
    main()
