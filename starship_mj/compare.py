"""Compare two trajectories sampled on different time grids (in the spirit of dymos'
``assert_timeseries_near_equal``).

Each side is either samples ``(time_s, values)`` or a callable ``f(time_s) -> values`` (a dense
output). The comparison runs on the *first* side's times inside the overlap of both time ranges; a
sampled second side is interpolated with a cubic spline, whose error (O(h^4)) is far below the
tolerances the project compares at.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

Series = tuple[np.ndarray, np.ndarray] | Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Comparison:
    """Per-channel differences of ``a - b``.

    Attributes
    ----------
    names : tuple of str
    time_s : ndarray, shape (n,)
        Times at which the two sides were compared.
    difference : ndarray, shape (n, k)
        ``a - b`` at those times.
    max_abs : dict
        Largest |a - b| per channel.
    max_rel : dict
        Largest |a - b| / |b| per channel (where |b| > 0).
    ok : bool
        Every sample satisfies ``|a - b| <= abs_tol + rel_tol * |b|`` (per-channel tolerances).
    worst : str
        The channel that is furthest past (or closest to) its tolerance.
    """

    names: tuple[str, ...]
    time_s: np.ndarray
    difference: np.ndarray
    max_abs: dict[str, float]
    max_rel: dict[str, float]
    ok: bool
    worst: str

    def summary(self) -> str:
        parts = [f"{n}: {self.max_abs[n]:.3g}" for n in self.names]
        return ("within tolerance; " if self.ok else "OUT of tolerance; ") + ", ".join(parts)


def _as_callable(side: Series) -> Callable[[np.ndarray], np.ndarray]:
    if callable(side):
        return side
    t, x = (np.asarray(a, dtype=float) for a in side)
    if x.ndim == 1:
        x = x[:, None]
    spline = CubicSpline(t, x, axis=0)
    return lambda tt: spline(tt)


def _time_range(side: Series) -> tuple[float, float]:
    if callable(side):
        return -np.inf, np.inf
    t = np.asarray(side[0], dtype=float)
    return float(t[0]), float(t[-1])


def compare_timeseries(
    a: Series,
    b: Series,
    *,
    names: Sequence[str],
    abs_tol: float | Sequence[float] = 0.0,
    rel_tol: float | Sequence[float] = 0.0,
    time_s: np.ndarray | None = None,
) -> Comparison:
    """Compare two trajectories; see the module docstring.

    Parameters
    ----------
    a, b : (time_s (n,), values (n, k)) or callable
        The two sides. If ``time_s`` is None, ``a`` must be samples and its times are used.
    names : sequence of k str
        Channel names, for the report.
    abs_tol, rel_tol : float or sequence of k floats
        Per-channel tolerances: ``|a - b| <= abs_tol + rel_tol * |b|``.
    time_s : ndarray, optional
        Explicit comparison times (clipped to the overlap of both sides).
    """
    lo_a, hi_a = _time_range(a)
    lo_b, hi_b = _time_range(b)
    lo, hi = max(lo_a, lo_b), min(hi_a, hi_b)
    if time_s is None:
        if callable(a):
            raise ValueError("time_s is required when the first side is a callable")
        time_s = np.asarray(a[0], dtype=float)
    time_s = np.asarray(time_s, dtype=float)
    time_s = time_s[(time_s >= lo) & (time_s <= hi)]
    if time_s.size == 0:
        raise ValueError(f"the two trajectories do not overlap in time ({lo:g} > {hi:g})")
    xa = np.asarray(_as_callable(a)(time_s), dtype=float).reshape(time_s.size, -1)
    xb = np.asarray(_as_callable(b)(time_s), dtype=float).reshape(time_s.size, -1)
    k = len(names)
    if xa.shape[1] != k or xb.shape[1] != k:
        raise ValueError(f"{k} names for {xa.shape[1]} and {xb.shape[1]} channels")
    abs_t = np.broadcast_to(np.asarray(abs_tol, dtype=float), (k,))
    rel_t = np.broadcast_to(np.asarray(rel_tol, dtype=float), (k,))
    diff = xa - xb
    bound = abs_t + rel_t * np.abs(xb)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(np.abs(xb) > 0, np.abs(diff) / np.abs(xb), 0.0)
        ratio = np.where(bound > 0, np.abs(diff) / bound, np.where(diff == 0, 0.0, np.inf))
    worst_idx = int(np.argmax(ratio.max(axis=0)))
    return Comparison(
        names=tuple(names),
        time_s=time_s,
        difference=diff,
        max_abs={n: float(np.max(np.abs(diff[:, i]))) for i, n in enumerate(names)},
        max_rel={n: float(np.max(rel[:, i])) for i, n in enumerate(names)},
        ok=bool(np.all(np.abs(diff) <= bound)),
        worst=names[worst_idx],
    )


def assert_timeseries_near_equal(a: Series, b: Series, **kwargs: object) -> Comparison:
    """:func:`compare_timeseries`, raising AssertionError with the per-channel maxima if not ok."""
    result = compare_timeseries(a, b, **kwargs)  # type: ignore[arg-type]
    if not result.ok:
        raise AssertionError(f"trajectories differ ({result.worst} worst): {result.summary()}")
    return result
