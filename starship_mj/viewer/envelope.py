"""The viewer's envelope: a coarse landing envelope of the page's scenario, in a worker process.

``POST /api/envelope`` (``docs/viewer.md``) sweeps a small grid of starts around the page's with
the library's own sweep (:func:`starship_mj.envelope.run_envelope`, as ``starship-mj envelope``
does: the scenario solved cold as the seed point, continuation from it, every plan flown in the
requested modes) and answers the ``envelope.json`` document.

Why a worker process: a sweep takes seconds to a minute, and it must neither hold the page's job
slot that long (sliders stay live) nor run unbounded. A process can be stopped at its deadline,
which a solve in a thread cannot; MuJoCo's force callback is global per process, so the sweep's
flights never meet the page's. One envelope runs at a time, in its own slot: with the page's one
job that is at most two busy cores. The worker stays up between envelopes, so only the first pays
the NLP build. It is not forked from the server, which has threads, but from a forkserver: a
fresh single-threaded process that imports the sweep's modules once (:data:`PRELOAD`), so a
worker started again after a deadline is a fork, not a new interpreter importing the engines.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import threading
from typing import Any

from starship_mj.envelope import Axis, coarse_axes, parse_axis, validate_grid
from starship_mj.errors import ScenarioError
from starship_mj.interrupts import worker_init
from starship_mj.scenario import Scenario

# What the worker answers instead of a document when the scenario itself cannot be solved.
NO_SEED_PLAN = "no_seed_plan"
# The modules the forkserver imports before it forks any worker: what sweep() runs.
PRELOAD = ["starship_mj.viewer.envelope", "optimize", "starship_mj.envelope", "starship_mj.sim"]


def grid_axes(scenario: Scenario, x: Any, y: Any, max_points: int) -> tuple[Axis, Axis]:
    """A request's grid: ``x`` and ``y`` as ``starship-mj envelope --x/--y`` takes them
    (``KEY=LO:HI:N``; None or empty: ``run``'s coarse grid around the scenario's start,
    :func:`~starship_mj.envelope.coarse_axes`), at most ``max_points`` points, every point a
    valid start.

    Raises
    ------
    ScenarioError
        The command's own line for the same axes (:func:`~starship_mj.envelope.parse_axis`,
        :func:`~starship_mj.envelope.validate_grid`), or the bound.
    """
    auto = coarse_axes(scenario)
    axes = []
    for flag, text, default in (("--x", x, auto[0]), ("--y", y, auto[1])):
        text = text or default
        if not isinstance(text, str):
            raise ScenarioError(f"{flag}: must be KEY=LO:HI:N text")
        axes.append(parse_axis(text, flag))
    gx, gy = axes
    if len(gx.values) * len(gy.values) > max_points:
        raise ScenarioError(
            f"--x and --y: the viewer sweeps at most {max_points} points (bounded compute "
            f"time), got {len(gx.values)} x {len(gy.values)}"
        )
    validate_grid(scenario, gx, gy)
    return gx, gy


def sweep(scenario: Scenario, x: Any, y: Any, modes: tuple[str, ...]) -> dict[str, Any]:
    """The envelope of ``scenario`` over ``x`` x ``y`` (Axis), flown in ``modes``: the
    ``envelope.json`` document, JSON-ready; or ``{"error": NO_SEED_PLAN, "message": ...}`` when
    the scenario's own start has no plan (then there is nothing to continue from).

    Runs in the worker process; its flights run one at a time (one thread).
    """
    from optimize import solve
    from starship_mj.envelope import envelope_document, run_envelope
    from starship_mj.errors import SolveError
    from starship_mj.results import json_ready

    try:
        base = solve(scenario)  # cold, as `starship-mj envelope` solves its folder's scenario
    except SolveError as exc:
        return {"error": NO_SEED_PLAN, "message": " ".join(str(exc).split())}
    with cf.ThreadPoolExecutor(1) as pool:
        result = run_envelope(base, x, y, modes, scenario=scenario, executor=pool, progress=False)
    return dict(json_ready(envelope_document(result)))


class EnvelopeWorker:
    """One worker process for envelopes, one envelope at a time, each within a deadline."""

    def __init__(self) -> None:
        self._slot = threading.Lock()
        self._pool: cf.ProcessPoolExecutor | None = None

    @property
    def running(self) -> bool:
        """Whether the worker process is up (started by an earlier envelope)."""
        return self._pool is not None

    def try_acquire(self) -> bool:
        """Take the envelope slot without waiting (False: an envelope is running)."""
        return self._slot.acquire(blocking=False)

    def release(self) -> None:
        self._slot.release()

    def run(
        self, scenario: Scenario, x: Any, y: Any, modes: tuple[str, ...], deadline_s: float
    ) -> dict[str, Any] | None:
        """:func:`sweep` in the worker (the caller holds the slot); None when it did not finish
        within ``deadline_s`` (s, wall), after which the worker is stopped and a new one is
        started by the next call."""
        if self._pool is None:
            context = multiprocessing.get_context("forkserver")
            context.set_forkserver_preload(PRELOAD)  # read when the forkserver starts (once)
            self._pool = cf.ProcessPoolExecutor(1, mp_context=context, initializer=worker_init)
        future = self._pool.submit(sweep, scenario, x, y, modes)
        try:
            return future.result(timeout=deadline_s)
        except cf.TimeoutError:
            self.stop()
            return None
        except cf.process.BrokenProcessPool:
            self.stop()
            raise

    def stop(self) -> None:
        """Stop the worker now (its running sweep is lost)."""
        from starship_mj.montecarlo import stop_pool

        pool, self._pool = self._pool, None
        if pool is not None:
            stop_pool(pool)

    def close(self) -> None:
        """End the worker: let an idle one exit by itself (its queues closed cleanly), stop a
        busy one (the server is stopping)."""
        if not self.try_acquire():
            self.stop()
            return
        try:
            pool, self._pool = self._pool, None
            if pool is not None:
                pool.shutdown(wait=True)
        finally:
            self.release()
