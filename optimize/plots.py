"""Figures of a solution (matplotlib, Agg): states and controls, costates, Hamiltonian.

They mirror the seed's Figures 8, 9 and 7. Collocation points are drawn as markers, the
transcription's interpolant as lines. Each PNG is written atomically. Every state of the plan's
layout is drawn, the mass and its costate too when the plan burns propellant.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from optimize.solution import Solution
from starship_mj.results import atomic_path

PLOT_FILES = ("states_controls.png", "costates.png", "hamiltonian.png")
# Points per segment of the dense interpolant lines.
_DENSE = 12


def _figure(rows: int, cols: int, size: tuple[float, float]) -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(rows, cols, figsize=size, sharex=True, squeeze=False)
    return plt, fig, axes


def _dense_times(sol: Solution) -> np.ndarray:
    b = sol.trajectory.segment_bounds_s
    parts = [np.linspace(b[j], b[j + 1], _DENSE, endpoint=False) for j in range(len(b) - 1)]
    return np.concatenate([*parts, [b[-1]]])


def _save(plt: Any, fig: Any, path: Path) -> None:
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def write_plots(sol: Solution, folder: str | Path) -> list[Path]:
    """Write the three figures into ``folder``; returns their paths."""
    folder = Path(folder)
    tr = sol.trajectory
    t = tr.time_s
    td = _dense_times(sol)
    xd = sol.state_at(td)
    layout = sol.plan.layout
    n_st = layout.size
    # Angles are shown in degrees.
    shown = [180 / np.pi if unit.startswith("rad") else 1.0 for unit in layout.units]
    units = [unit.replace("rad", "deg") for unit in layout.units]
    paths = []

    plt, fig, axes = _figure((n_st + 3) // 2, 2, (11, 2.5 * ((n_st + 3) // 2)))
    for i in range(n_st):
        ax = axes.flat[i]
        ax.plot(td, xd[:, i] * shown[i], "-", lw=1.2)
        ax.plot(t, tr.state[:, i] * shown[i], ".", ms=3)
        ax.set_ylabel(f"{layout.names[i]} [{units[i]}]")
    ctl_t = td[:-1]
    ud = np.vstack([sol.trajectory.control_at(ctl_t)])
    for k, (name, factor, unit) in enumerate(
        (("throttle", 1.0, "-"), ("gimbal", 180 / np.pi, "deg"))
    ):
        ax = axes.flat[n_st + k]
        ax.plot(ctl_t, ud[:, k] * factor, "-", lw=1.2)
        ax.plot(t[:-1], tr.control[:, k] * factor, ".", ms=3)
        ax.set_ylabel(f"{name} [{unit}]")
        ax.set_xlabel("t [s]")
    for ax in axes.flat[n_st + 2 :]:
        ax.set_visible(False)
    fig.suptitle(f"States and controls (t_f = {sol.t_final_s:.3f} s, {sol.nodes} nodes)")
    paths.append(folder / PLOT_FILES[0])
    _save(plt, fig, paths[-1])

    plt, fig, axes = _figure((n_st + 1) // 2, 2, (11, 2.7 * ((n_st + 1) // 2)))
    lam_d = sol.costate_at(td[:-1])
    for i in range(n_st):
        ax = axes.flat[i]
        ax.plot(td[:-1], lam_d[:, i], "-", lw=1.2)
        ax.plot(t[:-1], sol.costate[:, i], ".", ms=3)
        ax.set_ylabel(f"lambda_{layout.names[i]}")
        ax.ticklabel_format(axis="y", useOffset=False)
        values = sol.costate[:, i]
        mid, spread = float(np.mean(values)), float(np.ptp(values))
        if spread <= 1e-6 * max(abs(mid), 1e-300):  # constant (lambda_r): show it as a flat line
            pad = max(abs(mid), 1e-12)
            ax.set_ylim(mid - pad, mid + pad)
    for ax in axes.flat[n_st:]:
        ax.set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle("Costates (from the NLP multipliers)")
    paths.append(folder / PLOT_FILES[1])
    _save(plt, fig, paths[-1])

    plt, fig, axes = _figure(1, 1, (8, 4))
    ax = axes[0, 0]
    ax.plot(t[:-1], sol.hamiltonian, ".-", ms=3, lw=0.8)
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("H")
    ax.set_title(f"Hamiltonian (max |H| = {sol.hamiltonian_max_abs:.2e}; should be 0)")
    paths.append(folder / PLOT_FILES[2])
    _save(plt, fig, paths[-1])
    return paths


def plot_diagnosis(trajectory: Any, violations: dict[str, Any], path: str | Path) -> Path:
    """The least-violation trajectory of an infeasible start (``diagnosis.png``).

    The path in the (north, up) plane and the velocities, pitch and controls against time; the
    title lists each violated requirement with its amount.
    """
    plt, fig, axes = _figure(2, 2, (11, 7))
    t, x, u = trajectory.time_s, trajectory.state, trajectory.control
    ax = axes[0, 0]
    ax.plot(x[:, 1], x[:, 0], ".-", ms=3)
    ax.set_xlabel("north [m]")
    ax.set_ylabel("up [m]")
    ax = axes[0, 1]
    ax.plot(t, x[:, 2], ".-", ms=3, label="v_up")
    ax.plot(t, x[:, 3], ".-", ms=3, label="v_north")
    ax.set_ylabel("velocity [m/s]")
    ax.legend(fontsize=8)
    ax = axes[1, 0]
    ax.plot(t, np.degrees(x[:, 4]), ".-", ms=3)
    ax.set_ylabel("pitch [deg]")
    ax.set_xlabel("t [s]")
    ax = axes[1, 1]
    ax.plot(t[:-1], u[:, 0], ".-", ms=3, label="throttle")
    ax.plot(t[:-1], np.degrees(u[:, 1]) / 10.0, ".-", ms=3, label="gimbal / 10 deg")
    ax.set_xlabel("t [s]")
    ax.legend(fontsize=8)
    shown = ", ".join(f"{k} {v['amount']:.3g} {v['unit']}" for k, v in violations.items())
    fig.suptitle("Least-violation trajectory: " + (shown or "no violation"), fontsize=10)
    path = Path(path)
    _save(plt, fig, path)
    return path
