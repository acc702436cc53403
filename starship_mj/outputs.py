"""An output folder as a set: the manifest, claiming a folder, publishing a stage's files.

Every folder the tool writes holds a manifest, :data:`MANIFEST`: which file each stage wrote and
the ``solution_id`` (a content hash of ``solution.npz``) of the solution they derive from. A stage
writes its files into a hidden staging folder beside their final place, then
:func:`publish` moves them in together, deletes the files of that stage (and of the stages it
invalidates) that the new set no longer has, and renames the updated manifest into place last;
signals are held back for those few renames. The tool deletes only files its manifest lists, and
refuses a non-empty folder that has none. See docs/reliability.md.
"""

from __future__ import annotations

import errno
import fcntl
import functools
import hashlib
import json
import os
import re
import shutil
import socket
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from starship_mj import interrupts
from starship_mj.errors import EnvironmentFailure, ScenarioError, SolutionFolderError

MANIFEST = ".starship-mj.json"
# The file whose content hash is the folder's solution_id.
SOLUTION_NPZ = "solution.npz"
MANIFEST_SCHEMA = 1
STAGING_PREFIX = ".starship-mj-staging-"
# A staging folder's name after the prefix: its owner, then mkdtemp's random part. The owner is
# <machine>.<pid>.<start>: a hash naming this host, kernel boot and PID namespace, the process id,
# and the process's start time (clock ticks after boot), so a reused PID is not the owner.
STAGING_OWNER = re.compile(r"([0-9a-f]{12})\.(\d+)\.(\d+)-[^/]*")
# The largest manifest read back (a few hundred entries are a few kB).
MAX_MANIFEST_BYTES = 1 << 20
# Stages whose files are inputs of a solution, not derived from it: a new solution keeps them.
INDEPENDENT_STAGES = ("scenario",)
# OS errors that are the environment's failure (exit 6), not a wrong path or a bug: the disk, its
# permissions, and the machine's limits (file descriptors, memory, processes: a pool that cannot
# fork its workers gets EAGAIN).
ENVIRONMENT_ERRNOS = frozenset(
    {
        *(errno.ENOSPC, errno.EROFS, errno.EDQUOT, errno.EACCES, errno.EPERM, errno.EIO),
        *(errno.EFBIG, errno.EMFILE, errno.ENFILE, errno.ENOMEM, errno.EAGAIN),
    }
)


def is_environment_error(exc: BaseException) -> bool:
    """True for an :class:`OSError` the machine caused (disk full, read-only, permissions)."""
    return isinstance(exc, OSError) and exc.errno in ENVIRONMENT_ERRNOS


def environment_failure(exc: OSError, doing: str) -> EnvironmentFailure:
    """The one-line exit-6 error for an OS error met while ``doing`` something."""
    where = f" ({exc.filename})" if exc.filename else ""
    return EnvironmentFailure(f"{doing}: {exc.strerror or exc}{where}")


@functools.cache
def _machine() -> str | None:
    """12 hex digits naming this host, boot and PID namespace; None where Linux's /proc is not
    there to tell (then no staging folder is ever provably stale)."""
    try:
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
        namespace = os.stat("/proc/self/ns/pid").st_ino
    except OSError:
        return None
    key = f"{socket.gethostname()}\0{boot}\0{namespace}"
    return hashlib.sha256(key.encode()).hexdigest()[:12]


def _started(pid: int) -> int | None:
    """The start time of process ``pid`` (clock ticks after boot); None if it is gone (a zombie
    is gone: it can write nothing more)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat.rpartition(")")[2].split()  # the name in parentheses may hold spaces
    return None if fields[0] in ("Z", "X") else int(fields[19])


def _staging_prefix() -> str:
    """The prefix of this process's staging folders: :data:`STAGING_PREFIX` plus its owner."""
    machine, pid = _machine(), os.getpid()
    started = _started(pid)
    if machine is None or started is None:
        return STAGING_PREFIX  # no owner recorded: never removed by remove_stale_staging
    return f"{STAGING_PREFIX}{machine}.{pid}.{started}-"


def _new_staging(folder: Path) -> Path:
    return Path(tempfile.mkdtemp(prefix=_staging_prefix(), dir=folder))


def remove_stale_staging(folder: str | Path) -> list[str]:
    """Delete the staging folders in ``folder`` whose owner provably died; returns their names.

    A process killed outright (SIGKILL, an OOM kill, a power cut of the process alone) cannot
    remove its staging folder. One is stale only when all of this holds: its name records an
    owner on this machine (same host, boot and PID namespace), that process is gone (no such PID,
    or a PID reused by a process started at another time), and it holds only regular files.
    Another live run's folder, another machine's, one without an owner in its name (an older
    version's) and anything not shaped like ours stay untouched.
    """
    machine = _machine()
    if machine is None:
        return []
    removed = []
    for entry in sorted(Path(folder).iterdir()):
        if not entry.name.startswith(STAGING_PREFIX):
            continue
        owner = STAGING_OWNER.fullmatch(entry.name[len(STAGING_PREFIX) :])
        if owner is None or owner.group(1) != machine:
            continue
        pid, started = int(owner.group(2)), int(owner.group(3))
        if _started(pid) == started or entry.is_symlink() or not entry.is_dir():
            continue
        if all(p.is_file() and not p.is_symlink() for p in entry.iterdir()):
            shutil.rmtree(entry, ignore_errors=True)
            removed.append(entry.name)
    return removed


def solution_id_of(data: bytes) -> str:
    """The content hash that names a solution: ``sha256:`` + hex digest of ``solution.npz``."""
    return "sha256:" + hashlib.sha256(data).hexdigest()


def read_manifest(folder: str | Path) -> dict[str, Any] | None:
    """The folder's manifest, or None when it has none; a corrupt one is a SolutionFolderError."""
    path = Path(folder) / MANIFEST
    try:
        with path.open("rb") as fh:
            data = fh.read(MAX_MANIFEST_BYTES + 1)
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise SolutionFolderError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        if len(data) > MAX_MANIFEST_BYTES:
            raise ValueError(f"larger than {MAX_MANIFEST_BYTES} bytes")
        doc = json.loads(data.decode("utf-8"))
        files = doc["files"]
        if doc.get("tool") != "starship-mj" or not isinstance(files, dict):
            raise ValueError("not a starship-mj manifest")
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in files.items()):
            raise ValueError("bad file entries")
        if any(Path(k).name != k or k.startswith(".") for k in files):
            raise ValueError("a file entry is not a plain name in the folder")
    except (ValueError, KeyError, TypeError, RecursionError) as exc:
        raise SolutionFolderError(f"{path}: corrupt manifest ({exc})") from None
    return dict(doc)


def claim_output_folder(folder: str | Path, flag: str = "--out") -> Path:
    """Create ``folder`` or accept it as ours, and prove it writable, before any work.

    Raises
    ------
    ScenarioError
        Empty name, a file where the folder should be, or a non-empty folder without a manifest
        (exit 2: the user named a wrong path).
    EnvironmentFailure
        The folder cannot be created or written (read-only, disk full, no permission; exit 6).
    """
    if str(folder).strip() == "":
        raise ScenarioError(f"{flag}: must name a folder, got an empty string")
    path = Path(folder)
    if path.exists() and not path.is_dir():
        raise ScenarioError(f"{flag}: {path} exists and is not a folder")
    if path.is_dir() and read_manifest(path) is None:
        foreign = [p.name for p in path.iterdir() if not p.name.startswith(STAGING_PREFIX)]
        if foreign:
            raise ScenarioError(
                f"{flag}: {path} is not empty and is not a starship-mj folder (no {MANIFEST}); "
                "name a new or empty folder"
            )
    try:
        path.mkdir(parents=True, exist_ok=True)
    except (NotADirectoryError, FileExistsError):
        raise ScenarioError(f"{flag}: a parent of {path} is not a folder") from None
    except OSError as exc:
        if is_environment_error(exc):
            raise environment_failure(exc, f"{flag}: cannot create {path}") from None
        raise ScenarioError(f"{flag}: cannot create {path} ({exc.strerror})") from None
    check_writable(path, flag)
    return path


def check_writable(folder: str | Path, flag: str) -> None:
    """Prove ``folder`` writable by staging a small file in it (then removed), before any work;
    first remove the staging folders a killed run left there (:func:`remove_stale_staging`).

    ``os.access`` is not enough: it says yes to root on most read-only mounts' files, and nothing
    about free space.

    Raises
    ------
    SolutionFolderError
        The folder's manifest is corrupt (exit 2; found now, not when publishing after the work).
    EnvironmentFailure
        Read-only, full, or not permitted (exit 6).
    """
    read_manifest(folder)
    try:
        remove_stale_staging(folder)  # what a killed run left behind, and only that
        probe = _new_staging(Path(folder))
        try:
            (probe / "probe").write_bytes(b"\0" * 4096)
        finally:
            shutil.rmtree(probe, ignore_errors=True)
    except OSError as exc:
        if is_environment_error(exc):
            raise environment_failure(exc, f"{flag}: cannot write {folder}") from None
        raise


def _new_manifest() -> dict[str, Any]:
    return {"tool": "starship-mj", "schema_version": MANIFEST_SCHEMA, "files": {}}


@contextmanager
def publish(
    folder: str | Path,
    stage: str,
    *,
    invalidates: Iterable[str] = (),
) -> Iterator[Path]:
    """Yield a staging folder; on success move its files into ``folder`` as one set.

    Parameters
    ----------
    folder : path
        The output folder (it exists; see :func:`claim_output_folder`).
    stage : str
        The stage's name in the manifest (``"solve"``, ``"verify"``, ``"replay-tracking"``...).
        Files this stage wrote before and does not write now are deleted.
    invalidates : iterable of str
        Stages whose files the new set makes stale (deleted: a new solution invalidates everything
        derived from the old one). ``"*"`` means every other stage but
        :data:`INDEPENDENT_STAGES`.
    A staged :data:`SOLUTION_NPZ` sets the manifest's ``solution_id``.

    On any exception (an interrupt included) the staging folder is removed and the folder is left
    as it was. An environment :class:`OSError` becomes :class:`EnvironmentFailure` (exit 6).
    """
    folder = Path(folder)
    try:
        staging = _new_staging(folder)
    except OSError as exc:
        if is_environment_error(exc):
            raise environment_failure(exc, f"cannot write {folder}") from None
        raise
    try:
        yield staging
        interrupts.check()  # a signal a C library swallowed: publish nothing
        _commit(folder, staging, stage, set(invalidates))
    except OSError as exc:
        if is_environment_error(exc):
            raise environment_failure(exc, f"cannot write {folder}") from None
        raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)


@contextmanager
def folder_lock(folder: str | Path) -> Iterator[None]:
    """Hold the folder's exclusive lock: manifest updates of stages that run at once (``run``'s
    child processes) take turns. An advisory ``flock`` on the folder itself, so no lock file is
    left behind; released when the block ends, or when its process dies."""
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def can_lock(folder: str | Path) -> bool:
    """Whether :func:`folder_lock` works on this folder's file system (some network ones refuse
    ``flock``): stages may run at once only where it does."""
    try:
        with folder_lock(folder):
            return True
    except OSError:
        return False


def _commit(folder: Path, staging: Path, stage: str, invalidates: set[str]) -> None:
    with folder_lock(folder):  # read, update and replace the manifest as one step
        _commit_locked(folder, staging, stage, invalidates)


def _commit_locked(folder: Path, staging: Path, stage: str, invalidates: set[str]) -> None:
    names = sorted(p.name for p in staging.iterdir() if not p.name.startswith("."))
    blocked = [name for name in names if (folder / name).is_dir()]
    if blocked:  # os.replace cannot put a file onto a folder: refuse before moving anything
        raise ScenarioError(f"{folder / blocked[0]}: is a folder, where this stage writes a file")
    everything = "*" in invalidates
    manifest = read_manifest(folder) or _new_manifest()
    files: dict[str, str] = manifest["files"]
    # The user's own file under an output's name: replacing it would touch a file we did not write.
    foreign = [name for name in names if name not in files and os.path.lexists(folder / name)]
    if foreign:
        raise ScenarioError(
            f"{folder / foreign[0]}: exists and starship-mj did not write it (not in {MANIFEST}); "
            "move it away: the tool never overwrites a file it did not write"
        )
    stale = [
        name
        for name, owner in files.items()
        if name not in names
        and (
            owner == stage
            or owner in invalidates
            or (everything and owner != stage and owner not in INDEPENDENT_STAGES)
        )
    ]
    for name in [*stale, *names]:
        files.pop(name, None)
    files.update(dict.fromkeys(names, stage))
    manifest["files"] = dict(sorted(files.items()))
    if SOLUTION_NPZ in names:
        manifest["solution_id"] = solution_id_of((staging / SOLUTION_NPZ).read_bytes())
    elif everything:
        manifest.pop("solution_id", None)
    # The manifest is written in the staging folder first (it needs disk space; renames do not).
    (staging / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
    _make_readable(staging)
    with interrupts.deferred():
        for name in names:
            os.replace(staging / name, folder / name)
        for name in stale:
            (folder / name).unlink(missing_ok=True)
        os.replace(staging / MANIFEST, folder / MANIFEST)


def _make_readable(staging: Path) -> None:
    """Staged files get a plain ``open()``'s permissions (``mkstemp`` makes them 0600)."""
    umask = os.umask(0)
    os.umask(umask)
    for p in staging.iterdir():
        if p.is_file():
            os.chmod(p, 0o666 & ~umask)


def remove_outputs(folder: str | Path, stages: Iterable[str] = ("*",)) -> list[str]:
    """Delete the manifest-listed files of ``stages`` (``"*"``: all) from ``folder``; returns
    their names. Files the manifest does not list are never touched."""
    folder = Path(folder)
    with publish(folder, "", invalidates=stages):
        before = set((read_manifest(folder) or _new_manifest())["files"])
    after = set((read_manifest(folder) or _new_manifest())["files"])
    return sorted(before - after)
