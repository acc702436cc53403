"""Child processes that never outlive the test run that started them.

A test that starts a long command (a sweep, a campaign, a server, a busy loop) and is then cut
short -- it fails, pytest is interrupted, or pytest itself is killed -- must not leave that
command running, re-parented to init, for hours. Two guards, both needed:

* every child starts in its own session (its own process group, as a Ctrl-C would reach it) and
  :func:`end_group` kills that whole group, workers included, in the test's teardown;
* on Linux the child asks the kernel for SIGTERM when its parent dies (``PR_SET_PDEATHSIG``):
  no teardown runs when pytest is killed, and the commands' own SIGTERM path then reaps their
  workers.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

# prctl(2) option: the signal the calling process gets when its parent thread exits.
PR_SET_PDEATHSIG = 1
# Seconds to wait for a killed group's leader to be reaped.
REAP_TIMEOUT_S = 30.0


def _terminated_with(parent_pid: int) -> Callable[[], None]:
    """A ``preexec_fn``: SIGTERM to this child when ``parent_pid`` ends (Linux only)."""

    def preexec() -> None:
        if not sys.platform.startswith("linux"):
            return
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
        if os.getppid() != parent_pid:  # the parent died before the request: end now
            os._exit(1)

    return preexec


def start_group(cmd: Sequence[str], **popen_kwargs: Any) -> subprocess.Popen[Any]:
    """``subprocess.Popen(cmd)`` in a new session, terminated when this process ends."""
    return subprocess.Popen(
        list(cmd),
        start_new_session=True,
        preexec_fn=_terminated_with(os.getpid()),
        **popen_kwargs,
    )


def end_group(proc: subprocess.Popen[Any]) -> None:
    """Kill ``proc``'s process group (it leads it: :func:`start_group`), then reap ``proc``.

    Only while ``proc`` is not reaped: until then its PID, the group's id, cannot belong to
    anyone else; once reaped, the id may be reused by a stranger's group.
    """
    if proc.returncode is None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=REAP_TIMEOUT_S)
    for stream in (proc.stdin, proc.stdout, proc.stderr):
        if stream is not None:
            stream.close()


def descendants(pid: int) -> list[int]:
    """Process ids below ``pid``, read from /proc (no new dependency)."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            ppid = int(stat.rpartition(")")[2].split()[1])
            children.setdefault(ppid, []).append(int(entry))
    out, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


def alive(pids: list[int]) -> list[int]:
    """Those of ``pids`` still running (a zombie awaiting its reaper counts as gone)."""
    running = []
    for pid in pids:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0]
        except OSError:
            continue
        if state != "Z":
            running.append(pid)
    return running
