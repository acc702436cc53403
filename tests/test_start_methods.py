"""Local pool workers under each multiprocessing start method (docs/reliability.md, "Orphans").

The campaign's pool takes the platform's default start method: ``fork`` on Linux up to Python
3.13, ``forkserver`` from 3.14, ``spawn`` on macOS. Under a forkserver the worker's parent is the
forkserver, not the process that made the pool: its parent watch must still let it work, and
still end it when that process is SIGKILLed.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
from child_processes import alive

from starship_mj import interrupts

# Limit for the child script (s): interpreter start, imports, a forkserver, two answers.
SCRIPT_TIMEOUT_S = 120.0
# A SIGKILLed parent's worker must be gone after this (s): each worker polls every
# interrupts.PARENT_POLL_S = 0.2 s; the rest is slack for a loaded machine.
ORPHAN_GONE_S = 10.0

# Makes a pool under the start method argv[1], prints the worker's pid twice, several parent
# polls apart (a worker whose watch misreads its parent has SIGTERMed itself by the second),
# then waits to be killed.
_SCRIPT = textwrap.dedent(
    f"""
    import multiprocessing, os, sys, time

    def main():
        multiprocessing.set_start_method(sys.argv[1], force=True)
        from starship_mj import montecarlo

        pool = montecarlo._new_pool(1)
        print(pool.submit(os.getpid).result(timeout=60), flush=True)
        time.sleep({5 * interrupts.PARENT_POLL_S})
        print(pool.submit(os.getpid).result(timeout=60), flush=True)
        time.sleep(600)

    if __name__ == "__main__":
        main()
    """
)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_pool_workers_work_and_end_with_their_parent_under_a_forkserver(tmp_path):
    # (fork, today's default on Linux: tests/test_faults.py, the SIGKILLed commands)
    method = "forkserver"
    script = tmp_path / "pool.py"
    script.write_text(_SCRIPT)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, str(script), method],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        start_new_session=True,
    )
    try:
        assert proc.stdout is not None
        deadline = time.monotonic() + SCRIPT_TIMEOUT_S
        answers = []
        while len(answers) < 2 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            answers.append(int(line))
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        assert len(answers) == 2 and answers[0] == answers[1]  # the same worker, still alive
        proc.kill()  # SIGKILL: no clean-up runs
        proc.wait(timeout=SCRIPT_TIMEOUT_S)
        gone_by = time.monotonic() + ORPHAN_GONE_S
        while alive(answers[:1]) and time.monotonic() < gone_by:
            time.sleep(0.05)
        assert alive(answers[:1]) == []
    finally:  # a failure's orphans (and the forkserver) keep the session's group id
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=SCRIPT_TIMEOUT_S)


# A forked child that has not ended within this time (s) after its SIGTERM has hung.
CHILD_END_S = 10.0

_EARLY_SIGTERM = textwrap.dedent(
    """
    import os, signal, sys, time
    from starship_mj import interrupts

    with interrupts.handled():
        pid = os.fork()
        if pid == 0:  # a pool worker before its initializer: SIGTERM arrives now
            if sys.argv[1] == "adopt":
                interrupts.adopt()
            try:
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep({wait})
            except BaseException as exc:
                print(type(exc).__name__, flush=True)
            os._exit(3)
        _, status = os.waitpid(pid, 0)
        print(os.waitstatus_to_exitcode(status), flush=True)
    """
)


@pytest.mark.parametrize("claim", ["fork", "adopt"])
def test_a_signal_before_a_fork_takes_it_over_is_the_default_action(claim):
    """The command's handler, inherited by a fork that has not adopted it (a pool worker before
    its initializer), ends the child as SIGTERM's default would: no Interrupted raised in it (the
    'Exception in initializer' traceback of a broken pool). A child that adopted it raises."""
    script = _EARLY_SIGTERM.format(wait=CHILD_END_S)
    out = subprocess.run(
        [sys.executable, "-c", script, claim],
        capture_output=True, text=True, timeout=CHILD_END_S + 30,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    if claim == "fork":
        assert out.stdout.split() == [str(-signal.SIGTERM)]
    else:
        assert out.stdout.split() == ["Interrupted", "3"]
    assert "Traceback" not in out.stderr
