"""What the viewer answers: the ``solution.json`` and ``replay_<mode>.json`` documents plus the
arrays the page draws (``docs/viewer.md``, "The API").

The flown arrays are for drawing: every k-th MuJoCo step (:func:`drawn_rows`) rounded to
:data:`DRAWING_DIGITS` significant digits (:func:`drawing_list`); the documents' own values
(touchdown state, criteria, agreement) are exact.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

import optimize
from starship_mj.physics import VehicleParams
from starship_mj.results import json_ready
from starship_mj.scenario import Scenario, scenario_to_dict, state_to_initial_keys, world_to_dict
from starship_mj.verify import agreement_with_flight, cross_checkable
from starship_mj.world.build import World

# Significant digits of the flown arrays an answer carries for drawing: 0.1 mm in altitude,
# 1e-6 rad in pitch, 0.1 ms in time, far below a pixel; full precision would triple the answer
# (~370 kB for the seed's flight) and its encoding time (docs/viewer.md, "Speed"). The scalars
# of the replay document (touchdown state, criteria) are exact.
DRAWING_DIGITS = 7
# Most flown samples an answer carries: the plots are at most ~310 px wide, so 600 is two a
# pixel; the seed's flight has ~1700 MuJoCo steps (every third goes). The touchdown state and
# the criteria are the replay document's own, from every step.
MAX_DRAWN_SAMPLES = 600
# What a response shows for a table that came as text, instead of the server's private copy.
TABLE_FROM_REQUEST = "request"


@dataclass(frozen=True)
class Flight:
    """One flight of a plan: the result, the world it met, the flown vehicle, its mode."""

    result: Any  # sim.FlightResult
    world: World
    params: VehicleParams
    mode: str
    control_period_s: float
    controller: Any = None  # the flight's Controller (an MPC's keeps its plan history)


def public_scenario(scenario: Scenario) -> dict[str, Any]:
    """The resolved scenario for an answer: a table sent as text shows as ``"request"``."""
    doc = scenario_to_dict(scenario)
    if scenario.aero_table_path() is not None:
        doc["aero"]["table"] = TABLE_FROM_REQUEST
    return doc


def solution_document(sol: optimize.Solution, timing: dict[str, Any]) -> dict[str, Any]:
    """The ``solution.json`` document (audit included) plus ``time_s``, ``state``, ``control``.

    ``state`` (N+1, 6) at ``time_s`` (N+1,); ``control`` (N, 2) at ``control_time_s`` (N,), the
    collocation points. ``viewer`` holds this request's timings (``solve_s``; ``cached``,
    ``warm_started``).
    """
    from optimize.audit import audit

    doc = sol.summary()
    doc["scenario"] = public_scenario(sol.scenario)
    doc["audit"] = audit(sol).to_dict()
    tr = sol.trajectory
    doc.update(
        time_s=tr.time_s,
        state=tr.state,
        control=tr.control,
        control_time_s=tr.collocation_time_s,
        viewer=timing,
    )
    return doc


def flight_document(
    flight: Flight, sol: optimize.Solution, flown: Scenario, timing: dict[str, Any]
) -> dict[str, Any]:
    """The ``replay_<mode>.json`` document plus the flown arrays for drawing (``time_s``,
    ``state`` (n, 6), ``throttle``, ``gimbal_rad``, and the world's: ``command`` (n, 2),
    ``wind_m_s`` (n, 2), ``mass_kg`` (n,), with sensors ``estimate``; every ``drawn_every``-th
    MuJoCo step and the last, :func:`drawn_rows`, rounded by :func:`drawing_list`), ``plan``
    (the plan's ``t_final_s`` and ``cost``) and this request's timings under ``viewer``."""
    # The flight's rigid-body states (the world adds the mass if it burns).
    result, reference = flight.result, sol.trajectory.base()
    x0 = reference.state[0]
    states = result.states
    agreement = None
    if cross_checkable(flight.mode, flight.world):  # as `replay`: solve_ivp in the same world
        agreement = agreement_with_flight(
            result,
            reference,
            flight.params,
            x0.tolist(),
            flight.world,
            flight.control_period_s,
            until_plan_end=flight.mode == "open-loop",
        )
    doc = json_ready(
        {
            "schema_version": 1,
            **result.summary(),
            "agreement_with_solve_ivp": agreement,
            "initial_state": state_to_initial_keys(x0),
            "criteria_limits": dataclasses.asdict(sol.scenario.touchdown),
            "control_rate_hz": sol.scenario.tracking.control_rate_hz,
            "world": world_to_dict(flown),
            "plan": {"t_final_s": sol.t_final_s, "cost": sol.cost},
            "viewer": timing,
        }
    )
    arrays = {"time_s": result.time_s, "state": states}
    arrays.update(throttle=result.throttle, gimbal_rad=result.gimbal_rad)
    arrays.update(result.world_arrays())  # command, wind_m_s, mass_kg (, estimate, ...)
    if flight.mode == "mpc":
        doc["replans"] = replan_records(flight.controller)
    rows = drawn_rows(len(result.time_s))
    doc["drawn_every"] = int(rows[1] - rows[0]) if len(rows) > 1 else 1
    for name, values in arrays.items():
        doc[name] = drawing_list(values[rows])
    return doc


def replan_records(controller: Any) -> list[dict[str, Any]]:
    """An MPC flight's adopted re-plans, in order: ``solved_at_s`` (the flight time of the state
    it was solved from), ``effect_s`` (when it took over), and its nodes' flight times
    ``time_s`` (N + 1,) and rigid-body ``state`` (N + 1, 6), for drawing
    (:class:`starship_mj.guidance.mpc.PlanRecord`)."""
    out = []
    for record in controller.plan_history:
        nodes = record.nodes()
        out.append(
            {
                "solved_at_s": float(record.solved_at_s),
                "effect_s": float(record.effect_s),
                "time_s": drawing_list(nodes["time_s"]),
                "state": drawing_list(nodes["state"]),
            }
        )
    return out


def drawn_rows(n: int, most: int = MAX_DRAWN_SAMPLES) -> np.ndarray:
    """Indices of the samples an answer carries: every k-th of ``n`` (the smallest k that keeps
    at most ``most``), and the last one."""
    step = max(1, math.ceil(n / most))
    rows = np.arange(0, n, step)
    return rows if rows[-1] == n - 1 else np.append(rows, n - 1)


def drawing_list(values: np.ndarray, digits: int = DRAWING_DIGITS) -> Any:
    """An array as JSON lists for drawing: each column rounded to ``digits`` significant digits
    of its largest magnitude (``docs/viewer.md``, "Speed"). Non-finite values become None."""
    a = np.array(values, dtype=float)
    columns = a.reshape(len(a), -1) if a.ndim > 1 else a.reshape(-1, 1)
    for k in range(columns.shape[1]):
        finite = columns[np.isfinite(columns[:, k]), k]
        largest = float(np.max(np.abs(finite))) if finite.size else 0.0
        if largest > 0.0:
            decimals = digits - 1 - math.floor(math.log10(largest))
            columns[:, k] = np.round(columns[:, k], decimals)
    return a.tolist() if np.all(np.isfinite(a)) else json_ready(a)
