"""Monte Carlo robustness of a solved landing: dispersed vehicles flown in MuJoCo, in parallel.

A campaign draws N dispersed cases (SPEC section 3, scenario table ``[dispersions]``: 1-sigma
Gaussian, truncated at 3 sigma) and flies every case twice -- open loop and with the tracking layer
-- against the *same* nominal reference trajectory and the *same* nominal tracking gains. Only the
flown vehicle is dispersed: its initial state, thrust, mass (and pitch inertia with it), each aero
coefficient column and the position of its centre of mass along the long axis.

Execution goes through the :class:`concurrent.futures.Executor` interface: a local process pool by
default, or a Dask distributed cluster (``distributed.Client(address).get_executor()``; the optional
``cluster`` extra). Work is sent in chunks of runs; each worker process builds its flight context
(reference, scenario, aero model, MuJoCo model, tracking gains) once per campaign and caches it.

Determinism: the dispersion of run ``i`` is drawn from its own generator,
``numpy.random.SeedSequence(seed).spawn(N)[i]``, on the driver, and results are put back in run
order, so a given seed gives identical per-run results whatever the executor, worker count or chunk
size.

Public API: :func:`draw_dispersions`, :func:`dispersed_case`, :func:`run_campaign`
(-> :class:`CampaignResult`), :func:`campaign_summary`, :func:`write_campaign`,
:func:`wilson_interval` (from :mod:`starship_mj.stats`).
"""

from __future__ import annotations

import asyncio
import concurrent.futures as cf
import dataclasses
import importlib
import math
import os
import socket
import threading
import time
import uuid
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from starship_mj import interrupts
from starship_mj.campaign_world import (
    EFFECTS,
    WORLD_DRAW_NAMES,
    WORLD_STREAM,
    draw_world,
    effect_scenario,
    effects_present,
    run_world_scenario,
    scaled_dispersions,
)
from starship_mj.defaults import (  # the limits the CLI checks before importing this module
    CAMPAIGN_MODES,
    MAX_RUNS,
    check_workers,
    default_workers,
)
from starship_mj.errors import EnvironmentFailure, ScenarioError, environment_fault
from starship_mj.guidance import MODES as ALL_MODES
from starship_mj.physics import STATE_NAMES, VehicleParams, params_from_scenario
from starship_mj.scenario import Dispersions, Scenario, scenario_from_dict, scenario_to_dict
from starship_mj.stats import run_table_prefix, truncated_standard_normal, wilson_interval
from starship_mj.trajectory import Trajectory

# The modes a campaign flies unless told otherwise (``--modes``; every mode name:
# starship_mj.guidance.MODES).
MODES = CAMPAIGN_MODES
# Dispersion draws of one run, in this order (columns of the draws table). The aero_fraction sigma
# applies to each coefficient column independently: a table error is not a uniform scale.
DRAW_NAMES = (
    "altitude_m",
    "north_m",
    "v_up_m_s",
    "v_north_m_s",
    "pitch_deg",
    "pitch_rate_deg_s",
    "max_thrust_fraction",
    "mass_fraction",
    "aero_cx_fraction",
    "aero_cz_fraction",
    "aero_cm_fraction",
    "cm_offset_m",
)
# Each draw's 1-sigma field in :class:`~starship_mj.scenario.Dispersions`.
_SIGMA_FIELD = {name: name for name in DRAW_NAMES} | {
    "aero_cx_fraction": "aero_fraction",
    "aero_cz_fraction": "aero_fraction",
    "aero_cm_fraction": "aero_fraction",
}
TRUNCATION_SIGMA = 3.0
# Touchdown quantities recorded per run and mode (absolute values are what the criteria bound).
TOUCHDOWN_FIELDS = ("v_up_m_s", "v_north_m_s", "north_m", "pitch_deg", "pitch_rate_deg_s")
# (statistic name, touchdown field, criteria field in scenario.touchdown)
CRITERIA = (
    ("v_up", "v_up_m_s", "max_v_up_m_s"),
    ("v_north", "v_north_m_s", "max_v_north_m_s"),
    ("north_miss", "north_m", "max_north_miss_m"),
    ("pitch", "pitch_deg", "max_pitch_deg"),
    ("pitch_rate", "pitch_rate_deg_s", "max_pitch_rate_deg_s"),
)
# Default flight adapter (``module:function``), resolved inside each worker.
DEFAULT_FLIGHT = "starship_mj.montecarlo:mujoco_flight"
# Environment variable of the worker-loss fault injection (tests only; see _injected_worker_loss).
FAULT_EXIT_ONCE_ENV = "STARSHIP_MJ_FAULT_EXIT_ONCE"
# Lost chunks (a worker process or Dask worker gone) are re-run at most this many rounds; per-run
# seeds make a re-run exact. Beyond that the environment has failed (exit 6).
MAX_LOST_RETRIES = 2
# A round with nothing finished for STALL_LIMIT_S (s; polled every STALL_POLL_S) on an executor
# that cannot run work (a Dask cluster left without workers) has lost what is outstanding.
STALL_POLL_S = 1.0
STALL_LIMIT_S = 30.0
# A Dask scheduler must answer within this time (s), before any work.
SCHEDULER_TIMEOUT_S = 10.0
# A chunk holds at most this many runs (a few seconds of work): small enough for a live progress
# bar and load balance, large enough that per-future overhead (~ms on Dask) is negligible.
MAX_CHUNK_RUNS = 25
# Chunks per parallel slot: a campaign ends when its slowest slot's last chunk does, so a short
# campaign idles the other slots for up to one chunk (200 runs on 2 workers: 4 chunks of 25 runs,
# ~0.4 s each, in a ~2 s campaign). Eight keeps that tail near 5 % while a chunk stays large next
# to a future's overhead (~1 ms on Dask).
CHUNKS_PER_SLOT = 8


# --------------------------------------------------------------------------------------------
# Dispersions
# --------------------------------------------------------------------------------------------


def sigma_vector(dispersions: Dispersions) -> np.ndarray:
    """The 1-sigma value of each draw, in :data:`DRAW_NAMES` order; shape (12,)."""
    return np.array([getattr(dispersions, _SIGMA_FIELD[n]) for n in DRAW_NAMES], dtype=float)


def _truncated_normal(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` standard normal draws truncated at :data:`TRUNCATION_SIGMA`
    (:func:`~starship_mj.stats.truncated_standard_normal`)."""
    return truncated_standard_normal(rng, n, TRUNCATION_SIGMA)


def draw_dispersions(
    dispersions: Dispersions,
    seed: int,
    runs: int,
    overrides: Mapping[int, Mapping[str, float]] | None = None,
) -> np.ndarray:
    """The dispersion draws of every run, physical units; shape (runs, 12), :data:`DRAW_NAMES`.

    Run ``i`` uses ``numpy.random.SeedSequence(seed).spawn(runs)[i]`` alone, so its draws do not
    depend on how the runs are later split between workers.

    Parameters
    ----------
    overrides : mapping run index -> {draw name: value}, optional
        Replace chosen draws of chosen runs after drawing (what-if studies, and the hook tests use
        to inject an absurd case such as ``{"max_thrust_fraction": 1e6}``). Not truncated.
    """
    if not 1 <= runs <= MAX_RUNS:
        raise ScenarioError(f"--runs: must be in [1, {MAX_RUNS}], got {runs}")
    sigma = sigma_vector(dispersions)
    children = np.random.SeedSequence(seed).spawn(runs)
    draws = np.stack([_truncated_normal(np.random.default_rng(c), len(sigma)) for c in children])
    draws *= sigma
    for index, values in (overrides or {}).items():
        if not 0 <= index < runs:
            raise ScenarioError(f"override: run index {index} outside 0..{runs - 1}")
        for name, value in values.items():
            if name not in DRAW_NAMES:
                raise ScenarioError(f"override: unknown draw {name!r} (known: {DRAW_NAMES})")
            draws[index, DRAW_NAMES.index(name)] = float(value)
    return draws


def dispersed_case(
    nominal_state: Sequence[float] | np.ndarray,
    params: VehicleParams,
    draw: Sequence[float] | np.ndarray,
) -> tuple[np.ndarray, VehicleParams, float]:
    """Apply one row of draws to the nominal vehicle.

    Returns
    -------
    (initial_state (6,), flown_params, cm_offset_m)
        Initial state seed-ordered (SI, rad). Mass and pitch inertia scale together (the same
        vehicle, more or less propellant); the thrust and each aero column scale by their own
        factor. ``cm_offset_m`` (towards the nose) goes to the flight, which moves the geometry.
    """
    d = dict(zip(DRAW_NAMES, (float(v) for v in draw), strict=True))
    offsets = {
        "r_up": d["altitude_m"],
        "r_north": d["north_m"],
        "v_up": d["v_up_m_s"],
        "v_north": d["v_north_m_s"],
        "phi": math.radians(d["pitch_deg"]),
        "omega": math.radians(d["pitch_rate_deg_s"]),
    }
    x0 = np.asarray(nominal_state, dtype=float) + np.array([offsets[n] for n in STATE_NAMES])
    mass_scale = 1.0 + d["mass_fraction"]
    flown = dataclasses.replace(
        params,
        mass_kg=params.mass_kg * mass_scale,
        pitch_inertia_kg_m2=params.pitch_inertia_kg_m2 * mass_scale,
        max_thrust_n=params.max_thrust_n * (1.0 + d["max_thrust_fraction"]),
        aero=params.aero.scaled(
            1.0 + d["aero_cx_fraction"], 1.0 + d["aero_cz_fraction"], 1.0 + d["aero_cm_fraction"]
        ),
    )
    return x0, flown, d["cm_offset_m"]


# --------------------------------------------------------------------------------------------
# One flight: the adapter to starship_mj.sim (the only code that knows its API)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Touchdown:
    """Outcome of one flight, plain values (what workers send back).

    ``outcome`` is ``"landed"``, the flight's reason for not landing (``hard_landing``,
    ``tipped_over``, ``hull_strike``, ``no_touchdown``) or ``"error: <Type>: <message>"`` when the
    flight raised or went non-finite. ``touchdown`` is True when the legs touched first; the state
    fields are those of the first ground contact (legs or hull), NaN when there was none.
    Equality is bit-exact with NaN equal to NaN (the determinism checks compare results).
    """

    outcome: str
    touchdown: bool
    landed: bool
    time_s: float = math.nan
    v_up_m_s: float = math.nan
    v_north_m_s: float = math.nan
    north_m: float = math.nan
    pitch_deg: float = math.nan
    pitch_rate_deg_s: float = math.nan

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Touchdown):
            return NotImplemented
        return all(
            a == b or (isinstance(a, float) and isinstance(b, float) and a != a and b != b)
            for a, b in zip(dataclasses.astuple(self), dataclasses.astuple(other), strict=True)
        )

    def __hash__(self) -> int:
        return hash((self.outcome, self.touchdown, self.landed))

    @classmethod
    def error(cls, exc: BaseException | str) -> Touchdown:
        text = exc if isinstance(exc, str) else f"{type(exc).__name__}: {exc}"
        return cls(
            outcome="error: " + " ".join(str(text).split())[:200], touchdown=False, landed=False
        )


# MuJoCo's control callback is process-global: two flights in threads of one process (a Dask
# worker with threads, or a LocalCluster with processes=False) must not overlap.
_FLIGHT_LOCK = threading.Lock()


def mujoco_flight(
    reference: Trajectory,
    scenario: Scenario,
    mode: str,
    *,
    initial_state: np.ndarray,
    flown_params: VehicleParams,
    cm_offset_m: float,
    world: Any = None,
    **options: Any,
) -> Touchdown:
    """Fly one dispersed case with :func:`starship_mj.sim.fly`; reduce it to a :class:`Touchdown`.

    The adapter between this module and the MuJoCo harness: the only function that knows its API.
    The controller comes from :func:`starship_mj.guidance.make_controller`, designed on the
    *nominal* vehicle once per (reference, scenario) content and reused for every dispersed case
    (the designs are cached); an MPC's latency is its fixed budget unless the scenario says
    otherwise (``[mpc] latency``), so campaigns are bit-identical whatever the executor.
    ``world`` is the run's built (dispersed) :class:`~starship_mj.world.build.World`, None for
    the scenario's own.
    ``options`` (e.g. ``timestep_s``, ``settle_s``) go to ``fly``.
    """
    from starship_mj.guidance import CAMPAIGN_LATENCY, make_controller
    from starship_mj.sim import fly

    with _FLIGHT_LOCK:
        controller = make_controller(mode, reference, scenario, latency_default=CAMPAIGN_LATENCY)
        result = fly(
            reference,
            scenario,
            mode,
            initial_state=initial_state,
            flown_params=flown_params,
            cm_offset_m=cm_offset_m,
            world=world,
            record=False,
            controller=controller,
            **options,
        )
    td = result.touchdown_state
    if td is None:
        return Touchdown(outcome=str(result.outcome), touchdown=False, landed=False)
    return Touchdown(
        outcome=str(result.outcome),
        touchdown=bool(result.touchdown),
        landed=bool(result.landed),
        time_s=float(td.time_s),
        v_up_m_s=float(td.v_up_m_s),
        v_north_m_s=float(td.v_north_m_s),
        north_m=float(td.north_m),
        pitch_deg=float(td.pitch_deg),
        pitch_rate_deg_s=float(td.pitch_rate_deg_s),
    )


FlightFunction = Callable[..., Touchdown]


def resolve_flight(flight: str | FlightFunction) -> FlightFunction:
    """A flight function from ``"module:function"`` (resolved where it runs) or a callable."""
    if callable(flight):
        return flight
    module_name, _, attr = flight.partition(":")
    fn: FlightFunction = getattr(importlib.import_module(module_name), attr)
    return fn


def _checked(td: Touchdown) -> Touchdown:
    """A touchdown with a non-finite state is a failed run, not a data point."""
    finite = [math.isfinite(getattr(td, f)) for f in ("time_s", *TOUCHDOWN_FIELDS)]
    # All NaN is "no contact"; anything else short of all finite is a blown-up state.
    no_contact = not any(finite) and not td.touchdown
    if not all(finite) and not no_contact:
        return Touchdown.error("non-finite touchdown state")
    return td


# --------------------------------------------------------------------------------------------
# Workers: a per-process cache of the campaign context, and the chunk function
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CampaignPayload:
    """What every worker needs, as plain data (no shared filesystem needed on a cluster)."""

    token: str  # unique per campaign: the worker cache key
    trajectory: dict[str, np.ndarray]
    scenario: dict[str, Any]
    aero_table: str | None  # CSV path of a user table (must exist on the workers), None = default
    flight: str | FlightFunction = DEFAULT_FLIGHT
    flight_options: dict[str, Any] = field(default_factory=dict)
    modes: tuple[str, ...] = MODES


@dataclass
class _WorkerContext:
    reference: Trajectory
    scenario: Scenario
    params: VehicleParams
    nominal_state: np.ndarray
    flight: FlightFunction
    flight_options: dict[str, Any]
    # The last run's world (both modes of a run fly the same one): (row bytes, World).
    last_world: tuple[bytes, Any] | None = None

    def world_for(self, world_draw: np.ndarray) -> Any:
        """The built world of one row of world draws (:mod:`starship_mj.campaign_world`)."""
        key = np.asarray(world_draw, dtype=float).tobytes()
        if self.last_world is None or self.last_world[0] != key:
            from starship_mj.world.build import build_world

            run, sensor_seed = run_world_scenario(self.scenario, world_draw)
            ref = self.reference
            world = build_world(run, ref.time_s, ref.state, sensor_seed=sensor_seed)
            self.last_world = (key, world)
        return self.last_world[1]


_CONTEXTS: dict[str, _WorkerContext] = {}
_CONTEXTS_LOCK = threading.Lock()
# Contexts kept per process: a campaign uses one; a long-lived Dask worker may see many.
_MAX_CONTEXTS = 4


def _context(payload: CampaignPayload) -> _WorkerContext:
    with _CONTEXTS_LOCK:
        ctx = _CONTEXTS.get(payload.token)
        if ctx is None:
            scenario = scenario_from_dict(payload.scenario)
            if payload.aero_table is not None:
                scenario = dataclasses.replace(
                    scenario, aero=dataclasses.replace(scenario.aero, table=payload.aero_table)
                )
            ctx = _WorkerContext(
                reference=Trajectory(**payload.trajectory),
                scenario=scenario,
                params=params_from_scenario(scenario),
                nominal_state=np.array(scenario.initial_state()),
                flight=resolve_flight(payload.flight),
                flight_options=dict(payload.flight_options),
            )
            while len(_CONTEXTS) >= _MAX_CONTEXTS:
                _CONTEXTS.pop(next(iter(_CONTEXTS)))
            _CONTEXTS[payload.token] = ctx
        return ctx


def fly_case(ctx: _WorkerContext, draw: Sequence[float] | np.ndarray, mode: str) -> Touchdown:
    """One dispersed case in one mode; an exception the flight raises becomes that run's ``error``
    outcome, unless it is the environment's (:data:`~starship_mj.errors.ENVIRONMENT_FAULTS`).

    ``draw`` is the run's row: the 12 vehicle draws (:data:`DRAW_NAMES`), then its world draws
    (:data:`~starship_mj.campaign_world.WORLD_DRAW_NAMES`); a row of the vehicle draws alone flies
    the scenario's own world (the nominal case).

    Raises
    ------
    EnvironmentFailure
        Memory ran out, or the operating system failed the flight (an ``OSError``): never a
        result; the campaign stops with exit 6 (docs/reliability.md).
    """
    try:
        row = np.asarray(draw, dtype=float)
        n = len(DRAW_NAMES)
        x0, flown, cm_offset = dispersed_case(ctx.nominal_state, ctx.params, row[:n])
        world = ctx.world_for(row[n:]) if row.size > n else None
        return _checked(
            ctx.flight(
                ctx.reference,
                ctx.scenario,
                mode,
                initial_state=x0,
                flown_params=flown,
                cm_offset_m=cm_offset,
                world=world,
                **ctx.flight_options,
            )
        )
    except Exception as exc:  # the flight's own failure is recorded, never fatal ...
        interrupts.check()  # ... unless it was an interrupt that a callback turned into an error
        fault = environment_fault(exc, f"a flight in mode {mode}")
        if fault is not None:  # ... or the machine's, which no run may report as its outcome
            raise fault from exc
        return Touchdown.error(exc)


def run_chunk(
    payload: CampaignPayload, indices: Sequence[int], draws: np.ndarray
) -> tuple[list[int], list[dict[str, Touchdown]], float]:
    """Worker entry point: fly ``draws[k]`` (run ``indices[k]``) in every mode.

    Returns the indices, one ``{mode: Touchdown}`` per run, and the CPU time this chunk took (s,
    the worker thread's own: a throughput figure that other load on the machine does not skew).
    """
    _injected_worker_loss()
    start = time.thread_time()
    ctx = _context(payload)
    out = [{mode: fly_case(ctx, draw, mode) for mode in payload.modes} for draw in draws]
    return list(indices), out, time.thread_time() - start


def _injected_worker_loss() -> None:
    """Fault injection for the tests: with :data:`FAULT_EXIT_ONCE_ENV` naming a file that does not
    exist yet, the first chunk to create it ends its worker process abruptly (as a crash or an OOM
    kill would). Off unless the variable is set."""
    marker = os.environ.get(FAULT_EXIT_ONCE_ENV)
    if not marker:
        return
    try:
        fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except OSError:
        return
    os.close(fd)
    os._exit(70)


# --------------------------------------------------------------------------------------------
# Executors
# --------------------------------------------------------------------------------------------


@dataclass
class ExecutorHandle:
    """The executor of a campaign, its parallel slots, and how to replace it when it breaks.

    ``factory`` is set for a local process pool: a pool that lost a worker refuses all further
    work, so lost chunks go to a fresh one. A Dask cluster (and an executor handed in) reschedules
    by itself: ``factory`` is None and :meth:`renew` keeps it.
    """

    executor: cf.Executor
    slots: int
    description: str
    factory: Callable[[], cf.Executor] | None = None
    # Whether the executor can run work now (a Dask client still connected, with workers) and
    # whether it is connected at all (then its futures can be cancelled).
    healthy: Callable[[], bool] = lambda: True
    connected: Callable[[], bool] = lambda: True

    def renew(self) -> None:
        """Replace a broken local pool (its workers reaped first); a no-op otherwise.

        Raises
        ------
        EnvironmentFailure
            The executor is beyond recovery (its Dask scheduler is gone).
        """
        if not self.connected():
            raise EnvironmentFailure(f"{self.description}: lost (the scheduler is gone)")
        if self.factory is not None:
            stop_pool(self.executor)
            self.executor = self.factory()

    def cancel(self, futures: Iterable[cf.Future[Any]]) -> None:
        """Cancel outstanding futures (best effort: a lost cluster has nothing to cancel)."""
        if self.connected():
            for fut in futures:
                fut.cancel()


# How long stop_pool waits for a stopped pool's manager thread (s): it ends within milliseconds
# once the workers are reaped; the bound only keeps a wedged one from holding an interrupt.
MANAGER_JOIN_S = 5.0


def _new_pool(workers: int) -> cf.ProcessPoolExecutor:
    # The workers leave SIGINT to this process, die on SIGTERM and end when this process dies,
    # even by SIGKILL (interrupts.worker_init).
    return cf.ProcessPoolExecutor(
        max_workers=workers, initializer=interrupts.worker_init, initargs=(os.getpid(),)
    )


def stop_pool(pool: cf.Executor) -> None:
    """Stop a local process pool now: drop queued work, end its workers, reap them.

    ``ProcessPoolExecutor.shutdown`` waits for running chunks (seconds each); an interrupt must not.
    The workers get SIGTERM (then SIGKILL if one lingers) and are joined, so none is left behind.
    """
    processes = list((getattr(pool, "_processes", None) or {}).values())
    manager = getattr(pool, "_executor_manager_thread", None)
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in processes:
        if proc.is_alive():
            proc.terminate()
    for proc in processes:
        proc.join(timeout=5.0)
        if proc.is_alive():
            proc.kill()
            proc.join()
    if manager is not None:
        # Its last act closes the pool's wake-up pipe, which the interpreter's exit hook
        # (concurrent.futures' _python_exit) writes to without the pool's lock: exiting while
        # it runs printed "OSError: Bad file descriptor" with a traceback after an interrupt.
        manager.join(timeout=MANAGER_JOIN_S)


@contextmanager
def open_executor(workers: int | None = None, scheduler: Any = None) -> Iterator[ExecutorHandle]:
    """An executor for a campaign, as an :class:`ExecutorHandle`.

    ``scheduler`` None: a local :class:`~concurrent.futures.ProcessPoolExecutor` of ``workers``
    (default: CPU count), stopped at once (workers reaped) if the block raises or is interrupted.
    Else a Dask scheduler address (``"tcp://host:8786"``) or cluster object, through
    ``distributed.Client(scheduler).get_executor()`` (needs the ``cluster`` extra); it must answer
    within :data:`SCHEDULER_TIMEOUT_S`, and its pending futures are cancelled on the way out.
    """
    if scheduler is None:
        n = default_workers() if workers is None else int(workers)
        check_workers(n)
        handle = ExecutorHandle(
            _new_pool(n), n, f"local process pool, {n} worker(s)", lambda: _new_pool(n)
        )
        try:
            yield handle
        except BaseException:
            stop_pool(handle.executor)
            raise
        handle.executor.shutdown(wait=True)
        return
    client = connect_scheduler(scheduler)
    executor = client.get_executor()

    def running() -> bool:
        return bool(client.status == "running")

    def has_workers() -> bool:
        try:
            return running() and bool(client.scheduler_info().get("workers"))
        except Exception:  # the scheduler went away between the two questions
            return False

    try:
        info = client.scheduler_info()
        slots = sum(int(w.get("nthreads", 1)) for w in info.get("workers", {}).values()) or 1
        address = getattr(client.scheduler, "address", scheduler)
        description = f"Dask cluster at {address}, {slots} thread(s)"
        yield ExecutorHandle(executor, slots, description, healthy=has_workers, connected=running)
    except BaseException:
        if running():
            executor.shutdown(wait=False)  # cancels the campaign's futures on the cluster
        raise
    finally:
        client.close(timeout=SCHEDULER_TIMEOUT_S)


def connect_scheduler(scheduler: Any) -> Any:
    """A ``distributed.Client`` for ``scheduler``, or one line within :data:`SCHEDULER_TIMEOUT_S`.

    Raises
    ------
    ScenarioError
        Dask is not installed, or the address is malformed (exit 2).
    EnvironmentFailure
        Nothing answers at the address in time (exit 6).
    """
    try:
        import distributed
    except ImportError:
        raise ScenarioError(
            "--scheduler needs Dask distributed, which is not installed: "
            "pip install 'starship-mj[cluster]'"
        ) from None
    if isinstance(scheduler, str):
        _probe_scheduler(scheduler)
    try:
        return distributed.Client(
            scheduler, timeout=f"{SCHEDULER_TIMEOUT_S:g}s", set_as_default=False
        )
    except (ValueError, TypeError) as exc:
        raise ScenarioError(f"--scheduler {scheduler}: not a scheduler address ({exc})") from None
    except (OSError, TimeoutError) as exc:
        raise EnvironmentFailure(
            f"--scheduler {scheduler}: no scheduler answered within {SCHEDULER_TIMEOUT_S:g} s "
            f"({_one_line(exc)})"
        ) from None


def _probe_scheduler(address: str) -> None:
    """Ask ``address`` who it is, within :data:`SCHEDULER_TIMEOUT_S`, before making a Client.

    A ``distributed.Client`` that fails to start hangs in its destructor and prints a traceback
    (and an address where something else listens can make it fail in any way), so the address is
    checked first with one raw request: a malformed one is exit 2, silence or a stranger exit 6.
    """
    from distributed.comm import connect
    from distributed.comm.addressing import parse_address, parse_host_port
    from distributed.comm.registry import get_backend

    try:
        scheme, location = parse_address(address)
        get_backend(scheme)
        host, port = parse_host_port(location) if scheme in ("tcp", "tls") else (None, None)
    except (ValueError, TypeError) as exc:
        raise ScenarioError(f"--scheduler {address}: not a scheduler address ({exc})") from None
    if host is not None:  # a refused TCP port answers at once (Dask would retry for the timeout)
        try:
            socket.create_connection((host, port), timeout=SCHEDULER_TIMEOUT_S).close()
        except OSError as exc:
            raise EnvironmentFailure(
                f"--scheduler {address}: cannot connect ({exc.strerror or _one_line(exc)})"
            ) from None

    async def identity() -> Any:
        comm = await connect(address, timeout=SCHEDULER_TIMEOUT_S)
        try:
            await comm.write({"op": "identity", "reply": True})
            return await comm.read()
        finally:
            comm.abort()

    async def bounded() -> Any:
        return await asyncio.wait_for(identity(), SCHEDULER_TIMEOUT_S)

    try:
        reply = asyncio.run(bounded())
    except (Exception, asyncio.CancelledError) as exc:  # refused, timed out, or garbage
        raise EnvironmentFailure(
            f"--scheduler {address}: no Dask scheduler answered within "
            f"{SCHEDULER_TIMEOUT_S:g} s ({_one_line(exc)})"
        ) from None
    if not isinstance(reply, dict) or reply.get("type") != "Scheduler":
        kind = reply.get("type") if isinstance(reply, dict) else type(reply).__name__
        raise EnvironmentFailure(f"--scheduler {address}: answered as {kind!r}, not a scheduler")


def chunk_size_for(runs: int, slots: int) -> int:
    """About :data:`CHUNKS_PER_SLOT` chunks per parallel slot (load balance), at most
    :data:`MAX_CHUNK_RUNS` runs."""
    return max(1, min(MAX_CHUNK_RUNS, math.ceil(runs / (CHUNKS_PER_SLOT * max(1, slots)))))


# --------------------------------------------------------------------------------------------
# The campaign
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CampaignResult:
    """Every run of a campaign, in run order.

    Attributes
    ----------
    draws : ndarray, shape (runs, 12)
        Dispersion draws, :data:`DRAW_NAMES`, physical units.
    world_draws : ndarray, shape (runs, 6)
        World draws, :data:`~starship_mj.campaign_world.WORLD_DRAW_NAMES` (physical units; the
        seeds as integers: the scenario's own when ``world_seeds_dispersed`` is False).
    touchdowns : dict mode -> list of Touchdown
        One per run, for each flown mode (:attr:`modes`, in the order flown).
    """

    runs: int
    seed: int
    scenario: Scenario
    draws: np.ndarray
    touchdowns: dict[str, list[Touchdown]]
    wall_s: float
    executor: str
    slots: int
    chunk_size: int
    cpu_s: float  # worker CPU time over all chunks
    nominal: dict[str, Touchdown] = field(default_factory=dict)
    reflown_runs: int = 0  # runs flown again because the executor lost them (same results)
    world_draws: np.ndarray = field(default_factory=lambda: np.zeros((0, len(WORLD_DRAW_NAMES))))
    dispersion_scale: float = 1.0
    world_seeds_dispersed: bool = True
    # The by-effect table (:func:`by_effect`), when it was flown.
    by_effect: dict[str, Any] | None = None

    @property
    def modes(self) -> tuple[str, ...]:
        """The flown modes, in order."""
        return tuple(self.touchdowns)

    @property
    def cases_per_s(self) -> float:
        """Dispersed cases (each flown in both modes) completed per wall-clock second."""
        return self.runs / self.wall_s if self.wall_s > 0 else math.inf

    def column(self, mode: str, name: str) -> np.ndarray:
        """One field of every run's touchdown in ``mode``; shape (runs,)."""
        return np.array([getattr(td, name) for td in self.touchdowns[mode]])


def make_payload(
    reference: Trajectory,
    scenario: Scenario,
    flight: str | FlightFunction = DEFAULT_FLIGHT,
    flight_options: Mapping[str, Any] | None = None,
    modes: Sequence[str] = MODES,
) -> CampaignPayload:
    """The plain-data campaign context shipped to workers."""
    table = scenario.aero_table_path()
    doc = scenario_to_dict(scenario)
    doc["aero"]["table"] = "default"  # resolved path travels separately (workers' base_dir)
    return CampaignPayload(
        token=uuid.uuid4().hex,
        trajectory={
            k: np.asarray(getattr(reference, k))
            for k in ("time_s", "state", "control", "segment_sizes")
        },
        scenario=doc,
        aero_table=None if table is None else str(table.resolve()),
        flight=flight,
        flight_options=dict(flight_options or {}),
        modes=tuple(modes),
    )


def run_campaign(
    reference: Trajectory,
    scenario: Scenario,
    runs: int,
    *,
    seed: int = 0,
    workers: int | None = None,
    scheduler: Any = None,
    executor: cf.Executor | None = None,
    chunk_size: int | None = None,
    progress: bool = True,
    overrides: Mapping[int, Mapping[str, float]] | None = None,
    flight: str | FlightFunction = DEFAULT_FLIGHT,
    flight_options: Mapping[str, Any] | None = None,
    nominal: bool = True,
    modes: Sequence[str] = MODES,
    dispersion_scale: float = 1.0,
) -> CampaignResult:
    """Fly ``runs`` dispersed cases of ``reference`` in every mode of ``modes``; see the module
    docstring.

    Parameters
    ----------
    reference : Trajectory
        The (nominal) optimal trajectory; never dispersed.
    scenario : Scenario
        Nominal vehicle, ``[dispersions]`` (1-sigma), ``[touchdown]`` criteria, ``[tracking]``.
    runs, seed
        Number of cases and the campaign seed (``SeedSequence(seed).spawn(runs)``).
    workers, scheduler, executor
        Local process pool of ``workers`` (default CPU count); or a Dask scheduler address /
        cluster; or any ready :class:`concurrent.futures.Executor` (not shut down here).
    chunk_size : int, optional
        Runs per submitted task (default :func:`chunk_size_for`). Does not change results.
    progress : bool
        Show a tqdm progress bar (on stderr).
    overrides : mapping, optional
        Per-run replacement draws (see :func:`draw_dispersions`): the fault-injection hook.
    flight : ``"module:function"`` or callable
        The flight function (default: MuJoCo via :func:`mujoco_flight`); it must be importable or
        picklable where the workers run.
    flight_options : mapping, optional
        Extra keywords for the flight function (MuJoCo: ``timestep_s``, ``settle_s``).
    nominal : bool
        Also fly the undispersed case (in this process) and report it.
    modes : sequence of str
        The modes to fly (names of :data:`starship_mj.guidance.MODES`), each case in each.
    dispersion_scale : float
        Every 1-sigma value of ``[dispersions]`` times this (>= 0; 0 flies the nominal case in
        every run, the world's seeds included; :func:`~starship_mj.campaign_world.scaled_dispersions`).
    """
    if not 1 <= runs <= MAX_RUNS:
        raise ScenarioError(f"--runs: must be in [1, {MAX_RUNS}], got {runs}")
    if workers is not None:
        check_workers(workers)
    if chunk_size is not None and chunk_size < 1:
        raise ScenarioError(f"chunk_size: must be >= 1, got {chunk_size}")
    if seed < 0:
        raise ScenarioError(f"--seed: must be >= 0, got {seed}")
    unknown = [m for m in modes if m not in ALL_MODES]
    if unknown or not modes:
        raise ScenarioError(
            f"--modes: unknown mode {unknown[0] if unknown else ''!r} "
            f"(modes: {', '.join(ALL_MODES)})"
        )
    if dispersion_scale != 1.0:
        scenario = scaled_dispersions(scenario, dispersion_scale)
    seeds_dispersed = dispersion_scale > 0
    vehicle_draws = draw_dispersions(scenario.dispersions, seed, runs, overrides)
    # Not dispersed, every run keeps the scenario's own seed (as the nominal flight does).
    fixed_seed = None if seeds_dispersed else scenario.wind.seed
    world_draws = draw_world(scenario.dispersions, seed, runs, TRUNCATION_SIGMA, fixed_seed)
    draws = np.hstack([vehicle_draws, world_draws])  # a run's row: what its worker flies
    payload = make_payload(reference, scenario, flight, flight_options, modes)

    nominal_result: dict[str, Touchdown] = {}
    if nominal:
        # Also a smoke test of the context in this process: a broken setup fails here, loudly,
        # instead of as N identical "error" runs.
        ctx = _context(payload)
        nominal_result = {m: fly_case(ctx, np.zeros(len(DRAW_NAMES)), m) for m in modes}

    start = time.perf_counter()
    if executor is not None:
        given = ExecutorHandle(executor, workers or default_workers(), type(executor).__name__)
        results, busy, size, reflown = _dispatch(given, payload, draws, chunk_size, progress)
        slots, description = given.slots, given.description
    else:
        with open_executor(workers, scheduler) as handle:
            results, busy, size, reflown = _dispatch(handle, payload, draws, chunk_size, progress)
            slots, description = handle.slots, handle.description
    wall = time.perf_counter() - start
    return CampaignResult(
        runs=runs,
        seed=seed,
        scenario=scenario,
        draws=vehicle_draws,
        touchdowns={m: [r[m] for r in results] for m in modes},
        wall_s=wall,
        executor=description,
        slots=slots,
        chunk_size=size,
        cpu_s=busy,
        reflown_runs=reflown,
        nominal=nominal_result,
        world_draws=world_draws,
        dispersion_scale=dispersion_scale,
        world_seeds_dispersed=seeds_dispersed,
    )


def _dispatch(
    handle: ExecutorHandle,
    payload: CampaignPayload,
    draws: np.ndarray,
    chunk_size: int | None,
    progress: bool,
) -> tuple[list[dict[str, Touchdown]], float, int, int]:
    """Fly every chunk; re-run the chunks an executor lost, at most :data:`MAX_LOST_RETRIES` times.

    A flight's own failure is a recorded outcome (:func:`fly_case`); the environment failing a
    flight ends the campaign at once (:class:`EnvironmentFailure`); anything else a *future*
    raises is the executor's (a worker process killed, a Dask worker or scheduler gone): those runs
    are not results. They are flown again -- per-run seeds make that exact -- and if they keep getting
    lost the campaign stops with :class:`EnvironmentFailure` (exit 6). Returns the results in run
    order, the worker CPU time (s), the chunk size and how many runs were flown again.
    """
    from tqdm.auto import tqdm

    runs = len(draws)
    size = chunk_size or chunk_size_for(runs, handle.slots)
    results: list[dict[str, Touchdown] | None] = [None] * runs
    pending = [list(range(lo, min(runs, lo + size))) for lo in range(0, runs, size)]
    busy, reflown = 0.0, 0
    with tqdm(total=runs, desc="montecarlo", unit="run", disable=not progress) as bar:
        for attempt in range(MAX_LOST_RETRIES + 1):
            lost, reason, round_busy = _run_round(handle, payload, draws, pending, results, bar)
            busy += round_busy
            if not lost:
                break
            n_lost = sum(len(idx) for idx in lost)
            reflown += n_lost
            if attempt == MAX_LOST_RETRIES:
                raise EnvironmentFailure(
                    f"{n_lost} run(s) lost with their worker in each of {attempt + 1} attempts, "
                    "giving up "
                    f"(last: {reason})"
                )
            bar.write(
                f"montecarlo: {n_lost} run(s) lost with a worker ({reason}); flying them again"
            )
            handle.renew()
            pending = lost
    assert all(r is not None for r in results)
    return results, busy, size, reflown  # type: ignore[return-value]


def _run_round(
    handle: ExecutorHandle,
    payload: CampaignPayload,
    draws: np.ndarray,
    chunks: list[list[int]],
    results: list[dict[str, Touchdown] | None],
    bar: Any,
) -> tuple[list[list[int]], str, float]:
    """Submit ``chunks``, store what comes back in ``results``; returns the lost chunks, the last
    executor error and the worker CPU time. On an interrupt the outstanding futures are
    cancelled."""
    futures: dict[cf.Future[Any], list[int]] = {}
    lost: list[list[int]] = []
    reason = ""
    busy = 0.0
    try:
        for idx in chunks:
            try:
                futures[handle.executor.submit(run_chunk, payload, idx, draws[idx])] = idx
            except Exception as exc:  # a broken pool refuses new work
                lost.append(idx)
                reason = _one_line(exc)
        waiting, idle_s = set(futures), 0.0
        while waiting:
            done, waiting = cf.wait(waiting, timeout=STALL_POLL_S, return_when="FIRST_COMPLETED")
            idle_s = 0.0 if done else idle_s + STALL_POLL_S
            if idle_s >= STALL_LIMIT_S and not handle.healthy():
                # Nothing finished for a while and the cluster cannot run anything: what is
                # still out there is lost (renew() then says whether the executor can recover).
                handle.cancel(waiting)
                lost.extend(futures[f] for f in waiting)
                reason = f"no progress in {idle_s:g} s and {handle.description} cannot run work"
                break
            for fut in done:
                try:
                    got_idx, got, chunk_busy = fut.result()
                except EnvironmentFailure:
                    raise  # the machine failed a flight (fly_case): exit 6, not a lost chunk
                except (Exception, asyncio.CancelledError) as exc:  # the executor's failure
                    lost.append(futures[fut])
                    reason = _one_line(exc)
                    continue
                busy += chunk_busy
                _store(results, got_idx, got, bar)
    except BaseException:
        handle.cancel(futures)
        raise
    return lost, reason, busy


def _store(
    results: list[dict[str, Touchdown] | None],
    indices: list[int],
    got: list[dict[str, Touchdown]],
    bar: Any,
) -> None:
    for i, r in zip(indices, got, strict=True):
        results[i] = r
    bar.update(len(indices))
    shown = "tracking" if "tracking" in got[0] else next(iter(got[0]))  # the progress bar's mode
    landed = sum(1 for r in results if r is not None and r[shown].landed)
    done = sum(1 for r in results if r is not None)
    bar.set_postfix_str(f"{shown} landed {landed}/{done}", refresh=False)


def _one_line(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {' '.join(str(exc).split())}"[:200]


# --------------------------------------------------------------------------------------------
# World effects, one at a time
# --------------------------------------------------------------------------------------------

# The by-effect rows: the first stage's world, each effect alone, then every effect together.
EFFECT_ROWS = ("none", *EFFECTS, "all")


def by_effect(
    reference: Trajectory,
    scenario: Scenario,
    runs: int,
    main: CampaignResult | None = None,
    **campaign: Any,
) -> dict[str, Any]:
    """The ``by_effect`` document: landed fraction per mode with each world effect alone.

    Every row flies the same runs (same ``seed``: the same vehicle and world draws) in the
    world the plan assumed plus one effect at its scenario level
    (:func:`~starship_mj.campaign_world.effect_scenario`): ``none`` is the planned world itself
    (:func:`~starship_mj.campaign_world.planned_world`; the first stage's for a plan that knows
    nothing), ``all`` the whole world (``main``, the campaign already flown with these settings,
    when given). An effect the scenario does not have is not flown (``present`` false).

    Parameters
    ----------
    campaign : keywords
        For :func:`run_campaign` (``seed``, ``workers``, ``dispersion_scale``, ...); ``nominal``
        and ``progress`` are set here.
    """
    present = effects_present(scenario)
    campaign = {**campaign, "nominal": False}
    rows: dict[str, Any] = {}
    for name in EFFECT_ROWS:
        active = EFFECTS if name == "all" else () if name == "none" else (name,)
        if name in present and not present[name]:
            rows[name] = {"present": False, "effects": list(active)}
            continue
        if name == "all" and main is not None:
            result = main
        else:
            result = run_campaign(reference, effect_scenario(scenario, active), runs, **campaign)
        rows[name] = {"present": True, "effects": list(active), "wall_s": result.wall_s} | {
            mode: _landed_only(mode_summary(result, mode)) for mode in result.touchdowns
        }
    return {
        "rule": "the same runs (vehicle and world draws) in the world the plan assumed plus one "
        "effect at its scenario level, its own dispersion included; none = the planned world "
        "(the first stage's for a plan that knows nothing), all = every effect (the campaign "
        "above)",
        "effects": list(EFFECT_ROWS),
        "runs": runs,
        "rows": rows,
    }


def _landed_only(summary: dict[str, Any]) -> dict[str, Any]:
    keys = ("landed", "landed_fraction", "landed_fraction_ci95", "outcomes", "errors")
    return {k: summary[k] for k in keys}


# --------------------------------------------------------------------------------------------
# Statistics and files
# --------------------------------------------------------------------------------------------


def _stats(values: np.ndarray) -> dict[str, Any]:
    v = np.abs(values[np.isfinite(values)])
    if v.size == 0:
        return {
            "n": 0,
            "mean": None,
            "std": None,
            "p50": None,
            "p95": None,
            "p99": None,
            "max": None,
        }
    return {
        "n": int(v.size),
        "mean": float(v.mean()),
        "std": float(v.std(ddof=1)) if v.size > 1 else 0.0,
        "p50": float(np.percentile(v, 50)),
        "p95": float(np.percentile(v, 95)),
        "p99": float(np.percentile(v, 99)),
        "max": float(v.max()),
    }


def mode_summary(result: CampaignResult, mode: str) -> dict[str, Any]:
    """``landed_fraction``, its Wilson 95 % interval and touchdown statistics of one mode."""
    tds = result.touchdowns[mode]
    n = len(tds)
    landed = sum(td.landed for td in tds)
    lo, hi = wilson_interval(landed, n)
    crit = result.scenario.touchdown
    violations = {}
    for name, fld, limit_key in CRITERIA:
        offset = result.scenario.final.north_m if fld == "north_m" else 0.0
        vals = np.abs(result.column(mode, fld) - offset)
        violations[name] = int(np.sum(np.isfinite(vals) & (vals > getattr(crit, limit_key))))
    return {
        "landed": int(landed),
        "landed_fraction": landed / n,
        "landed_fraction_ci95": [lo, hi],
        "landed_fraction_ci95_method": "Wilson score",
        "touchdowns": int(sum(td.touchdown for td in tds)),
        "errors": int(sum(td.outcome.startswith("error") for td in tds)),
        "outcomes": dict(Counter(td.outcome for td in tds).most_common()),
        "criterion_violations": violations,
        "touchdown_time_s": _stats(result.column(mode, "time_s")),
        "abs_v_up_m_s": _stats(result.column(mode, "v_up_m_s")),
        "abs_v_north_m_s": _stats(result.column(mode, "v_north_m_s")),
        "abs_north_miss_m": _stats(result.column(mode, "north_m") - result.scenario.final.north_m),
        "abs_pitch_deg": _stats(result.column(mode, "pitch_deg")),
        "abs_pitch_rate_deg_s": _stats(result.column(mode, "pitch_rate_deg_s")),
    }


def campaign_summary(result: CampaignResult) -> dict[str, Any]:
    """The ``montecarlo.json`` document (SPEC section 3 keys first)."""
    from starship_mj.results import SCHEMA_VERSION, library_versions

    s = result.scenario
    doc: dict[str, Any] = {
        "schema_version": SCHEMA_VERSION,
        "runs": result.runs,
        "seed": result.seed,
        "dispersions": dataclasses.asdict(s.dispersions)
        | {
            "distribution": f"Gaussian, 1-sigma values, truncated at {TRUNCATION_SIGMA:g} sigma",
            "draws": list(DRAW_NAMES),
            "seeding": "numpy.random.SeedSequence(seed).spawn(runs)[i] for run i",
            "world_draws": list(WORLD_DRAW_NAMES),
            "world_seeding": f"numpy.random.SeedSequence(seed, spawn_key=(i, {WORLD_STREAM}))"
            " for run i (apart from the vehicle draws)",
            "world_seeds_dispersed": result.world_seeds_dispersed,
            "dispersion_scale": result.dispersion_scale,
        },
        "criteria": dataclasses.asdict(s.touchdown),
        "wall_s": result.wall_s,
    }
    for mode in result.modes:
        doc[mode] = mode_summary(result, mode)
    if result.by_effect is not None:
        doc["by_effect"] = result.by_effect
    doc["nominal"] = {m: dataclasses.asdict(td) for m, td in result.nominal.items()}
    doc["execution"] = {
        "executor": result.executor,
        "parallel_slots": result.slots,
        "chunk_size": result.chunk_size,
        "cases_per_s": result.cases_per_s,
        "worker_cpu_s": result.cpu_s,
        "cpu_s_per_case": result.cpu_s / result.runs,
        "reflown_runs": result.reflown_runs,
    }
    doc["scenario"] = scenario_to_dict(s)
    doc["versions"] = library_versions()
    return doc


def run_table(result: CampaignResult) -> dict[str, np.ndarray]:
    """Every run as columns: ``run``, the draws, and per mode the touchdown fields.

    Mode columns are prefixed ``open_loop_`` / ``tracking_``.
    """
    cols: dict[str, np.ndarray] = {"run": np.arange(result.runs)}
    for j, name in enumerate(DRAW_NAMES):
        cols[f"draw_{name}"] = result.draws[:, j]
    for j, name in enumerate(WORLD_DRAW_NAMES):
        cols[f"world_{name}"] = result.world_draws[:, j]
    for mode in result.modes:
        prefix = run_table_prefix(mode)
        cols[prefix + "landed"] = result.column(mode, "landed").astype(bool)
        cols[prefix + "touchdown"] = result.column(mode, "touchdown").astype(bool)
        cols[prefix + "outcome"] = result.column(mode, "outcome").astype(str)
        for name in ("time_s", *TOUCHDOWN_FIELDS):
            cols[prefix + name] = result.column(mode, name).astype(float)
    return cols


def _write_csv(path: Path, cols: dict[str, np.ndarray]) -> None:
    import csv
    import io

    from starship_mj.results import atomic_path

    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(cols)
    for row in zip(*cols.values(), strict=True):
        writer.writerow(
            [
                repr(float(v))
                if isinstance(v, np.floating)
                else (int(v) if isinstance(v, np.bool_) else v)
                for v in row
            ]
        )
    with atomic_path(path) as tmp:
        tmp.write_text(buf.getvalue(), encoding="utf-8")


OUTPUT_FILES = (
    "montecarlo.json",
    "montecarlo_runs.npz",
    "montecarlo_runs.csv",
    "montecarlo_scatter.png",
    "montecarlo_histograms.png",
    "montecarlo_landed.png",
)


def write_campaign(
    result: CampaignResult, folder: str | Path, plots: bool = True, solution_id: str | None = None
) -> dict[str, Any]:
    """Publish the run table (npz + CSV), the plots and ``montecarlo.json`` into ``folder`` as one
    set (:func:`starship_mj.outputs.publish`); ``solution_id`` names the solution flown."""
    from starship_mj.outputs import publish
    from starship_mj.results import write_json, write_npz

    cols = run_table(result)
    doc = campaign_summary(result)
    doc["solution_id"] = solution_id
    with publish(folder, "montecarlo") as staging:
        write_npz(staging / "montecarlo_runs.npz", **cols)
        _write_csv(staging / "montecarlo_runs.csv", cols)
        if plots:
            # The plots read the result data (run table and summary), never this module.
            from starship_mj.montecarlo_plots import write_plots

            doc["plots"] = [p.name for p in write_plots(cols, doc, staging)]
        write_json(staging / "montecarlo.json", doc)
    return doc
