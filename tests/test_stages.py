"""``run``'s stages two at a time (starship_mj/commands/stages.py): they overlap, publish into one
folder without losing a manifest entry, report in their own order, stop at a failure and are
reaped on an interrupt. Tiny stand-in stages, so the file takes seconds."""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from child_processes import alive, descendants

from starship_mj import interrupts
from starship_mj.commands.stages import StageResult, run_in_order, run_two_at_a_time
from starship_mj.errors import Interrupted, ScenarioError
from starship_mj.outputs import MANIFEST, STAGING_PREFIX, publish, read_manifest

# How long a stand-in stage works (s): long enough that two started together overlap.
STAGE_S = 0.5
# Publishes per stand-in stage in the manifest race: each one a read-modify-write of the manifest.
PUBLISHES = 15


# How long a stand-in stage waits to meet another one (s): two stages run at once meet within
# a process start; run one after the other, the first would wait for ever.
MEET_TIMEOUT_S = 60.0


def _meet(args: argparse.Namespace) -> None:
    """Mark this stage started (in ``args.marks``) and, with ``--meet NAME``, wait until stage
    NAME has started too: a stage that returns met the other one while both ran, whatever the
    machine's load made of their start times."""
    if args.marks is None:
        return
    (args.marks / f"{args.name}.started").touch()
    if args.meet:
        end = time.monotonic() + MEET_TIMEOUT_S
        while not (args.marks / f"{args.meet}.started").exists():
            if time.monotonic() > end:
                raise ScenarioError(f"{args.name}: {args.meet} never started beside it")
            time.sleep(0.01)


def _write(args: argparse.Namespace) -> int:
    """A stage that publishes ``args.count`` files, one set at a time, and records when it ran."""
    start = time.time()
    _meet(args)
    for k in range(args.count):
        with publish(args.folder, f"{args.name}-{k}") as staging:
            (staging / f"{args.name}-{k}.txt").write_text("x")
    time.sleep(args.sleep)
    with publish(args.folder, args.name) as staging:
        (staging / f"{args.name}.json").write_text(json.dumps([start, time.time()]))
    print(f"{args.name}: wrote")
    return args.code


def _fail(args: argparse.Namespace) -> int:
    raise ScenarioError(f"{args.name}: refused")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(required=True)
    # "montecarlo" stands for a stage with a worker pool of its own (it runs alone), "solve" for
    # one whose folder the later stages read.
    commands = (("write", _write), ("fail", _fail), ("montecarlo", _write), ("solve", _write))
    for name, handler in commands:
        p = sub.add_parser(name)
        p.add_argument("folder", type=Path)
        p.add_argument("name")
        p.add_argument("--sleep", type=float, default=STAGE_S)
        p.add_argument("--count", type=int, default=0)
        p.add_argument("--code", type=int, default=0)
        p.add_argument("--marks", type=Path, default=None)  # folder of the start marks (_meet)
        p.add_argument("--meet", default="")
        p.set_defaults(handler=handler)
    return parser


def _span(folder: Path, name: str) -> tuple[float, float]:
    start, end = json.loads((folder / f"{name}.json").read_text())
    return start, end


def _stage(command: str, folder: Path, name: str, *extra: str) -> tuple[str, list[str]]:
    return name, [command, str(folder), name, *extra]


def _marks(tmp_path: Path) -> tuple[Path, list[str]]:
    """The stage folder and the start marks' folder beside it (``--marks``)."""
    folder, marks = tmp_path / "out", tmp_path / "marks"
    folder.mkdir()
    marks.mkdir()
    return folder, ["--marks", str(marks)]


def test_two_stages_run_at_once_and_report_in_their_order(tmp_path):
    folder, marks = _marks(tmp_path)
    stages = [_stage("write", folder, "a", *marks, "--meet", "b"),
              _stage("write", folder, "b", *marks, "--meet", "a"),
              _stage("write", folder, "c", *marks)]  # fmt: skip
    results: list[StageResult] = []
    assert run_two_at_a_time(stages, _parser(), 2, 4, results) == 0
    assert [r.name for r in results] == ["a", "b", "c"]
    assert all(r.status == "ok" and r.seconds >= STAGE_S for r in results)
    (a0, a1), (b0, b1), (c0, _) = (_span(folder, n) for n in ("a", "b", "c"))
    # a and b ran at the same time (each met the other: the point, their overlap is the time
    # saved), and c only once one of them had ended (two at a time, not three). Read from the
    # stages' own clocks and marks: a loaded machine's process starts move the times, not these.
    assert a0 < b1 and b0 < a1
    assert c0 >= min(a1, b1)
    files = read_manifest(folder)["files"]  # type: ignore[index]
    assert {"a.json", "b.json", "c.json"} <= set(files)


def test_a_stage_with_its_own_worker_pool_runs_alone(tmp_path):
    folder, marks = _marks(tmp_path)
    stages = [_stage("write", folder, "a", *marks, "--meet", "b"),
              _stage("montecarlo", folder, "pool"),
              _stage("write", folder, "b", *marks, "--meet", "a")]  # fmt: skip
    results: list[StageResult] = []
    assert run_two_at_a_time(stages, _parser(), 1, 3, results) == 0
    assert [r.name for r in results] == ["a", "pool", "b"]  # reported in the stages' order
    (a0, a1), (p0, p1), (b0, b1) = (_span(folder, n) for n in ("a", "pool", "b"))
    assert a0 < b1 and b0 < a1  # b went ahead beside a while the pool stage waited ...
    assert p0 >= max(a1, b1)  # ... for both slots


def test_the_stages_after_a_solve_wait_for_it(tmp_path):
    folder, marks = _marks(tmp_path)
    stages = [_stage("write", folder, "a", "--sleep", "0.2", *marks, "--meet", "s"),
              _stage("solve", folder, "s", "--sleep", "1.5", *marks),
              _stage("write", folder, "after", "--sleep", "0")]  # fmt: skip
    assert run_two_at_a_time(stages, _parser(), 1, 3, []) == 0
    (a0, a1), (s0, s1), (t0, _) = (_span(folder, n) for n in ("a", "s", "after"))
    assert s0 < a1  # the solve went beside the stage before it ...
    assert t0 >= s1  # ... and the one after waited for it, though a slot was free from a1 on


def test_concurrent_publishes_lose_no_manifest_entry(tmp_path):
    stages = [_stage("write", tmp_path, n, "--sleep", "0", "--count", str(PUBLISHES)) for n in "pq"]
    assert run_two_at_a_time(stages, _parser(), 1, 2, []) == 0
    files = read_manifest(tmp_path)["files"]  # type: ignore[index]
    expected = {f"{n}-{k}.txt" for n in "pq" for k in range(PUBLISHES)} | {"p.json", "q.json"}
    assert set(files) == expected
    assert {p.name for p in tmp_path.iterdir()} == expected | {MANIFEST}


def test_a_failing_stage_stops_the_later_ones_and_keeps_what_the_others_wrote(tmp_path):
    stages = [
        _stage("fail", tmp_path, "bad"),
        _stage("write", tmp_path, "running"),
        _stage("write", tmp_path, "never"),
    ]
    results: list[StageResult] = []
    with pytest.raises(ScenarioError, match="bad: refused"):
        run_two_at_a_time(stages, _parser(), 2, 4, results)
    assert [(r.name, r.status) for r in results] == [
        ("bad", "FAILED: bad: refused"),
        ("running", "ok"),
    ]
    assert (tmp_path / "running.json").exists() and not (tmp_path / "never.json").exists()


def test_an_exit_code_stops_the_later_stages_as_in_order_does(tmp_path):
    for runner in (run_in_order, run_two_at_a_time):
        folder = tmp_path / runner.__name__
        folder.mkdir()
        stages = [_stage("write", folder, "three", "--code", "3", "--sleep", "0"),
                  _stage("write", folder, "later", "--sleep", "1")]  # fmt: skip
        if runner is run_two_at_a_time:
            stages.append(_stage("write", folder, "never"))
        assert runner(stages, _parser(), 1, 3, []) == 3
        assert not (folder / "never.json").exists()


def test_an_interrupt_stops_and_reaps_the_children_and_leaves_no_staging(tmp_path, monkeypatch):
    # The signal stays recorded after the block (a command ends there); the tests after this one
    # must not inherit it: monkeypatch puts the "no signal" state back at teardown.
    monkeypatch.setattr(interrupts, "_received", None)
    stages = [_stage("write", tmp_path, n, "--sleep", "30") for n in ("x", "y", "z")]
    results: list[StageResult] = []
    timer = threading.Timer(1.0, os.kill, (os.getpid(), signal.SIGTERM))
    t0 = time.perf_counter()
    with interrupts.handled():
        timer.start()
        with pytest.raises(Interrupted):
            run_two_at_a_time(stages, _parser(), 1, 3, results)
    assert time.perf_counter() - t0 < 20.0  # stopped, not waited for
    assert results == []  # neither running stage finished
    assert not any(p.name.startswith(STAGING_PREFIX) for p in tmp_path.iterdir())
    assert not any(p.suffix == ".json" and p.name != MANIFEST for p in tmp_path.iterdir())


def test_a_child_interrupted_alone_stops_the_run_with_its_signal(tmp_path, monkeypatch):
    # A stage's process that gets SIGTERM by itself (a `kill` of that PID) ends as an
    # interrupted command: its Interrupted crosses the result pipe and the run stops with 143.
    monkeypatch.setattr(interrupts, "_received", None)
    folder, marks = _marks(tmp_path)
    stages = [_stage("write", folder, "x", "--sleep", "30", *marks)]

    def kill_the_child() -> None:
        started = tmp_path / "marks" / "x.started"  # the stage runs: the command's signals are its
        end = time.monotonic() + MEET_TIMEOUT_S
        while time.monotonic() < end:
            children = multiprocessing.active_children()
            if children and started.exists():
                os.kill(children[0].pid, signal.SIGTERM)
                return
            time.sleep(0.05)

    timer = threading.Thread(target=kill_the_child)
    t0 = time.perf_counter()
    with interrupts.handled():
        timer.start()
        with pytest.raises(Interrupted) as raised:
            run_two_at_a_time(stages, _parser(), 1, 1, [])
    timer.join()
    assert raised.value.exit_code == 128 + signal.SIGTERM
    assert time.perf_counter() - t0 < 20.0
    assert not any(p.name.startswith(STAGING_PREFIX) for p in folder.iterdir())


# A stage whose run was SIGKILLed must be gone within this time (s): it polls its parent every
# interrupts.PARENT_POLL_S = 0.2 s; the rest is slack for a loaded machine.
ORPHAN_GONE_S = 10.0


def _run_one_long_stage(folder: Path) -> None:
    """``run``'s part in a forked process: one stage that works for a minute."""
    with interrupts.handled():
        run_two_at_a_time([_stage("write", folder, "long", "--sleep", "60")], _parser(), 1, 1, [])


def test_a_stage_ends_when_its_run_is_killed(tmp_path):
    context = multiprocessing.get_context("fork")
    runner = context.Process(target=_run_one_long_stage, args=(tmp_path,))
    runner.start()
    deadline = time.monotonic() + ORPHAN_GONE_S
    while not (stages := alive(descendants(runner.pid))) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert len(stages) == 1
    runner.kill()  # SIGKILL: run's own clean-up never runs
    runner.join()
    deadline = time.monotonic() + ORPHAN_GONE_S
    while alive(stages) and time.monotonic() < deadline:
        time.sleep(0.05)
    left = alive(stages)
    for pid in left:  # a failure's orphan
        os.kill(pid, signal.SIGKILL)
    assert left == []


# A forked child that has not solved within this time (s) has hung (it takes ~0.5 s).
FORKED_CHILD_TIMEOUT_S = 60.0
# The same BLAS product in the child: threads may split the sums differently, so round-off only.
BLAS_ROUND_OFF = 1e-12


def _solve_in_child(scenario, a, send) -> None:  # type: ignore[no-untyped-def]
    import optimize

    send.send((optimize.solve(scenario).t_final_s, a @ a))
    send.close()


def forked_child_solves_and_multiplies(scenario, t_final_s: float) -> None:  # type: ignore[no-untyped-def]
    """Solve here, then fork a child (as commands/stages.py) that must solve to the same t_f and
    use BLAS again, where a fork hazard would hang or crash it."""
    import numpy as np

    import optimize

    assert optimize.solve(scenario).t_final_s == t_final_s  # CasADi and IPOPT run here first
    a = np.random.default_rng(0).normal(size=(300, 300))
    expected = a @ a  # BLAS busy in this process before the fork
    context = multiprocessing.get_context("fork")  # as commands/stages.py
    receive, send = context.Pipe(duplex=False)
    child = context.Process(target=_solve_in_child, args=(scenario, a, send))
    child.start()
    send.close()
    answered = receive.poll(FORKED_CHILD_TIMEOUT_S)  # read before joining: the pipe is finite
    if not answered:
        child.kill()
        child.join()
        pytest.fail(f"the forked child did not answer within {FORKED_CHILD_TIMEOUT_S:g} s")
    child_t_final_s, product = receive.recv()
    child.join(timeout=FORKED_CHILD_TIMEOUT_S)
    assert child.exitcode == 0
    assert child_t_final_s == t_final_s  # the same NLP, the same arithmetic
    np.testing.assert_allclose(product, expected, rtol=BLAS_ROUND_OFF)


def test_a_stage_forked_after_a_solve_still_solves_and_multiplies(seed_solution, seed_scenario):
    """``run`` forks its stages after its solve ran in the parent, with CasADi and IPOPT loaded
    and one BLAS thread per process (the CLI's rule; no OpenMP runtime: docs/run.md)."""
    forked_child_solves_and_multiplies(seed_scenario, seed_solution.t_final_s)


# The same check in a fresh interpreter whose OpenBLAS copies start worker threads (a user who
# set OPENBLAS_NUM_THREADS): those pools are alive at the fork.
FORK_WITH_BLAS_THREADS = """
import sys
sys.path.insert(0, sys.argv[1])
from test_stages import forked_child_solves_and_multiplies
from starship_mj.scenario import default_scenario
forked_child_solves_and_multiplies(default_scenario(), float(sys.argv[2]))
"""


def test_a_stage_forked_after_a_solve_with_blas_threads_still_solves(seed_solution):
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "2"}
    argv = [sys.executable, "-c", FORK_WITH_BLAS_THREADS, str(Path(__file__).parent),
            repr(seed_solution.t_final_s)]  # fmt: skip
    done = subprocess.run(argv, env=env, capture_output=True, text=True,
                          timeout=3 * FORKED_CHILD_TIMEOUT_S)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
