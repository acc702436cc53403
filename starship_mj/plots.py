"""Shared plotting helpers (matplotlib, off-screen Agg backend, atomic PNG writes)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from starship_mj.results import atomic_path  # noqa: E402

# Display units of the six states (seed order): label, factor from SI/rad.
STATE_LABELS = (
    ("altitude r_up [m]", 1.0),
    ("north r_north [m]", 1.0),
    ("v_up [m/s]", 1.0),
    ("v_north [m/s]", 1.0),
    ("pitch phi [deg]", 180.0 / np.pi),
    ("pitch rate omega [deg/s]", 180.0 / np.pi),
)


def save_figure(fig: Any, path: str | Path, dpi: int = 110) -> Path:
    """Write a figure to PNG atomically and close it."""
    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=dpi, format="png", bbox_inches="tight")
    finally:
        plt.close(fig)
    return path


def plot_verification(trajectory: Any, propagations: dict[str, Any], path: str | Path) -> Path:
    """Seed Figure 10, quantified: collocated states (markers) vs propagated (lines), and the
    error of each state against time on a log scale, one line per interpolation."""
    t_fine = np.linspace(0.0, trajectory.t_final_s, 600)
    fig, axes = plt.subplots(4, 3, figsize=(13, 11), sharex=True)
    colors = {"consistent": "C0", "linear": "C3", "zoh": "C2"}
    for i, (label, scale) in enumerate(STATE_LABELS):
        ax = axes[2 * (i // 3), i % 3]
        ax.plot(trajectory.time_s, trajectory.state[:, i] * scale, "ko", ms=3, label="collocated")
        for name, prop in propagations.items():
            ax.plot(t_fine, prop(t_fine)[:, i] * scale, color=colors.get(name, "C4"), lw=1,
                    label=f"solve_ivp ({name})")  # fmt: skip
        ax.set_ylabel(label)
        err_ax = axes[2 * (i // 3) + 1, i % 3]
        for name, prop in propagations.items():
            err = np.abs(prop(trajectory.time_s)[:, i] - trajectory.state[:, i]) * scale
            err_ax.semilogy(trajectory.time_s, np.maximum(err, 1e-16),
                            color=colors.get(name, "C4"), lw=1, label=name)  # fmt: skip
        err_ax.set_ylabel("|error| " + label.split(" [")[-1].rstrip("]").join("[]"))
    axes[0, 0].legend(fontsize=7)
    axes[1, 0].legend(fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    fig.suptitle("V&V: collocated states vs solve_ivp (DOP853) re-propagation")
    return save_figure(fig, path)


def plot_aero_table(model: Any, path: str | Path, table: np.ndarray | None = None) -> Path:
    """The three coefficients against angle of attack (like the seed's Figure 3).

    ``table`` (n, 4), if given, is drawn as markers over the smooth series the physics uses.
    """
    alpha = np.linspace(0.0, 360.0, 721)
    coeffs = model.coefficients_deg(alpha)
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for i, (name, color) in enumerate((("C_x", "C0"), ("C_z", "C1"), ("C_M", "C2"))):
        ax.plot(alpha, coeffs[i], color=color, label=f"{name} (series used by the physics)")
        if table is not None:
            ax.plot(table[:, 0], table[:, i + 1], ".", color=color, ms=4)
    for a, text in ((180.0, "tail-first\n(landing)"), (270.0, "belly-flop\n(start)")):
        ax.axvline(a, color="0.6", lw=0.8, ls="--")
        ax.text(a + 3, ax.get_ylim()[1] * 0.8, text, fontsize=8, color="0.3")
    ax.set_xlim(0, 360)
    ax.set_xticks(np.arange(0, 361, 45))
    ax.set_xlabel("angle of attack alpha [deg]")
    ax.set_ylabel("coefficient [-]")
    ax.set_title(f"Aerodynamic table ({model.source}); dots: CSV rows")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower left")
    return save_figure(fig, path)
