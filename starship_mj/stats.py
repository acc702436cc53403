"""Campaign statistics and run-table naming shared by the engine and the plots (no engine imports).

The binomial confidence interval lives here, below both :mod:`starship_mj.montecarlo` (which
summarises a campaign) and :mod:`starship_mj.montecarlo_plots` (which draws it from the result
data), so neither imports the other.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import binomtest

# The confidence level of every landed-fraction interval the project reports.
CONFIDENCE_LEVEL = 0.95


def wilson_interval(
    successes: int, n: int, confidence_level: float = CONFIDENCE_LEVEL
) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion; ``(lo, hi)``.

    :func:`scipy.stats.binomtest` with ``proportion_ci(method="wilson")``; at 0 (or ``n``)
    successes its lower (upper) bound is exactly 0 (1). With no trials the interval is the whole
    ``[0, 1]``.

    Parameters
    ----------
    successes : int
        Number of successes, ``0 <= successes <= n``.
    n : int
        Number of trials.
    confidence_level : float
        Two-sided confidence level (default :data:`CONFIDENCE_LEVEL`).
    """
    if n <= 0:
        return (0.0, 1.0)
    ci = binomtest(int(successes), int(n)).proportion_ci(
        confidence_level=confidence_level, method="wilson"
    )
    return (float(ci.low), float(ci.high))


def run_table_prefix(mode: str) -> str:
    """Prefix of a mode's columns in the run table (``montecarlo_runs.npz/.csv``): ``open_loop_``."""
    return mode.replace("-", "_") + "_"


def truncated_standard_normal(rng: np.random.Generator, n: int, limit: float) -> np.ndarray:
    """``n`` standard normal draws truncated at ``limit`` sigma: rejection, per entry; shape (n,).

    Kept instead of ``scipy.stats.truncnorm.rvs`` (measured, one run = 12 draws: 7 us here
    against 660 us; 470 us frozen): truncnorm samples by inverse CDF, so it would also change
    every published campaign's draws for the same seed. The test suite checks these draws
    against ``scipy.stats.truncnorm`` (Kolmogorov-Smirnov and moments).
    """
    z = rng.standard_normal(n)
    bad = np.abs(z) > limit
    while bad.any():
        z[bad] = rng.standard_normal(int(bad.sum()))
        bad = np.abs(z) > limit
    return z
