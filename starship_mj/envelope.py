"""The landing envelope: over a grid of initial states, where a plan exists and which mode lands it.

At every point of an ``nx x ny`` grid over two ``[initial]`` keys the landing is solved -- each
solve warm-started from a solved neighbour (continuation) -- and each solved plan is flown in
MuJoCo in every requested mode (``docs/envelope.md``).

Continuation order (fixed by the grid alone, so results do not depend on scheduling; each phase
starts when the one before has finished):

1. The *seed column* ``i0`` (the x value nearest the solution's own start) is solved serially in
   this process, outward from the seed row ``j0``, each point warm-started from the last solved
   point of its chain (the seed point from the solution itself), down the whole ladder.
2. Every row ``j`` is two tasks, its half-rows: outward from its seed-column point, to the
   right (this task also flies the seed-column point) and to the left, each point warm-started
   from its predecessor (that rung alone), stopping at the first point that fails; a task also
   flies its points.
   Tasks run in parallel through the Monte Carlo executors (process pool or Dask).
3. Repair passes: a point without a plan that has a solved 4-neighbour it was not started from
   is solved again from each such neighbour (fixed order) until one converges; repeated while a
   pass solves something, at most :data:`MAX_REPAIR_PASSES` times.
4. The rest of the ladder at each point still without a plan, one task per point.
5. Repair passes again, from the plans phase 4 found.

Each point goes down a fallback ladder ordered by cost (:func:`solve_point`): the warm starts,
the elastic diagnosis from a neighbour's plan and the cold guesses' paths (until two starts
agree), the cold guesses (only the first after a confirmed violation, with IPOPT's options for a
problem expected to be infeasible), and -- only where the diagnosis confirmed no
violation -- the altitude homotopy. "infeasible" needs a confirmed violation *and* the failure
of every solve (:func:`confirmed_violation`; docs/envelope.md states the rule).

Public API: :func:`parse_axis`, :func:`validate_grid`, :func:`run_envelope`
(-> :class:`EnvelopeResult`), :func:`envelope_document`, :func:`write_envelope`.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import math
import time
import uuid
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from starship_mj.defaults import CLEARANCE_APPROACH_ACCEL_M_S2, INITIAL_KEYS
from starship_mj.errors import ScenarioError, environment_fault
from starship_mj.layout import R_UP
from starship_mj.scenario import Scenario, scenario_from_dict, scenario_to_dict

# Largest axis: a 101 x 101 grid is ~10^4 solves and flights (minutes on a cluster).
MAX_AXIS_POINTS = 101
# Repair passes after the row sweep (each only re-solves points next to newly solved ones).
MAX_REPAIR_PASSES = 3
# Iteration limit of a warm start from a grid neighbour (the ladder's first rung). Converging
# steps of the seed's box take a median of 6-9 and at most 78 iterations (7 x 7) and 51
# (21 x 21; bench/envelope_speed.py); a failing one otherwise runs 300-1000. A step stopped here
# is not a verdict: the point goes on down the ladder.
WARM_MAX_ITERATIONS = 100
# Iteration limit of each start of the elastic diagnosis: its starts converge in 15-130
# iterations on the seed's boxes (docs/envelope.md); one that does not is not a confirmation.
ELASTIC_MAX_ITERATIONS = 300
# The smallest violation, per unit, that confirms a start cannot land (confirmed_violation):
# 100x above the elastic solve's own floor (optimize.elastic.VIOLATION_TOL of the scales: ~5e-4 m,
# ~1e-4 m/s on the seed) and far below what a landing tolerates (docs/envelope.md).
CONFIRMED_VIOLATION = {"m": 0.1, "m/s": 0.1, "deg": 0.1, "deg/s": 0.1, "kg": 1.0}
# The cold Hermite guesses a point gets after its diagnosis confirmed a violation (of the three
# optimize.solve tries, in its order). Where a confirmed point has a plan after all, the first
# guess found it at every such point measured (bench/envelope_speed.py prints them; figures in
# docs/envelope.md), while at the points with no plan each guess costs 0.4-6 CPU s of
# restoration-phase iterations before IPOPT reports local infeasibility.
CONFIRMED_HERMITE_GUESSES = 1
# IPOPT options of that cold guess: the heuristics for a problem expected to be infeasible
# (restoration sooner, left only after a larger reduction of the violation). On the seed's
# 21 x 21 box they end the failing guesses several times sooner, and every plan a cold guess
# found there after a confirmed violation, they find too, sooner (bench/cold_rung_options.py;
# figures in docs/envelope.md). Elsewhere (solve's own defaults) the options stay IPOPT's.
CONFIRMED_IPOPT_OPTIONS: dict[str, Any] = {"expect_infeasible_problem": "yes"}
# A plan's CM this far below its final (landing) altitude has met the ground on the way (m).
BELOW_LANDING_TOL_M = 0.01
# A flight that is not flown (no plan at the point).
NO_PLAN = "no_plan"


# --------------------------------------------------------------------------------------------
# The grid
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Axis:
    """One axis of the grid: an ``[initial]`` key and its values (the key's unit)."""

    key: str
    values: tuple[float, ...]

    def as_dict(self) -> dict[str, Any]:
        """The ``envelope.json`` axis object: ``{"key": ..., "values": [...]}``."""
        return {"key": self.key, "values": list(self.values)}


def parse_axis(text: str, flag: str = "--x") -> Axis:
    """``KEY=LO:HI:N`` -> :class:`Axis` of ``N`` evenly spaced values from LO to HI.

    ``KEY`` is an ``[initial]`` key (``altitude_m`` or ``initial.altitude_m``); ``N`` in
    [1, :data:`MAX_AXIS_POINTS`]; ``LO < HI`` unless ``N`` is 1 (then ``LO == HI``).

    Raises
    ------
    ScenarioError
        One line naming ``flag`` and what is wrong.
    """
    key, sep, spec = str(text).partition("=")
    key = key.strip().removeprefix("initial.")
    if not sep:
        raise ScenarioError(f"{flag}: expected KEY=LO:HI:N, got {text!r}")
    if key not in INITIAL_KEYS:
        raise ScenarioError(
            f"{flag}: {key!r} is not an [initial] key (keys: {', '.join(INITIAL_KEYS)})"
        )
    parts = spec.split(":")
    if len(parts) != 3:
        raise ScenarioError(f"{flag}: expected KEY=LO:HI:N, got {text!r}")
    try:
        lo, hi = float(parts[0]), float(parts[1])
        n = int(parts[2])
    except ValueError:
        raise ScenarioError(
            f"{flag}: LO and HI must be numbers and N an integer, got {spec!r}"
        ) from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ScenarioError(f"{flag}: LO and HI must be finite, got {spec!r}")
    if not 1 <= n <= MAX_AXIS_POINTS:
        raise ScenarioError(f"{flag}: N must be in [1, {MAX_AXIS_POINTS}], got {n}")
    if n == 1 and lo != hi:
        raise ScenarioError(f"{flag}: one point (N = 1) needs LO == HI, got {lo:g}:{hi:g}")
    if n > 1 and not lo < hi:
        raise ScenarioError(f"{flag}: LO must be < HI, got {lo:g}:{hi:g}")
    return Axis(key, tuple(float(v) for v in np.linspace(lo, hi, n)))


# The coarse envelope of ``run``: points per axis, and the half-width of each axis as a fraction
# of the start's altitude and vertical speed (vertical speed: at least COARSE_MIN_V_UP_M_S). +-20 %
# keeps the seed's box clear of its low-fast corner, whose infeasible points cost 10-30x a
# feasible one (docs/envelope.md): run's time budget.
COARSE_POINTS = 5
QUICK_POINTS = 3
COARSE_HALF_WIDTH = 0.2
QUICK_HALF_WIDTH = 0.15
COARSE_MIN_V_UP_M_S = 20.0


def coarse_axes(scenario: Scenario, quick: bool = False) -> tuple[str, str]:
    """``--x`` and ``--y`` of ``run``'s coarse envelope: altitude x vertical speed around the start.

    The altitude axis never goes below the start itself where its lower part would be an invalid
    start (e.g. the hull below the ground).
    """
    n = QUICK_POINTS if quick else COARSE_POINTS
    half = QUICK_HALF_WIDTH if quick else COARSE_HALF_WIDTH
    h0, v0 = scenario.initial.altitude_m, scenario.initial.v_up_m_s
    dv = max(half * abs(v0), COARSE_MIN_V_UP_M_S)
    y = f"v_up_m_s={v0 - dv:.6g}:{v0 + dv:.6g}:{n}"
    for lo in ((1.0 - half) * h0, h0):
        x = f"altitude_m={lo:.6g}:{(1.0 + half) * h0:.6g}:{n}"
        try:
            validate_grid(scenario, parse_axis(x, "--x"), parse_axis(y, "--y"))
        except ScenarioError:
            continue
        return x, y
    return x, y  # the command will say which point is invalid


def with_plan_clearance(scenario: Scenario) -> Scenario:
    """``scenario`` with ``[constraints] ground_clearance = true`` and, unless it sets its own,
    ``approach_accel_m_s2`` = :data:`CLEARANCE_APPROACH_ACCEL_M_S2` (the envelope's default)."""
    c = scenario.constraints
    k = c.approach_accel_m_s2 if c.approach_accel_m_s2 > 0 else CLEARANCE_APPROACH_ACCEL_M_S2
    constraints = dataclasses.replace(c, ground_clearance=True, approach_accel_m_s2=k)
    return dataclasses.replace(scenario, constraints=constraints)


def point_scenario(base: Scenario, x: Axis, y: Axis, i: int, j: int) -> Scenario:
    """``base`` with its start moved to grid point (column ``i``, row ``j``)."""
    initial = dataclasses.replace(base.initial, **{x.key: x.values[i], y.key: y.values[j]})
    return dataclasses.replace(base, initial=initial)


def validate_grid(base: Scenario, x: Axis, y: Axis) -> None:
    """Every grid point is a valid scenario (checked before any work).

    Raises
    ------
    ScenarioError
        The axes share a key, or a point's start is invalid (one line naming the point).
    """
    if x.key == y.key:
        raise ScenarioError(f"--x and --y: both sweep {x.key!r}; choose two different keys")
    doc = scenario_to_dict(base)
    for j, yv in enumerate(y.values):
        for i, xv in enumerate(x.values):
            point = dict(doc)
            point["initial"] = dict(doc["initial"], **{x.key: xv, y.key: yv})
            try:
                scenario_from_dict(point, base.base_dir)
            except ScenarioError as exc:
                raise ScenarioError(
                    f"grid point {x.key}={xv:g}, {y.key}={yv:g} (column {i}, row {j}): {exc}"
                ) from None


def seed_indices(base: Scenario, x: Axis, y: Axis) -> tuple[int, int]:
    """(column, row) of the grid point nearest the base start on each axis."""
    xi = int(np.argmin(np.abs(np.array(x.values) - getattr(base.initial, x.key))))
    yj = int(np.argmin(np.abs(np.array(y.values) - getattr(base.initial, y.key))))
    return xi, yj


def outward(n: int, start: int) -> tuple[list[int], list[int]]:
    """The two half-lines of ``range(n)`` leaving ``start``: (``start+1 ... n-1``, ``start-1 ... 0``)."""
    return list(range(start + 1, n)), list(range(start - 1, -1, -1))


# --------------------------------------------------------------------------------------------
# One point: solve (warm, then cold) and fly
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PointResult:
    """What one grid point came to (plain values; what workers send back).

    ``verdict`` is ``"feasible"`` (a converged plan that stays above the ground), ``"infeasible"``
    (the elastic diagnosis confirmed a violation, :func:`confirmed_violation`) or ``"unsolved"``
    (every rung failed without such a confirmation). ``warm_from`` is the (column, row) the
    converged solve started from, None for a cold start. ``outcome``/``landed`` per mode;
    :data:`NO_PLAN` where nothing was flown.
    """

    verdict: str
    status: str
    t_final_s: float | None = None
    cost: float | None = None
    peak_throttle: float | None = None
    peak_gimbal_deg: float | None = None
    # The plan's lowest CM altitude (m): 0 where the CM-above-ground bound is active, i.e. the plan
    # dives to the ground and back (the hull would strike: [constraints] ground_clearance).
    min_altitude_m: float | None = None
    iterations: int = 0
    solve_s: float = 0.0
    initial_guess: str | None = None
    warm_from: tuple[int, int] | None = None
    outcome: dict[str, str] = field(default_factory=dict)
    diagnosis: dict[str, Any] | None = None
    # This process's CPU seconds for the point's solves and diagnosis (docs/envelope.md).
    solve_cpu_s: float = 0.0
    # One line per rung of the fallback ladder the point went down (solve_point), and the CPU
    # seconds of each (this process's).
    ladder: tuple[str, ...] = ()
    rung_cpu_s: tuple[float, ...] = ()

    @property
    def feasible(self) -> bool:
        return self.verdict == "feasible"

    def landed(self, mode: str) -> bool:
        return self.outcome.get(mode) == "landed"


class _Ladder:
    """One point's way down the fallback ladder (docs/envelope.md, "No false infeasible").

    Each rung is one call (a solve or the elastic diagnosis); the ladder adds up their
    iterations and times and keeps a line per rung (``PointResult.ladder``).
    """

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.rungs: list[str] = []
        self.rung_cpu_s: list[float] = []  # this process's CPU seconds per rung
        self.iterations = 0
        self.solve_s = 0.0
        self.last_status = "not solved"
        self.diagnosis: dict[str, Any] | None = None
        self.guess: Any | None = None  # the least-violation trajectory, when not confirmed

    def solve(self, rung: str, **options: Any) -> Any | None:
        """``optimize.solve`` with ``options``; its Solution if it converged, else None."""
        from optimize import solve
        from optimize.solve import TUNNELS, plan_above_ground

        c0 = time.process_time()
        # Each point's start sets its own variable scaling: run-time numbers of the same
        # compiled stage functions (docs/optimize.md, "The stage evaluations in C").
        sol = solve(self.scenario, raise_on_failure=False, **options)
        self.iterations += sol.iterations
        self.solve_s += sol.solve_time_s
        ok = sol.success and plan_above_ground(sol.trajectory)
        self.last_status = sol.return_status if ok or not sol.success else TUNNELS
        self.rungs.append(f"{rung}: {self.last_status} ({sol.iterations} iterations)")
        self.rung_cpu_s.append(time.process_time() - c0)
        return sol if ok else None

    def diagnose(self, warm: Any | None) -> bool:
        """The elastic diagnosis from ``warm``'s plan and the cold guesses; True if it confirms
        a violation (:func:`confirmed_violation`)."""
        from optimize.elastic import diagnose
        from optimize.solve import RETRY_TIME_FACTORS, plan_above_ground

        # The neighbour's plan (continuation), then the cold guesses' final times.
        hermite = (1.0, *RETRY_TIME_FACTORS)
        starts = ((warm.trajectory,) if warm is not None else ()) + hermite
        c0 = time.process_time()
        found = diagnose(
            self.scenario,
            starts=starts,
            max_iterations=ELASTIC_MAX_ITERATIONS,
            accept=plan_above_ground,
            stop_when_agreed=True,
        )
        self.iterations += found.iterations
        self.solve_s += found.solve_time_s
        doc = dict(found.to_dict())
        doc.pop("final_state", None)
        self.diagnosis = doc
        confirmed = confirmed_violation(doc)
        if found.status in ("feasible", "infeasible") and not confirmed:
            self.guess = found.trajectory
        largest = max(doc["violations"].items(), key=lambda kv: kv[1]["amount"], default=None)
        shown = "none" if largest is None else f"{largest[0]} {largest[1]['amount']:.3g}"
        self.rungs.append(
            f"elastic from {len(starts)} start(s): {found.status}, largest violation "
            f"{shown}{' (confirmed)' if confirmed else ''}"
        )
        self.rung_cpu_s.append(time.process_time() - c0)
        return confirmed


def merged(earlier: PointResult, later: PointResult) -> PointResult:
    """``later`` (a point's result after more rungs) with the rungs, iterations and times of
    ``earlier`` (the same point's rungs before) in front of its own."""
    return dataclasses.replace(
        later,
        iterations=earlier.iterations + later.iterations,
        solve_s=earlier.solve_s + later.solve_s,
        solve_cpu_s=earlier.solve_cpu_s + later.solve_cpu_s,
        ladder=earlier.ladder + later.ladder,
        rung_cpu_s=earlier.rung_cpu_s + later.rung_cpu_s,
        diagnosis=later.diagnosis if later.diagnosis is not None else earlier.diagnosis,
    )


def confirmed_violation(diagnosis: Mapping[str, Any]) -> bool:
    """Whether an elastic diagnosis document confirms that the start cannot land.

    It must have converged to a least-violation trajectory (``status`` "infeasible") whose
    violations include one at least :data:`CONFIRMED_VIOLATION` in its unit; a smaller one is
    ambiguous (the solver's floor, or a start just outside the boundary), an unknown unit never
    confirms.
    """
    if diagnosis.get("status") != "infeasible":
        return False
    return any(
        v.get("unit") in CONFIRMED_VIOLATION
        and float(v.get("amount", 0.0)) >= CONFIRMED_VIOLATION[v["unit"]]
        for v in diagnosis.get("violations", {}).values()
    )


def solve_point(
    scenario: Scenario,
    warm: Any | None,
    warm_from: tuple[int, int] | None,
    *,
    full: bool = True,
    warm_rung: bool = True,
) -> tuple[PointResult, Any | None]:
    """Solve one point down the fallback ladder, cheapest rung first (docs/envelope.md).

    1. warm from ``warm`` (a neighbour's Solution), at most :data:`WARM_MAX_ITERATIONS`;
    2. the elastic diagnosis from ``warm``'s plan and from the cold guesses' Hermite paths;
    3. the cold guesses of :func:`optimize.solve` -- after the least-violation trajectory and
       followed by the altitude homotopy where the diagnosis confirmed no violation. If they
       fail: ``infeasible`` with a confirmed violation (:func:`confirmed_violation`), else
       ``unsolved``.

    ``full`` False: the warm rung alone (a continuation step or a repair pass; nothing without
    ``warm``). ``warm_rung`` False: the rungs after it (the warm start from ``warm`` was tried
    before; its plan still starts the diagnosis). Returns the point's result (flights not yet
    flown) and its Solution (None unless converged). A solver exception is recorded as that
    point's status, never raised.
    """
    c0 = time.process_time()
    ladder = _Ladder(scenario)
    try:
        sol = _climb(ladder, warm, warm_from, full, warm_rung)
    except Exception as exc:  # a failing point is recorded, never fatal
        _reraise_unrecordable(exc, "a point's solve")
        ladder.rungs.append(f"error: {type(exc).__name__}: {exc}"[:200])
        return PointResult(
            "unsolved", ladder.rungs[-1], ladder=tuple(ladder.rungs), diagnosis=ladder.diagnosis
        ), None
    cpu_s = time.process_time() - c0
    if sol is None:
        confirmed = ladder.diagnosis is not None and confirmed_violation(ladder.diagnosis)
        return (
            PointResult(
                "infeasible" if confirmed else "unsolved",
                ladder.last_status,
                iterations=ladder.iterations,
                solve_s=ladder.solve_s,
                solve_cpu_s=cpu_s,
                diagnosis=ladder.diagnosis,
                ladder=tuple(ladder.rungs),
                rung_cpu_s=tuple(ladder.rung_cpu_s),
            ),
            None,
        )
    u = sol.trajectory.control
    return (
        PointResult(
            "feasible",
            sol.return_status,
            t_final_s=float(sol.t_final_s),
            cost=float(sol.cost),
            peak_throttle=float(np.max(u[:, 0])),
            peak_gimbal_deg=float(np.degrees(np.max(np.abs(u[:, 1])))),
            min_altitude_m=float(np.min(sol.trajectory.state[:, R_UP])),
            iterations=ladder.iterations,
            solve_s=ladder.solve_s,
            solve_cpu_s=cpu_s,
            initial_guess=sol.initial_guess,
            warm_from=warm_from if sol.initial_guess == "warm start" else None,
            diagnosis=ladder.diagnosis,
            ladder=tuple(ladder.rungs),
            rung_cpu_s=tuple(ladder.rung_cpu_s),
        ),
        sol,
    )


def _climb(
    ladder: _Ladder,
    warm: Any | None,
    warm_from: tuple[int, int] | None,
    full: bool,
    warm_rung: bool,
) -> Any | None:
    """The rungs of :func:`solve_point`; the converged Solution, or None."""
    if warm is None and not full:
        return None
    if warm is not None and warm_rung:
        sol = ladder.solve(
            f"warm from {list(warm_from) if warm_from else 'the base solution'}",
            warm_start=warm,
            cold_fallback=False,
            homotopy=False,
            warm_max_iterations=WARM_MAX_ITERATIONS,
        )
        if sol is not None or not full:
            return sol
    confirmed = ladder.diagnose(warm)
    # A cold guess always gets its turn (a confirmed violation is a local answer: from the seed's
    # box, 2 of 9 confirmed points of a 7 x 7 with --clearance on have a plan the first Hermite
    # guess finds); after a confirmation only the first CONFIRMED_HERMITE_GUESSES of them
    # (docs/envelope.md), without one the least-violation trajectory first, all of them, and the
    # altitude homotopy last.
    if confirmed:
        return ladder.solve(
            "cold guesses",
            elastic_guess=False,
            homotopy=False,
            hermite_guesses=CONFIRMED_HERMITE_GUESSES,
            ipopt_extra=CONFIRMED_IPOPT_OPTIONS,
        )
    return ladder.solve("cold guesses, homotopy", guess=ladder.guess, elastic_guess=False)


def _reraise_unrecordable(exc: Exception, doing: str) -> None:
    """Raise what no point may record as its result (docs/reliability.md): a signal that CasADi
    or a callback turned into an error (an interrupt, never retried), and the machine's faults
    (:data:`~starship_mj.errors.ENVIRONMENT_FAULTS`: exit 6)."""
    from starship_mj import interrupts

    interrupts.check()
    fault = environment_fault(exc, doing)
    if fault is not None:
        raise fault from exc


def fly_point(solution: Any, scenario: Scenario, modes: Sequence[str]) -> dict[str, str]:
    """Fly a point's own plan from its start in every mode; ``{mode: outcome}``.

    The flight meets the scenario's world (``fly`` builds it from the scenario's sections: the
    ``--world`` ones when given). The controller is a campaign's
    (:func:`starship_mj.guidance.make_controller`; an MPC's latency is its fixed budget,
    ``CAMPAIGN_LATENCY``, unless the scenario says otherwise, so the sweep is bit-identical
    whatever the executor). A flight that raises is that mode's ``error: ...`` outcome.
    """
    from starship_mj.guidance import CAMPAIGN_LATENCY, make_controller
    from starship_mj.sim import fly

    reference = solution.trajectory.base()  # the flown world brings its own mass state
    out = {}
    for mode in modes:
        try:
            controller = make_controller(
                mode, reference, scenario, latency_default=CAMPAIGN_LATENCY
            )
            flight = fly(reference, scenario, mode, record=False, controller=controller)
            out[mode] = str(flight.outcome)
        except Exception as exc:  # a failing flight is recorded, never fatal
            _reraise_unrecordable(exc, f"a flight in mode {mode}")
            out[mode] = f"error: {type(exc).__name__}: {exc}"[:200]
    return out


# --------------------------------------------------------------------------------------------
# Tasks: chains of points, run where the executor puts them
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SweepPayload:
    """Plain data every task needs (no shared filesystem needed on a cluster)."""

    token: str
    scenario: dict[str, Any]
    base_dir: str
    x: Axis
    y: Axis
    modes: tuple[str, ...]


_SCENARIOS: dict[str, Scenario] = {}


def _base(payload: SweepPayload) -> Scenario:
    """The base scenario of a sweep, built once per process."""
    got = _SCENARIOS.get(payload.token)
    if got is None:
        got = scenario_from_dict(payload.scenario, payload.base_dir)
        _SCENARIOS.clear()
        _SCENARIOS[payload.token] = got
    return got


# One task's answer: (column, row) -> (result with its flights, converged Solution or None).
Solved = dict[tuple[int, int], tuple[PointResult, Any | None]]


def solve_chain(
    payload: SweepPayload,
    chain: Sequence[tuple[int, int]],
    start: Any | None,
    start_at: tuple[int, int] | None,
    full: bool = True,
) -> Solved:
    """Solve ``chain`` in order, each point warm from the last solved one (first: ``start``);
    ``full`` False: the warm rung alone (:func:`solve_point`), and only from the point's
    predecessor: after the first point that fails, the rest of the chain is left unsolved (the
    repair passes start those points from their own solved 4-neighbours, and the ladder then
    takes the rest; docs/envelope.md, "Continuation")."""
    base = _base(payload)
    out: Solved = {}
    warm, warm_at = start, start_at
    for i, j in chain:
        scenario = point_scenario(base, payload.x, payload.y, i, j)
        result, sol = solve_point(scenario, warm, warm_at, full=full)
        out[(i, j)] = (result, sol)
        if sol is not None:
            warm, warm_at = sol, (i, j)
        elif not full:
            warm, warm_at = None, None
    return out


def half_row_task(
    payload: SweepPayload,
    j: int,
    i0: int,
    seed: tuple[PointResult, Any | None],
    right: bool,
) -> tuple[Solved, float]:
    """Half of row ``j``, outward from its seed-column point (to the right: the seed point too),
    each point warm from the last solved one (that rung alone: the points it leaves without a
    plan go on down the ladder later, :func:`_sweep`); then every point of it flown.

    The two halves of a row start from the same seed-column point and share nothing else, so
    they are separate tasks (twice as many as rows: the workers stay busy while one half-row
    climbs a long fallback ladder). Returns the points and the CPU time the task took (s, this
    thread's own).
    """
    t0 = time.thread_time()
    half = outward(len(payload.x.values), i0)[0 if right else 1]
    sol0 = seed[1]
    out: Solved = {(i0, j): seed} if right else {}
    chain = [(i, j) for i in half]
    out.update(solve_chain(payload, chain, sol0, (i0, j) if sol0 else None, full=False))
    return _flown(payload, out), time.thread_time() - t0


def repair_task(
    payload: SweepPayload,
    point: tuple[int, int],
    neighbours: Sequence[tuple[tuple[int, int], Any]],
    earlier: PointResult,
) -> tuple[Solved, float]:
    """Re-solve a point without a plan warm from each solved neighbour in turn until one
    converges; its result keeps the rungs it went down before (``earlier``)."""
    t0 = time.thread_time()
    base = _base(payload)
    scenario = point_scenario(base, payload.x, payload.y, *point)
    result, sol = earlier, None
    for at, neighbour in neighbours:
        tried, sol = solve_point(scenario, neighbour, at, full=False)
        # A failed repair keeps the point's verdict so far (a confirmed violation stays one).
        result = merged(result, tried if sol is not None else _failed_try(earlier, tried))
        if sol is not None:
            break
    return _flown(payload, {point: (result, sol)}), time.thread_time() - t0


def _failed_try(earlier: PointResult, tried: PointResult) -> PointResult:
    """A failed warm try of a point: only its rungs and times count; its verdict, status and
    diagnosis stay those of ``earlier`` (:func:`merged` adds the times)."""
    return dataclasses.replace(
        earlier,
        iterations=tried.iterations,
        solve_s=tried.solve_s,
        solve_cpu_s=tried.solve_cpu_s,
        ladder=tried.ladder,
        rung_cpu_s=tried.rung_cpu_s,
        diagnosis=None,
    )


def ladder_task(
    payload: SweepPayload,
    point: tuple[int, int],
    neighbour: tuple[tuple[int, int], Any] | None,
    earlier: PointResult,
) -> tuple[Solved, float]:
    """The rest of the fallback ladder at a point whose warm starts all failed (the elastic
    diagnosis, from ``neighbour``'s plan too, and the cold guesses; :func:`solve_point`)."""
    t0 = time.thread_time()
    base = _base(payload)
    scenario = point_scenario(base, payload.x, payload.y, *point)
    at, warm = neighbour if neighbour is not None else (None, None)
    result, sol = solve_point(scenario, warm, at, warm_rung=False)
    return _flown(payload, {point: (merged(earlier, result), sol)}), time.thread_time() - t0


def _flown(payload: SweepPayload, solved: Solved) -> Solved:
    """Every converged point of ``solved`` flown in the payload's modes."""
    base = _base(payload)
    out: Solved = {}
    for (i, j), (result, sol) in solved.items():
        if sol is None:
            outcome = dict.fromkeys(payload.modes, NO_PLAN)
        else:
            outcome = fly_point(
                sol, point_scenario(base, payload.x, payload.y, i, j), payload.modes
            )
        out[(i, j)] = (dataclasses.replace(result, outcome=outcome), sol)
    return out


# --------------------------------------------------------------------------------------------
# The sweep
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EnvelopeResult:
    """Every grid point of a sweep; ``points[j][i]`` is column ``i`` of row ``j``."""

    x: Axis
    y: Axis
    modes: tuple[str, ...]
    seed_index: tuple[int, int]
    scenario: Scenario
    points: list[list[PointResult]]
    wall_s: float
    cpu_s: float
    executor: str
    repair_passes: int
    repaired: int

    def grid(self, fn: Any) -> list[list[Any]]:
        """``fn(point)`` at every point; ny lists of nx."""
        return [[fn(p) for p in row] for row in self.points]


def run_envelope(
    solution: Any,
    x: Axis,
    y: Axis,
    modes: Sequence[str],
    *,
    scenario: Scenario | None = None,
    workers: int | None = None,
    scheduler: Any = None,
    executor: cf.Executor | None = None,
    progress: bool = True,
) -> EnvelopeResult:
    """Sweep the grid ``x`` x ``y`` around ``solution``'s start (see the module docstring).

    Parameters
    ----------
    solution : Solution
        The solved base problem: the seed point's warm start.
    x, y : Axis
        The grid (``x`` columns, ``y`` rows).
    modes : sequence of str
        Flight modes (of :data:`starship_mj.guidance.MODES`); may be empty (plans only).
    scenario : Scenario, optional
        The base scenario (default the solution's): e.g. with a ``--world``.
    workers, scheduler, executor
        As :func:`starship_mj.montecarlo.run_campaign`.
    progress : bool
        tqdm progress bar on stderr.
    """
    from starship_mj.guidance import MODES
    from starship_mj.montecarlo import open_executor

    base = scenario if scenario is not None else solution.scenario
    for mode in modes:
        if mode not in MODES:
            raise ScenarioError(f"--modes: unknown mode {mode!r} (modes: {', '.join(MODES)})")
    validate_grid(base, x, y)
    payload = SweepPayload(
        uuid.uuid4().hex, scenario_to_dict(base), base.base_dir, x, y, tuple(modes)
    )
    i0, j0 = seed_indices(base, x, y)
    start = time.perf_counter()
    with _progress(len(x.values) * len(y.values), progress) as bar:
        cpu0 = time.thread_time()
        column = _seed_column(payload, solution, i0, j0)
        cpu = time.thread_time() - cpu0
        if executor is not None:
            solved, busy, passes, repaired = _sweep(executor, payload, column, (i0, j0), bar)
            description = type(executor).__name__
        else:
            with open_executor(workers, scheduler) as handle:
                solved, busy, passes, repaired = _sweep(
                    handle.executor, payload, column, (i0, j0), bar
                )
                description = handle.description
    points = [[solved[(i, j)][0] for i in range(len(x.values))] for j in range(len(y.values))]
    return EnvelopeResult(
        x=x,
        y=y,
        modes=tuple(modes),
        seed_index=(i0, j0),
        scenario=base,
        points=points,
        wall_s=time.perf_counter() - start,
        cpu_s=cpu + busy,
        executor=description,
        repair_passes=passes,
        repaired=repaired,
    )


def _seed_column(payload: SweepPayload, solution: Any, i0: int, j0: int) -> Solved:
    """The seed column, serially here: outward from the seed point, warm from the solution."""
    ny = len(payload.y.values)
    up, down = outward(ny, j0)
    out = solve_chain(payload, [(i0, j0)], solution, None)
    sol0 = out[(i0, j0)][1]
    for half in (up, down):
        out.update(solve_chain(payload, [(i0, j) for j in half], sol0, (i0, j0) if sol0 else None))
    return out


def _sweep(
    executor: cf.Executor,
    payload: SweepPayload,
    column: Solved,
    seed_at: tuple[int, int],
    bar: Any,
) -> tuple[Solved, float, int, int]:
    """The phases after the seed column (docs/envelope.md, "Continuation"); returns every point,
    worker CPU s, repair passes, repaired points.

    1. half-rows in parallel, each point warm from the last solved one of its chain;
    2. repair passes: a point without a plan, warm from each solved 4-neighbour not tried yet;
    3. the rest of the ladder (diagnosis, cold guesses) at each point still without a plan that
       has not been down it, one task per point;
    4. repair passes again, from the plans phase 3 found.
    """
    ny, nx = len(payload.y.values), len(payload.x.values)
    i0 = seed_at[0]
    right, left = outward(nx, i0)
    tasks, counts = [], []
    for j in range(ny):
        for is_right, n in ((True, len(right) + 1), (False, len(left))):
            if n:
                tasks.append((half_row_task, (payload, j, i0, column[(i0, j)], is_right)))
                counts.append(n)
    solved, busy = _run_tasks(executor, tasks, bar, counts=counts)
    tried = _chain_tries(solved, payload, seed_at)
    passes, repaired, more = _repair(executor, payload, solved, tried)
    busy += more
    jobs = _ladder_jobs(solved, payload)
    if jobs:
        if bar is not None:  # the bar goes on: one step per point down the rest of the ladder
            bar.total += len(jobs)
            bar.refresh()
        ladder_tasks = [(ladder_task, (payload, *job)) for job in jobs]
        got, more = _run_tasks(executor, ladder_tasks, bar, postfix=False)
        solved.update(got)
        busy += more
        again, fixed, more = _repair(executor, payload, solved, tried)
        passes, repaired, busy = passes + again, repaired + fixed, busy + more
    return solved, busy, passes, repaired


def _chain_tries(
    solved: Solved, payload: SweepPayload, seed_at: tuple[int, int]
) -> set[tuple[tuple[int, int], tuple[int, int]]]:
    """The (point, neighbour) warm starts the chains tried: each point's predecessor on its
    half-row or on the seed column, where that one has a plan (a chain starts each point from its
    last solved point, which is the predecessor exactly when the predecessor was solved)."""
    i0, j0 = seed_at
    tried = set()
    for i, j in solved:
        if (i, j) == seed_at:
            continue
        if i == i0:
            pred = (i, j - 1) if j > j0 else (i, j + 1)
        else:
            pred = (i - 1, j) if i > i0 else (i + 1, j)
        if solved[pred][1] is not None:
            tried.add(((i, j), pred))
    return tried


def _repair(
    executor: cf.Executor,
    payload: SweepPayload,
    solved: Solved,
    tried: set[tuple[tuple[int, int], tuple[int, int]]],
) -> tuple[int, int, float]:
    """Repair passes (at most :data:`MAX_REPAIR_PASSES`, while one solves something), updating
    ``solved`` and ``tried``; returns the passes, the points repaired and the workers' CPU s."""
    passes = repaired = 0
    busy = 0.0
    for _ in range(MAX_REPAIR_PASSES):
        jobs = _repair_jobs(solved, payload, tried)
        if not jobs:
            break
        passes += 1
        got, more = _run_tasks(executor, [(repair_task, (payload, *job)) for job in jobs], None)
        busy += more
        solved.update(got)  # a failed repair keeps the point's verdict, its rungs recorded
        fixed = sum(1 for _, sol in got.values() if sol is not None)
        repaired += fixed
        if not fixed:
            break
    return passes, repaired, busy


def _repair_jobs(
    solved: Solved, payload: SweepPayload, tried: set[tuple[tuple[int, int], tuple[int, int]]]
) -> list[tuple[tuple[int, int], list[tuple[tuple[int, int], Any]], PointResult]]:
    """Points without a plan with solved 4-neighbours not tried yet (neighbours in the order of
    :func:`_around`), each with its result so far. A point with a confirmed violation too: a
    warm start that converges is a plan all the same."""
    jobs = []
    for j in range(len(payload.y.values)):
        for i in range(len(payload.x.values)):
            result, sol = solved[(i, j)]
            if sol is not None:
                continue
            neighbours = []
            for at in _around(i, j):
                if at not in solved or solved[at][1] is None or ((i, j), at) in tried:
                    continue
                tried.add(((i, j), at))
                neighbours.append((at, solved[at][1]))
            if neighbours:
                jobs.append(((i, j), neighbours, result))
    return jobs


def _ladder_jobs(
    solved: Solved, payload: SweepPayload
) -> list[tuple[tuple[int, int], tuple[tuple[int, int], Any] | None, PointResult]]:
    """Points without a plan that have not been down the rest of the ladder: each with its first
    solved 4-neighbour in the order of :func:`_around` (None if none) and its result so far."""
    jobs = []
    for j in range(len(payload.y.values)):
        for i in range(len(payload.x.values)):
            result, sol = solved[(i, j)]
            if sol is not None or any(r.startswith("elastic") for r in result.ladder):
                continue
            near = [at for at in _around(i, j) if at in solved and solved[at][1] is not None]
            neighbour = (near[0], solved[near[0]][1]) if near else None
            jobs.append(((i, j), neighbour, result))
    return jobs


def _around(i: int, j: int) -> tuple[tuple[int, int], ...]:
    """The 4-neighbours of (i, j) in the fixed order left, right, below, above."""
    return ((i - 1, j), (i + 1, j), (i, j - 1), (i, j + 1))


def _run_tasks(
    executor: cf.Executor,
    tasks: list[tuple[Any, tuple[Any, ...]]],
    bar: Any,
    counts: Sequence[int] | None = None,
    postfix: bool = True,
) -> tuple[Solved, float]:
    """Submit every task, gather their points (any order: each task's answer is its own).

    ``counts``: the points each task advances the progress bar by (default 1 each);
    ``postfix``: the bar shows the feasible share of these tasks' points.
    """
    futures = [executor.submit(fn, *args) for fn, args in tasks]
    advance = dict(zip(futures, counts if counts is not None else [1] * len(futures), strict=True))
    solved: Solved = {}
    busy = 0.0
    try:
        for fut in cf.as_completed(futures):
            got, task_busy = fut.result()
            solved.update(got)
            busy += task_busy
            if bar is not None:
                bar.update(advance[fut])
            if bar is not None and postfix:
                feasible = sum(1 for r, _ in solved.values() if r.feasible)
                bar.set_postfix_str(f"feasible {feasible}/{len(solved)}", refresh=False)
    except BaseException:
        for fut in futures:
            fut.cancel()
        raise
    return solved, busy


def _progress(total: int, enabled: bool) -> Any:
    from tqdm.auto import tqdm

    return tqdm(total=total, desc="envelope", unit="point", disable=not enabled)


# --------------------------------------------------------------------------------------------
# envelope.json and the plots
# --------------------------------------------------------------------------------------------


def envelope_document(result: EnvelopeResult, solution_id: str | None = None) -> dict[str, Any]:
    """The ``envelope.json`` document (SPEC keys first, then the extras)."""
    from starship_mj.results import SCHEMA_VERSION, library_versions

    points = [p for row in result.points for p in row]
    i0, j0 = result.seed_index
    base = result.scenario.initial
    doc: dict[str, Any] = {
        "schema_version": SCHEMA_VERSION,
        "x": result.x.as_dict(),
        "y": result.y.as_dict(),
        "feasible": result.grid(lambda p: p.feasible),
        "t_final_s": result.grid(lambda p: p.t_final_s),
        "landed": {m: result.grid(lambda p, m=m: p.landed(m)) for m in result.modes},
        "solution_id": solution_id,
        "seed_start": {
            result.x.key: getattr(base, result.x.key),
            result.y.key: getattr(base, result.y.key),
        },
        "seed_index": {"column": i0, "row": j0},
        "verdict": result.grid(lambda p: p.verdict),
        "status": result.grid(lambda p: p.status),
        "cost": result.grid(lambda p: p.cost),
        "peak_throttle": result.grid(lambda p: p.peak_throttle),
        "peak_gimbal_deg": result.grid(lambda p: p.peak_gimbal_deg),
        "min_altitude_m": result.grid(lambda p: p.min_altitude_m),
        "iterations": result.grid(lambda p: p.iterations),
        "solve_s": result.grid(lambda p: p.solve_s),
        "solve_cpu_s": result.grid(lambda p: p.solve_cpu_s),
        "ladder": result.grid(lambda p: list(p.ladder)),
        "rung_cpu_s": result.grid(lambda p: list(p.rung_cpu_s)),
        "initial_guess": result.grid(lambda p: p.initial_guess),
        "warm_from": result.grid(lambda p: None if p.warm_from is None else list(p.warm_from)),
        "outcome": {m: result.grid(lambda p, m=m: p.outcome.get(m, NO_PLAN)) for m in result.modes},
        "diagnosis": result.grid(lambda p: p.diagnosis),
        "counts": {
            "points": len(points),
            "feasible": sum(p.feasible for p in points),
            "verdicts": dict(Counter(p.verdict for p in points).most_common()),
            "landed": {m: sum(p.landed(m) for p in points) for m in result.modes},
            "repaired": result.repaired,
            # Plans whose CM goes below its landing height: the legs (or the hull) meet the
            # ground before t_f, so no flight can follow them ([constraints] ground_clearance).
            "plans_below_landing_height": sum(
                p.min_altitude_m is not None
                and p.min_altitude_m < result.scenario.final_altitude_m - BELOW_LANDING_TOL_M
                for p in points
            ),
        },
        "continuation": {
            "order": "seed column serially outward from the seed point (whole ladder), then "
            "each half-row outward from its seed-column point, each point warm from its "
            "predecessor, to the first point that fails; repair passes of the points without a plan from solved "
            "4-neighbours; then at each point still without one the elastic diagnosis and the "
            "cold guesses (after a confirmed violation the first only; without one the "
            "least-violation trajectory first and the altitude homotopy last), one task per "
            "point; repair passes again",
            "confirmed_hermite_guesses": CONFIRMED_HERMITE_GUESSES,
            "confirmed_ipopt_options": dict(CONFIRMED_IPOPT_OPTIONS),
            "confirmed_violation": dict(CONFIRMED_VIOLATION),
            "repair_passes": result.repair_passes,
        },
        "execution": {"executor": result.executor, "wall_s": result.wall_s, "cpu_s": result.cpu_s},
        "scenario": scenario_to_dict(result.scenario),
        "versions": library_versions(),
    }
    return doc


OUTPUT_FILES = ("envelope.json", "envelope.png")


def write_envelope(
    result: EnvelopeResult,
    folder: str | Path,
    plots: bool = True,
    solution_id: str | None = None,
) -> dict[str, Any]:
    """Publish ``envelope.json`` and ``envelope.png`` (drawn from the document) into ``folder`` as
    one set (:func:`starship_mj.outputs.publish`); ``solution_id`` names the solution swept."""
    from starship_mj.outputs import publish
    from starship_mj.results import write_json

    doc = envelope_document(result, solution_id)
    with publish(folder, "envelope") as staging:
        if plots:
            from starship_mj.envelope_plots import write_envelope_plot

            doc["plots"] = [write_envelope_plot(doc, staging / "envelope.png").name]
        write_json(staging / "envelope.json", doc)
    return doc


def points_without_plan(doc: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The points of an ``envelope.json`` document that have no plan, row by row: x and y value,
    verdict, IPOPT status, iterations and solver wall time."""
    xs, ys = doc["x"]["values"], doc["y"]["values"]
    return [
        {
            "x": xs[i],
            "y": ys[j],
            "verdict": verdict,
            "status": doc["status"][j][i],
            "iterations": doc["iterations"][j][i],
            "solve_s": doc["solve_s"][j][i],
        }
        for j, row in enumerate(doc["verdict"])
        for i, verdict in enumerate(row)
        if verdict != "feasible"
    ]


def landed_fraction(doc: Mapping[str, Any], mode: str) -> float | None:
    """Landed points over feasible points of an ``envelope.json`` document (None: none feasible)."""
    feasible = [f for row in doc["feasible"] for f in row]
    landed = [lv for row in doc["landed"][mode] for lv in row]
    n = sum(feasible)
    return None if n == 0 else sum(lv and f for lv, f in zip(landed, feasible, strict=True)) / n
