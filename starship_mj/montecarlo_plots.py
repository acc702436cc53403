"""Plots of a Monte Carlo campaign: touchdown scatter, histograms, landed fraction with its CI.

The plots read the campaign's result data -- the run table (the columns of
``montecarlo_runs.npz``) and the summary document (``montecarlo.json``) -- through
:class:`CampaignData`, never the Monte Carlo engine, so they can be redrawn from a folder alone
(:meth:`CampaignData.from_folder`).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from starship_mj.plots import plt, save_figure
from starship_mj.stats import run_table_prefix, wilson_interval

MODE_STYLE = {
    "open-loop": ("C3", "s"),
    "tracking": ("C0", "o"),
    "pd": ("C1", "^"),
    "mpc": ("C2", "D"),
}
# The running landed-fraction band is evaluated at most at this many run counts (log-spaced):
# scipy's Wilson interval costs ~0.5 ms a call, so one per run would take ~1 s per 1000 runs,
# and the band looks the same.
RUNNING_POINTS = 200
# The by-effect figure's file (written only for a campaign flown with --by-effect).
BY_EFFECT_PLOT = "montecarlo_by_effect.png"


@dataclass(frozen=True)
class CampaignData:
    """A campaign as the plots see it: plain result data.

    Attributes
    ----------
    table : mapping column name -> ndarray, shape (runs,)
        The run table (``montecarlo_runs.npz``), mode columns prefixed ``open_loop_`` etc.
    modes : tuple of str
        The flown modes: the summary's entries that carry a ``landed_fraction``.
    runs, seed : int
    criteria : mapping
        The touchdown criteria (``montecarlo.json`` ``criteria``; ``max_v_up_m_s``, ...).
    final_north_m : float
        North coordinate of the landing point (m); misses are measured from it.
    """

    table: Mapping[str, np.ndarray]
    modes: tuple[str, ...]
    runs: int
    seed: int
    criteria: Mapping[str, float]
    final_north_m: float

    @classmethod
    def from_results(
        cls, table: Mapping[str, np.ndarray], summary: Mapping[str, Any]
    ) -> CampaignData:
        """From a run table and its ``montecarlo.json`` document."""
        modes = tuple(
            k for k, v in summary.items() if isinstance(v, Mapping) and "landed_fraction" in v
        )
        return cls(
            table=table,
            modes=modes,
            runs=int(summary["runs"]),
            seed=int(summary["seed"]),
            criteria=summary["criteria"],
            final_north_m=float(summary["scenario"]["final"]["north_m"]),
        )

    @classmethod
    def from_folder(cls, folder: str | Path) -> CampaignData:
        """From the ``montecarlo_runs.npz`` and ``montecarlo.json`` written into ``folder``."""
        folder = Path(folder)
        with np.load(folder / "montecarlo_runs.npz", allow_pickle=False) as data:
            table = {k: data[k] for k in data.files}
        summary = json.loads((folder / "montecarlo.json").read_text(encoding="utf-8"))
        return cls.from_results(table, summary)

    def column(self, mode: str, name: str) -> np.ndarray:
        """One touchdown field of every run in ``mode``; shape (runs,)."""
        return np.asarray(self.table[run_table_prefix(mode) + name])


def _style(mode: str, k: int) -> tuple[str, str]:
    """(colour, marker) of a mode: the fixed pair of a known mode, else the k-th cycle colour."""
    return MODE_STYLE.get(mode, (f"C{(k + 4) % 10}", "^"))


def plot_touchdown_scatter(result: CampaignData, path: str | Path) -> Path:
    """North miss vs vertical touchdown speed, both modes, with the criteria box."""
    crit = result.criteria
    north_f = result.final_north_m
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.2))
    for ax, zoom in zip(axes, (False, True), strict=True):
        for k, mode in enumerate(result.modes):
            color, marker = _style(mode, k)
            miss = result.column(mode, "north_m") - north_f
            v_up = np.abs(result.column(mode, "v_up_m_s"))
            landed = result.column(mode, "landed").astype(bool)
            ok = np.isfinite(miss) & np.isfinite(v_up)
            frac = landed.mean()
            ax.scatter(
                miss[ok & landed],
                v_up[ok & landed],
                s=10,
                color=color,
                marker=marker,
                alpha=0.6,
                label=f"{mode}: landed ({frac:.1%})",
            )
            ax.scatter(
                miss[ok & ~landed],
                v_up[ok & ~landed],
                s=18,
                color=color,
                marker="x",
                alpha=0.8,
                label=f"{mode}: not landed",
            )
        box_x = [
            -crit["max_north_miss_m"],
            crit["max_north_miss_m"],
            crit["max_north_miss_m"],
            -crit["max_north_miss_m"],
            -crit["max_north_miss_m"],
        ]
        box_y = [0, 0, crit["max_v_up_m_s"], crit["max_v_up_m_s"], 0]
        ax.plot(box_x, box_y, "k--", lw=1.2, label="touchdown criteria")
        ax.set_xlabel("north miss at touchdown [m]")
        ax.set_ylabel("|vertical speed| at touchdown [m/s]")
        ax.grid(alpha=0.3)
        if zoom:
            ax.set_xlim(-2 * crit["max_north_miss_m"], 2 * crit["max_north_miss_m"])
            ax.set_ylim(0, 2 * crit["max_v_up_m_s"])
            ax.set_title("zoom on the criteria box")
        else:
            ax.set_title(f"{result.runs} dispersed runs, seed {result.seed}")
            ax.legend(fontsize=8, loc="upper right")
    fig.suptitle("Monte Carlo touchdown: open loop vs tracking (the reference is not dispersed)")
    return save_figure(fig, path)


def plot_histograms(result: CampaignData, path: str | Path) -> Path:
    """Histograms of the five touchdown quantities (absolute values), both modes, with limits."""
    crit = result.criteria
    north_f = result.final_north_m
    items = (
        ("|v_up| [m/s]", "v_up_m_s", 0.0, crit["max_v_up_m_s"]),
        ("|v_north| [m/s]", "v_north_m_s", 0.0, crit["max_v_north_m_s"]),
        ("|north miss| [m]", "north_m", north_f, crit["max_north_miss_m"]),
        ("|pitch| [deg]", "pitch_deg", 0.0, crit["max_pitch_deg"]),
        ("|pitch rate| [deg/s]", "pitch_rate_deg_s", 0.0, crit["max_pitch_rate_deg_s"]),
    )
    fig, axes = plt.subplots(2, 3, figsize=(14, 7.5))
    flat = axes.ravel()
    for ax, (label, fld, offset, limit) in zip(flat, items, strict=False):
        data = {m: np.abs(result.column(m, fld) - offset) for m in result.modes}
        # Zoom on the criterion (3x the limit): the region that decides landed or not; the last
        # bin collects everything beyond, so open-loop tails stay counted.
        top = 3.0 * limit
        bins = np.linspace(0.0, top, 40)
        for k, mode in enumerate(result.modes):
            d = data[mode]
            d = np.clip(d[np.isfinite(d)], 0.0, top)  # the last bin collects the tail
            ax.hist(d, bins=bins, color=_style(mode, k)[0], alpha=0.55, label=mode)
        ax.axvline(limit, color="k", ls="--", lw=1.2, label="criterion")
        ax.set_xlabel(label + " (last bin: all beyond)")
        ax.set_ylabel("runs")
        ax.grid(alpha=0.3)
    flat[0].legend(fontsize=8)
    ax = flat[-1]
    flown = {m: result.column(m, "outcome").astype(str) for m in result.modes}
    outcomes = sorted({str(o) for m in result.modes for o in flown[m]})
    y = np.arange(len(outcomes))
    height = 0.8 / max(1, len(result.modes))
    for k, mode in enumerate(result.modes):
        counts = [int(np.sum(flown[mode] == o)) for o in outcomes]
        offset = height * (k - 0.5 * (len(result.modes) - 1))
        ax.barh(y + offset, counts, height=height, color=_style(mode, k)[0], label=mode)
    ax.set_yticks(y, [o if len(o) <= 32 else o[:30] + "..." for o in outcomes], fontsize=7)
    ax.set_xlabel("runs")
    ax.set_title("outcomes")
    fig.suptitle(f"Touchdown state distributions, {result.runs} dispersed runs")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_landed_fraction(result: CampaignData, path: str | Path) -> Path:
    """Landed fraction per mode with its Wilson 95 % interval, and its running estimate."""
    fig, (ax, ax_run) = plt.subplots(1, 2, figsize=(12, 4.5))
    for k, mode in enumerate(result.modes):
        landed = result.column(mode, "landed").astype(bool)
        n = landed.size
        lo, hi = wilson_interval(int(landed.sum()), n)
        p = landed.mean()
        color = _style(mode, k)[0]
        ax.bar(k, p, color=color, alpha=0.7)
        ax.errorbar(
            k, p, yerr=[[max(0.0, p - lo)], [max(0.0, hi - p)]], color="k", capsize=8, lw=1.5
        )
        ax.text(
            k,
            min(1.02, hi + 0.02),
            f"{p:.1%}\n[{lo:.1%}, {hi:.1%}]",
            ha="center",
            va="bottom",
            fontsize=9,
        )
        counts = np.cumsum(landed)
        trials = np.arange(1, n + 1)
        at = np.unique(np.geomspace(1, n, min(n, RUNNING_POINTS)).round().astype(int))
        bounds = np.array([wilson_interval(int(counts[t - 1]), int(t)) for t in at])
        ax_run.plot(trials, counts / trials, color=color, label=mode)
        ax_run.fill_between(at, bounds[:, 0], bounds[:, 1], color=color, alpha=0.2)
    ax.axhline(0.99, color="0.4", ls=":", lw=1, label="99 % target")
    ax.set_xticks(range(len(result.modes)), result.modes)
    ax.set_ylim(0, 1.15)
    ax.set_ylabel("landed fraction")
    ax.set_title("landed fraction, Wilson 95 % interval")
    ax.legend(fontsize=8, loc="upper left")
    ax_run.set_xlabel("runs")
    ax_run.set_ylabel("landed fraction so far")
    ax_run.set_ylim(0, 1.05)
    ax_run.set_title("running estimate (band: Wilson 95 %)")
    ax_run.grid(alpha=0.3)
    ax_run.legend(fontsize=8)
    return save_figure(fig, path)


def plot_by_effect(by_effect: Mapping[str, Any], path: str | Path) -> Path:
    """Landed fraction per mode with each world effect alone (``montecarlo.json`` ``by_effect``).

    Bars with their Wilson 95 % interval, one group per row (``none``, each effect, ``all``);
    an effect the scenario does not have is marked, not drawn.
    """
    names = list(by_effect["effects"])
    rows = by_effect["rows"]
    modes = [m for m in MODE_STYLE if any(m in rows[n] for n in names)]
    fig, ax = plt.subplots(figsize=(10, 4.2), constrained_layout=True)
    width = 0.8 / max(1, len(modes))
    for j, mode in enumerate(modes):
        color, _ = _style(mode, j)
        for k, name in enumerate(names):
            x = k + (j - (len(modes) - 1) / 2) * width
            entry = rows[name].get(mode)
            if entry is None:
                if j == 0:
                    ax.text(k, 0.02, "not in\nthis world", ha="center", va="bottom", fontsize=8)
                continue
            p = float(entry["landed_fraction"])
            lo, hi = entry["landed_fraction_ci95"]
            ax.bar(x, p, width * 0.9, color=color, label=mode if k == 0 else None)
            ax.errorbar(x, p, yerr=[[p - lo], [hi - p]], color="k", capsize=3, lw=1)
            ax.text(x, min(1.08, hi + 0.01), f"{p:.0%}", ha="center", va="bottom", fontsize=8)
    ax.axhline(0.95, color="0.4", ls=":", lw=1, label="95 % target")
    ax.set_xticks(range(len(names)), names)
    ax.set_ylim(0, 1.15)
    ax.set_ylabel("landed fraction")
    ax.set_title(f"each world effect alone ({by_effect['runs']} runs each; Wilson 95 % interval)")
    ax.legend(fontsize=8, loc="upper right")
    return save_figure(fig, path)


def write_plots(
    table: Mapping[str, np.ndarray], summary: Mapping[str, Any], folder: str | Path
) -> list[Path]:
    """The campaign figures into ``folder``, from the run table and its summary document: three,
    and ``montecarlo_by_effect.png`` when the summary has a ``by_effect`` table.

    Parameters
    ----------
    table : mapping column name -> ndarray, shape (runs,)
        The run table (``montecarlo_runs.npz`` columns).
    summary : mapping
        The ``montecarlo.json`` document of the same campaign.
    folder : path
        Where the PNGs go.
    """
    folder = Path(folder)
    result = CampaignData.from_results(table, summary)
    paths = [
        plot_touchdown_scatter(result, folder / "montecarlo_scatter.png"),
        plot_histograms(result, folder / "montecarlo_histograms.png"),
        plot_landed_fraction(result, folder / "montecarlo_landed.png"),
    ]
    if "by_effect" in summary:
        paths.append(plot_by_effect(summary["by_effect"], folder / BY_EFFECT_PLOT))
    return paths
