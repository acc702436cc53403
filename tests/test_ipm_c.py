"""The iteration in C (optimize/ipm_loop.c) against the Python reference (ipm._Run).

Each solve the Python loop runs in the pipeline is recorded (solver, arguments, result) and run
again with ``IPMOptions.loop == "c"`` on the same arguments: the same iteration count and return
status, and the same iterate. The C does the Python's operations in the same order (numpy's
pairwise sums too), so the results are expected bit-identical; the tolerance only allows the
barrier objective's slope, a BLAS dot product in Python, to round differently.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import threading
import time
from typing import Any

import numpy as np
import pytest
from test_fatrop import CASES, NODES
from test_plan import SEED

import optimize
from optimize import ipm, ipm_c, riccati_nlp
from starship_mj import interrupts
from starship_mj.errors import Interrupted

# Relative to the largest entry of each result: the same operations in the same order but one
# dot product (measured: 0, bit-identical, on all five cases).
SAME_LOOP_REL_TOL = 1e-12
# The seed's mesh at fewer nodes: a quick problem for the limit and fault tests.
QUICK_NODES = 40
# When the interrupt test's SIGINT comes (s), and how much slower its evaluations are made (s).
INTERRUPT_AFTER_S = 0.05
SLOW_EVAL_S = 0.02
# How long the C-evaluator interrupt test solves again and again waiting for its SIGINT (s).
INTERRUPT_WAIT_S = 20.0
INTERRUPT_TRIES = 5
# The derivatives call from which the NaN test's Hessian entry is NaN (1: the start's).
POISON_FROM = 3

_ORIGINAL_CALL = ipm.RiccatiSolver.__call__


def _record(monkeypatch: pytest.MonkeyPatch, scenario: Any, nodes: int) -> list[tuple]:
    """The Python loop's solves of one same-mesh pipeline: (solver, arguments, result, stats)."""
    calls: list[tuple] = []

    def recording(self: ipm.RiccatiSolver, **kw: Any) -> dict:
        out = _ORIGINAL_CALL(self, **kw)
        calls.append((self, kw, out, self.stats()))
        return out

    monkeypatch.setattr(ipm.RiccatiSolver, "__call__", recording)
    monkeypatch.setattr(riccati_nlp, "IPM_LOOP", "python")
    riccati_nlp.clear_cache()
    sol = optimize.solve(
        scenario, nodes=nodes, refine=False, solver="riccati", fatrop_fallback=False
    )
    monkeypatch.undo()
    riccati_nlp.clear_cache()
    assert sol.success and calls and all(st["loop"] == "python" for *_, st in calls)
    return calls


def _in_c(solver: ipm.RiccatiSolver, **changes: Any) -> ipm.RiccatiSolver:
    return ipm.RiccatiSolver(
        solver.blocks, dataclasses.replace(solver.options, loop="c", **changes)
    )


def _assert_same(out_c: dict, out_py: dict) -> None:
    assert out_c["f"] == pytest.approx(out_py["f"], rel=SAME_LOOP_REL_TOL, abs=0.0)
    for name in ("x", "lam_g", "lam_x"):
        a, b = np.asarray(out_c[name], float).ravel(), np.asarray(out_py[name], float).ravel()
        scale = max(float(np.max(np.abs(b))), 1e-300)
        assert float(np.max(np.abs(a - b))) <= SAME_LOOP_REL_TOL * scale, name


@pytest.fixture(scope="module")
def same_mesh_calls() -> dict[str, list[tuple]]:
    """Each case's recorded Python-loop solves on the same mesh, made on first use."""
    return {}


@pytest.mark.parametrize("evaluator", ["python", "c"])
@pytest.mark.parametrize("name", list(CASES), ids=str)
def test_c_loop_equals_the_python_loop_on_the_same_mesh(
    name: str, evaluator: str, same_mesh_calls: dict[str, list[tuple]]
) -> None:
    """With either evaluator: the Python callbacks into StageBlocks, or the compiled stage
    functions called from C (optimize/stage_eval.c, bit-identical to CasADi's VM here); the
    monotone barrier (the adaptive one: below)."""
    if name not in same_mesh_calls:
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(riccati_nlp, "MU_STRATEGY", "monotone")
            mp.setattr(riccati_nlp, "WARM_MU_STRATEGY", "monotone")
            same_mesh_calls[name] = _record(mp, CASES[name], NODES)
    for solver, kw, out, stats in same_mesh_calls[name]:
        c = _in_c(solver, evaluator=evaluator)
        out_c = c(**kw)
        stats_c = c.stats()
        assert stats_c["loop"] == "c"
        assert stats_c["iter_count"] == stats["iter_count"]
        assert stats_c["return_status"] == stats["return_status"] == "Solve_Succeeded"
        _assert_same(out_c, out)


@pytest.mark.parametrize("least_squares_y", [False, True], ids=["zero-y", "least-squares-y"])
def test_c_loop_equals_the_python_loop_from_starts_with_multipliers(
    least_squares_y: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The refined pipeline's solves (its refined solve starts from the loose solve's bound and
    slack multipliers, the equality ones by least squares), with and without the least-squares
    start of the cold solve: the C's iterates are the Python's."""
    calls: list[tuple] = []

    def recording(self: ipm.RiccatiSolver, **kw: Any) -> dict:
        calls.append((self, kw))
        return _ORIGINAL_CALL(self, **kw)

    monkeypatch.setattr(ipm.RiccatiSolver, "__call__", recording)
    sol = optimize.solve(SEED, solver="riccati", fatrop_fallback=False)
    monkeypatch.setattr(ipm.RiccatiSolver, "__call__", _ORIGINAL_CALL)
    assert sol.success and any("lam_x0" in kw for _, kw in calls)
    for solver, kw in calls:
        options = dataclasses.replace(solver.options, least_squares_y=least_squares_y)
        py = ipm.RiccatiSolver(solver.blocks, options)
        c = ipm.RiccatiSolver(solver.blocks, dataclasses.replace(options, loop="c"))
        out_py, out_c = py(**kw), c(**kw)
        assert c.stats()["loop"] == "c"
        assert c.stats()["iter_count"] == py.stats()["iter_count"]
        assert c.stats()["return_status"] == py.stats()["return_status"] == "Solve_Succeeded"
        _assert_same(out_c, out_py)


@pytest.fixture(scope="module")
def quick_call() -> tuple:
    """One recorded Python-loop solve of the seed at QUICK_NODES: (solver, arguments), with
    the monotone barrier (the fault tests count its derivative calls and iterations)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(riccati_nlp, "MU_STRATEGY", "monotone")
        solver, kw, _, _ = _record(mp, SEED, QUICK_NODES)[0]
    return solver, kw


@pytest.mark.parametrize(
    ("limits", "status"),
    [
        ({"max_iter": 5}, "Maximum_Iterations_Exceeded"),
        ({"max_cpu_s": 0.0}, "Maximum_CpuTime_Exceeded"),
    ],
    ids=["max_iter", "cpu"],
)
def test_limits_end_both_loops_alike(quick_call: tuple, limits: dict, status: str) -> None:
    solver, kw = quick_call
    py = ipm.RiccatiSolver(solver.blocks, dataclasses.replace(solver.options, **limits))
    c = _in_c(solver, **limits)
    out_py, out_c = py(**kw), c(**kw)
    assert c.stats()["return_status"] == py.stats()["return_status"] == status
    assert c.stats()["iter_count"] == py.stats()["iter_count"] == limits.get("max_iter", 0)
    _assert_same(out_c, out_py)


class _FailingEvaluator(ipm_c.PythonEvaluator):
    """The reference evaluator whose ``fail_at``-th values call (0: the start) returns nonzero."""

    def __init__(self, blocks: Any, par: np.ndarray, fail_at: int) -> None:
        super().__init__(blocks, par)
        self.calls, self.fail_at = 0, fail_at

    def _values(self, ctx: Any, w: int, f: int, g: int) -> int:
        self.calls += 1
        if self.calls - 1 == self.fail_at:
            self._done.value = 1  # the callback ran to its end (ipm_c's callback protocol)
            return 1  # a failure without an exception (as a C evaluator's)
        return super()._values(ctx, w, f, g)


def test_a_failed_evaluation_is_a_rejected_trial_point(
    quick_call: tuple, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The first trial point of the first iteration fails in C; in Python the same evaluation
    returns NaN rows (which the filter rejects, with no second-order correction): the same
    iterations and result, and not those of the run without the failure."""
    solver, kw = quick_call
    plain = solver(**kw)
    fail_at = 1  # C: 0 is the start; Python evaluates the start twice
    monkeypatch.setattr(
        ipm_c, "evaluator", lambda blocks, par, kind: _FailingEvaluator(blocks, par, fail_at)
    )
    c = _in_c(solver)
    out_c = c(**kw)
    values, count = solver.blocks.values, [0]

    def nan_once(w: np.ndarray, par: np.ndarray) -> Any:
        ev = values(w, par)
        count[0] += 1
        if count[0] - 1 == fail_at + 1:
            ev.g = np.full_like(ev.g, np.nan)
        return ev

    monkeypatch.setattr(solver.blocks, "values", nan_once)
    py = ipm.RiccatiSolver(solver.blocks, solver.options)
    out_py = py(**kw)
    assert c.stats()["return_status"] == py.stats()["return_status"] == "Solve_Succeeded"
    assert c.stats()["iter_count"] == py.stats()["iter_count"]
    _assert_same(out_c, out_py)
    assert not np.array_equal(out_c["x"], plain["x"])  # the failure changed the path


class _PoisonedEvaluator(ipm_c.PythonEvaluator):
    """The reference evaluator whose derivatives put a NaN into a Hessian entry from the
    POISON_FROM-th call on (the KKT solve then reports a non-finite system)."""

    def __init__(self, blocks: Any, par: np.ndarray, entry: int) -> None:
        super().__init__(blocks, par)
        self.calls, self.entry = 0, entry

    def derivatives(self, w: int, y: int, f: int, g: int, grad_f: int, jt_y: int, raw: int) -> None:
        super().derivatives(w, y, f, g, grad_f, jt_y, raw)
        self.calls += 1
        if self.calls >= POISON_FROM:
            self._view(raw, self.blocks.raw.size)[self.entry] = np.nan


def _hessian_entry(solver: ipm.RiccatiSolver) -> int:
    """The entry of raw that a control's Hessian diagonal in stage 1 is gathered from."""
    structure = next(iter(solver.blocks.structures.values()))
    nz = int(structure.shape.nz[1])
    control = int(structure.shape.nx[1]) + 1
    entry = int(structure.gat["H"][int(structure.shape.nz[0]) ** 2 + control * (nz + 1)])
    assert entry < solver.blocks.raw.size - 2  # not the gathers' shared zero or one
    return entry


def test_a_nan_in_the_kkt_blocks_ends_both_loops_with_a_failed_step(
    quick_call: tuple, monkeypatch: pytest.MonkeyPatch
) -> None:
    solver, kw = quick_call
    entry = _hessian_entry(solver)
    monkeypatch.setattr(
        ipm_c, "evaluator", lambda blocks, par, kind: _PoisonedEvaluator(blocks, par, entry)
    )
    c = _in_c(solver)
    out_c = c(**kw)
    derivatives, count = solver.blocks.derivatives, [0]

    def poisoned(w: np.ndarray, par: np.ndarray, lam: np.ndarray) -> Any:
        d = derivatives(w, par, lam)
        count[0] += 1
        if count[0] >= POISON_FROM:
            d.raw[entry] = np.nan
        return d

    monkeypatch.setattr(solver.blocks, "derivatives", poisoned)
    py = ipm.RiccatiSolver(solver.blocks, solver.options)
    out_py = py(**kw)
    assert c.stats()["return_status"] == py.stats()["return_status"] == "Error_In_Step_Computation"
    assert c.stats()["iter_count"] == py.stats()["iter_count"] == POISON_FROM - 1
    _assert_same(out_c, out_py)


def test_a_failed_start_evaluation_ends_the_solve(
    quick_call: tuple, monkeypatch: pytest.MonkeyPatch
) -> None:
    solver, kw = quick_call
    monkeypatch.setattr(
        ipm_c, "evaluator", lambda blocks, par, kind: _FailingEvaluator(blocks, par, 0)
    )
    c = _in_c(solver)
    c(**kw)
    assert c.stats()["return_status"] == "Invalid_Number_Detected"
    assert c.stats()["iter_count"] == 0


class _SlowEvaluator(ipm_c.PythonEvaluator):
    """The reference evaluator, each derivatives call SLOW_EVAL_S longer (a signal then lands
    inside a callback)."""

    def derivatives(self, *addresses: int) -> None:
        time.sleep(SLOW_EVAL_S)
        super().derivatives(*addresses)


def test_sigint_inside_an_evaluation_ends_the_c_loop_as_an_interrupt(
    quick_call: tuple, monkeypatch: pytest.MonkeyPatch
) -> None:
    """SIGINT a moment into a C-loop solve whose evaluations are slow: the handler's
    Interrupted, raised inside the evaluator's callback, ends the solve and is raised from it."""
    solver, kw = quick_call
    monkeypatch.setattr(ipm_c, "evaluator", lambda blocks, par, kind: _SlowEvaluator(blocks, par))
    monkeypatch.setattr(interrupts, "_received", None)  # restored: later solves' check() passes
    c = _in_c(solver)
    timer = threading.Timer(INTERRUPT_AFTER_S, os.kill, (os.getpid(), signal.SIGINT))
    t0 = time.perf_counter()
    with interrupts.handled():
        timer.start()
        try:
            with pytest.raises(Interrupted):
                c(**kw)
        finally:
            timer.cancel()
        assert interrupts.received() == signal.SIGINT
    # It stopped at the interrupted evaluation, not after the solve's ~20 of them.
    assert time.perf_counter() - t0 < INTERRUPT_AFTER_S + 5 * SLOW_EVAL_S


def _interrupted_solves(solver: ipm.RiccatiSolver, kw: dict) -> Any:
    """Solve again and again until a SIGINT sent from outside (after INTERRUPT_AFTER_S)
    raises Interrupted; its traceback."""
    command = f"sleep {INTERRUPT_AFTER_S}; kill -INT {os.getpid()}"
    deadline = time.monotonic() + INTERRUPT_WAIT_S
    with interrupts.handled():
        killer = subprocess.Popen(["sh", "-c", command])
        try:
            with pytest.raises(Interrupted) as info:
                while time.monotonic() < deadline:
                    solver(**kw)
        finally:
            killer.wait()
    return info.traceback


def test_sigint_inside_the_c_loop_is_raised_from_the_call(
    quick_call: tuple, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With the C evaluator the whole solve is C (holding the GIL): a SIGINT from outside runs
    the handler at the loop's next poll, and its Interrupted is raised from the C call itself.
    A signal can also land in the wrapper's Python between two solves (a few % of the time):
    then another try, up to INTERRUPT_TRIES."""
    solver, kw = quick_call
    c = _in_c(solver, evaluator="c", tol=0.0, max_iter=100_000)
    c(**kw)  # the C evaluator made (its stage functions' C text found), before any signal
    monkeypatch.setattr(interrupts, "_received", None)  # restored: later solves' check() passes
    callers = []
    for _ in range(INTERRUPT_TRIES):
        traceback = _interrupted_solves(c, kw)
        # The handler's frame, and what it was called from.
        assert traceback[-1].path.name == "interrupts.py"
        caller = traceback[-2]
        callers.append(f"{caller.path.name}: {caller.statement}")
        if caller.path.name == "ipm_c.py" and "ipm_solve(" in str(caller.statement):
            return
    pytest.fail(f"no interrupt came from the C call: {callers}")


def test_options_refuse_an_unknown_loop_or_evaluator() -> None:
    with pytest.raises(ValueError, match="loop must be"):
        ipm.IPMOptions(loop="fortran")
    with pytest.raises(ValueError, match="evaluator must be"):
        ipm.IPMOptions(evaluator="numba")


@pytest.mark.parametrize("name", list(CASES), ids=str)
def test_c_loop_equals_the_python_loop_with_the_adaptive_barrier(
    name: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """IPOPT's adaptive barrier (quality-function oracle, its two KKT solves per iteration with
    one inertia correction, the progress filter) in C: the Python's iterates, from the cold
    start with least-squares multipliers (measured: bit-identical on all five cases)."""
    monkeypatch.setattr(riccati_nlp, "MU_STRATEGY", "adaptive")
    riccati_nlp.clear_cache()
    for solver, kw, out, stats in _record(monkeypatch, CASES[name], NODES):
        assert solver.options.mu_strategy == "adaptive" and solver.options.least_squares_y
        c = _in_c(solver)
        out_c = c(**kw)
        assert c.stats()["loop"] == "c"
        assert c.stats()["iter_count"] == stats["iter_count"]
        assert c.stats()["return_status"] == stats["return_status"] == "Solve_Succeeded"
        _assert_same(out_c, out)
    riccati_nlp.clear_cache()


def test_without_a_c_compiler_ipopt_solves_in_riccatis_place(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Any
) -> None:
    """Our interior point exists only in C: with no compiler on PATH, solve(solver="riccati")
    is IPOPT's solve, and says so, as after a failed riccati run."""
    monkeypatch.setenv("PATH", str(tmp_path))  # an empty folder: no cc, no gcc
    monkeypatch.setenv("CC", "cc")
    sol = optimize.solve(SEED, nodes=QUICK_NODES, solver="riccati")
    monkeypatch.undo()
    ref = optimize.solve(SEED, nodes=QUICK_NODES, solver="ipopt")
    assert sol.solver == "ipopt" and sol.success
    assert sol.solver_settings["fallback_from"] == (
        "riccati: compiled C code needs a C compiler (cc or gcc) on PATH"
    )
    assert sol.t_final_s == ref.t_final_s and sol.cost == ref.cost


def test_the_library_is_one_source_of_the_interface_kkt_and_loop() -> None:
    """What the content hash covers: stage_eval.h, riccati_kkt.c's KKT solve and the loop."""
    text = ipm_c.source()
    assert "typedef struct ric_evaluator" in text and "int ric_ws_solve(" in text
    assert "int ipm_solve(" in text and ipm_c.INCLUDE not in text
    assert riccati_nlp.IPM_LOOP in ("python", "c")


def test_a_nan_in_the_kkt_blocks_ends_both_loops_alike(
    quick_call: tuple, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The second derivatives evaluation puts a NaN in every derivative entry: the KKT solve's
    non-finite return (riccati.NonFiniteKKT, a NotPositiveDefinite) ends both loops alike, after
    the same inertia-correction attempts, with Error_In_Step_Computation (not as the C's
    out-of-memory)."""
    solver, kw = quick_call
    monkeypatch.setattr(
        ipm_c, "evaluator", lambda blocks, par, kind: ipm_c.PythonEvaluator(blocks, par)
    )
    derivatives, count = solver.blocks.derivatives, [0]

    def nan_second(w: np.ndarray, par: np.ndarray, lam: np.ndarray) -> Any:
        d = derivatives(w, par, lam)
        count[0] += 1
        if count[0] == 2:
            d.raw[:-2] = np.nan  # the last two are the gathers' zero and one
        return d

    monkeypatch.setattr(solver.blocks, "derivatives", nan_second)
    py = ipm.RiccatiSolver(solver.blocks, solver.options)
    out_py = py(**kw)
    count[0] = 0
    c = _in_c(solver)
    out_c = c(**kw)
    assert c.stats()["return_status"] == py.stats()["return_status"]
    assert py.stats()["return_status"] == "Error_In_Step_Computation"
    assert c.stats()["iter_count"] == py.stats()["iter_count"] == 1
    _assert_same(out_c, out_py)


def test_every_iteration_limit_ends_both_loops_alike(monkeypatch: pytest.MonkeyPatch) -> None:
    """Stopped after each iteration count in turn, the loops leave the same iterate and
    multipliers: also the fixed variables' ones right after a second-order correction (the
    seed's mesh takes some, before iterations 6, 7 and 10), which a converged solve no longer
    shows (a full step replaces them)."""
    solver, kw, _, stats = _record(monkeypatch, CASES["seed"], NODES)[0]
    for max_iter in range(1, stats["iter_count"]):
        py = ipm.RiccatiSolver(
            solver.blocks, dataclasses.replace(solver.options, max_iter=max_iter)
        )
        c = _in_c(solver, max_iter=max_iter)
        out_py, out_c = py(**kw), c(**kw)
        assert c.stats()["return_status"] == py.stats()["return_status"], max_iter
        _assert_same(out_c, out_py)


# The most time from a SIGINT to its Interrupted out of a C-evaluator solve while another thread
# keeps the GIL busy (s): a poll every ipm_c.POLL_INTERVAL_S of CPU time, plus the GIL's switch
# interval (5 ms) to take it back, with room for a loaded machine.
INTERRUPT_LATENCY_S = 0.25
# Solves the thread tests run.
THREAD_SOLVES = 4
# The thread test's GIL switch interval (s; Python's default 5 ms would let the other thread
# run for long stretches at each call's Python ends), and the most of a C call the other thread
# may go without counting, in the median call (measured at THREAD_NODES: 0.11-0.14 with the GIL
# let go, 0.86-0.99 with the C holding it).
SWITCH_INTERVAL_S = 1e-4
LARGEST_GAP_OF_CALL = 0.5
# The thread tests' mesh: solves of ~30 ms (tol 0), long beside the machine's scheduling noise.
THREAD_NODES = 120


@pytest.fixture(scope="module")
def long_call() -> tuple:
    """As quick_call, at THREAD_NODES."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(riccati_nlp, "MU_STRATEGY", "monotone")
        solver, kw, _, _ = _record(mp, SEED, THREAD_NODES)[0]
    return solver, kw


class _Busy:
    """A Python thread counting as fast as it can while it holds the GIL (the time of every
    100th count in ``times``)."""

    def __init__(self) -> None:
        self.times: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        count = 0
        while not self._stop.is_set():
            count += 1
            if count % 100 == 0:
                self.times.append(time.perf_counter())

    def __enter__(self) -> _Busy:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def _timed_library(monkeypatch: pytest.MonkeyPatch) -> list[tuple[float, float]]:
    """Record when each ``ipm_solve`` call began and ended."""
    lib, calls = ipm_c._library(), []

    class Timed:
        def __getattr__(self, name: str) -> Any:
            return getattr(lib, name)

        def ipm_solve(self, *args: Any) -> int:
            t0 = time.perf_counter()
            status = lib.ipm_solve(*args)
            calls.append((t0, time.perf_counter()))
            return status

    monkeypatch.setattr(ipm_c, "_library", lambda: Timed())
    return calls


def test_another_python_thread_runs_inside_a_c_evaluator_solve(
    long_call: tuple, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The C lets go of the GIL for the solve: another thread counts on through each call (before,
    the C held the GIL throughout and the count stood still until the call's Python end), and
    the results are those of solves with no other thread."""
    solver, kw = long_call
    c = _in_c(solver, evaluator="c", tol=0.0)
    alone = c(**kw)
    calls = _timed_library(monkeypatch)
    switch = sys.getswitchinterval()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    try:
        with _Busy() as busy:
            outs = [c(**kw) for _ in range(THREAD_SOLVES)]
    finally:
        sys.setswitchinterval(switch)
    times = np.array(busy.times)
    gaps = []
    for t0, t1 in calls:  # the longest the other thread went without counting, of each call
        counted = np.concatenate([[t0], times[(times > t0) & (times < t1)], [t1]])
        gaps.append(float(np.max(np.diff(counted))) / (t1 - t0))
    assert len(calls) == THREAD_SOLVES and float(np.median(gaps)) < LARGEST_GAP_OF_CALL, gaps
    for out in outs:
        _assert_bit_identical(out, alone)


def test_python_callbacks_take_the_gil_back_beside_another_thread(quick_call: tuple) -> None:
    """With the GIL let go, a Python evaluator's callbacks take it back (ctypes): the same
    results beside a busy thread as alone."""
    solver, kw = quick_call
    c = _in_c(solver, evaluator="python", tol=0.0)
    alone = c(**kw)
    with _Busy():
        outs = [c(**kw) for _ in range(THREAD_SOLVES)]
    for out in outs:
        _assert_bit_identical(out, alone)


def _assert_bit_identical(a: dict, b: dict) -> None:
    assert a["f"] == b["f"]
    for name in ("x", "lam_g", "lam_x"):
        assert np.array_equal(a[name], b[name]), name


def test_sigint_stops_a_c_solve_promptly_while_another_thread_runs(
    long_call: tuple, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With another thread busy in Python (it holds the GIL whenever the solve lets go), a
    SIGINT still ends C-evaluator solves within INTERRUPT_LATENCY_S, as Interrupted."""
    solver, kw = long_call
    c = _in_c(solver, evaluator="c", tol=0.0, max_iter=100_000)
    monkeypatch.setattr(interrupts, "_received", None)  # restored: later solves' check() passes
    sent: list[float] = []

    def kill() -> None:
        sent.append(time.perf_counter())
        os.kill(os.getpid(), signal.SIGINT)

    c(**kw)  # the C evaluator made before any signal
    timer = threading.Timer(INTERRUPT_AFTER_S, kill)
    deadline = time.monotonic() + INTERRUPT_WAIT_S
    with _Busy(), interrupts.handled():
        timer.start()
        try:
            with pytest.raises(Interrupted):
                while time.monotonic() < deadline:
                    c(**kw)
        finally:
            timer.cancel()
        raised = time.perf_counter()
    assert sent and raised - sent[0] < INTERRUPT_LATENCY_S


class _EscapingEvaluator(ipm_c.PythonEvaluator):
    """The reference evaluator whose ``escape_at``-th derivatives callback raises before its
    ``try`` (as a signal handler's exception does when it runs at the callback's first
    bytecode): ctypes reports it as ignored and returns an undefined value."""

    def __init__(self, blocks: Any, par: np.ndarray, escape_at: int) -> None:
        super().__init__(blocks, par)
        self.calls, self.escape_at = 0, escape_at

    def _derivatives(self, ctx: Any, *addresses: int) -> int:
        self.calls += 1
        if self.calls - 1 == self.escape_at:
            raise Interrupted(signal.SIGINT)
        return super()._derivatives(ctx, *addresses)


# ctypes reports the escaped exception as ignored (what the test reproduces).
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize("handler", ["ours", "python's"])
def test_an_exception_escaping_a_python_callback_stops_the_solve(
    quick_call: tuple, monkeypatch: pytest.MonkeyPatch, handler: str
) -> None:
    """The callback's done flag stays unset: the C stops at once (no evaluation after it) and
    the solve raises the recorded interrupt (our handler's Interrupted), or KeyboardInterrupt
    (Python's default handler, which records nothing). Before, the solve went on to its end."""
    solver, kw = quick_call
    escape_at = 3
    made: list[_EscapingEvaluator] = []

    def escaping(blocks: Any, par: np.ndarray, kind: str) -> _EscapingEvaluator:
        made.append(_EscapingEvaluator(blocks, par, escape_at))
        return made[-1]

    monkeypatch.setattr(ipm_c, "evaluator", escaping)
    monkeypatch.setattr(interrupts, "_received", signal.SIGINT if handler == "ours" else None)
    with pytest.raises(Interrupted if handler == "ours" else KeyboardInterrupt):
        _in_c(solver)(**kw)
    assert made[0].calls == escape_at + 1  # nothing evaluated after the escape


def test_a_kept_workspace_serves_another_structure_and_back(
    quick_call: tuple, monkeypatch: pytest.MonkeyPatch
) -> None:
    """One workspace lent to solves of two structures in turn (the C re-makes it for each):
    every result is the one of a solve with a workspace of its own."""
    solver, kw = quick_call
    other_solver, other_kw, _, _ = _record(monkeypatch, SEED, QUICK_NODES + 10)[0]
    c, other = _in_c(solver), _in_c(other_solver, mu_strategy=solver.options.mu_strategy)
    fresh, other_fresh = c(**kw), other(**other_kw)
    shared = ipm_c._Workspace()
    monkeypatch.setattr(ipm_c._StructureArrays, "lend", lambda self: shared)
    monkeypatch.setattr(ipm_c._StructureArrays, "keep", lambda self, ws: None)
    for _ in range(2):
        _assert_bit_identical(c(**kw), fresh)
        _assert_bit_identical(other(**other_kw), other_fresh)


def test_a_solve_after_failed_ones_on_a_kept_workspace_equals_a_fresh_one(
    quick_call: tuple, monkeypatch: pytest.MonkeyPatch
) -> None:
    """One workspace through an iteration limit and a NaN Hessian (Error_In_Step_Computation),
    then the plain solve: the bits of that solve on a workspace of its own, and of none (the C
    makes one for the call)."""
    solver, kw = quick_call
    c, limited = _in_c(solver), _in_c(solver, max_iter=5)
    fresh = c(**kw)
    shared = ipm_c._Workspace()
    monkeypatch.setattr(ipm_c._StructureArrays, "lend", lambda self: shared)
    monkeypatch.setattr(ipm_c._StructureArrays, "keep", lambda self, ws: None)
    limited(**kw)
    assert limited.stats()["return_status"] == "Maximum_Iterations_Exceeded"
    with monkeypatch.context() as mp:
        mp.setattr(
            ipm_c,
            "evaluator",
            lambda blocks, par, kind: _PoisonedEvaluator(blocks, par, _hessian_entry(solver)),
        )
        c(**kw)
    assert c.stats()["return_status"] == "Error_In_Step_Computation"
    _assert_bit_identical(c(**kw), fresh)

    class NoWorkspace:
        address = None  # NULL: ipm_solve makes and frees one for the call

    monkeypatch.setattr(ipm_c._StructureArrays, "lend", lambda self: NoWorkspace())
    _assert_bit_identical(c(**kw), fresh)


def test_the_c_assembles_the_multipliers_as_the_python_does(
    quick_call: tuple, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The C's lam_g and lam_x of its last iterate are ipm.assembled_multipliers' to the bit
    (signed zeros included), on a cold start and on a start with multipliers."""
    solver, kw = quick_call
    solve, seen = ipm_c.solve, []

    def recording(prob: Any, *args: Any) -> tuple:
        out = solve(prob, *args)
        seen.append((prob, out))
        return out

    monkeypatch.setattr(ipm_c, "solve", recording)
    c = _in_c(solver)
    out = c(**kw)
    c(**kw, lam_g0=out["lam_g"], lam_x0=out["lam_x"])
    assert len(seen) == 2
    for prob, (w, s, y, zl, zu, v, fixed, _, _, lam_g, lam_x) in seen:
        ref = ipm.assembled_multipliers(prob, ipm._Point(w, s, y, zl, zu, v), fixed)
        assert ref[0].tobytes() == lam_g.tobytes() and ref[1].tobytes() == lam_x.tobytes()


def test_two_threads_solving_at_once_get_the_results_of_one(quick_call: tuple) -> None:
    """With the GIL let go, two threads' C solves of one structure run at the same time, each on
    a workspace and an evaluator of its own: every result is that of the solve alone."""
    solver, kw = quick_call
    c = _in_c(solver, evaluator="c")
    alone = c(**kw)
    outs: list[dict] = []

    def solve_some() -> None:
        mine = _in_c(solver, evaluator="c")
        outs.extend(mine(**kw) for _ in range(THREAD_SOLVES))

    threads = [threading.Thread(target=solve_some) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(outs) == 2 * THREAD_SOLVES
    for out in outs:
        _assert_bit_identical(out, alone)
