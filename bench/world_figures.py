"""Figures of the world models for docs/world.md: the realistic wind along a plan, the turbulence
spectra against the Dryden model, and the realistic actuators' response to a command step.

Run: ``python bench/world_figures.py DIR [--out docs/world_models.png]`` with DIR a solution folder
(``starship-mj solve --out DIR``). Prints the break frequencies and sigmas it plots.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import scipy.signal

from starship_mj.results import load_solution
from starship_mj.scenario import resolve_scenario_arg
from starship_mj.world.actuators import ActuatorModel, FlownActuators
from starship_mj.world.wind import (
    AirspeedProfile,
    WindField,
    dryden_psd_u,
    dryden_psd_w,
    dryden_scales,
    steady_wind_north_m_s,
    turbulence_samples,
)


def wind_along_plan(ax: plt.Axes, folder: Path) -> None:
    sol = load_solution(folder)
    t, x = sol.trajectory.time_s, sol.trajectory.state
    wind = resolve_scenario_arg("realistic").wind
    profile = AirspeedProfile.from_path(t, x[:, 0], x[:, 2], x[:, 3], wind)
    grid = np.linspace(0.0, t[-1], 900)
    h = np.interp(grid, t, x[:, 0])
    for seed in range(3):
        field = WindField(dataclasses.replace(wind, seed=seed), profile)
        values = np.array([field.value(tk, hk) for tk, hk in zip(grid, h, strict=True)])
        ax.plot(grid, values[:, 1], lw=0.8, color=f"C{seed}", label=f"w_north, seed {seed}")
        ax.plot(grid, values[:, 0], lw=0.8, ls="--", color=f"C{seed}")
    shear = [steady_wind_north_m_s(hk, wind) for hk in h]
    ax.plot(grid, shear, color="k", lw=1.5, label="steady shear")
    ax.set(xlabel="time along the plan (s)", ylabel="air velocity (m/s)")
    ax.set_title("realistic wind along the seed plan (dashed: w_up)", fontsize=9)
    ax.legend(fontsize=7)


def spectra(ax: plt.Axes) -> None:
    altitude_m, airspeed_m_s = 30.0, 120.0
    s = dryden_scales(altitude_m, "moderate")
    profile = AirspeedProfile.constant(altitude_m, airspeed_m_s)
    _, u, w = turbulence_samples("moderate", 1, profile, 8000.0)
    for name, samples, psd, sigma, length, color in (
        ("u (north)", u, dryden_psd_u, s.sigma_u_m_s, s.length_u_m, "C0"),
        ("w (up)", w, dryden_psd_w, s.sigma_w_m_s, s.length_w_m, "C3"),
    ):
        f_hz, p_hz = scipy.signal.welch(samples, fs=100.0, nperseg=2**14)
        time_scale = length / airspeed_m_s
        model = 2 * math.pi * psd(2 * math.pi * f_hz, sigma, time_scale)
        ax.loglog(f_hz[1:], p_hz[1:], color=color, lw=0.6, alpha=0.7, label=f"{name}, realisation")
        ax.loglog(f_hz[1:], model[1:], color="k", lw=1.0, ls=":")
        print(f"{name}: break {1 / (2 * math.pi * time_scale):.3f} Hz, sigma {sigma:.2f} m/s")
    ax.set(xlabel="frequency (Hz)", ylabel="PSD ((m/s)^2/Hz)", xlim=(1e-3, 50))
    ax.set_title("moderate Dryden at 30 m, 120 m/s (dotted: model)", fontsize=9)
    ax.legend(fontsize=7)


def actuator_step(ax: plt.Axes) -> None:
    model = ActuatorModel.from_section(resolve_scenario_arg("realistic").actuators)
    flown = FlownActuators(model, (0.4, 0.0))
    flown.command(0.1, (1.0, math.radians(10.0)))
    flown.command(1.0, (0.4, math.radians(-5.0)))
    t = np.linspace(0.0, 2.0, 801)
    values = np.array([flown.value(tk) for tk in t])
    commands = np.array(
        [(0.4, 0.0) if tk < 0.1 else (1.0, 10.0) if tk < 1.0 else (0.4, -5.0) for tk in t]
    )
    ax.plot(t, commands[:, 1], color="C1", lw=0.8, ls="--", label="gimbal command (deg)")
    ax.plot(t, np.degrees(values[:, 1]), color="C1", label="gimbal flown (deg)")
    ax.plot(t, 10 * commands[:, 0], color="C2", lw=0.8, ls="--", label="10 x throttle command")
    ax.plot(t, 10 * values[:, 0], color="C2", label="10 x throttle flown")
    ax.set(xlabel="time (s)")
    ax.set_title("realistic actuators: 0.02 s delay, rate limits, lags", fontsize=9)
    ax.legend(fontsize=7)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("folder", type=Path)
    parser.add_argument("--out", type=Path, default=Path("docs/world_models.png"))
    args = parser.parse_args()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    wind_along_plan(axes[0], args.folder)
    spectra(axes[1])
    actuator_step(axes[2])
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
