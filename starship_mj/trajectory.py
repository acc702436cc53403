"""A solved trajectory and the interpolant its transcription defines.

The optimizer (``optimize/``) uses Legendre-Gauss-Radau (LGR) collocation in segments. Inside segment
j, over ``[t_j, t_{j+1}]`` with ``d_j`` collocation points (the segment start and ``d_j - 1`` interior LGR
points; the segment end is the next segment's start):

* the state is the degree-``d_j`` polynomial through the ``d_j`` collocation points and the segment end;
* the control is the degree-``d_j - 1`` polynomial through the ``d_j`` collocation points (there is no
  control variable at the segment end; the polynomial is evaluated up to it).

States are therefore continuous; controls may jump at segment boundaries, which is where
re-propagation must break its integration (:attr:`Trajectory.segment_bounds_s`).

This module sits below every engine: the optimizer builds a :class:`Trajectory`, the ``solve_ivp``
verification and the MuJoCo replay consume one.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from starship_mj.layout import N_CONTROLS, N_STATES


def lgr_points(n: int) -> np.ndarray:
    """The ``n`` Legendre-Gauss-Radau points on ``[-1, 1)`` (including -1), ascending; shape (n,).

    Roots of ``P_{n-1}(tau) + P_n(tau)``.
    """
    if n < 1:
        raise ValueError("need at least one LGR point")
    if n == 1:
        return np.array([-1.0])
    coeffs = np.zeros(n + 1)
    coeffs[n - 1] = 1.0
    coeffs[n] = 1.0
    roots = np.polynomial.legendre.legroots(coeffs)
    roots = np.sort(roots.real)
    roots[0] = -1.0
    return roots


# The transcription needs the interpolation and differentiation *matrices* (they enter the NLP),
# which scipy.interpolate.BarycentricInterpolator gives only indirectly (interpolating the identity:
# equal to 2e-16 here, tests/test_trajectory.py), and 2-5x slower per call (measured: 17 vs 80 us
# for one point of a degree-4 segment, 48 vs 103 us for 500), which the per-stage feedforward and
# solve_ivp's right-hand side pay at every call. So these stay.


def barycentric_weights(nodes: np.ndarray) -> np.ndarray:
    """Barycentric Lagrange weights of distinct nodes; shape (n,) (or (sets, n) for node sets
    (sets, n), each row's weights to the bit as alone)."""
    diff = nodes[..., :, None] - nodes[..., None, :]
    diag = np.arange(nodes.shape[-1])
    diff[..., diag, diag] = 1.0
    return 1.0 / np.prod(diff, axis=-1)


def lagrange_matrix(nodes: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Matrix L (len(at), len(nodes)) with ``L @ values`` = the interpolating polynomial at ``at``."""
    return _lagrange_rows(nodes[None, :], at, barycentric_weights(nodes)[None, :])


def _lagrange_rows(nodes: np.ndarray, at: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(points, n): row ``i`` is the Lagrange row of ``at[i]`` on its own nodes ``nodes[i]``
    with their barycentric ``weights`` (both (points, n), or (1, n) for one node set):
    :func:`lagrange_matrix`'s rows, to the bit, for points on different node sets at once."""
    diff = at[:, None] - nodes
    exact = diff == 0.0
    diff[exact] = 1.0
    terms = weights / diff
    mat = terms / terms.sum(axis=1, keepdims=True)
    rows = exact.any(axis=1)
    mat[rows] = exact[rows].astype(float)
    return mat


def differentiation_matrix(nodes: np.ndarray) -> np.ndarray:
    """D (n, n) with ``(D @ values)[i]`` = derivative of the interpolant at ``nodes[i]``."""
    w = barycentric_weights(nodes)
    diff = nodes[:, None] - nodes[None, :]
    np.fill_diagonal(diff, 1.0)
    mat = (w[None, :] / w[:, None]) / diff
    np.fill_diagonal(mat, 0.0)
    np.fill_diagonal(mat, -mat.sum(axis=1))
    return mat


@dataclass(frozen=True)
class Trajectory:
    """States and controls on an LGR-segment grid, with the transcription's interpolant.

    Attributes
    ----------
    time_s : ndarray, shape (N + 1,)
        The N collocation times followed by the final time.
    state : ndarray, shape (N + 1, n_states)
        States at ``time_s`` (``layout.BASE_LAYOUT`` order, then any extra states such as the
        mass; SI units, radians).
    control : ndarray, shape (N, 2)
        ``(throttle, gimbal_rad)`` at the N collocation points.
    segment_sizes : ndarray of int, shape (n_segments,)
        Collocation points per segment; sums to N.
    """

    time_s: np.ndarray
    state: np.ndarray
    control: np.ndarray
    segment_sizes: np.ndarray

    def __post_init__(self) -> None:
        n = int(np.sum(self.segment_sizes))
        # Any layout that starts with the base one (layout.StateLayout.extended): a mass state
        # or others follow the rigid body's six.
        rows_ok = self.state.ndim == 2 and self.state.shape[0] == n + 1
        if self.control.shape != (n, N_CONTROLS) or not rows_ok or self.state.shape[1] < N_STATES:
            raise ValueError(
                f"inconsistent trajectory: {n} collocation points, state {self.state.shape}, "
                f"control {self.control.shape}"
            )
        if self.time_s.shape != (n + 1,) or np.any(np.diff(self.time_s) <= 0):
            raise ValueError("time_s must have N + 1 strictly increasing entries")

    @property
    def t_final_s(self) -> float:
        return float(self.time_s[-1])

    @property
    def n_nodes(self) -> int:
        """Number of collocation points N."""
        return int(self.control.shape[0])

    @cached_property
    def _segment_starts(self) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(self.segment_sizes)]).astype(int)

    @property
    def segment_bounds_s(self) -> np.ndarray:
        """Segment boundary times, shape (n_segments + 1,): where controls may be discontinuous."""
        return self.time_s[self._segment_starts]

    @property
    def collocation_time_s(self) -> np.ndarray:
        """Times of the N collocation points, shape (N,)."""
        return self.time_s[:-1]

    def _segment_index(self, t: np.ndarray) -> np.ndarray:
        bounds = self.segment_bounds_s
        idx = np.searchsorted(bounds, t, side="right") - 1
        return np.clip(idx, 0, len(self.segment_sizes) - 1)

    def _evaluate(self, t: np.ndarray, values: np.ndarray, include_end: bool) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        scalar = t.ndim == 0
        t = np.atleast_1d(t)
        # The times segment by segment (in their order within each), and each segment's nodes.
        seg = self._segment_index(t)
        starts = self._segment_starts
        end = 1 if include_end else 0
        if seg[0] == seg[-1] and np.all(seg == seg[0]):  # one segment (a single time, often)
            j = int(seg[0])
            nodes = self.time_s[starts[j] : starts[j + 1] + end]
            out = lagrange_matrix(nodes, t) @ values[starts[j] : starts[j + 1] + end]
            return out[0] if scalar else out
        order = np.argsort(seg, kind="stable")
        segs, first = np.unique(seg[order], return_index=True)
        last = np.append(first[1:], t.size)
        lo, hi = starts[segs], starts[segs + 1] + end
        out = np.empty((t.size, values.shape[1]))
        # The Lagrange rows of all times whose segments have n nodes at once; the product with
        # the values segment by segment (the same products, to the bit, as one segment alone).
        for n in np.unique(hi - lo):
            group = np.flatnonzero(hi - lo == n)
            nodes = self.time_s[lo[group, None] + np.arange(n)]
            counts = last[group] - first[group]
            owner = np.repeat(np.arange(group.size), counts)
            picked = order[np.repeat(hi - lo == n, last - first)]  # in segment order
            rows = _lagrange_rows(nodes[owner], t[picked], barycentric_weights(nodes)[owner])
            at = 0
            for g, count in zip(group, counts, strict=True):
                out[picked[at : at + count]] = rows[at : at + count] @ values[lo[g] : hi[g]]
                at += count
        return out[0] if scalar else out

    @property
    def n_states(self) -> int:
        """States per point (6, or more when the plan carries extra states such as the mass)."""
        return int(self.state.shape[1])

    def base(self) -> Trajectory:
        """This trajectory with only the rigid-body states (``layout.BASE_LAYOUT``): what a
        flight follows, the flown world adding its own mass state (itself if already so)."""
        if self.n_states == N_STATES:
            return self
        return dataclasses.replace(self, state=self.state[:, :N_STATES].copy())

    def state_at(self, t: float | np.ndarray) -> np.ndarray:
        """State polynomial at times t (s); shape (6,) for a scalar, else (len(t), 6).

        Times outside ``[0, t_f]`` extrapolate the first/last segment's polynomial.
        """
        return self._evaluate(np.asarray(t), self.state, include_end=True)

    def control_at(self, t: float | np.ndarray) -> np.ndarray:
        """Control polynomial at times t (s); shape (2,) for a scalar, else (len(t), 2).

        At a segment boundary the value of the segment that starts there is returned.
        """
        return self._evaluate(np.asarray(t), self.control, include_end=False)

    def control_at_segment(self, t: np.ndarray, segment: int) -> np.ndarray:
        """Control polynomial of one segment at times t (for integrating inside that segment)."""
        starts = self._segment_starts
        nodes = self.time_s[starts[segment] : starts[segment + 1]]
        return (
            lagrange_matrix(nodes, np.atleast_1d(np.asarray(t, float)))
            @ self.control[starts[segment] : starts[segment + 1]]
        )
