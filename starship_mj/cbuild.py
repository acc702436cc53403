"""Compile C once, cache the shared library on disk by the content of what built it.

The one compile-and-cache core of the project: the flights' native callback
(``starship_mj/sim/native.py``), the navigation filter's compiled step (``world/ekf.py``) and the
solver's compiled derivatives (``optimize/compiled.py``) all build through :func:`build`.

- **Content-hashed.** The library's name carries the sha256 of the source, the flags, the link
  arguments, the compiler's path, the machine's architecture (a home shared by a cluster's
  machines) and the caller's extra key (a library version, say). Equal sources share one
  library across processes and sessions; any change builds a new one.
- **Atomic.** The compiler writes a temporary file in the cache folder, which is flushed to the
  disk, then ``os.replace`` renames it: a concurrent build in another worker never leaves half
  a library, two workers building the same text at once both end with the same complete file,
  and a crash never leaves the name on an empty file. A cached file that is not a whole shared
  library anyway (cut short: a truncated copy of the cache) is compiled again over it.
- **The environment's failure.** No compiler, or a compiler that fails, raises
  :class:`~starship_mj.errors.EnvironmentFailure` (exit 6) with the compiler's last line.
- **IEEE order.** :data:`CFLAGS` forbid fast-math and FMA contraction, so compiled code does
  each floating-point operation of its source, in order: what makes the C paths bit-identical to
  their references (``docs/architecture.md``, "The native path").
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import platform
import shutil
import signal
import struct
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from starship_mj.errors import EnvironmentFailure

# -O2 without fast-math and without FMA contraction: IEEE operations in source order.
CFLAGS = ("-O2", "-shared", "-fPIC", "-std=c99", "-ffp-contract=off", "-fno-fast-math")
DIGEST_CHARS = 32  # of the sha256 in a library's name: collisions need 2^64 texts
# Set (to anything) to run no compiled code: flights fly the Python path, the filter its
# CasADi virtual machine (the references the compiled paths are tested against).
DISABLE_ENV = "STARSHIP_MJ_NO_NATIVE"


def disabled() -> bool:
    """True when :data:`DISABLE_ENV` asks this process to run no compiled code."""
    return bool(os.environ.get(DISABLE_ENV))


def can_compile() -> bool:
    """Whether compiled code may be built here: not :func:`disabled` and a compiler on PATH.
    For callers that prefer their reference to an environment failure (exit 6) for a speed-up."""
    if disabled():
        return False
    try:
        compiler()
    except EnvironmentFailure:
        return False
    return True


def cache_folder(env: str, name: str) -> Path:
    """``$env`` if set, else ``~/.cache/starship-mj/<name>``."""
    value = os.environ.get(env)
    return Path(value) if value else Path.home() / ".cache" / "starship-mj" / name


def compiler() -> str:
    """The C compiler's path: ``$CC`` (default ``cc``), else ``gcc``.

    Raises
    ------
    EnvironmentFailure
        When neither is on PATH.
    """
    found = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    if found is None:
        # The machine lacks a tool: its failure (exit 6), not the computation's.
        raise EnvironmentFailure("compiled C code needs a C compiler (cc or gcc) on PATH")
    return found


def build(
    source: str,
    stem: str,
    folder: Path,
    link: Sequence[str] = (),
    key: Sequence[str] = (),
    cflags: Sequence[str] = CFLAGS,
) -> Path:
    """The shared library of ``source``, compiled on first use and cached in ``folder``.

    Parameters
    ----------
    source
        The whole C file.
    stem
        Start of the library's file name (``<stem>-<digest>.so``).
    folder
        The cache folder (created when missing).
    link
        Arguments after the source file on the compiler's line (include paths, libraries).
    key
        Further strings the library depends on (a library's version), hashed with the rest.
    cflags
        The compiler's flags (hashed): :data:`CFLAGS` unless a caller measured better ones
        (keep ``-ffp-contract=off -fno-fast-math``: the IEEE order).

    Returns
    -------
    Path
        The library's path (it exists).
    """
    library = library_path(source, stem, folder, link, key, cflags)
    if not _whole(library):
        _compile(source, library, compiler(), link, cflags)
    return library


def library_path(
    source: str,
    stem: str,
    folder: Path,
    link: Sequence[str] = (),
    key: Sequence[str] = (),
    cflags: Sequence[str] = CFLAGS,
) -> Path:
    """Where :func:`build` keeps (or will keep) the library of these arguments; compiles nothing.

    Raises :class:`~starship_mj.errors.EnvironmentFailure` without a C compiler (its path is
    part of the key).
    """
    text = "\0".join((source, *cflags, *link, compiler(), platform.machine(), *key))
    digest = hashlib.sha256(text.encode()).hexdigest()[:DIGEST_CHARS]
    return folder / f"{stem}-{digest}.so"


# An ELF file's identification and where its header says the section table lies (the table
# is written last: a file cut short loses it). Offsets of e_shoff, e_shentsize, e_shnum.
_ELF_MAGIC = b"\x7fELF"
_ELF_TABLE = {1: (0x20, "I", 0x2E), 2: (0x28, "Q", 0x3A)}  # EI_CLASS: 32-bit, 64-bit


def _whole(library: Path) -> bool:
    """Whether the cached ``library`` exists and, on an ELF system, is a whole shared object:
    its section header table (at the end of the file) lies within the file. A file cut short
    would fail every later load (``ctypes`` raises; CasADi too), so it is built again."""
    try:
        with library.open("rb") as file:
            head, size = file.read(64), os.fstat(file.fileno()).st_size
    except OSError:  # missing or unreadable: built again (a failure there is the machine's)
        return False
    if not head.startswith(_ELF_MAGIC):
        return not sys.platform.startswith("linux")  # Mach-O, PE: not checked here
    layout = _ELF_TABLE.get(head[4])
    if layout is None or len(head) < 0x3E or head[5] not in (1, 2):
        return False
    at, offset_kind, sizes_at = layout
    order = "<" if head[5] == 1 else ">"
    (table,) = struct.unpack_from(order + offset_kind, head, at)
    entry, count = struct.unpack_from(order + "HH", head, sizes_at)
    return table + entry * count <= size  # (no table, e_shoff 0: nothing more to check)


def _compile(
    source: str, library: Path, cc: str, link: Sequence[str], cflags: Sequence[str]
) -> None:
    """Build ``source`` into ``library`` through a temporary file in the same folder.

    Any OS error on the way (the cache folder not a folder, not writable, full; the compiler
    not executable) is the machine's failure: :class:`EnvironmentFailure`, one line (exit 6).
    """
    try:
        library.parent.mkdir(parents=True, exist_ok=True)
        # (A pass killed mid-write may still be closing a file as the folder goes.)
        build_folder = tempfile.TemporaryDirectory(
            dir=library.parent, prefix=".build-", ignore_cleanup_errors=True
        )
        with build_folder as tmp:
            c_file, partial = Path(tmp) / f"{library.stem}.c", Path(tmp) / library.name
            c_file.write_text(source)
            returncode, stderr = _run_compiler(
                [cc, *cflags, str(c_file), "-o", str(partial), *link], tmp
            )
            if returncode != 0:
                said = stderr.strip().splitlines()
                detail = f": {said[-1]}" if said else ""
                raise EnvironmentFailure(
                    f"compiling {library.stem} with {cc} failed (exit {returncode}){detail}"
                )
            with partial.open("rb") as built:  # on the disk before the name points at it
                os.fsync(built.fileno())
            os.replace(partial, library)  # atomic: no reader ever sees half a library
    except OSError as exc:
        where = f" ({exc.filename})" if exc.filename else ""
        raise EnvironmentFailure(
            f"cannot build {library.name} in {library.parent}: {exc.strerror or exc}{where}"
        ) from exc


# The signals that end a command (SIGINT, SIGTERM): held back while the compiler is spawned, so
# that its process id is known before a handler can raise; in the compiler itself they, and
# what Python ignores (SIGPIPE, SIGXFSZ), are the defaults again.
_HELD = (signal.SIGINT, signal.SIGTERM)
_DEFAULTS = (*_HELD, signal.SIGPIPE, signal.SIGXFSZ)


def _run_compiler(command: list[str], tmp: str) -> tuple[int, str]:
    """Run the compiler in a process group of its own, its temporary files in ``tmp`` (the
    build folder): ``(exit status, what it wrote on stderr)``.

    Interrupted (SIGINT or SIGTERM raising here), the whole group is killed and reaped before
    the exception goes on. gcc's driver removes its passes' temporaries only when the signal
    reaches it itself, and ``kill`` (or a scheduler) signals this process alone, which left
    ``cc1`` compiling on and its ``/tmp/cc*.s`` behind. Its temporaries now live in the build
    folder, which goes with the exception. ``posix_spawn`` with the signals held back in this
    thread: a signal during the spawn is raised once the process id is known
    (``subprocess.Popen`` raised it while still waiting for the exec, and the compiler ran on).
    One window is left: a signal the kernel gives another thread has its Python handler run here
    at once, and one at the very end of the spawn call (microseconds) loses the id.
    """
    said = os.path.join(tmp, "compiler.stderr")
    actions = [
        (os.POSIX_SPAWN_OPEN, 0, os.devnull, os.O_RDONLY, 0),
        (os.POSIX_SPAWN_OPEN, 1, os.devnull, os.O_WRONLY, 0),
        (os.POSIX_SPAWN_OPEN, 2, said, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600),
    ]
    pid = 0
    try:
        held = signal.pthread_sigmask(signal.SIG_BLOCK, _HELD)
        try:
            pid = os.posix_spawn(
                command[0],
                command,
                {**os.environ, "TMPDIR": tmp},
                file_actions=actions,
                setpgroup=0,  # its own group, led by the compiler: killpg(pid) ends every pass
                setsigmask=(),
                setsigdef=_DEFAULTS,
            )
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, held)
        _, status = os.waitpid(pid, 0)
    except BaseException:
        if pid:
            with contextlib.suppress(ProcessLookupError):  # (the group has ended already)
                os.killpg(pid, signal.SIGKILL)
            with contextlib.suppress(ChildProcessError):
                os.waitpid(pid, 0)
        raise
    with open(said, errors="replace") as stderr:
        return os.waitstatus_to_exitcode(status), stderr.read()


def casadi_source(function: Any) -> str:
    """The C text of a ``casadi.Function`` (``casadi.CodeGenerator``, no header)."""
    import casadi as ca

    generator = ca.CodeGenerator(f"{function.name()}.c", {"with_header": False})
    generator.add(function)
    return str(generator.dump())


def casadi_external(function: Any, folder: Path) -> Any:
    """``function`` compiled to C, as a ``casadi.external`` of the same name, inputs and outputs.

    The generated text is the cache key, so equal graphs (same constants) share one library.
    """
    import casadi as ca

    library = build(casadi_source(function), function.name(), folder, link=("-lm",))
    return ca.external(function.name(), str(library))
