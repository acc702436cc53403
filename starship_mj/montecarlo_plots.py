"""Plots of a Monte Carlo campaign: touchdown scatter, histograms, landed fraction with its CI."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from starship_mj.montecarlo import MODES, CampaignResult, wilson_interval
from starship_mj.plots import plt, save_figure

MODE_STYLE = {"open-loop": ("C3", "s"), "tracking": ("C0", "o")}


def plot_touchdown_scatter(result: CampaignResult, path: str | Path) -> Path:
    """North miss vs vertical touchdown speed, both modes, with the criteria box."""
    crit = result.scenario.touchdown
    north_f = result.scenario.final.north_m
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.2))
    for ax, zoom in zip(axes, (False, True), strict=True):
        for mode in MODES:
            color, marker = MODE_STYLE[mode]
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
            -crit.max_north_miss_m,
            crit.max_north_miss_m,
            crit.max_north_miss_m,
            -crit.max_north_miss_m,
            -crit.max_north_miss_m,
        ]
        box_y = [0, 0, crit.max_v_up_m_s, crit.max_v_up_m_s, 0]
        ax.plot(box_x, box_y, "k--", lw=1.2, label="touchdown criteria")
        ax.set_xlabel("north miss at touchdown [m]")
        ax.set_ylabel("|vertical speed| at touchdown [m/s]")
        ax.grid(alpha=0.3)
        if zoom:
            ax.set_xlim(-2 * crit.max_north_miss_m, 2 * crit.max_north_miss_m)
            ax.set_ylim(0, 2 * crit.max_v_up_m_s)
            ax.set_title("zoom on the criteria box")
        else:
            ax.set_title(f"{result.runs} dispersed runs, seed {result.seed}")
            ax.legend(fontsize=8, loc="upper right")
    fig.suptitle("Monte Carlo touchdown: open loop vs tracking (the reference is not dispersed)")
    return save_figure(fig, path)


def plot_histograms(result: CampaignResult, path: str | Path) -> Path:
    """Histograms of the five touchdown quantities (absolute values), both modes, with limits."""
    crit = result.scenario.touchdown
    north_f = result.scenario.final.north_m
    items = (
        ("|v_up| [m/s]", "v_up_m_s", 0.0, crit.max_v_up_m_s),
        ("|v_north| [m/s]", "v_north_m_s", 0.0, crit.max_v_north_m_s),
        ("|north miss| [m]", "north_m", north_f, crit.max_north_miss_m),
        ("|pitch| [deg]", "pitch_deg", 0.0, crit.max_pitch_deg),
        ("|pitch rate| [deg/s]", "pitch_rate_deg_s", 0.0, crit.max_pitch_rate_deg_s),
    )
    fig, axes = plt.subplots(2, 3, figsize=(14, 7.5))
    flat = axes.ravel()
    for ax, (label, fld, offset, limit) in zip(flat, items, strict=False):
        data = {m: np.abs(result.column(m, fld) - offset) for m in MODES}
        # Zoom on the criterion (3x the limit): the region that decides landed or not; the last
        # bin collects everything beyond, so open-loop tails stay counted.
        top = 3.0 * limit
        bins = np.linspace(0.0, top, 40)
        for mode in MODES:
            d = data[mode]
            d = np.clip(d[np.isfinite(d)], 0.0, top)  # the last bin collects the tail
            ax.hist(d, bins=bins, color=MODE_STYLE[mode][0], alpha=0.55, label=mode)
        ax.axvline(limit, color="k", ls="--", lw=1.2, label="criterion")
        ax.set_xlabel(label + " (last bin: all beyond)")
        ax.set_ylabel("runs")
        ax.grid(alpha=0.3)
    flat[0].legend(fontsize=8)
    ax = flat[-1]
    outcomes = sorted({td.outcome for m in MODES for td in result.touchdowns[m]})
    y = np.arange(len(outcomes))
    for k, mode in enumerate(MODES):
        counts = [sum(td.outcome == o for td in result.touchdowns[mode]) for o in outcomes]
        ax.barh(y + 0.4 * k - 0.2, counts, height=0.4, color=MODE_STYLE[mode][0], label=mode)
    ax.set_yticks(y, [o if len(o) <= 32 else o[:30] + "..." for o in outcomes], fontsize=7)
    ax.set_xlabel("runs")
    ax.set_title("outcomes")
    fig.suptitle(f"Touchdown state distributions, {result.runs} dispersed runs")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_landed_fraction(result: CampaignResult, path: str | Path) -> Path:
    """Landed fraction per mode with its Wilson 95 % interval, and its running estimate."""
    fig, (ax, ax_run) = plt.subplots(1, 2, figsize=(12, 4.5))
    for k, mode in enumerate(MODES):
        landed = result.column(mode, "landed").astype(bool)
        n = landed.size
        lo, hi = wilson_interval(int(landed.sum()), n)
        p = landed.mean()
        color = MODE_STYLE[mode][0]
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
        bounds = np.array(
            [wilson_interval(int(c), int(t)) for c, t in zip(counts, trials, strict=True)]
        )
        ax_run.plot(trials, counts / trials, color=color, label=mode)
        ax_run.fill_between(trials, bounds[:, 0], bounds[:, 1], color=color, alpha=0.2)
    ax.axhline(0.99, color="0.4", ls=":", lw=1, label="99 % target")
    ax.set_xticks(range(len(MODES)), MODES)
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


def write_plots(result: CampaignResult, folder: str | Path) -> list[Path]:
    """The three campaign figures into ``folder``."""
    folder = Path(folder)
    return [
        plot_touchdown_scatter(result, folder / "montecarlo_scatter.png"),
        plot_histograms(result, folder / "montecarlo_histograms.png"),
        plot_landed_fraction(result, folder / "montecarlo_landed.png"),
    ]
