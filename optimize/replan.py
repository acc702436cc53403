"""Fast warm re-solves of one landing problem from new start states (the MPC's re-plans).

:func:`optimize.solve` is general: it picks a mesh, builds or finds the NLP, chooses a warm or
cold start, refines, falls back, and extracts costates, Hamiltonian and multipliers for the
audit. A re-plan needs none of that: the mesh, the scaling and the built solver are fixed for a
whole flight, only the start state (and the known mass) changes, and the previous plan's primal
and dual values start IPOPT. :class:`Replanner` prepares all of it once from a solved plan and
then runs IPOPT alone per re-plan; its result is the same as ``solve(problem, warm_start=...,
refine=False, cold_fallback=False, homotopy=False)`` on the same mesh (tested), without
``solve``'s per-call set-up and costate extraction (``docs/guidance.md``, "`mpc`: re-planning on
board").
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from optimize.riccati_nlp import build_riccati_nlp, riccati_options, warm_duals
from optimize.solution import Solution
from optimize.solve import (
    _variable_bounds,
    boundary_and_scaling,
    ipopt_options,
    problem_parameters,
    solution_mesh_lengths,
)
from optimize.transcription import (
    BuiltNLP,
    Handover,
    NLPProblem,
    Scaling,
    build_nlp,
    mesh_with_lengths,
)
from starship_mj import interrupts
from starship_mj.physics import MASS, VehicleParams, extended_state
from starship_mj.planning import plan_model
from starship_mj.scenario import Scenario
from starship_mj.trajectory import Trajectory

# Shortest horizon (s) of a shifted warm start: a plan at its end still has a positive t_f.
MIN_SHIFTED_HORIZON_S = 0.1


@dataclass(frozen=True)
class Replan:
    """One re-solve: the plan (``trajectory``, from its own t = 0) and its NLP vectors.

    Attributes
    ----------
    trajectory : Trajectory
        States (N + 1, n_states) and controls (N, 2) at the nodes, physical units.
    success : bool
        IPOPT converged (``Solve_Succeeded``).
    return_status : str
        IPOPT's status.
    iterations : int
        IPOPT iterations.
    cpu_s : float
        IPOPT's own CPU time (s).
    w, lam_g, lam_x : ndarray
        Scaled primal vector and multipliers: the next re-plan's warm start.
    """

    trajectory: Trajectory
    success: bool
    return_status: str
    iterations: int
    cpu_s: float
    w: np.ndarray
    lam_g: np.ndarray
    lam_x: np.ndarray

    @property
    def t_final_s(self) -> float:
        return self.trajectory.t_final_s


class Replanner:
    """Re-solves ``problem`` from new start states on the mesh and scaling of ``plan``.

    Parameters
    ----------
    problem : Scenario
        The problem (its ``[initial]`` is replaced by each re-plan's start).
    plan : Solution
        A solution of ``problem`` (its refined mesh and scaling are kept for every re-plan).
    params : VehicleParams
        The rigid vehicle the plan was solved with.
    scaling : Scaling
        The NLP's scaling (the plan's own: one built solver for the flight).
    compiled : bool, optional
        Every function IPOPT evaluates compiled to C (the same re-plans, ~0.8x their CPU; the
        first use of a structure on a machine compiles it, ~3 s at 100 nodes:
        ``docs/optimize.md``, "Compiled solvers"); None: ``transcription.COMPILED`` (off).
    options : mapping, optional
        IPOPT options over the warm-start ones of :func:`optimize.solve.ipopt_options`.
    handover : Handover, optional
        A hand-over term in the re-plans' running cost (:class:`optimize.transcription.Handover`);
        ``plan`` need not have it (its values only start the first re-plan). ``"riccati"``'s
        stage-ordered NLP has no such term: the two together raise ValueError.
    solver : str, optional
        ``"ipopt"`` (default) or ``"riccati"``: our interior point on the stage-ordered NLP
        (``docs/optimize.md``, "A solver of our own"), warm-started from the primal vector only
        (its bound multipliers start on the central path of its small warm barrier parameter).
    """

    def __init__(
        self,
        problem: Scenario,
        plan: Solution,
        params: VehicleParams,
        scaling: Scaling,
        compiled: bool | None = None,
        options: Mapping[str, Any] | None = None,
        handover: Handover | None = None,
        solver: str = "ipopt",
    ) -> None:
        self.model = plan_model(problem, params)
        sizes = plan.trajectory.segment_sizes
        self.mesh = mesh_with_lengths(sizes, solution_mesh_lengths(plan))
        opts = ipopt_options(problem, warm=True)
        opts.update(options or {})
        self.nlp: BuiltNLP
        nlp_problem = dataclasses.replace(NLPProblem.of(problem), handover=handover)
        if solver == "riccati" and handover is not None:
            raise ValueError("the riccati re-plan solver has no hand-over cost: use ipopt")
        if solver == "riccati":
            self.nlp = build_riccati_nlp(
                self.model,
                self.mesh,
                scaling,
                nlp_problem,
                options=riccati_options(opts),
            )
        elif solver == "ipopt":
            self.nlp = build_nlp(
                self.model,
                self.mesh,
                scaling,
                nlp_problem,
                ipopt_options=opts,
                compiled=compiled,
            )
        else:
            raise ValueError(f"a re-plan's solver is ipopt or riccati, not {solver!r}")
        x0, xf, _ = boundary_and_scaling(problem, self.model.params)
        self.lbx, self.ubx = _variable_bounds(self.nlp, problem, x0, xf)
        self.par = np.concatenate(
            [problem_parameters(problem, self.model), self.mesh.segment_lengths]
        )
        self._state_scale = np.array(scaling.state)
        self._control_scale = np.array(scaling.control)

    def warm_vectors(self, plan: Solution | Replan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The (w, lam_g, lam_x) of a solution or a re-plan."""
        if isinstance(plan, Replan):
            return plan.w, plan.lam_g, plan.lam_x
        vec = plan.nlp_vectors
        return vec["w"], vec["lam_g"], vec["lam_x"]

    def shifted_primal(self, plan: Solution | Replan, elapsed_s: float) -> np.ndarray:
        """The scaled primal vector of ``plan`` flown from ``elapsed_s`` (s) after its own t = 0:
        its states and controls on this mesh over the ``t_f - elapsed_s`` left (at least
        :data:`MIN_SHIFTED_HORIZON_S`). Without the shift, every node of the warm start lies
        ``elapsed_s`` of motion behind the state the re-plan starts from
        (``docs/guidance.md``, "Re-plan speed")."""
        traj = plan.trajectory
        t_f = max(traj.t_final_s - elapsed_s, MIN_SHIFTED_HORIZON_S)
        t = elapsed_s + self.mesh.s * t_f
        states = traj.state_at(t) / self._state_scale
        controls = traj.control_at(t[:-1]) / self._control_scale
        return self.nlp.layout.join(states, controls, t_f / self.nlp.scaling.time_s)

    def solve(
        self,
        start: Sequence[float],
        warm: Solution | Replan,
        mass_kg: float | None = None,
        elapsed_s: float = 0.0,
    ) -> Replan:
        """Re-solve from the rigid-body ``start`` (6, SI/rad), warm-started from ``warm``.

        ``mass_kg`` starts the mass state when the plan carries one (default the vehicle's).
        ``elapsed_s`` (s) is the time from ``warm``'s own t = 0 to ``start``: with it > 0 the
        primal warm start is ``warm`` shifted by it (:meth:`shifted_primal`); the multipliers
        are ``warm``'s as they are.
        """
        lay, n_st = self.nlp.layout, self.nlp.layout.n_states
        x0 = np.array(extended_state(tuple(float(v) for v in start[:6]), self.model.params))
        if mass_kg is not None and self.model.has_mass:
            x0[MASS] = float(mass_kg)
        lbx, ubx = self.lbx.copy(), self.ubx.copy()
        lbx[:n_st] = ubx[:n_st] = x0 / self._state_scale
        if self.model.has_mass:  # burnt, never refilled: at most the start mass
            ubx[MASS : lay.n_x : n_st] = x0[MASS] / self._state_scale[MASS]
        w0, lam_g0, lam_x0 = self.warm_vectors(warm)
        if elapsed_s > 0.0:
            w0 = np.clip(self.shifted_primal(warm, elapsed_s), lbx, ubx)
        solver = self.nlp.solver
        if self.nlp.stages is not None:  # the bounds' and inequality rows' multipliers
            bounds = {"lbx": lbx, "ubx": ubx}
            duals = warm_duals(self.nlp, {"lam_g0": lam_g0, "lam_x0": lam_x0})
            result = self.nlp.stages.call(solver, self.par, bounds, w0, duals)
        else:
            result = solver(
                x0=w0,
                lam_g0=lam_g0,
                lam_x0=lam_x0,
                lbx=lbx,
                ubx=ubx,
                lbg=self.nlp.lbg,
                ubg=self.nlp.ubg,
                p=self.par,
            )
        interrupts.check()  # CasADi swallows an interrupt raised while IPOPT runs
        stats = solver.stats()
        w = np.asarray(result["x"]).ravel()
        xs_, us_, tfs = lay.split(w)
        tf = tfs * self.nlp.scaling.time_s
        status = str(stats.get("return_status", "unknown"))
        trajectory = Trajectory(
            time_s=self.mesh.s * tf,
            state=xs_ * self._state_scale,
            control=us_ * self._control_scale,
            segment_sizes=self.mesh.segment_sizes.copy(),
        )
        return Replan(
            trajectory=trajectory,
            success=status == "Solve_Succeeded",
            return_status=status,
            iterations=int(stats.get("iter_count", 0)),
            cpu_s=float(stats.get("t_proc_total", 0.0)),
            w=w,
            lam_g=np.asarray(result["lam_g"]).ravel(),
            lam_x=np.asarray(result["lam_x"]).ravel(),
        )
