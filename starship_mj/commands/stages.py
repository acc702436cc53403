"""Running the stages of ``starship-mj run``: one after another in this process, or two at a time
in child processes.

After the solve, every stage reads only the solution folder and publishes its own files
(:func:`starship_mj.outputs.publish` takes the folder's lock for each manifest update), and most
of them (verify, the replays, the plots, the video) keep one core busy: on a machine with two
cores two stages at a time finish sooner and write the same files (docs/run.md). Each child runs its stage exactly as the subcommand would; its output is collected and
printed when it ends, so the two stages' lines do not interleave.
"""

from __future__ import annotations

import argparse
import multiprocessing
import multiprocessing.connection
import os
import signal
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass
from typing import IO, Any

from starship_mj import interrupts
from starship_mj.errors import Interrupted, StarshipError

# A stopped child (SIGTERM: it cleans up like an interrupted command) must be gone within this
# time (s), else it is killed.
STOP_WITHIN_S = 15.0
# Subcommands that start a worker pool of their own (one process per core): such a stage runs
# alone, so that it does not compete with another for the cores it already fills.
POOLED_COMMANDS = ("montecarlo", "envelope")


@dataclass
class StageResult:
    """One stage's name, its wall time (s) and ``"ok"``, an exit code or ``"FAILED: ..."``."""

    name: str
    seconds: float
    status: str


Stage = tuple[str, list[str]]  # (name shown, the subcommand's argv)


def run_in_order(
    stages: list[Stage], parser: argparse.ArgumentParser, first: int, total: int,
    results: list[StageResult],
) -> int:  # fmt: skip
    """Run ``stages`` here, one after another (numbered from ``first`` of ``total``); append their
    results. Returns 0, or the first non-zero exit code (the rest are not run); a stage's
    :class:`StarshipError` is re-raised after its result is recorded."""
    for i, (name, argv) in enumerate(stages, start=first):
        print(f"\n[{i}/{total}] {name}: starship-mj {' '.join(argv)}", flush=True)
        stage_args = parser.parse_args(argv)
        t0 = time.perf_counter()
        try:
            code = int(stage_args.handler(stage_args))
        except StarshipError as exc:
            results.append(StageResult(name, time.perf_counter() - t0, f"FAILED: {exc}"))
            raise
        results.append(StageResult(name, time.perf_counter() - t0, _status(code)))
        if code != 0:
            return code
    return 0


@dataclass
class _Child:
    number: int
    name: str
    argv: list[str]
    process: Any  # multiprocessing.Process
    outcome: Any  # the receiving end of its result pipe
    log: IO[bytes]  # its stdout and stderr (an unlinked temporary file)


def run_two_at_a_time(
    stages: list[Stage], parser: argparse.ArgumentParser, first: int, total: int,
    results: list[StageResult], slots: int = 2,
) -> int:  # fmt: skip
    """Run ``stages`` in child processes, at most ``slots`` at once: whenever slots are free, the
    first waiting stage that fits starts (one of :data:`POOLED_COMMANDS` needs them all), but
    never before a ``solve`` listed before it has finished.

    Returns and raises as :func:`run_in_order`; after a failure no further stage starts and the
    running ones finish (what they write is valid). An interrupt stops the children (SIGTERM:
    each cleans up as an interrupted command does) and is re-raised.
    """
    context = multiprocessing.get_context("fork")  # the children share the parsed parser
    pending = list(enumerate(stages, start=first))
    running: dict[int, _Child] = {}
    done: dict[int, StageResult] = {}
    code, failure = 0, None
    try:
        while running or (pending and failure is None and code == 0):
            while failure is None and code == 0:
                k = _next_to_start(pending, list(running.values()), slots)
                if k is None:
                    break
                i, (name, argv) = pending.pop(k)
                print(f"\n[{i}/{total}] {name}: starship-mj {' '.join(argv)} (started)", flush=True)
                child = _start(context, parser, i, name, argv)
                running[child.process.sentinel] = child
            for sentinel in multiprocessing.connection.wait(list(running)):
                assert isinstance(sentinel, int)  # what was waited on: process sentinels
                child = running.pop(sentinel)
                result, stage_code, error = _finish(child, total)
                done[child.number] = result
                interrupts.check()
                if isinstance(error, Interrupted):
                    raise error  # a child interrupted alone: the whole run stops as one
                failure = failure or error
                code = code or stage_code
    except BaseException:
        _stop(list(running.values()))
        raise
    finally:
        results.extend(done[i] for i in sorted(done))  # in the stages' order, as run_in_order
    if failure is not None:
        raise failure
    return code


def _next_to_start(
    pending: list[tuple[int, Stage]], running: list[_Child], slots: int
) -> int | None:
    """The index in ``pending`` of the first stage that may start now, None if none may.

    It must fit in the free slots, and no ``solve`` before it may be unfinished: what follows a
    solve reads the folder it writes (``run``'s guidance comparison solves a second folder).
    """
    free = slots - sum(_needs(c.argv, slots) for c in running)
    solving = any(c.argv[0] == "solve" for c in running)
    for k, (_, (_, argv)) in enumerate(pending):
        if solving:
            return None
        if _needs(argv, slots) <= free:
            return k
        solving = argv[0] == "solve"
    return None


def _needs(argv: list[str], slots: int) -> int:
    """The slots a stage takes: all of them for a stage with its own worker pool, else one."""
    return slots if argv[0] in POOLED_COMMANDS else 1


def _status(code: int) -> str:
    return "ok" if code == 0 else str(code)


def _start(
    context: Any, parser: argparse.ArgumentParser, i: int, name: str, argv: list[str]
) -> _Child:
    log = tempfile.TemporaryFile()  # unlinked at once: nothing is left behind, even on SIGKILL
    receive, send = context.Pipe(duplex=False)
    sys.stdout.flush()
    sys.stderr.flush()
    process = context.Process(
        target=_child_main, args=(parser, argv, log.fileno(), send, os.getpid())
    )
    process.start()
    send.close()
    return _Child(i, name, argv, process, receive, log)


def _child_main(
    parser: argparse.ArgumentParser, argv: list[str], log_fd: int, send: Any, parent_pid: int
) -> None:
    """A child's whole life: the stage with its output in ``log_fd``, the outcome sent back as
    ``(exit code, seconds, error or None)``. It stops as if interrupted (SIGTERM) when the run
    that started it dies (:func:`~starship_mj.interrupts.watch_parent`)."""
    interrupts.adopt()
    interrupts.watch_parent(parent_pid)
    os.dup2(log_fd, 1)
    os.dup2(log_fd, 2)
    t0 = time.perf_counter()
    error: BaseException | None = None
    code = 1
    try:
        stage_args = parser.parse_args(argv)
        code = int(stage_args.handler(stage_args))
        interrupts.check()
    except (StarshipError, Interrupted) as exc:
        error = exc
    except BaseException:  # a bug: its traceback goes into the stage's output
        traceback.print_exc()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
    send.send((code, time.perf_counter() - t0, error))
    send.close()


def _finish(child: _Child, total: int) -> tuple[StageResult, int, BaseException | None]:
    """Reap a child that ended and print its output; its result, exit code and error."""
    child.process.join()
    code, seconds, error = 1, 0.0, None
    if child.outcome.poll():
        code, seconds, error = child.outcome.recv()
    child.outcome.close()
    child.log.seek(0)
    text = child.log.read().decode("utf-8", "replace")
    child.log.close()
    print(f"\n[{child.number}/{total}] {child.name}: done ({seconds:.2f} s)", flush=True)
    print(_last_of_each_line(text), end="", flush=True)
    if child.process.exitcode != 0 and error is None and code == 0:
        code = 1  # killed, or died before it could answer
    if error is not None:
        return StageResult(child.name, seconds, f"FAILED: {error}"), 0, error
    return StageResult(child.name, seconds, _status(code)), code, None


def _last_of_each_line(text: str) -> str:
    """Progress bars redraw a line with carriage returns; keep what each line ended as."""
    lines = [line.rstrip("\r").rsplit("\r", 1)[-1] for line in text.split("\n")]
    return "".join(line + "\n" for line in lines if line.strip())


def _stop(children: list[_Child]) -> None:
    """End the children still running (SIGTERM: their stages clean up) and reap them."""
    for child in children:
        if child.process.is_alive():
            os.kill(child.process.pid, signal.SIGTERM)
    for child in children:
        child.process.join(STOP_WITHIN_S)
        if child.process.is_alive():
            child.process.kill()
            child.process.join()
        child.log.close()
        child.outcome.close()
