"""How well the navigation EKF tracks the seed plan flown open loop in the realistic world, for a
few process-noise levels: the filter's consistency (mean NEES against its state count) and its
errors. The truth is solve_ivp through the realistic wind (steady + Dryden + seeded per run), the
measurements the realistic sensors with a 1-sigma gyro bias; the filter knows neither the wind
nor the bias (it estimates the bias).

Run: ``python bench/ekf_tuning.py [--runs N]``. Prints one line per process-noise level.
"""

from __future__ import annotations

import argparse
import dataclasses
import math

import numpy as np

import optimize
from starship_mj.layout import BASE_SLICE, OMEGA, PHI, R_NORTH, R_UP, V_NORTH, V_UP
from starship_mj.physics import casadi_rhs_function, params_from_scenario
from starship_mj.scenario import resolve_scenario_arg
from starship_mj.verify import propagate
from starship_mj.world.build import build_world
from starship_mj.world.ekf import navigation_filter
from starship_mj.world.sensors import SensorModel, SensorSuite

# Process-noise levels tried: (q_up, q_north) in (m/s^2)^2/Hz, q_pitch in (rad/s^2)^2/Hz.
LEVELS = ((0.001, 1e-7), (0.01, 1e-6), (0.1, 1e-5), (1.0, 1e-4), (10.0, 1e-3))
INITIAL_SIGMA = (2.0, 2.0, 0.5, 0.5, math.radians(1.0), math.radians(0.5))


def truth_run(realistic, reference, params, run: int):
    """The open-loop flight through run ``run``'s turbulence (solve_ivp)."""
    scenario = dataclasses.replace(realistic, wind=dataclasses.replace(realistic.wind, seed=run))
    world = build_world(scenario, reference.time_s, reference.state)
    return propagate(reference, params, wind=world.wind.value)


def one_run(realistic, reference, truth, rhs, run: int, q: float, q_pitch: float):
    bias = math.radians(realistic.dispersions.gyro_bias_deg_s)
    model = dataclasses.replace(SensorModel.from_section(realistic.sensors), gyro_bias_rad_s=bias)
    sensors = SensorSuite(model, seed=run)
    ekf = navigation_filter(
        rhs, model, reference.state[0][BASE_SLICE], INITIAL_SIGMA, (q, q, q_pitch), bias
    )
    dt = model.period_s
    steps = int(reference.t_final_s / dt)
    nees, err = [], []
    for k in range(1, steps + 1):
        u = reference.control_at((k - 0.5) * dt)  # the plan's control over the step
        x = truth(k * dt)
        ekf.step(u, sensors.measure(k, x).z)
        e = np.append(x[BASE_SLICE], bias) - ekf.x
        nees.append(e @ np.linalg.solve(ekf.P, e))
        err.append(e)
    return np.array(nees), np.array(err)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--runs", type=int, default=6)
    args = parser.parse_args()
    seed = resolve_scenario_arg("seed")
    realistic = resolve_scenario_arg("realistic")
    reference = optimize.solve(seed).trajectory
    params = params_from_scenario(seed)
    rhs = casadi_rhs_function(params)
    print(f"EKF on the seed plan in the realistic world, {args.runs} runs (7 states: mean NEES 7 "
          "is consistent)")  # fmt: skip
    truths = [truth_run(realistic, reference, params, r) for r in range(args.runs)]
    for q, q_pitch in LEVELS:
        nees, errs = zip(
            *(
                one_run(realistic, reference, truth, rhs, r, q, q_pitch)
                for r, truth in enumerate(truths)
            ),
            strict=True,
        )
        e = np.concatenate(errs)
        rms = np.sqrt(np.mean(e**2, axis=0))
        print(
            f"  q = {q:6g} (m/s^2)^2/Hz, q_pitch = {q_pitch:.0e}: mean NEES "
            f"{np.mean(np.concatenate(nees)):8.1f}; RMS error altitude {rms[R_UP]:.2f} m, "
            f"north {rms[R_NORTH]:.2f} m, v_up {rms[V_UP]:.2f} m/s, v_north {rms[V_NORTH]:.2f} m/s, "
            f"pitch {math.degrees(rms[PHI]):.3f} deg, pitch rate {math.degrees(rms[OMEGA]):.3f} "
            f"deg/s, bias {math.degrees(rms[-1]):.4f} deg/s"
        )


if __name__ == "__main__":
    main()
