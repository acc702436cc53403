"""``envelope.png``: heatmaps of an envelope, drawn from the ``envelope.json`` document alone.

Panels: the verdict at each point (feasible / infeasible / unsolved, with the binding constraint
written in the cell where the elastic diagnosis named one), the final time, the cost, and one
landed/not-landed map per flown mode. The seed's start is marked on every panel.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.colors import ListedColormap

from starship_mj.plots import plt, save_figure

# Verdict -> (code, colour) of the feasibility panel.
VERDICTS = {"feasible": (0, "#4caf50"), "unsolved": (1, "#ffb300"), "infeasible": (2, "#c62828")}
LANDED_COLOURS = ("#c62828", "#4caf50")  # not landed, landed
# Cells with text annotations are only written below this many points (else unreadable).
MAX_ANNOTATED_POINTS = 150


def _edges(values: list[float]) -> np.ndarray:
    """Cell edges around the grid values (midpoints; half a step beyond the ends)."""
    v = np.asarray(values, dtype=float)
    if v.size == 1:
        return np.array([v[0] - 0.5, v[0] + 0.5])
    mid = 0.5 * (v[1:] + v[:-1])
    return np.concatenate([[2 * v[0] - mid[0]], mid, [2 * v[-1] - mid[-1]]])


def _grid(doc: Mapping[str, Any], key: str) -> np.ndarray:
    """A ny x nx grid of numbers, NaN where null."""
    return np.array([[np.nan if v is None else float(v) for v in row] for row in doc[key]])


def _binding(diagnosis: Mapping[str, Any] | None) -> str | None:
    """The largest violation's constraint name of an elastic diagnosis, if any."""
    if not diagnosis or not diagnosis.get("violations"):
        return None
    violations = diagnosis["violations"]
    name = max(violations, key=lambda k: abs(_amount(violations[k])))
    return str(name)


def _amount(value: Any) -> float:
    if isinstance(value, Mapping):
        value = value.get("amount", 0.0)
    try:
        return float(value)
    except (TypeError, ValueError):
        return 0.0


def write_envelope_plot(doc: Mapping[str, Any], path: str | Path) -> Path:
    """Draw the envelope panels of ``doc`` (an ``envelope.json`` document) into ``path``."""
    modes = list(doc.get("landed", {}))
    panels = ["verdict", "t_final_s", "cost", *[f"landed:{m}" for m in modes]]
    ncol = min(3, len(panels))
    nrow = -(-len(panels) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.6 * ncol, 3.9 * nrow), squeeze=False)
    xe, ye = _edges(doc["x"]["values"]), _edges(doc["y"]["values"])
    for ax, panel in zip(axes.flat, panels, strict=False):
        if panel == "verdict":
            _verdict_panel(ax, doc, xe, ye)
        elif panel.startswith("landed:"):
            _landed_panel(ax, doc, panel.partition(":")[2], xe, ye)
        else:
            label = "final time t_f [s]" if panel == "t_final_s" else "cost [-]"
            mesh = ax.pcolormesh(xe, ye, _grid(doc, panel), cmap="viridis", shading="flat")
            fig.colorbar(mesh, ax=ax, label=label)
            ax.set_title(label)
        _mark_seed(ax, doc)
        ax.set_xlabel(doc["x"]["key"])
        ax.set_ylabel(doc["y"]["key"])
    for ax in list(axes.flat)[len(panels) :]:
        ax.set_visible(False)
    counts = doc.get("counts", {})
    fig.suptitle(
        f"Landing envelope: {counts.get('feasible', '?')}/{counts.get('points', '?')} points "
        "with a plan (star: the seed's start)"
    )
    fig.tight_layout()
    return save_figure(fig, path)


def _verdict_panel(ax: Any, doc: Mapping[str, Any], xe: np.ndarray, ye: np.ndarray) -> None:
    codes = np.array([[VERDICTS.get(v, (1, ""))[0] for v in row] for row in doc["verdict"]])
    cmap = ListedColormap([c for _, c in VERDICTS.values()])
    ax.pcolormesh(xe, ye, codes, cmap=cmap, vmin=-0.5, vmax=2.5, shading="flat")
    ax.set_title("plan: green feasible, amber unsolved, red infeasible")
    diagnoses = doc.get("diagnosis") or []
    if codes.size > MAX_ANNOTATED_POINTS:
        return
    xs, ys = doc["x"]["values"], doc["y"]["values"]
    for j, row in enumerate(diagnoses):
        for i, diag in enumerate(row):
            name = _binding(diag)
            if name is not None:
                ax.text(xs[i], ys[j], name, ha="center", va="center", fontsize=6)


def _landed_panel(
    ax: Any, doc: Mapping[str, Any], mode: str, xe: np.ndarray, ye: np.ndarray
) -> None:
    landed = np.array(doc["landed"][mode], dtype=float)
    feasible = np.array(doc["feasible"], dtype=bool)
    landed[~feasible] = np.nan  # nothing was flown there
    ax.pcolormesh(
        xe, ye, landed, cmap=ListedColormap(LANDED_COLOURS), vmin=0, vmax=1, shading="flat"
    )
    n = int(feasible.sum())
    got = int(np.nansum(landed))
    ax.set_title(f"{mode}: landed {got}/{n} feasible (green); blank: no plan")


def _mark_seed(ax: Any, doc: Mapping[str, Any]) -> None:
    seed = doc.get("seed_start") or {}
    x, y = seed.get(doc["x"]["key"]), seed.get(doc["y"]["key"])
    if x is not None and y is not None:
        ax.plot([x], [y], marker="*", color="white", markeredgecolor="black", markersize=14)
