"""The ``mpc`` mode: re-plan the rest of the flight with the optimizer, on board, as it flies.

Every ``1 / [mpc] replan_hz`` seconds the controller solves its on-board problem again from the
state it sees (free final time: the horizon is the rest of the flight and shrinks with it; the
scenario's problem with the ``[mpc]`` ground clearance, approach shape and pad-distance cost:
:func:`onboard_problem`), from the mass it knows it burnt, warm-started from its current plan
shifted to the present (and solved to ``[mpc] tolerance``), on ``[mpc] nodes`` collocation
points: one mesh and one variable scaling for the whole flight, so the built solver (the
default, riccati: :func:`replan_solver`) and the previous plan's multipliers are reused
(:class:`optimize.replan.Replanner`). A new plan takes effect only after its compute time (the latency is
part of the simulation):

* ``measured``: the re-solve's wall time; a re-solve slower than ``budget_ms`` is discarded;
* ``budget``: exactly ``budget_ms``, whatever the wall time, so a campaign is bit-identical
  whatever the machine, executor or worker count (the re-solve's iterations are bounded by
  ``[mpc] max_iterations``, not by a clock; re-solves that took longer than the budget are
  counted in ``over_budget``).

A failed re-solve keeps the previous plan. Between re-plans the time-varying LQR of the reference
(:mod:`starship_mj.sim.tracking`) flies the current plan: the plan's control plus ``-K (x -
x_plan)``, ``K`` taken at the same time-to-go on the reference. Below the switch height the shared
terminal descent law takes over (and no more re-plans are made); ``fly`` cuts the engine at
touchdown. ``docs/guidance.md`` has the choices and the measurements.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from optimize.replan import Replan, Replanner
from optimize.solution import Solution
from optimize.solve import solve
from optimize.transcription import Handover, Scaling
from starship_mj import cbuild
from starship_mj.defaults import DEFAULT_SOLVER
from starship_mj.errors import ENVIRONMENT_FAULTS, SolveError
from starship_mj.fingerprint import ContentCache, content_hash
from starship_mj.guidance.thrust_estimate import ThrustToMassEstimate
from starship_mj.layout import BASE_LAYOUT, V_NORTH
from starship_mj.physics import VehicleParams, mass_flow_kg_s, params_key
from starship_mj.scenario import Scenario
from starship_mj.sim.actuator_aware import ActuatorMemory, ActuatorPlant, plan_reference
from starship_mj.sim.tracking import (
    TerminalDescent,
    TrackingGains,
    command_behind_actuators,
    correction,
    leg_height_m,
)
from starship_mj.trajectory import Trajectory

# CPU limit of one re-plan (s): only a runaway is stopped by it, far beyond any budget.
MAX_REPLAN_CPU_S = 5.0
# No re-plan when less than this much of the plan is left (s): the terminal law flies the end.
MIN_HORIZON_S = 1.0
# Plan samples evaluated at a time (s of flight): a plan usually flies one re-plan period.
SAMPLE_AHEAD_S = 0.25

# IPOPT options of a re-plan over the warm-start ones: a warm start from the previous plan is
# already near the solution, so the barrier starts small and decreases monotonically (the
# adaptive rule ignores mu_init and wandered between 1e-5 and 1e-11 in the first iterations:
# docs/guidance.md, "Re-plan speed").
REPLAN_IPOPT_OPTIONS = {"mu_strategy": "monotone", "mu_init": 1e-7}

_PLANS: ContentCache[Solution] = ContentCache(4)
_FIRST: ContentCache[Replan] = ContentCache(4)  # first plans with the hand-over cost
# Re-planners by (design, thrust-to-mass step): a plan without a mass state re-plans on a vehicle
# whose mass is the nominal one over the estimate, rounded to ETA_STEP (one solver per step).
_REPLANNERS: ContentCache[Replanner] = ContentCache(32)
ETA_STEP = 0.01
# With [mpc] aero_estimate, the same for the aerodynamic scale the estimate reads (its alpha).
AERO_STEP = 0.05
N_BASE = BASE_LAYOUT.size  # the rigid-body states


@dataclass(frozen=True)
class MPCDesign:
    """What every MPC flight of one reference shares (picklable).

    ``scenario`` is the on-board problem (:func:`onboard_problem`: the flight's scenario with the
    ``[mpc]`` plan constraints and cost); ``plan0`` is the on-board plan at t = 0, that problem
    solved on ``[mpc] nodes`` points; ``latency`` is "measured" or "budget" (resolved from the
    scenario's "auto").
    """

    scenario: Scenario
    params: VehicleParams
    plan0: Solution
    scaling: Scaling
    gains: TrackingGains
    latency: str
    replan_period_s: float
    budget_s: float
    # The on-board problem at full throttle (no margin): a re-plan that fails within the margin
    # is made again on it; None without a margin.
    full_throttle: Scenario | None = None
    # With a hand-over cost: plan0 re-solved with it from the same start (the first plan flown
    # and the first warm start; plan0 keeps the mesh and scaling of every re-planner).
    first: Replan | None = None

    @property
    def first_plan(self) -> Solution | Replan:
        """The plan flown from t = 0: :attr:`first`, or ``plan0`` without a hand-over cost."""
        return self.plan0 if self.first is None else self.first


def plan_solver(scenario: Scenario) -> str:
    """The solver of the MPC's plans: the default (:data:`starship_mj.defaults.DEFAULT_SOLVER`),
    or IPOPT when ``[mpc]`` sets a hand-over cost term (the stage-ordered NLP has none:
    docs/guidance.md) or when :data:`starship_mj.cbuild.DISABLE_ENV` asks for no compiled code
    (riccati runs only in C; the MPC's compiled speed-ups give way to the references, as the
    flights and the filter do)."""
    m = scenario.mpc
    if m.handover_lateral_weight_s2_per_m2 > 0 or m.handover_sink_weight_s2_per_m2 > 0:
        return "ipopt"
    if cbuild.disabled():
        return "ipopt"
    return DEFAULT_SOLVER


def initial_plan(scenario: Scenario, params: VehicleParams) -> Solution:
    """The scenario's problem on ``[mpc] nodes`` points (cached by content), solved by
    :func:`plan_solver`'s solver, or IPOPT where that cannot run (no C compiler, a failed
    build: :func:`optimize.solve`'s fallback); the re-plans it warm-starts and scales use the
    solver that solved it (docs/optimize.md, "Which solver is the default")."""
    nodes = scenario.mpc.nodes
    solver = plan_solver(scenario)
    key = (content_hash(scenario), params_key(params), nodes, solver)
    return _PLANS.get(key, lambda: solve(scenario, nodes=nodes, params=params, solver=solver))


def design_mpc(
    scenario: Scenario, params: VehicleParams, gains: TrackingGains, latency_default: str
) -> MPCDesign:
    """The MPC's shared part; ``latency_default`` replaces the scenario's ``"auto"``."""
    full = onboard_problem(scenario, margin=False)
    scenario = onboard_problem(scenario)
    plan0 = initial_plan(scenario, params)
    vec = plan0.nlp_vectors
    thr_scale, gimbal_scale = (float(v) for v in vec["scaling_control"])
    scaling = Scaling(  # the plan's own: every re-plan reuses its built solver
        tuple(float(v) for v in vec["scaling_state"]),
        (thr_scale, gimbal_scale),
        float(vec["scaling_time"][0]),
    )
    m = scenario.mpc
    design = MPCDesign(
        scenario=scenario,
        params=params,
        plan0=plan0,
        scaling=scaling,
        gains=gains,
        latency=latency_default if m.latency == "auto" else m.latency,
        replan_period_s=1.0 / m.replan_hz,
        budget_s=m.budget_ms / 1000.0,
        full_throttle=full if m.throttle_margin > 0 else None,
    )
    if handover_term(design) is None:
        return design
    return dataclasses.replace(design, first=first_handover_plan(design))


def first_handover_plan(design: MPCDesign) -> Replan:
    """``design.plan0`` re-solved with the hand-over cost from its own start, to the first
    plan's ``[solver] max_iterations`` (cached by content): a re-plan bounded by ``[mpc]
    max_iterations`` cannot go that far from a plan without the term in one step.

    Raises
    ------
    SolveError
        The re-solve did not converge (the hand-over keys ask for a problem it cannot solve).
    """
    term = handover_term(design)
    key = (content_hash(design.scenario), params_key(design.params), term)

    def make() -> Replan:
        solver = Replanner(
            design.scenario,
            design.plan0,
            design.params,
            design.scaling,
            options=REPLAN_IPOPT_OPTIONS,
            handover=term,
        )
        out = solver.solve(design.plan0.trajectory.state[0, :N_BASE].tolist(), design.plan0)
        if not out.success:
            raise SolveError(
                f"mpc: the first plan with the hand-over cost did not converge ({out.return_status})"
            )
        return out

    return _FIRST.get(key, make)


@dataclass
class _Plan:
    """A plan and, once adopted, its state and control at the control instants it flies.

    The instants are evaluated in vectorised chunks of :data:`SAMPLE_AHEAD_S` as the flight
    reaches them: a plan is usually replaced after one re-plan period, so evaluating its whole
    horizon at once (seconds of instants) was most of the work beside the re-solves.
    """

    solution: Solution | Replan
    start_s: float  # flight time of the plan's t = 0 (the state it was solved from)
    grid_t0_s: float = 0.0
    period_s: float = 1.0
    states: list[list[float]] = dataclasses.field(default_factory=list)
    controls: list[list[float]] = dataclasses.field(default_factory=list)
    # Behind non-ideal actuators: the plant, and per instant the reference of the augmented
    # state z = [x, y_lagged, c_{k-1}, ...] and the command that flies the plan's control.
    plant: ActuatorPlant | None = None
    z_refs: list[list[float]] = dataclasses.field(default_factory=list)
    c_refs: list[list[float]] = dataclasses.field(default_factory=list)

    @property
    def end_s(self) -> float:
        return self.start_s + self.solution.trajectory.t_final_s

    @property
    def n_instants(self) -> int:
        """Control instants from ``grid_t0_s`` to the plan's end (the last at or after it)."""
        return max(1, math.ceil((self.end_s - self.grid_t0_s) / self.period_s) + 1)

    def sample(self, t0_s: float, period_s: float) -> None:
        """Evaluate the plan from ``t0_s`` on, every ``period_s`` (the first chunk)."""
        self.grid_t0_s, self.period_s = t0_s, period_s
        self.states, self.controls, self.z_refs, self.c_refs = [], [], [], []
        self._extend()

    def index(self, j: int) -> int:
        """Instant ``j`` (clamped to the plan), evaluating further chunks as needed."""
        while j >= len(self.states) and len(self.states) < self.n_instants:
            self._extend()
        return min(max(j, 0), len(self.states) - 1)

    def _extend(self) -> None:
        traj = self.solution.trajectory
        j0 = len(self.states)
        n = min(self.n_instants - j0, max(1, math.ceil(SAMPLE_AHEAD_S / self.period_s)))
        t = self.grid_t0_s + np.arange(j0, j0 + n) * self.period_s
        tau = np.minimum(t - self.start_s, traj.t_final_s)
        # The rigid-body states: a plan that knows the propellant carries the mass as a 7th
        # (the tracking gains and the estimate have the 6; re-plans start from the mass the
        # controller integrates from its own commands: docs/guidance.md).
        states = traj.state_at(tau)[:, :N_BASE]
        self.states += states.tolist()
        self.controls += traj.control_at(tau).tolist()
        if self.plant is not None:
            c_ref, aug_ref = plan_reference(traj.control_at, tau, self.plant, traj.t_final_s)
            self.z_refs += np.hstack([states, aug_ref]).tolist()
            self.c_refs += c_ref.tolist()


class MPCController:
    """The re-planning law (a :class:`starship_mj.sim.controller.Controller`)."""

    saturate = True

    def __init__(self, design: MPCDesign):
        self.d = design
        g = design.gains
        self.terminal = TerminalDescent(g)
        self._gain_thr = g.gain[:, 0, :].tolist()
        self._gain_gim = g.gain[:, 1, :].tolist()
        self._model = design.plan0.plan
        self.replanner = replanner(design)
        self._solvers: dict[tuple[float, float, bool], Replanner] = {}
        # Behind non-ideal actuators the plans are flown by the tracking mode's actuator-aware
        # law (its gains at the same time-to-go), the terminal law with the same memory.
        aware = g.actuator_aware
        self.memory: ActuatorMemory | None = None
        self._plant: ActuatorPlant | None = None
        if aware is not None:
            self.memory = ActuatorMemory(aware.model, aware.plant, aware.initial_command)
            self.terminal.memory = self.memory
            self._plant = aware.plant
            self._aware_thr = aware.gain[:, 0, :].tolist()
            self._aware_gim = aware.gain[:, 1, :].tolist()
        self.estimate: ThrustToMassEstimate | None = None
        if design.scenario.mpc.thrust_estimate:
            self.estimate = ThrustToMassEstimate(g.nominal, g.wind)
        self.reset()

    @property
    def terminal_since_s(self) -> float | None:
        """Time (s) the terminal law took over, or None."""
        return self.terminal.since_s

    def reset(self, reference: Trajectory | None = None) -> None:
        """Back to the on-board plan at t = 0, no re-plan made, the full initial mass."""
        self.terminal.reset()
        if self.memory is not None:
            self.memory.reset()
        if self.estimate is not None:
            self.estimate.reset()
        self.mass_kg = float(self.d.params.mass_kg)
        self._issued: tuple[float, float, float] | None = None  # (t, throttle, gimbal) last sent
        self.plan_history: list[PlanRecord] = []
        self.plan = _Plan(self.d.first_plan, 0.0, plant=self._plant)
        self.plan.sample(0.0, self.d.gains.control_period_s)
        self.pending: tuple[float, _Plan] | None = None  # (takes effect at, plan)
        self.next_replan_s = self.d.replan_period_s
        self.solve_ms: list[float] = []  # wall time of each re-solve
        self.solve_cpu_ms: list[float] = []  # this thread's CPU time of each re-solve
        self.failures = 0
        self.raised = 0  # failed re-plans that raised instead of returning a solver status
        self.over_budget = 0
        self.full_throttle = 0  # re-plans adopted from the full-throttle retry
        self.adopted: list[tuple[float, float]] = []  # (flight time, plan start) of each switch
        self.iterations: list[int] = []  # solver iterations of each successful re-solve

    def update(
        self, t: float, x: tuple[float, ...], height_m: float | None = None
    ) -> tuple[float, float, float]:
        """Weight 0 and the command: the current plan tracked, or the terminal law."""
        flown = self._flown(t)
        self._burn(t)
        if self.estimate is not None and flown is not None:
            self.estimate.observe(t, x, flown, self.mass_kg)
        cmd = self._command(t, x, height_m)
        self._issued = (t, cmd[1], cmd[2])
        return cmd

    def _flown(self, t: float) -> tuple[float, float] | None:
        """The controls the engine flew since the last instant, as the controller knows them:
        its last command saturated, or behind the actuators their replay at mid-period."""
        if self._issued is None:
            return None
        t_sent, thr, gim = self._issued
        if self.memory is not None:
            return self.memory.flown.value(0.5 * (t_sent + t))
        return self.d.gains.saturated(thr, gim)

    @property
    def effective_mass_kg(self) -> float:
        """The mass (kg) that gives the model's engine the measured thrust-to-mass ratio."""
        eta = 1.0 if self.estimate is None else self.estimate.eta
        return self.mass_kg / eta

    def _burn(self, t: float) -> None:
        """The known mass: the last command's propellant flow over the time since it was sent.

        Only the plan's own model burns (``[plan] knows_propellant``, ``isp_s > 0``): the
        controller knows what it commanded, not what the engine delivered.
        """
        model = self._model
        if self._issued is None or not model.has_mass:
            return
        t_sent, thr, gim = self._issued
        thr = self.d.gains.saturated(thr, gim)[0]
        flow = mass_flow_kg_s((thr, gim), model.params)
        self.mass_kg = max(self.mass_kg + float(flow) * (t - t_sent), model.dry_mass_kg)

    def _command(
        self, t: float, x: tuple[float, ...], height_m: float | None
    ) -> tuple[float, float, float]:
        height = leg_height_m(self.d.gains, x, height_m)
        if self.pending is not None and t >= self.pending[0] - 1e-9:
            self.plan = self.pending[1]
            self.plan.sample(t, self.d.gains.control_period_s)
            self.adopted.append((t, self.plan.start_s))
            self.plan_history.append(
                PlanRecord(self.plan.start_s, t, self.plan.solution.trajectory)
            )
            self.pending = None
        before = self.terminal.since_s
        if self.terminal.due(t, self._switch_height(t, height, x[V_NORTH]), self.plan.end_s):
            if before is None and self.estimate is not None:
                self.terminal.mass_kg = self.effective_mass_kg
            return (0.0, *self.terminal.command(x, height, t))
        if t >= self.next_replan_s - 1e-9:
            self.next_replan_s += self.d.replan_period_s
            if self.plan.end_s - t > MIN_HORIZON_S:
                self._replan(t, x)
        return (0.0, *self._track(t, x))

    def _switch_height(self, t: float, height: float, v_north_m_s: float) -> float:
        """The height the terminal law's switch sees: ``height``, or infinity (no switch yet)
        while the plan has more than ``[mpc] handover_time_to_go_s`` left, the vehicle moves
        faster than ``handover_lateral_speed_m_s`` sideways and its legs are above
        ``handover_floor_m``. Re-plans go on meanwhile: a plan that reaches the switch height
        moving sideways is flown on instead of leaving the terminal law a lateral correction it
        cannot make (``docs/guidance.md``, "Hand-over")."""
        m = self.d.scenario.mpc
        unfinished = m.handover_time_to_go_s > 0 and self.plan.end_s - t > m.handover_time_to_go_s
        sideways = abs(v_north_m_s) > m.handover_lateral_speed_m_s
        if unfinished and sideways and height > m.handover_floor_m:
            return math.inf
        return height

    def _track(self, t: float, x: tuple[float, ...]) -> tuple[float, float]:
        """The current plan's control at ``t`` plus the reference's LQR correction."""
        plan, g = self.plan, self.d.gains
        j = plan.index(round((t - plan.grid_t0_s) / g.control_period_s))
        to_go = plan.end_s - t
        i = round((g.t_final_s - to_go) / g.control_period_s)
        i = min(max(i, 0), len(self._gain_thr) - 1)
        if self.memory is not None:
            rows = (self._aware_thr[i], self._aware_gim[i], plan.z_refs[j], plan.c_refs[j])
            return command_behind_actuators(g, self.memory, rows, t, x)
        d_thr, d_gim = correction(self._gain_thr[i], self._gain_gim[i], plan.states[j], x[:6])
        u_plan = plan.controls[j]
        return u_plan[0] + d_thr, u_plan[1] + d_gim

    def _replan(self, t: float, x: tuple[float, ...]) -> None:
        """Solve from ``x`` at ``t``; schedule the plan after its latency, or count a failure."""
        d = self.d
        warm = self.pending[1] if self.pending is not None else self.plan
        wall0, cpu0 = time.perf_counter(), time.thread_time()
        try:
            # Set-up, not flight compute: a new estimate step's solvers are built once per
            # process (a flight computer would carry them built), so the clock starts after it.
            solver = self._solver()
            full = None if d.full_throttle is None else self._solver(full=True)
            wall0, cpu0 = time.perf_counter(), time.thread_time()
            elapsed = t - warm.start_s
            new = solver.solve(x, warm.solution, self.effective_mass_kg, elapsed)
            if not new.success and full is not None:
                new = full.solve(x, warm.solution, self.effective_mass_kg, elapsed)
                self.full_throttle += new.success
            ok = new.success
        except ENVIRONMENT_FAULTS:
            raise  # the machine's failure (exit 6), never a failed re-plan (docs/reliability.md)
        except Exception:  # a re-plan that raises is a failed re-plan: keep flying the old one,
            ok = False  # but count it apart (summary "raised"), so a bug there shows
            self.raised += 1
        wall_s = time.perf_counter() - wall0
        self.solve_ms.append(wall_s * 1000.0)
        self.solve_cpu_ms.append((time.thread_time() - cpu0) * 1000.0)
        late = wall_s > d.budget_s
        self.over_budget += late
        if not ok or (late and d.latency == "measured"):
            self.failures += 1
            return
        self.iterations.append(new.iterations)
        latency_s = wall_s if d.latency == "measured" else d.budget_s
        self.pending = (t + latency_s, _Plan(new, t, plant=self._plant))

    def _solver(self, full: bool = False) -> Replanner:
        """The re-planner for the current estimate: the design's own when the plan carries the
        mass (the effective mass starts its mass state), else one per :data:`ETA_STEP`; with
        ``full``, the same at full throttle."""
        eta = aero = 1.0
        if self.estimate is not None and not self._model.has_mass:
            eta = round(self.estimate.eta / ETA_STEP) * ETA_STEP
            if self.d.scenario.mpc.aero_estimate:
                aero = round(self.estimate.alpha / AERO_STEP) * AERO_STEP
        if not full and eta == 1.0 and aero == 1.0:
            return self.replanner
        # Looked up once per flight: the process cache hashes the problem by content (~1 ms).
        key = (eta, aero, full)
        found = self._solvers.get(key)
        if found is None:
            found = self._solvers[key] = replanner(self.d, eta, full, aero)
        return found

    def summary(self) -> dict[str, Any]:
        """``replan``: count, failures (of which ``raised``: an exception, not a solver status),
        solve time percentiles (ms: wall, and this thread's CPU
        time, which other load on the machine does not inflate), the latency model."""
        ms = np.array(self.solve_ms)
        cpu = np.array(self.solve_cpu_ms)

        def pct(q: float, v: np.ndarray = ms) -> float | None:
            return float(np.percentile(v, q)) if v.size else None

        return {
            "replan": {
                "count": int(ms.size),
                "failures": int(self.failures),
                "raised": int(self.raised),
                "over_budget": int(self.over_budget),
                "full_throttle": int(self.full_throttle),
                "adopted": len(self.adopted),
                "solve_ms_p50": pct(50),
                "solve_ms_p99": pct(99),
                "solve_ms_max": float(ms.max()) if ms.size else None,
                "solve_cpu_ms_p50": pct(50, cpu),
                "solve_cpu_ms_p99": pct(99, cpu),
                "iterations_p50": pct(50, np.array(self.iterations)),
                "iterations_max": max(self.iterations) if self.iterations else None,
                "latency": self.d.latency,
                "budget_ms": self.d.budget_s * 1000.0,
                "replan_hz": 1.0 / self.d.replan_period_s,
                "nodes": self.d.scenario.mpc.nodes,
                "thrust_to_mass_estimate": None if self.estimate is None else self.estimate.eta,
                "solver": replan_solver(self.d),
            }
        }


@dataclass(frozen=True)
class PlanRecord:
    """One adopted re-plan, for drawing the plan as it changes (``render --mode mpc``).

    Attributes
    ----------
    solved_at_s : float
        Flight time (s) of the state the plan was solved from (its own t = 0).
    effect_s : float
        Flight time (s) the plan took over (``solved_at_s`` + latency, on the control grid).
    trajectory : Trajectory
        The plan from its own t = 0 (``trajectory.time_s + solved_at_s`` are flight times).
    """

    solved_at_s: float
    effect_s: float
    trajectory: Trajectory

    def nodes(self) -> dict[str, np.ndarray]:
        """``time_s`` (N + 1,) flight times and ``state`` (N + 1, 6) rigid-body states."""
        tr = self.trajectory
        return {"time_s": tr.time_s + self.solved_at_s, "state": tr.state[:, :N_BASE]}


def onboard_problem(scenario: Scenario, margin: bool = True) -> Scenario:
    """The problem the MPC re-solves: ``scenario`` with the ``[mpc]`` plan constraints and cost.

    ``[mpc] ground_clearance``, ``approach_accel_m_s2`` and ``pad_distance_weight_per_m2`` replace
    the ``[constraints]`` and ``[cost]`` keys of the same names (``docs/guidance.md``: without them
    minimum-effort re-plans drift off the pad and dive the CM below its landing height). With
    ``margin`` the plans' throttle stops ``[mpc] throttle_margin`` below the vehicle's.
    """
    m = scenario.mpc
    if margin and m.throttle_margin > 0:
        vehicle = dataclasses.replace(
            scenario.vehicle, throttle_max=scenario.vehicle.throttle_max - m.throttle_margin
        )
        scenario = dataclasses.replace(scenario, vehicle=vehicle)
    constraints = dataclasses.replace(
        scenario.constraints,
        ground_clearance=m.ground_clearance,
        approach_accel_m_s2=m.approach_accel_m_s2,
    )
    cost = dataclasses.replace(
        scenario.cost, pad_distance_weight_per_m2=m.pad_distance_weight_per_m2
    )
    return dataclasses.replace(scenario, constraints=constraints, cost=cost)


def bounded(problem: Scenario) -> Scenario:
    """``problem`` with the re-plans' iteration and CPU bounds and their tolerance."""
    m = problem.mpc
    solver = dataclasses.replace(
        problem.solver,
        max_iterations=m.max_iterations,
        max_cpu_s=MAX_REPLAN_CPU_S,
        tolerance=m.tolerance,
    )
    return dataclasses.replace(problem, solver=solver)


def replanner(
    design: MPCDesign, eta: float = 1.0, full: bool = False, aero: float = 1.0
) -> Replanner:
    """The re-solver of ``design``'s on-board problem (cached by content: one per process) on
    the vehicle whose thrust-to-mass ratio is ``eta`` times the design's (its mass and pitch
    inertia over ``eta``: the same vehicle with more or less propellant) and whose aerodynamic
    acceleration is ``aero`` times the design's (its force coefficients times ``aero / eta``,
    since the mass divides them too); with ``full`` the problem at full throttle
    (:attr:`MPCDesign.full_throttle`)."""
    problem = design.full_throttle if full and design.full_throttle is not None else design.scenario
    params = design.params
    if eta != 1.0:
        params = dataclasses.replace(
            params,
            mass_kg=params.mass_kg / eta,
            pitch_inertia_kg_m2=params.pitch_inertia_kg_m2 / eta,
        )
    if aero != 1.0:
        force = aero / eta
        params = dataclasses.replace(params, aero=params.aero.scaled(force, force, 1.0))
    compiled = compiled_replans(design)
    solver = replan_solver(design)
    key = (
        content_hash(problem),
        params_key(params),
        content_hash(design.scaling),
        compiled,
        solver,
    )
    return _REPLANNERS.get(
        key,
        lambda: Replanner(
            bounded(problem),
            design.plan0,
            params,
            design.scaling,
            compiled,
            options=REPLAN_IPOPT_OPTIONS,
            handover=handover_term(design),
            solver=solver,
        ),
    )


def replan_solver(design: MPCDesign) -> str:
    """The re-plans' solver: the one that solved ``plan0`` (:func:`plan_solver`'s: IPOPT with a
    hand-over cost term or without compiled code; else riccati, or IPOPT where riccati could not
    run or did not converge). With riccati, every estimate step's re-planner shares one
    compiled library (docs/optimize.md, "The stage evaluations in C")."""
    return "riccati" if design.plan0.solver == "riccati" else "ipopt"


def handover_term(design: MPCDesign) -> Handover | None:
    """The re-plans' hand-over cost from the ``[mpc] handover_*`` keys (None when both weights
    are 0): its descent profile is the terminal law's (``design.gains``), its height measured
    from the CM's altitude on its legs (so ``h`` is the terminal law's leg height)."""
    m = design.scenario.mpc
    if m.handover_lateral_weight_s2_per_m2 <= 0 and m.handover_sink_weight_s2_per_m2 <= 0:
        return None
    return Handover(
        lateral_weight_s2_per_m2=m.handover_lateral_weight_s2_per_m2,
        sink_weight_s2_per_m2=m.handover_sink_weight_s2_per_m2,
        height_m=m.handover_height_m,
        descent_gain_1_s=design.gains.descent_gain_1_s,
        sink_margin_m_s=m.handover_sink_margin_m_s,
        landing_up_m=design.gains.ground_altitude_m,
    )


def compiled_replans(design: MPCDesign) -> bool:
    """Whether ``design``'s re-planners run compiled C: with ``[mpc] compiled``, a plan that
    carries the mass (one re-planner per design, two with the full-throttle retry; a plan
    without it has one per thrust-to-mass step, each a library of its own to compile) and a C
    compiler on the machine, unless ``STARSHIP_MJ_NO_NATIVE`` asks for no compiled code at all.
    Otherwise the re-plans run on CasADi's virtual machine: the same re-plans, as the native
    flight and the filter fall back to their references, rather than an environment failure
    (exit 6) for a speed-up."""
    return (
        bool(design.scenario.mpc.compiled and design.plan0.plan.has_mass) and cbuild.can_compile()
    )
