"""Reading an input file safely: a regular file of bounded size, read once (docs/reliability.md).

A FIFO would block forever, ``/dev/zero`` would fill memory, a multi-gigabyte "scenario" would take
minutes to be rejected: each is refused before it is read, with one line naming the file.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from starship_mj.errors import ScenarioError

# Size limits of the files a user hands in (far above any real one).
MAX_SCENARIO_BYTES = 1 << 20  # a scenario TOML: 1 MiB
MAX_TABLE_BYTES = 8 << 20  # an aerodynamic coefficient CSV: 8 MiB


def read_regular_file(path: str | Path, max_bytes: int, what: str) -> bytes:
    """The bytes of ``path`` if it is a regular file of at most ``max_bytes`` bytes.

    Raises
    ------
    ScenarioError
        Missing or unreadable, not a regular file (folder, FIFO, device), or too large; the
        message starts with ``what``.
    """
    path = Path(path)
    try:
        # O_NONBLOCK: opening a FIFO must not wait for a writer; fstat then says what it is.
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as exc:
        raise ScenarioError(f"{what}: cannot read ({exc.strerror})") from None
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
        except OSError as exc:
            raise ScenarioError(f"{what}: cannot read ({exc.strerror})") from None
    if len(data) > max_bytes:  # it grew while we looked
        raise ScenarioError(f"{what}: larger than the limit of {max_bytes} bytes")
    return data
