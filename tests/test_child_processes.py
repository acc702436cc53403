"""The tests' own child processes die with the test run (tests/child_processes.py)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from child_processes import end_group, start_group

# A process that was told to end must be gone within this time (s); it only has to exit.
GONE_WITHIN_S = 10.0
TESTS = str(Path(__file__).parent)


def _gone(pid: int) -> bool:
    """True when ``pid`` has ended (a zombie awaiting its reaper counts as gone)."""
    deadline = time.monotonic() + GONE_WITHIN_S
    while time.monotonic() < deadline:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0]
        except OSError:
            return True
        if state == "Z":
            return True
        time.sleep(0.02)
    return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_child_ends_when_the_process_that_started_it_is_killed():
    # A stand-in for pytest: it starts a sleeper through start_group, says its PID, and waits.
    parent_code = (
        "import sys, time\n"
        f"sys.path.insert(0, {TESTS!r})\n"
        "from child_processes import start_group\n"
        "child = start_group([sys.executable, '-c', 'import time; time.sleep(600)'])\n"
        "print(child.pid, flush=True)\n"
        "time.sleep(600)\n"
    )
    parent = subprocess.Popen(
        [sys.executable, "-c", parent_code], stdout=subprocess.PIPE, text=True
    )
    try:
        assert parent.stdout is not None
        child_pid = int(parent.stdout.readline())
        parent.kill()  # as a killed pytest: no teardown, no finally
        parent.wait(timeout=GONE_WITHIN_S)
        assert _gone(child_pid)
    finally:
        parent.kill()
        parent.wait(timeout=GONE_WITHIN_S)
        if parent.stdout is not None:
            parent.stdout.close()


def test_ending_a_group_ends_the_grandchildren_too():
    code = (
        "import subprocess, sys, time\n"
        "g = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(600)'])\n"
        "print(g.pid, flush=True)\n"
        "time.sleep(600)\n"
    )
    proc = start_group([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    grandchild = int(proc.stdout.readline())
    end_group(proc)
    assert proc.returncode == -signal.SIGKILL
    assert _gone(grandchild)
