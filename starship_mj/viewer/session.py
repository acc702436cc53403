"""What the viewer's API does, without HTTP: validate a request, solve, fly, answer a document.

:class:`ViewerSession` holds the server's state: the solutions it has computed (by content, so the
page's ``/api/fly`` after its ``/api/solve`` flies the plan it was shown without solving again),
the previous answer that the next solve is warm-started from, the one job lock, and a private
folder for aero tables sent as CSV text. Every input goes through the library's own validation
(:func:`~starship_mj.scenario.scenario_from_dict`, the aero table reader), so a request is refused
with the same one line the command line prints for the same scenario in a TOML file
(``docs/viewer.md``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import optimize
from starship_mj.aero import load_aero_model
from starship_mj.envelope import Axis, with_plan_clearance
from starship_mj.errors import EnvironmentFailure, ScenarioError, SolveError, StarshipError
from starship_mj.fingerprint import ContentCache, content_hash
from starship_mj.guidance import MODES, REPLAY_LATENCY, check_modes, make_controller
from starship_mj.physics import VehicleParams, scenario_params
from starship_mj.planning import plan_model
from starship_mj.results import atomic_path, json_ready
from starship_mj.scenario import (
    FILTERS,
    PRESETS,
    TURBULENCE_LEVELS,
    Scenario,
    load_scenario,
    preset_path,
    scenario_from_dict,
    scenario_to_dict,
    with_world_sections,
)
from starship_mj.sim import MODES as SIM_MODES
from starship_mj.sim import fly
from starship_mj.sim.flight_world import timing_problem, with_propellant
from starship_mj.sim.model import DEFAULT_TIMESTEP_S, timestep_divides
from starship_mj.sim.world_timing import check_world_timing
from starship_mj.viewer.documents import (
    Flight,
    flight_document,
    public_scenario,
    solution_document,
)
from starship_mj.viewer.envelope import NO_SEED_PLAN, EnvelopeWorker, grid_axes
from starship_mj.world.build import build_world

# The request key that carries an aero table's CSV text (the browser never names a server file).
TABLE_TEXT_KEY = "table_csv"
# The keys whose value is one of a few names (the page shows a menu).
CHOICES = {"wind.turbulence": list(TURBULENCE_LEVELS), "sensors.filter": list(FILTERS)}


@dataclass(frozen=True)
class Limits:
    """Bounds on what one request may ask of the server (``docs/viewer.md``).

    Attributes
    ----------
    max_body_bytes : int
        Largest request body (bytes); larger ones are refused (413) unread.
    max_table_bytes : int
        Largest aero table CSV text (bytes); the default table is 4 KiB.
    max_nodes : int
        Largest ``[solver] nodes`` (400 is 4x the seed's and solves in about a second).
    max_cpu_s : float
        Cap on ``[solver] max_cpu_s`` (s): a request asking for more gets this.
    queue_wait_s : float
        How long a request waits for the running job before it is answered 503 (s): longer than
        one job may take (a warm and a cold solve of at most ``max_cpu_s`` each, and a flight),
        so the page's own two requests never see it.
    max_envelope_points : int
        Largest envelope grid (points): 7 x 7; ``run``'s coarse grid is 5 x 5.
    envelope_s : float
        Wall time an envelope may take (s), the worker's start included; then it is stopped
        and answered 503. The 5 x 5 grid in three modes takes about 10-20 s on a busy 2-core
        machine (``docs/viewer.md``).
    """

    max_body_bytes: int = 1 << 20
    max_table_bytes: int = 256 << 10
    max_nodes: int = 400
    max_cpu_s: float = 5.0
    queue_wait_s: float = 20.0
    max_envelope_points: int = 49
    envelope_s: float = 90.0


class RequestError(Exception):
    """A request the server refuses: HTTP ``status`` and the one-line ``message``.

    ``extra`` holds more keys for the JSON answer (the elastic diagnosis of a 422).
    """

    def __init__(self, status: int, message: str, extra: dict[str, Any] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.message = message
        self.extra = extra or {}


class ClientGone(Exception):
    """The request's client hung up before its job could start: nothing is run or answered."""


# Whether a request's client has hung up (asked just before its job would start).
Gone = Callable[[], bool]


def cli_line(command: str, exc: BaseException) -> str:
    """The one line ``starship-mj COMMAND`` prints on stderr for a library error."""
    return f"starship-mj {command}: error: {' '.join(str(exc).split())}"


def elastic_diagnosis(scenario: Scenario) -> dict[str, Any] | None:
    """The least-violation diagnosis of an infeasible scenario, or None where none exists.

    The 422 answer's ``diagnosis``: the ``diagnosis.json`` document of ``solve --elastic``
    (:func:`optimize.diagnose`, bounded by the same ``[solver] max_cpu_s`` as the solve). None
    when the elastic solve itself does not converge or finds no violation (then the start may be
    feasible after all, and the answer says only that the solve failed).
    """
    try:
        diagnosis = optimize.diagnose(scenario)
    except EnvironmentFailure:
        raise  # the machine failed the diagnosis: not "no diagnosis exists" (answered 503)
    except StarshipError:
        return None
    return diagnosis.to_dict() if diagnosis.status == "infeasible" else None


class ViewerSession:
    """The viewer's state and its two jobs, :meth:`solve` and :meth:`fly` (thread-safe).

    Parameters
    ----------
    limits : Limits
    diagnose : callable, optional
        ``scenario -> dict | None``, the 422 answer's diagnosis (default :func:`elastic_diagnosis`).
    """

    def __init__(
        self,
        limits: Limits | None = None,
        diagnose: Callable[[Scenario], dict[str, Any] | None] = elastic_diagnosis,
    ) -> None:
        self.limits = limits or Limits()
        self.diagnose = diagnose
        self._job = threading.Lock()
        self._solutions: ContentCache[optimize.Solution] = ContentCache(32)
        self._previous: optimize.Solution | None = None
        self._tables = Path(tempfile.mkdtemp(prefix="starship-mj-serve-"))
        self._envelopes = EnvelopeWorker()
        # Diagnostics for tests and the benchmark: jobs run, and the most that ever overlapped.
        self.jobs_run = 0
        self.jobs_dropped = 0  # not run: the client had hung up
        self.max_concurrent_jobs = 0
        self._running = 0

    def close(self) -> None:
        """Stop the envelope worker, remove the private table folder."""
        self._envelopes.close()
        shutil.rmtree(self._tables, ignore_errors=True)

    # -- requests -----------------------------------------------------------------------------

    def presets(self) -> dict[str, Any]:
        """``GET /api/presets``: the preset names, each one's resolved scenario, the modes."""
        scenarios = {name: public_scenario(load_scenario(preset_path(name))) for name in PRESETS}
        return {
            "presets": list(PRESETS),
            "scenarios": scenarios,
            "modes": list(MODES),
            "choices": CHOICES,
        }

    def solve(self, body: Any, gone: Gone | None = None) -> dict[str, Any]:
        """``POST /api/solve``: the ``solution.json`` document plus the trajectory's arrays.

        ``gone``: whether the request's client has hung up (then the job is not run once the
        slot is free: :class:`ClientGone`); likewise for :meth:`fly`.
        """
        scenario = self.scenario_from_request(body, "solve")
        with self._one_job(gone):
            sol, timing = self._solution(scenario)
        return json_ready(solution_document(sol, timing))

    def fly(self, body: Any, gone: Gone | None = None) -> dict[str, Any]:
        """``POST /api/fly``: the ``replay_<mode>.json`` document plus the flown arrays.

        The body is ``{"scenario": {...}, "mode": ..., "world": {...}}``; the plan is the
        scenario's solution (computed here if the session has not solved it yet).
        """
        if not isinstance(body, dict):
            raise RequestError(400, "starship-mj replay: error: request: must be a JSON object")
        unknown = sorted(set(body) - {"scenario", "mode", "world"})
        if unknown:
            raise RequestError(
                400,
                f"starship-mj replay: error: {unknown[0]}: unknown key "
                "(known: scenario, mode, world)",
            )
        mode = body.get("mode", "tracking")
        if mode not in MODES:
            raise RequestError(
                400,
                f"starship-mj replay: error: mode: must be one of {', '.join(MODES)}, got {mode!r}",
            )
        scenario = self.scenario_from_request(body.get("scenario", {}), "solve")
        flown = self.world_from_request(scenario, body.get("world", {}))
        check_control_period(scenario, (mode,), "replay")
        with self._one_job(gone):
            sol, timing = self._solution(scenario)
            t0 = time.perf_counter()
            flight = fly_plan(sol, flown, mode)
            timing["fly_s"] = time.perf_counter() - t0
        return flight_document(flight, sol, flown, timing)

    def envelope(self, body: Any) -> dict[str, Any]:
        """``POST /api/envelope``: the ``envelope.json`` document of a coarse grid of starts.

        The body is ``{"scenario": {...}, "x": "KEY=LO:HI:N", "y": ..., "modes": [...]}``, the
        axes as ``starship-mj envelope --x/--y`` takes them (default: ``run``'s coarse grid around
        the scenario's start, :func:`~starship_mj.envelope.coarse_axes`), ``modes`` default the
        simulator's own laws. At most :attr:`Limits.max_envelope_points` points; the sweep runs
        in the envelope worker (:mod:`starship_mj.viewer.envelope`), one at a time, within
        :attr:`Limits.envelope_s`.
        """
        scenario, x, y, modes = self.envelope_request(body)
        if not self._envelopes.try_acquire():
            raise RequestError(
                503, "starship-mj serve: error: busy: another envelope is being computed; retry"
            )
        try:
            started = self._envelopes.running
            t0 = time.perf_counter()
            doc = self._envelopes.run(scenario, x, y, modes, self.limits.envelope_s)
            wall_s = time.perf_counter() - t0
        finally:
            self._envelopes.release()
        if doc is None:
            raise RequestError(
                503,
                f"starship-mj serve: error: the envelope did not finish within "
                f"{self.limits.envelope_s:g} s; ask for fewer points or modes",
            )
        if doc.get("error") == NO_SEED_PLAN:
            raise RequestError(
                422, f"starship-mj envelope: error: the scenario's own start has no plan: "
                f"{doc['message']}",
            )  # fmt: skip
        doc["scenario"] = public_scenario(scenario)
        doc["viewer"] = {"envelope_s": wall_s, "worker_was_running": started}
        return doc

    # -- validation -----------------------------------------------------------------------------

    def envelope_request(self, body: Any) -> tuple[Scenario, Axis, Axis, tuple[str, ...]]:
        """The validated scenario, axes and modes of an envelope request (400 with the line
        ``starship-mj envelope`` prints for the same axes or modes)."""
        command = "envelope"
        if not isinstance(body, dict):
            raise RequestError(400, f"starship-mj {command}: error: request: must be a JSON object")
        unknown = sorted(set(body) - {"scenario", "x", "y", "modes"})
        if unknown:
            raise RequestError(
                400,
                f"starship-mj {command}: error: {unknown[0]}: unknown key "
                "(known: scenario, x, y, modes)",
            )
        # Planned with the whole outline above the ground, as `starship-mj envelope` plans by
        # default (--clearance on; docs/envelope.md), so the page shows the CLI's envelope.
        requested = self.scenario_from_request(body.get("scenario", {}), "solve")
        scenario = with_plan_clearance(requested)
        modes_raw = body.get("modes", list(SIM_MODES))
        try:
            if not isinstance(modes_raw, list) or not all(isinstance(m, str) for m in modes_raw):
                raise ScenarioError("--modes: must be a list of mode names")
            modes = check_modes(",".join(modes_raw)) if modes_raw else ()
            x, y = grid_axes(
                scenario, body.get("x"), body.get("y"), self.limits.max_envelope_points
            )
        except (ScenarioError, ValueError) as exc:
            raise RequestError(400, cli_line(command, exc)) from None
        check_control_period(scenario, modes, command)
        if modes:  # the flights' world timing, before the sweep (as the command checks it)
            try:
                check_world_timing(scenario, DEFAULT_TIMESTEP_S)
            except ScenarioError as exc:
                raise RequestError(400, cli_line(command, exc)) from None
        return scenario, x, y, modes

    def scenario_from_request(self, raw: Any, command: str) -> Scenario:
        """The validated scenario of a request's JSON (the TOML structure as JSON).

        An aero table may come as CSV text in ``aero.table_csv``; ``aero.table`` names no file
        (only ``"default"``). ``[solver] nodes`` is bounded and ``max_cpu_s`` capped
        (:class:`Limits`).
        """
        if not isinstance(raw, dict):
            raise RequestError(
                400, f"starship-mj {command}: error: scenario: must be a JSON object"
            )
        raw = dict(raw)
        aero = raw.get("aero", {})
        text = None
        if isinstance(aero, dict):
            aero = dict(aero)
            text = aero.pop(TABLE_TEXT_KEY, None)
            table = aero.get("table", "default")
            if table != "default":
                raise RequestError(
                    400,
                    f"starship-mj {command}: error: aero.table: the viewer reads no file on the "
                    f"server (got {table!r}); send the CSV text as aero.{TABLE_TEXT_KEY}",
                )
            if text is not None:
                aero["table"] = str(self._table_file(text, command))
            raw["aero"] = aero
        try:
            scenario = scenario_from_dict(raw)
            if scenario.solver.nodes > self.limits.max_nodes:
                raise ScenarioError(
                    f"solver.nodes: the viewer solves at most {self.limits.max_nodes} nodes "
                    f"(bounded compute time), got {scenario.solver.nodes}"
                )
            if text is not None:  # a bad table fails here, by the TOML path's own reader
                load_aero_model(scenario.aero_table_path())
        except ScenarioError as exc:
            message = cli_line(command, exc)
            if text is not None:  # name the request's key, not the server's private copy
                message = message.replace(f"aero.table {aero['table']}", f"aero.{TABLE_TEXT_KEY}")
            raise RequestError(400, message) from None
        cpu_s = min(scenario.solver.max_cpu_s, self.limits.max_cpu_s)
        return dataclasses.replace(
            scenario, solver=dataclasses.replace(scenario.solver, max_cpu_s=cpu_s)
        )

    def world_from_request(self, scenario: Scenario, world: Any) -> Scenario:
        """The flown scenario: ``scenario`` with a request's world sections replacing its own
        (``replay --world``'s rule, :func:`~starship_mj.scenario.with_world_sections`)."""
        if world is None:
            return scenario
        if not isinstance(world, dict):
            raise RequestError(400, "starship-mj replay: error: world: must be a JSON object")
        try:
            return with_world_sections(scenario, world)
        except ScenarioError as exc:
            raise RequestError(400, cli_line("replay", exc)) from None

    def _table_file(self, text: Any, command: str) -> Path:
        if not isinstance(text, str):
            raise RequestError(
                400, f"starship-mj {command}: error: aero.{TABLE_TEXT_KEY}: must be CSV text"
            )
        data = text.encode("utf-8")
        if len(data) > self.limits.max_table_bytes:
            raise RequestError(
                413,
                f"starship-mj {command}: error: aero.{TABLE_TEXT_KEY}: {len(data)} bytes, larger "
                f"than the limit of {self.limits.max_table_bytes} bytes",
            )
        path = self._tables / f"aero_{hashlib.sha256(data).hexdigest()[:16]}.csv"
        if not path.exists():  # named by content: a file that exists holds these bytes
            with atomic_path(path) as tmp:
                tmp.write_bytes(data)
        return path

    # -- jobs -----------------------------------------------------------------------------------

    @contextmanager
    def _one_job(self, gone: Gone | None = None) -> Iterator[None]:
        """Hold the one job slot, or answer 503 after :attr:`Limits.queue_wait_s`; raise
        :class:`ClientGone` instead of running a job whose client hung up while it waited (the
        page drops a stale flight when the start changes again: ``docs/viewer.md``)."""
        if not self._job.acquire(timeout=self.limits.queue_wait_s):
            raise RequestError(
                503,
                "starship-mj serve: error: busy: another solve or flight is running "
                f"(waited {self.limits.queue_wait_s:g} s); retry",
            )
        if gone is not None and gone():
            self.jobs_dropped += 1
            self._job.release()
            raise ClientGone
        try:
            self._running += 1
            self.max_concurrent_jobs = max(self.max_concurrent_jobs, self._running)
            self.jobs_run += 1
            yield
        finally:
            self._running -= 1
            self._job.release()

    def _solution(self, scenario: Scenario) -> tuple[optimize.Solution, dict[str, Any]]:
        """The scenario's solution: cached, or warm-started from the previous answer, or cold."""
        key = content_hash(scenario_to_dict(scenario), _table_digest(scenario))
        timing: dict[str, Any] = {"cached": True, "warm_started": False, "solve_s": 0.0}
        t0 = time.perf_counter()

        def make() -> optimize.Solution:
            timing["cached"] = False
            return self._solve(scenario, timing)

        sol = self._solutions.get(key, make)
        timing["solve_s"] = time.perf_counter() - t0
        self._previous = sol
        return sol, timing

    def _solve(self, scenario: Scenario, timing: dict[str, Any]) -> optimize.Solution:
        params = scenario_params(scenario)
        previous = self._previous
        if previous is not None and not warm_startable(previous, scenario, params):
            previous = None  # another state layout (a plan that burns propellant, or not)
        try:
            # A failed warm start goes on from the scenario's own guesses inside solve. A
            # vehicle edit is new numbers for the same compiled stage functions
            # (docs/optimize.md, "The stage evaluations in C"): nothing compiles per edit.
            sol = optimize.solve(scenario, warm_start=previous, params=params)
        except SolveError as exc:
            extra = {"diagnosis": self.diagnose(scenario)}
            raise RequestError(422, cli_line("solve", exc), extra) from None
        except EnvironmentFailure as exc:  # the machine's failure (exit 6), not the request's
            raise RequestError(503, cli_line("solve", exc)) from None
        except StarshipError as exc:  # anything else the library refuses is the input's fault
            raise RequestError(400, cli_line("solve", exc)) from None
        timing["warm_started"] = sol.initial_guess == "warm start"
        return sol


def fly_plan(sol: optimize.Solution, flown: Scenario, mode: str) -> Flight:
    """One MuJoCo flight of the plan through the world of ``flown`` (the plan's scenario with
    the flight's world sections), as ``replay --world`` flies it, except that settling ends once
    its verdict is decided (``stop_when_decided``: the touchdown state and the verdict are the
    same, the flight is shorter). The controller is ``replay``'s
    (:func:`starship_mj.guidance.make_controller`; an MPC's latency model is the replay's,
    ``REPLAY_LATENCY``, where the scenario says ``auto``).

    Raises
    ------
    RequestError
        400 when the world's timing does not fit the MuJoCo step (actuator latency, sensor rate).
    """
    reference, scenario = sol.trajectory.base(), sol.scenario  # the world adds its own mass
    world = build_world(flown, reference.time_s, reference.state)
    period_s = 1.0 / scenario.tracking.control_rate_hz
    problem = timing_problem(world, DEFAULT_TIMESTEP_S, period_s)
    if problem is not None:  # the line `replay --world` prints at its default timestep
        raise RequestError(400, f"starship-mj replay: error: --timestep: {problem}")
    controller = make_controller(mode, reference, scenario, latency_default=REPLAY_LATENCY)
    result = fly(
        reference, scenario, mode, world=world, stop_when_decided=True, controller=controller
    )
    params = with_propellant(scenario_params(scenario), world)
    return Flight(result, world, params, mode, period_s, controller)


def warm_startable(previous: optimize.Solution, scenario: Scenario, params: VehicleParams) -> bool:
    """Whether ``previous`` can warm-start ``scenario``'s solve: the same planned state layout
    (the warm start's vectors are the previous NLP's, state by state)."""
    return previous.plan.layout == plan_model(scenario, params).layout


def check_control_period(scenario: Scenario, modes: tuple[str, ...], command: str) -> None:
    """400 unless every closed-loop mode of ``modes`` can hold the control period to the MuJoCo
    step (``replay``'s rule)."""
    period_s = 1.0 / scenario.tracking.control_rate_hz
    closed_loop = any(m != "open-loop" for m in modes)
    if closed_loop and not timestep_divides(period_s, DEFAULT_TIMESTEP_S):
        raise RequestError(
            400,
            f"starship-mj {command}: error: tracking.control_rate_hz: the control period "
            f"{period_s:.6g} s must be a whole number of MuJoCo steps of "
            f"{DEFAULT_TIMESTEP_S:.6g} s, got {scenario.tracking.control_rate_hz:g} Hz",
        )


def _table_digest(scenario: Scenario) -> str | None:
    path = scenario.aero_table_path()
    return None if path is None else hashlib.sha256(path.read_bytes()).hexdigest()
