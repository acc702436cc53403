"""SIGINT and SIGTERM as one typed exception, :class:`~starship_mj.errors.Interrupted`.

Why a handler of our own for both signals (docs/reliability.md): CasADi polls Python's signal
handlers while IPOPT runs and *swallows* the exception a handler raises -- the solve returns
``NonIpopt_Exception_Thrown`` as if it had failed, and a caller would try the next initial guess.
The handler therefore also records the signal, and :func:`check` (called after every solver run
and every flight) re-raises it. SIGTERM gets the same path as SIGINT, so the same cleanup runs
(pool workers reaped, staging folders removed). Only the first signal raises: a second one during
that cleanup must not cut it short.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

from starship_mj.errors import Interrupted

SIGNALS = (signal.SIGINT, signal.SIGTERM)
_received: int | None = None
# The process whose signals the handler turns into Interrupted (set by handled() and adopt()).
_owner_pid: int | None = None


def _handler(signum: int, frame: FrameType | None) -> None:
    global _received
    if os.getpid() != _owner_pid:
        _default_action(signum)
        return
    first = _received is None
    _received = signum
    if first:
        raise Interrupted(signum)


def _default_action(signum: int) -> None:
    """What a forked child that has not taken the command's signals over does with one.

    A fork inherits the handler: a pool worker between its fork and its initializer (where
    :func:`worker_init` sets its own dispositions) is not the command, and the SIGTERM a broken
    pool sends all its workers must end it as the default would, not raise the command's
    :class:`Interrupted` inside the initializer (a traceback on the command's stderr). SIGINT is
    ignored there, as :func:`worker_init` does: the parent stops the pool.
    """
    if signum == signal.SIGTERM:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        os.kill(os.getpid(), signal.SIGTERM)


def adopt() -> None:
    """Make this forked child's inherited handler its own: SIGINT/SIGTERM raise
    :class:`Interrupted` here too (a ``run`` stage, which cleans up like the command it is)."""
    global _owner_pid, _received
    _owner_pid = os.getpid()
    _received = None


@contextmanager
def handled() -> Iterator[None]:
    """Within the block, SIGINT and SIGTERM raise :class:`Interrupted`; the handlers in place
    before come back afterwards (main thread only; elsewhere the block runs unchanged)."""
    global _received, _owner_pid
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _received = None
    _owner_pid = os.getpid()
    previous = {sig: signal.signal(sig, _handler) for sig in SIGNALS}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def received() -> int | None:
    """The signal number received in the current :func:`handled` block, or None."""
    return _received


def check() -> None:
    """Raise :class:`Interrupted` if a signal arrived (even one a C library swallowed)."""
    if _received is not None:
        raise Interrupted(_received)


@contextmanager
def deferred() -> Iterator[None]:
    """Hold SIGINT/SIGTERM back for a short block that must finish (publishing a file set); a
    signal that arrived meanwhile is delivered, and raises, when the block ends."""
    old = signal.pthread_sigmask(signal.SIG_BLOCK, SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


# How often a child checks that its parent lives (s): one whose parent was SIGKILLed (no clean-up
# ran, nothing reaps it) ends within about this time.
PARENT_POLL_S = 0.2
# After its SIGTERM to itself, the time an orphan has for its own clean-up (s) before it exits.
ORPHAN_GRACE_S = 15.0


def watch_parent(parent_pid: int | None = None) -> None:
    """End this process once its parent is gone: SIGTERM to itself, as if the parent had stopped it.

    A thread polls ``os.getppid()`` every :data:`PARENT_POLL_S` and, once the process has been
    re-parented (the parent died, even by SIGKILL), sends this process SIGTERM, so it takes its own
    SIGTERM path: a pool worker dies at once, a ``run`` stage cleans up like an interrupted
    command. If that has not ended it within :data:`ORPHAN_GRACE_S`, it exits. Not the kernel's
    ``PR_SET_PDEATHSIG``, which fires when the *thread* that forked the child ends: the viewer
    starts its pools from request threads (docs/reliability.md, "Orphans").

    Parameters
    ----------
    parent_pid : int, optional
        The process that started this one. When it is the parent (a fork or spawn start) it is
        compared at once, so a parent that died before the watch started is seen. When it lives
        but is not the parent, this process was started through a forkserver (Python 3.14's
        default start method on Linux): it then ends when either the forkserver (which exits
        with the process that started it) or ``parent_pid`` is gone. None: the current parent
        (the viewer's forkserver worker).
    """
    first = os.getppid()
    parent = first if parent_pid is None else int(parent_pid)

    def parent_lives() -> bool:
        if os.getppid() != first:  # re-parented: whoever started this process is gone
            return False
        return parent == first or _exists(parent)

    def watch() -> None:
        while parent_lives():
            time.sleep(PARENT_POLL_S)
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(ORPHAN_GRACE_S)
        os._exit(128 + signal.SIGTERM)

    threading.Thread(target=watch, name="starship-mj-parent-watch", daemon=True).start()


def _exists(pid: int) -> bool:
    """Whether process ``pid`` exists (signal 0 checks without sending anything)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: it exists
        return True
    return True


def worker_init(parent_pid: int | None = None) -> None:
    """Initializer of local pool workers: the parent owns interrupts, and its death ends them.

    SIGINT (a Ctrl-C reaches the whole process group) is ignored: the parent stops the pool.
    SIGTERM is the default (die at once), which is how the parent reaps its workers, and how a
    worker whose parent was killed ends (:func:`watch_parent`, given ``parent_pid``).
    """
    global _received
    _received = None
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    watch_parent(parent_pid)
