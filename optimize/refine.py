"""Mesh refinement: put segment boundaries where a control enters or leaves its bound.

Inside a segment the control is one polynomial, so a kink (a bound becoming active) inside a
segment costs accuracy -- it is where the Hamiltonian of a uniform mesh departs from 0. Controls
may jump at segment boundaries, so moving a boundary onto each switch time restores the
transcription's accuracy without adding points. Switch times come from the *unclipped* control
``u + mu / w`` (the minimiser of H ignoring the bound, from stationarity ``w u + lambda f_u + mu =
0``), which is smooth across a switch and crosses the bound there.
"""

from __future__ import annotations

import math

import numpy as np

from optimize.solution import Solution

# Switches closer than this fraction of an average segment (to each other or to an end) are merged
# into one breakpoint: the shortest segment stays >= 0.1 of the average.
MERGE_FRACTION = 0.1


def switch_times(sol: Solution) -> np.ndarray:
    """Times (s) where a control's bound becomes active or inactive, ascending."""
    tr = sol.trajectory
    v = sol.scenario.vehicle
    g = math.radians(v.gimbal_max_deg)
    lower = np.array([v.throttle_min, -g])
    upper = np.array([v.throttle_max, g])
    weights = np.array([sol.scenario.cost.throttle_weight, sol.scenario.cost.gimbal_weight])
    t = tr.collocation_time_s
    out: list[float] = []
    for k in range(2):
        if weights[k] <= 0:
            continue
        free = tr.control[:, k] + sol.control_bound_multipliers[:, k] / weights[k]
        for bound in (lower[k], upper[k]):
            side = np.sign(free - bound)
            for i in np.nonzero(side[:-1] * side[1:] < 0)[0]:
                a, b = free[i] - bound, free[i + 1] - bound
                out.append(t[i] + (t[i + 1] - t[i]) * a / (a - b))
    return np.sort(np.array(out))


def aligned_lengths(sizes: np.ndarray, switches_s: np.ndarray) -> np.ndarray:
    """Segment lengths (in s, sum 1) with a boundary at each normalised switch time.

    The intervals between switches get whole numbers of segments in proportion to their length
    (at least one each); inside an interval, lengths are proportional to point counts.
    """
    sizes = np.asarray(sizes, dtype=int)
    n_seg = len(sizes)
    uniform = sizes / sizes.sum()
    merge = MERGE_FRACTION / n_seg
    breaks = [0.0]
    for s in np.sort(np.asarray(switches_s, dtype=float)):
        if merge < s < 1.0 - merge and s - breaks[-1] > merge:
            breaks.append(float(s))
    breaks.append(1.0)
    spans = np.diff(breaks)
    if len(spans) > n_seg:
        return uniform
    raw = spans * n_seg
    count = np.maximum(1, np.floor(raw).astype(int))
    while count.sum() < n_seg:
        count[int(np.argmax(raw - count))] += 1
    while count.sum() > n_seg:
        can = np.nonzero(count > 1)[0]
        count[can[int(np.argmin((raw - count)[can]))]] -= 1
    lengths = np.empty(n_seg)
    j = 0
    for span, c in zip(spans, count, strict=True):
        part = sizes[j : j + c].astype(float)
        lengths[j : j + c] = span * part / part.sum()
        j += c
    return lengths
