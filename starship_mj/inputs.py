"""Reading an input file safely: a regular file of bounded size, read once (docs/reliability.md).

A FIFO would block forever, ``/dev/zero`` would fill memory, a multi-gigabyte "scenario" would take
minutes to be rejected: each is refused before it is read, with one line naming the file.
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path

from starship_mj.errors import EnvironmentFailure, ScenarioError, environment_fault

# Size limits of the files a user hands in (far above any real one).
MAX_SCENARIO_BYTES = 1 << 20  # a scenario TOML: 1 MiB
MAX_TABLE_BYTES = 8 << 20  # an aerodynamic coefficient CSV: 8 MiB
# Why a path cannot be opened or read that is the path's own fault (the user's: exit 2): it is
# missing, not a file, not ours to read. Any other failure (EIO, ENOMEM, EMFILE, ...) is the
# machine's (exit 6, docs/reliability.md).
USERS_ERRNOS = frozenset(
    {
        errno.ENOENT,
        errno.ENOTDIR,
        errno.EISDIR,
        errno.EACCES,
        errno.EPERM,
        errno.ELOOP,
        errno.ENAMETOOLONG,
        errno.ENXIO,
    }
)


def read_regular_file(path: str | Path, max_bytes: int, what: str) -> bytes:
    """The bytes of ``path`` if it is a regular file of at most ``max_bytes`` bytes.

    Raises
    ------
    ScenarioError
        Missing or unreadable, not a regular file (folder, FIFO, device), or too large; the
        message starts with ``what``.
    EnvironmentFailure
        The machine failed the read (an I/O error, memory or file descriptors running out).
    """
    path = Path(path)
    try:
        # O_NONBLOCK: opening a FIFO must not wait for a writer; fstat then says what it is.
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as exc:
        raise _unreadable(exc, what) from None
    info = os.fstat(fd)
    if not stat.S_ISREG(info.st_mode):
        os.close(fd)
        raise ScenarioError(f"{what}: not a regular file")
    if info.st_size > max_bytes:
        os.close(fd)
        raise ScenarioError(
            f"{what}: {info.st_size} bytes, larger than the limit of {max_bytes} bytes"
        )
    with os.fdopen(fd, "rb") as fh:
        try:
            data = fh.read(max_bytes + 1)
        except (OSError, MemoryError) as exc:
            raise _unreadable(exc, what) from None
    if len(data) > max_bytes:  # it grew while we looked
        raise ScenarioError(f"{what}: larger than the limit of {max_bytes} bytes")
    return data


def _unreadable(exc: OSError | MemoryError, what: str) -> ScenarioError | EnvironmentFailure:
    """The user's error for a path that is wrong (:data:`USERS_ERRNOS`), else the machine's."""
    if isinstance(exc, OSError) and exc.errno in USERS_ERRNOS:
        return ScenarioError(f"{what}: cannot read ({exc.strerror})")
    fault = environment_fault(exc, f"reading {what}")
    assert fault is not None  # OSError and MemoryError are environment faults
    return fault
