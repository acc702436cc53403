"""The result of :func:`optimize.solve`: trajectory, costates, Hamiltonian and solver statistics."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from starship_mj.physics import VehicleParams
from starship_mj.scenario import Scenario, scenario_to_dict
from starship_mj.trajectory import Trajectory, lagrange_matrix


@dataclass(frozen=True)
class Solution:
    """One solve of the landing problem.

    Attributes
    ----------
    status : str
        ``"optimal"`` when IPOPT converged (``Solve_Succeeded``), else IPOPT's return status.
    return_status : str
        IPOPT's return status, verbatim.
    iterations : int
        IPOPT iterations.
    build_time_s, solve_time_s : float
        Wall time to build the NLP (0 when the cached solver was reused) and of the IPOPT call.
    trajectory : Trajectory
        States at the N collocation points and t_f, controls at the N collocation points.
    cost : float
        ``1/2 integral (w_thr throttle^2 + w_g delta^2) dt`` by the LGR quadrature.
    costate : ndarray, shape (N, n_states)
        Costate estimates at the collocation points, from the defect multipliers (covector
        mapping of the LGR transcription: ``lambda_i = -lam_g_i / (scale * w_i)``).
    hamiltonian : ndarray, shape (N,)
        ``H = L + lambda . f`` at the collocation points (should be 0: free t_f, autonomous).
    control_bound_multipliers : ndarray, shape (N, 2)
        ``mu`` of the control bounds, scaled so that ``dH/du + mu = 0``; ``mu <= 0`` at a lower
        bound, ``>= 0`` at an upper bound, 0 inside.
    """

    status: str
    return_status: str
    iterations: int
    build_time_s: float
    solve_time_s: float
    trajectory: Trajectory
    cost: float
    costate: np.ndarray
    hamiltonian: np.ndarray
    control_bound_multipliers: np.ndarray
    scenario: Scenario
    params: VehicleParams
    degree: int
    solver_settings: dict[str, Any]
    # Raw scaled NLP vectors, for warm starts: w, lam_g, lam_x, and the scaling used.
    nlp_vectors: dict[str, np.ndarray] = field(repr=False)
    initial_guess: str = "hermite"
    attempts: int = 1
    # True when the final mesh has segment boundaries on the control switches (optimize.refine).
    refined: bool = False
    # IPOPT's process (CPU) time over all runs: steadier than wall time on a shared machine.
    solve_cpu_s: float = 0.0

    @property
    def success(self) -> bool:
        return self.status == "optimal"

    @property
    def t_final_s(self) -> float:
        return self.trajectory.t_final_s

    @property
    def nodes(self) -> int:
        return self.trajectory.n_nodes

    @property
    def hamiltonian_max_abs(self) -> float:
        return float(np.max(np.abs(self.hamiltonian)))

    def state_at(self, t: float | np.ndarray) -> np.ndarray:
        """State polynomial of the transcription at times t (s); see :class:`Trajectory`."""
        return self.trajectory.state_at(t)

    def control_at(self, t: float | np.ndarray) -> np.ndarray:
        """Control polynomial of the transcription at times t (s); see :class:`Trajectory`."""
        return self.trajectory.control_at(t)

    def costate_at(self, t: float | np.ndarray) -> np.ndarray:
        """Costate interpolant (degree d-1 per segment, like the control) at times t (s)."""
        tr = self.trajectory
        t = np.asarray(t, dtype=float)
        scalar = t.ndim == 0
        t = np.atleast_1d(t)
        seg = tr._segment_index(t)
        starts = np.concatenate([[0], np.cumsum(tr.segment_sizes)]).astype(int)
        out = np.empty((t.size, self.costate.shape[1]))
        for j in np.unique(seg):
            sel = seg == j
            nodes = tr.time_s[starts[j] : starts[j + 1]]
            out[sel] = lagrange_matrix(nodes, t[sel]) @ self.costate[starts[j] : starts[j + 1]]
        return out[0] if scalar else out

    def extra_arrays(self) -> dict[str, np.ndarray]:
        """Arrays that ``solution.npz`` holds beside the trajectory."""
        return {
            "costate": self.costate,
            "hamiltonian": self.hamiltonian,
            "control_bound_multipliers": self.control_bound_multipliers,
        }

    def summary(self) -> dict[str, Any]:
        """The ``solution.json`` document (SPEC section 3 keys first), audit not included."""
        return {
            "status": self.status,
            "t_final_s": self.t_final_s,
            "cost": self.cost,
            "nodes": self.nodes,
            "iterations": self.iterations,
            "solve_time_s": self.solve_time_s,
            "hamiltonian_max_abs": self.hamiltonian_max_abs,
            "scenario": scenario_to_dict(self.scenario),
            "build_time_s": self.build_time_s,
            "solve_cpu_s": self.solve_cpu_s,
            "ipopt_return_status": self.return_status,
            "transcription": {
                "method": "Legendre-Gauss-Radau collocation in segments",
                "degree": self.degree,
                "segments": len(self.trajectory.segment_sizes),
                "segment_sizes": self.trajectory.segment_sizes.tolist(),
            },
            "initial_guess": self.initial_guess,
            "attempts": self.attempts,
            "mesh_refined": self.refined,
            "segment_bounds_s": self.trajectory.segment_bounds_s.tolist(),
            "solver_settings": self.solver_settings,
        }
