"""Result files: atomic writers and the solution folder (``solution.npz`` + ``solution.json``).

Results are data (STYLE principle 3): arrays in ``npz`` (loaded with ``allow_pickle=False``) and a
JSON document with a schema version, the resolved scenario and library versions. Every writer goes
through a temporary file in the same folder and :func:`os.replace`, so a failed step never leaves a
file that claims success.
"""

from __future__ import annotations

import io
import json
import math
import os
import platform
import tempfile
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np

from starship_mj.errors import ScenarioError, SolutionFolderError, environment_fault
from starship_mj.inputs import read_regular_file
from starship_mj.outputs import SOLUTION_NPZ, solution_id_of
from starship_mj.scenario import Scenario, scenario_from_dict
from starship_mj.trajectory import Trajectory

SCHEMA_VERSION = 1
SOLUTION_JSON = "solution.json"
# Arrays every solution.npz holds (the Trajectory); costates etc. are optional extras.
TRAJECTORY_ARRAYS = ("time_s", "state", "control", "segment_sizes")


# A user aero table is copied into the solution folder under this name, so the folder stands alone.
AERO_TABLE_COPY = "aero_table.csv"
# The largest JSON summary read back (a resolved scenario and statistics are a few tens of kB).
MAX_JSON_BYTES = 16 << 20
# The largest solution.npz read back (20000 nodes with costates are a few MB).
MAX_NPZ_BYTES = 512 << 20


def library_versions() -> dict[str, str]:
    """Versions of Python and the libraries behind a result."""
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for pkg in ("starship-mj", "numpy", "scipy", "casadi", "mujoco"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def move_into_place(tmp: Path, path: Path) -> None:
    """Rename a finished temporary file onto ``path`` with a plain ``open()``'s permissions.

    ``mkstemp`` creates files 0600; results are meant to be read by others too.
    """
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, path)


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; move it into place only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        move_into_place(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _finite_or_none(obj: Any) -> Any:
    """JSON has no NaN/inf: write them as null."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite_or_none(v) for v in obj]
    return obj


def json_ready(document: Any) -> Any:
    """``document`` with NumPy values as plain Python and NaN/inf as None (strict JSON)."""
    return _finite_or_none(json.loads(json.dumps(document, default=_json_default)))


def write_json(path: str | Path, document: Mapping[str, Any]) -> None:
    """Write a JSON document atomically (NaN/inf become null)."""
    text = json.dumps(json_ready(document), indent=2)
    with atomic_path(path) as tmp:
        tmp.write_text(text + "\n", encoding="utf-8")


def write_npz(path: str | Path, **arrays: np.ndarray) -> None:
    """Write arrays to an ``npz`` atomically."""
    with atomic_path(path) as tmp, tmp.open("wb") as fh:
        # cast: numpy's stubs read **arrays as possibly targeting `allow_pickle`.
        cast(Any, np.savez)(fh, **{k: np.asarray(v) for k, v in arrays.items()})


def read_json(path: str | Path) -> dict[str, Any]:
    """Read a JSON document; a missing or corrupt file is a :class:`SolutionFolderError`."""
    path = Path(path)
    if not path.exists():
        raise SolutionFolderError(f"{path}: missing")
    try:
        data = read_regular_file(path, MAX_JSON_BYTES, str(path))
        doc = json.loads(data.decode("utf-8"))
    except ScenarioError as exc:
        raise SolutionFolderError(str(exc)) from None
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        why = "nested too deeply" if isinstance(exc, RecursionError) else str(exc)
        raise SolutionFolderError(f"{path}: not a readable JSON document ({why})") from None
    if not isinstance(doc, dict):
        raise SolutionFolderError(f"{path}: expected a JSON object")
    return doc


@dataclass(frozen=True)
class SolutionFolder:
    """A solution read back from disk; ``solution_id`` is the content hash of its npz."""

    path: Path
    trajectory: Trajectory
    summary: dict[str, Any]
    scenario: Scenario
    arrays: dict[str, np.ndarray]
    solution_id: str = ""


def save_solution(
    folder: str | Path,
    trajectory: Trajectory,
    summary: Mapping[str, Any],
    extra_arrays: Mapping[str, np.ndarray] | None = None,
) -> str:
    """Write ``solution.npz`` then ``solution.json`` (the JSON last: it is the success marker).

    The JSON records the npz's ``solution_id`` (content hash), which every reader checks.
    Returns the ``solution_id``.
    """
    folder = Path(folder)
    # The JSON is the success marker: remove an old one first, so a crash while the new arrays
    # are written cannot leave an "optimal" summary beside them.
    (folder / SOLUTION_JSON).unlink(missing_ok=True)
    arrays = {name: getattr(trajectory, name) for name in TRAJECTORY_ARRAYS}
    arrays.update(extra_arrays or {})
    write_npz(folder / SOLUTION_NPZ, **arrays)
    solution_id = solution_id_of((folder / SOLUTION_NPZ).read_bytes())
    doc = {
        "schema_version": SCHEMA_VERSION,
        **summary,
        "solution_id": solution_id,
        "versions": library_versions(),
    }
    write_json(folder / SOLUTION_JSON, doc)
    return solution_id


def load_solution(folder: str | Path, require_optimal: bool = True) -> SolutionFolder:
    """Read a solution folder written by ``starship-mj solve``.

    Raises
    ------
    SolutionFolderError
        Missing folder/files, corrupt arrays, or (``require_optimal``) a non-optimal status.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise SolutionFolderError(f"{folder}: no such solution folder")
    summary = read_json(folder / SOLUTION_JSON)
    if require_optimal and summary.get("status") != "optimal":
        raise SolutionFolderError(
            f"{folder / SOLUTION_JSON}: status is {summary.get('status')!r}, not 'optimal'"
        )
    npz_path = folder / SOLUTION_NPZ
    if not npz_path.exists():
        raise SolutionFolderError(f"{npz_path}: missing")
    try:
        raw = read_regular_file(npz_path, MAX_NPZ_BYTES, str(npz_path))
    except ScenarioError as exc:
        raise SolutionFolderError(str(exc)) from None
    solution_id = solution_id_of(raw)
    if summary.get("solution_id") != solution_id:
        raise SolutionFolderError(
            f"{npz_path}: does not match {SOLUTION_JSON} (solution_id "
            f"{summary.get('solution_id')!r} recorded, {solution_id!r} found): the folder mixes "
            "two solutions; run solve again"
        )
    try:
        with np.load(io.BytesIO(raw), allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except MemoryError as exc:  # the machine's fault, not the file's (exit 6, docs/reliability.md)
        fault = environment_fault(exc, f"reading {npz_path}")
        assert fault is not None
        raise fault from None
    except Exception as exc:  # zipfile/pickle/ValueError: any unreadable npz
        raise SolutionFolderError(f"{npz_path}: corrupt ({type(exc).__name__}: {exc})") from None
    missing = [k for k in TRAJECTORY_ARRAYS if k not in arrays]
    if missing:
        raise SolutionFolderError(f"{npz_path}: missing array(s) {', '.join(missing)}")
    try:
        trajectory = Trajectory(**{k: arrays[k] for k in TRAJECTORY_ARRAYS})
    except ValueError as exc:
        raise SolutionFolderError(f"{npz_path}: {exc}") from None
    if not all(np.all(np.isfinite(arrays[k])) for k in ("time_s", "state", "control")):
        raise SolutionFolderError(f"{npz_path}: non-finite trajectory values")
    if "scenario" not in summary or not isinstance(summary["scenario"], dict):
        raise SolutionFolderError(f"{folder / SOLUTION_JSON}: no 'scenario' object")
    try:
        scenario = scenario_from_dict(summary["scenario"], base_dir=folder)
    except ScenarioError as exc:
        raise SolutionFolderError(f"{folder / SOLUTION_JSON}: scenario invalid ({exc})") from None
    return SolutionFolder(folder, trajectory, summary, scenario, arrays, solution_id)


def check_derived(doc: Mapping[str, Any], name: str, solution_id: str) -> None:
    """Refuse a summary ``name`` derived from another solution than ``solution_id`` (exit 2)."""
    if doc.get("solution_id") != solution_id:
        raise SolutionFolderError(
            f"{name}: derived from solution {doc.get('solution_id')!r}, not from this folder's "
            f"{solution_id!r}; run that stage again"
        )
