"""The result of :func:`optimize.solve`: trajectory, costates, Hamiltonian and solver statistics."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from starship_mj.physics import MASS, VehicleParams
from starship_mj.planning import PlanModel
from starship_mj.scenario import Scenario, scenario_to_dict
from starship_mj.trajectory import Trajectory, differentiation_matrix, lagrange_matrix

# Samples per segment at which the control polynomials' rates are measured (their maxima lie
# between the nodes; the rate of a degree-3 control is a quadratic, resolved to ~1e-4 relative).
RATE_SAMPLES_PER_SEGMENT = 64


def control_rates(trajectory: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """Max ``|du/dt|`` inside the segments and max ``|jump|`` at their boundaries, per control.

    The control is the transcription's: each segment's polynomial through its collocation points
    (:meth:`Trajectory.control_at_segment`). Returns two arrays of shape (2,): rates (control
    unit per second) and jumps (control unit) between one segment's end and the next one's start.
    """
    tr = trajectory
    bounds = tr.segment_bounds_s
    starts = np.concatenate([[0], np.cumsum(tr.segment_sizes)]).astype(int)
    rate = np.zeros(2)
    jump = np.zeros(2)
    for j in range(len(tr.segment_sizes)):
        nodes = tr.time_s[starts[j] : starts[j + 1]]
        u = tr.control[starts[j] : starts[j + 1]]
        probe = np.linspace(bounds[j], bounds[j + 1], RATE_SAMPLES_PER_SEGMENT)
        if len(nodes) > 1:
            # The derivative (degree d - 2) is exact through the d nodes' derivative values.
            du = lagrange_matrix(nodes, probe) @ (differentiation_matrix(nodes) @ u)
            rate = np.maximum(rate, np.max(np.abs(du), axis=0))
        if j + 1 < len(tr.segment_sizes):
            end = lagrange_matrix(nodes, np.array([bounds[j + 1]]))[0] @ u
            jump = np.maximum(jump, np.abs(end - tr.control[starts[j + 1]]))
    return rate, jump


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
    # What the plan modelled of the world (mass state, steady wind, rate limits).
    model: PlanModel | None = None
    solver: str = "ipopt"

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

    @property
    def plan(self) -> PlanModel:
        """The plan's model of the world (the rigid vehicle in still air if none was recorded).

        ``params`` is the one source of the vehicle: a copy made with other ``params`` plans with
        them, in the recorded wind and rate limits.
        """
        if self.model is None:
            return PlanModel(self.params)
        if self.model.params is self.params:
            return self.model
        return dataclasses.replace(self.model, params=self.params)

    @property
    def propellant_used_kg(self) -> float:
        """Initial minus final mass (kg); 0 with constant mass."""
        if not self.plan.has_mass:
            return 0.0
        mass = self.trajectory.state[:, MASS]
        return float(mass[0] - mass[-1])

    def world_summary(self) -> dict[str, Any]:
        """The ``solution.json`` keys of what the plan modelled (SPEC section 4)."""
        rate, jump = control_rates(self.trajectory)
        plan = self.plan
        return {
            "solver": self.solver,
            "propellant_used_kg": self.propellant_used_kg,
            "final_mass_kg": float(self.trajectory.state[-1, MASS])
            if plan.has_mass
            else self.params.mass_kg,
            "max_gimbal_rate_deg_s": float(np.degrees(rate[1])),
            "max_throttle_rate_per_s": float(rate[0]),
            # A jump between segments is an infinite rate; 0 whenever a rate is limited.
            "max_gimbal_jump_deg": float(np.degrees(jump[1])),
            "max_throttle_jump": float(jump[0]),
            "plan": {
                "states": list(plan.layout.names),
                "wind_speed_m_s": 0.0 if plan.wind is None else plan.wind.speed_m_s,
                "gimbal_rate_max_deg_s": float(np.degrees(plan.gimbal_rate_max_rad_s)),
                "throttle_rate_max_per_s": plan.throttle_rate_max_per_s,
                "dry_mass_kg": plan.dry_mass_kg,
            },
        }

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
            **self.world_summary(),
        }
