"""A Riccati solve of stage-structured KKT systems, in C (``optimize/riccati_kkt.c``).

The Newton step of an interior-point method on the stage-ordered transcription
(:mod:`optimize.stages`) is the equality-constrained QP of ``riccati_kkt.c``'s header: stage
blocks ``z_k = [x_k; u_k]``, dynamics rows ``x_{k+1} = A_k x_k + B_k u_k + b_k``, per-stage
equality rows ``C_k x_k + D_k u_k + e_k = 0`` (the interior collocation rows, fixed variables),
and the barrier terms (bound diagonals, inequality rows ``G_k`` with weights). Its cost is linear
in the number of stages; the derivation is in ``docs/optimize.md`` ("A solver of our own").

The C source is built once through :func:`starship_mj.cbuild.build` (content-hashed, cached in
the solvers' folder :func:`optimize.compiled.cache_dir`, atomic). Each thread keeps one C
workspace per stage shape (``ric_ws_create``), reused by every solve of that shape.
"""

from __future__ import annotations

import ctypes
import threading
from collections import OrderedDict
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from optimize.compiled import cache_dir
from starship_mj.cbuild import build

SOURCE = Path(__file__).with_name("riccati_kkt.c")
# Rank test of the elimination that splits a stage's rows (relative to the largest entry of the
# rows' u part, and absolute): a row whose largest remaining u entry is below it has no u left
# and is passed back to the previous stage.
RANK_RTOL = 1e-11
RANK_ATOL = 1e-13
# Workspaces kept per thread (one per stage shape; an interior point uses one or two shapes).
WORKSPACES_KEPT = 4
# ric_ws_solve's return codes beside 0 and a stage's k + 1.
_OUT_OF_MEMORY = -1
_NON_FINITE = -2
_NO_FACTORS = -3  # ric_ws_resolve: the workspace's last solve failed, or there was none


class NotPositiveDefinite(ArithmeticError):
    """A stage's reduced Hessian is not positive definite (wrong inertia: regularise more)."""

    def __init__(self, stage: int) -> None:
        super().__init__(f"reduced Hessian of stage {stage} is not positive definite")
        self.stage = stage


class NonFiniteKKT(NotPositiveDefinite):
    """The KKT blocks, or the step solved from them, hold a NaN or an infinity (no stage: a
    caller that only knows :class:`NotPositiveDefinite` gives up after raising delta, as it did
    when a NaN failed the inertia test; one that knows this class can stop at once)."""

    def __init__(self) -> None:
        ArithmeticError.__init__(
            self, "the KKT system has a NaN or an infinity in its blocks or its solution"
        )
        self.stage = -1


@dataclass(frozen=True)
class StageShape:
    """Sizes of stages ``0..N`` (each an int array of length ``N + 1``).

    ``nx``: states, ``nu``: controls, ``ne``: equality rows, ``ni``: inequality rows of the
    barrier (``G_k``); ``nx[k + 1]`` rows of dynamics leave stage ``k < N``.
    """

    nx: np.ndarray
    nu: np.ndarray
    ne: np.ndarray
    ni: np.ndarray

    @classmethod
    def of(cls, nx: Any, nu: Any, ne: Any, ni: Any) -> StageShape:
        as_int = lambda v: np.ascontiguousarray(v, dtype=np.int32)  # noqa: E731
        return cls(as_int(nx), as_int(nu), as_int(ne), as_int(ni))

    def key(self) -> bytes:
        """The sizes as bytes (a workspace's key)."""
        return b"".join(v.tobytes() for v in (self.nx, self.nu, self.ne, self.ni))

    @property
    def n_stages(self) -> int:
        """N + 1."""
        return int(self.nx.size)

    @property
    def nz(self) -> np.ndarray:
        return self.nx + self.nu

    def sizes(self) -> dict[str, int]:
        """Lengths of the flat arrays :func:`solve_kkt` takes (column-major blocks, stage order)."""
        nz, nxn = self.nz.astype(int), self.nx[1:].astype(int)
        return {
            "H": int(np.sum(nz * nz)),
            "g": int(np.sum(nz)),
            "AB": int(np.sum(nxn * nz[:-1])),
            "b": int(np.sum(nxn)),
            "CD": int(np.sum(self.ne * nz)),
            "e": int(np.sum(self.ne)),
            "GI": int(np.sum(self.ni * nz)),
            "sig": int(np.sum(self.ni)),
        }


@cache
def _library() -> Any:
    return load_library(SOURCE.read_text(), "riccati_kkt")


def load_library(source: str, name: str) -> Any:
    """The ``ric_*`` entry points of ``source`` (``riccati_kkt.c`` or a variant of it, e.g. with
    its refinement off for a test of the recursion alone), built as ``name`` and bound."""
    lib = ctypes.CDLL(str(build(source, name, cache_dir(), link=("-lm",))))
    vp = ctypes.c_void_p  # array addresses (int32 for the sizes, float64 for the rest)
    lib.ric_solve.restype = ctypes.c_int
    lib.ric_solve.argtypes = [ctypes.c_int, *[vp] * 13, *[ctypes.c_double] * 3, vp, vp, vp]
    lib.ric_ws_create.restype = vp
    lib.ric_ws_create.argtypes = [ctypes.c_int, vp, vp, vp, vp]
    lib.ric_ws_free.restype = None
    lib.ric_ws_free.argtypes = [vp]
    lib.ric_ws_solve.restype = ctypes.c_int
    lib.ric_ws_solve.argtypes = [vp, *[vp] * 9, *[ctypes.c_double] * 3, vp, vp, vp]
    lib.ric_ws_resolve.restype = ctypes.c_int
    lib.ric_ws_resolve.argtypes = [vp, *[vp] * 9, ctypes.c_double, vp, vp, vp]
    lib.ric_ws_stats.restype = None
    lib.ric_ws_stats.argtypes = [vp, vp]
    return lib


class _Workspace:
    """A C workspace for one stage shape (of ``lib``: :func:`load_library`'s; this module's kernel
    by default), freed with this object."""

    def __init__(self, shape: StageShape, lib: Any = None) -> None:
        self.lib = _library() if lib is None else lib
        self.shape = shape  # holds the size arrays the C side copied from
        address = self.lib.ric_ws_create(
            shape.n_stages - 1, *[getattr(shape, n).ctypes.data for n in ("nx", "nu", "ne", "ni")]
        )
        if not address:
            raise MemoryError("the Riccati solve could not allocate its workspace")
        self.address = address

    def __del__(self) -> None:
        address, self.address = getattr(self, "address", None), None
        if address:
            self.lib.ric_ws_free(address)


_local = threading.local()


def _workspace(shape: StageShape) -> _Workspace:
    """This thread's workspace for ``shape`` (the most recently used :data:`WORKSPACES_KEPT`)."""
    kept: OrderedDict[bytes, _Workspace] | None = getattr(_local, "workspaces", None)
    if kept is None:
        kept = _local.workspaces = OrderedDict()
    key = shape.key()
    ws = kept.get(key)
    if ws is None:
        ws = kept[key] = _Workspace(shape)
        while len(kept) > WORKSPACES_KEPT:
            kept.popitem(last=False)
    kept.move_to_end(key)
    return ws


def last_solve_stats(shape: StageShape, ws: _Workspace | None = None) -> dict[str, int]:
    """What this thread's last solve of ``shape`` (or ``ws``'s last) did: its refinement
    ``steps``, the rows it ``carried`` (eliminated at no stage, docs/optimize.md "The KKT
    kernel"), the ``stages`` they were carried through (each row counted) and the ``folds``
    that solved them."""
    out = np.zeros(4, dtype=np.int32)
    ws = _workspace(shape) if ws is None else ws
    ws.lib.ric_ws_stats(ws.address, out.ctypes.data)
    return {
        "steps": int(out[0]),
        "carried": int(out[1]),
        "stages": int(out[2]),
        "folds": int(out[3]),
    }


def solve_kkt(
    shape: StageShape,
    blocks: dict[str, np.ndarray],
    delta: float = 0.0,
    again: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Solve the stage QP; returns ``(z, pi, mu)``: the stage blocks, the dynamics multipliers
    (``sum nx[1:]``) and the equality rows' (``sum ne``), signs as in ``riccati_kkt.c``.

    ``blocks``: flat float64 arrays ``H, g, AB, b, CD, e, GI, sig, diag`` of the lengths
    :meth:`StageShape.sizes` gives (``diag`` as ``g``); ``delta`` is added to every Hessian
    diagonal. Raises :class:`NotPositiveDefinite` on a wrong inertia, :class:`NonFiniteKKT`
    when the blocks or the step hold a NaN or an infinity. ``again``: the matrix (``H, AB, CD,
    GI, sig, diag``, ``delta``) is the one this thread's last successful solve of ``shape``
    factored, only ``g, b, e`` are new: its factors are reused (``ric_ws_resolve``); a
    RuntimeError when the last solve of ``shape`` on this thread failed, or there was none.
    """
    sizes = shape.sizes()
    arrays = {}
    for name in ("H", "g", "AB", "b", "CD", "e", "GI", "sig", "diag"):
        a = np.ascontiguousarray(blocks[name], dtype=np.float64)
        want = sizes["g" if name == "diag" else name]
        if a.size != want:
            raise ValueError(f"{name} has {a.size} entries, the stage shape needs {want}")
        arrays[name] = a
    z = np.empty(sizes["g"])
    pi = np.empty(sizes["b"])
    mu = np.empty(sizes["e"])
    return _call(shape, arrays, delta, z, pi, mu, again)


def _call(
    shape: StageShape,
    arrays: dict[str, np.ndarray],
    delta: float,
    z: np.ndarray,
    pi: np.ndarray,
    mu: np.ndarray,
    again: bool = False,
    ws: _Workspace | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ws = _workspace(shape) if ws is None else ws
    data = [arrays[n].ctypes.data for n in ("H", "g", "AB", "b", "CD", "e", "GI", "sig", "diag")]
    out = (z.ctypes.data, pi.ctypes.data, mu.ctypes.data)
    if again:
        status = ws.lib.ric_ws_resolve(ws.address, *data, delta, *out)
    else:
        status = ws.lib.ric_ws_solve(ws.address, *data, delta, RANK_RTOL, RANK_ATOL, *out)
    if status == _OUT_OF_MEMORY:
        raise MemoryError("the Riccati solve could not allocate its workspace")
    if status == _NON_FINITE:
        raise NonFiniteKKT()
    if status == _NO_FACTORS:
        raise RuntimeError("solve_kkt(again=True) without a successful solve of this shape before")
    if status > 0:
        raise NotPositiveDefinite(status - 1)
    return z, pi, mu
