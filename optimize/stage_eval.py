"""The stage-ordered NLP's evaluations in C: ``optimize/stage_eval.h``'s evaluator.

:class:`CEvaluator` does what :meth:`optimize.stage_blocks.StageBlocks.values` and
:meth:`~optimize.stage_blocks.StageBlocks.derivatives` do, in ``optimize/stage_eval.c``: it
calls the compiled stage functions (one library per segment size and one for the final state,
:func:`optimize.compiled.compiled_library`, the same libraries ``StageBlocks(in_c=True)`` loads)
through their C entry points, and writes ``f``, ``g``, ``grad_f``, ``J' y`` and ``raw`` in
StageBlocks' layouts, to the bit. Its :attr:`~CEvaluator.address` is a ``ric_evaluator *`` for
an interior point in C; :meth:`~CEvaluator.values` and :meth:`~CEvaluator.derivatives` call it
from Python (the tests). docs/optimize.md, "The stage evaluations in C".
"""

from __future__ import annotations

import ctypes
import weakref
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from optimize.compiled import STAGE_CFLAGS, cache_dir, compiled_library
from starship_mj.cbuild import build

SOURCE = Path(__file__).with_name("stage_eval.c")
HEADER = Path(__file__).with_name("stage_eval.h")


@dataclass
class Evaluation:
    """One evaluation of the NLP at a point (stage layout)."""

    f: float
    g: np.ndarray  # (n_g,)
    grad_f: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (n_w,)
    jt_y: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (n_w,) J' lam
    raw: np.ndarray = field(default_factory=lambda: np.zeros(0))  # the gathers' source


_DOUBLES = ctypes.POINTER(ctypes.c_double)
_VALUES = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, _DOUBLES, _DOUBLES, _DOUBLES)
_DERIVATIVES = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, *([_DOUBLES] * 7))


class RicEvaluator(ctypes.Structure):
    """``ric_evaluator`` of ``optimize/stage_eval.h``."""

    _fields_ = [("ctx", ctypes.c_void_p), ("values", _VALUES), ("derivatives", _DERIVATIVES)]


class _Group(ctypes.Structure):
    """``ceval_group`` of ``optimize/stage_eval.c``."""

    _fields_ = [
        ("values", ctypes.c_void_p),
        ("derivs", ctypes.c_void_p),
        ("n_stages", ctypes.c_int),
        ("stages", ctypes.POINTER(ctypes.c_int)),
        ("at", ctypes.c_longlong * 3),
        ("nnz", ctypes.c_longlong * 3),
        ("nz", ctypes.c_int),
    ]


@cache
def _library() -> ctypes.CDLL:
    """The evaluator's library (the header inlined, so its text is part of the cache key)."""
    source = SOURCE.read_text().replace('#include "stage_eval.h"', HEADER.read_text())
    lib = ctypes.CDLL(str(build(source, "stage_eval", cache_dir())))
    longs = ctypes.POINTER(ctypes.c_longlong)
    lib.ceval_new.restype = ctypes.c_void_p
    lib.ceval_new.argtypes = [
        ctypes.c_int,
        ctypes.c_int,
        ctypes.c_int,
        longs,
        longs,
        ctypes.c_int,
        ctypes.POINTER(_Group),
        ctypes.c_void_p,
        ctypes.c_void_p,
        longs,
        ctypes.c_longlong,
        longs,
    ]
    lib.ceval_bind.argtypes = [ctypes.c_void_p, _DOUBLES]
    lib.ceval_bind.restype = None
    lib.ceval_evaluator.argtypes = [ctypes.c_void_p]
    lib.ceval_evaluator.restype = ctypes.c_void_p
    lib.ceval_free.argtypes = [ctypes.c_void_p]
    lib.ceval_free.restype = None
    return lib


def _longs(values: Any) -> Any:
    return np.ascontiguousarray(values, dtype=np.int64)


def _ptr(array: np.ndarray, kind: Any) -> Any:
    return array.ctypes.data_as(ctypes.POINTER(kind))


class _Libraries:
    """The stage functions' libraries of one structure, loaded, and what ``ceval_new`` takes
    of them (entry points, groups, work sizes): made once per blocks and flags."""

    def __init__(self, blocks: Any, cflags: Sequence[str]) -> None:
        functions = [grp.functions for grp in blocks.groups] + [blocks.end_functions]
        made = [grp.library for grp in blocks.groups] + [blocks.end_library]
        if tuple(cflags) != STAGE_CFLAGS or None in made:  # the same text: the same library
            made = [compiled_library(list(f), cflags) for f in functions]
        self.libs = [ctypes.CDLL(str(path)) for path in made]
        entry = [
            tuple(ctypes.cast(getattr(so, fun.name()), ctypes.c_void_p).value for fun in f)
            for so, f in zip(self.libs, functions, strict=True)
        ]
        self.end_entry = entry[-1]
        self.stages = [np.ascontiguousarray(grp.stages, dtype=np.int32) for grp in blocks.groups]
        self.groups = (_Group * len(blocks.groups))()
        for i, grp in enumerate(blocks.groups):
            per_stage = [grp.counts[n] // grp.stages.size for n in ("AB", "J", "H")]
            self.groups[i] = _Group(
                entry[i][0],
                entry[i][1],
                int(grp.stages.size),
                _ptr(self.stages[i], ctypes.c_int),
                (ctypes.c_longlong * 3)(*[grp.at[n] for n in ("AB", "J", "H")]),
                (ctypes.c_longlong * 3)(*per_stage),
                int(grp.nz),
            )
        every = [fun for f in functions for fun in f]
        self.sizes = _longs([max(int(getattr(f, s)()) for f in every) for s in _WORK])
        self.offset, self.row0 = _longs(blocks.offset), _longs(blocks.row0)
        self.end_at = _longs([blocks.end_at["J"], blocks.end_at["H"]])


# Per StageBlocks (while it lives) and flag set.
_LIBRARIES: weakref.WeakKeyDictionary[Any, dict[tuple[str, ...], _Libraries]] = (
    weakref.WeakKeyDictionary()
)


def _libraries(blocks: Any, cflags: Sequence[str]) -> _Libraries:
    per_flags = _LIBRARIES.setdefault(blocks, {})
    key = tuple(cflags)
    if key not in per_flags:
        per_flags[key] = _Libraries(blocks, cflags)
    return per_flags[key]


class CEvaluator:
    """The C evaluator of one :class:`~optimize.stage_blocks.StageBlocks` structure (typed
    ``Any`` here: that module builds on this one), bound to ``par`` where given (else call
    :meth:`bind` before evaluating). One per concurrent solve: it keeps scratch.

    ``cflags``: the stage functions' compiler flags (:func:`optimize.compiled.compiled_library`;
    the default is StageBlocks(in_c=True)'s, whose libraries it then shares). Raises
    :class:`~starship_mj.errors.EnvironmentFailure` (exit 6) without a C compiler.
    """

    def __init__(
        self, blocks: Any, par: np.ndarray | None = None, cflags: Sequence[str] = STAGE_CFLAGS
    ) -> None:
        self.blocks = blocks
        #: An exception an evaluation met (never: the C reports failures by its return value);
        #: the C loop's evaluator protocol (optimize.ipm_c).
        self.pending: BaseException | None = None
        lib = _library()
        self._libs = libs = _libraries(blocks, cflags)
        longs = ctypes.c_longlong
        self._ctx = lib.ceval_new(
            blocks.n_x,
            blocks.n_fixed,
            len(blocks.sizes),
            _ptr(libs.offset, longs),
            _ptr(libs.row0, longs),
            len(blocks.groups),
            libs.groups,
            libs.end_entry[0],
            libs.end_entry[1],
            _ptr(libs.end_at, longs),
            int(blocks.raw.size),
            _ptr(libs.sizes, longs),
        )
        if not self._ctx:
            raise MemoryError("the stage evaluator's buffers")
        self._lib = lib
        #: ``ric_evaluator *`` (an int) for an interior point in C; valid while this lives.
        self.address = int(lib.ceval_evaluator(self._ctx))
        self._ev = RicEvaluator.from_address(self.address)
        if par is not None:
            self.bind(par)

    def bind(self, par: np.ndarray) -> None:
        """Bind the problem's parameters (fixed parameters, then the segment lengths)."""
        par = np.ascontiguousarray(par, dtype=float)
        assert par.size == self.blocks.n_fixed + len(self.blocks.sizes), par.size
        self._lib.ceval_bind(self._ctx, _ptr(par, ctypes.c_double))

    def values(self, w: np.ndarray) -> Evaluation:
        """f and g at ``w`` (after :meth:`bind`), through the ``ric_evaluator``."""
        b = self.blocks
        w = np.ascontiguousarray(w, dtype=float)
        f, g = np.zeros(1), np.zeros(b.n_g)
        doubles = [_ptr(a, ctypes.c_double) for a in (w, f, g)]
        if self._ev.values(self._ev.ctx, *doubles):
            raise ArithmeticError("a stage function failed")
        return Evaluation(float(f[0]), g)

    def derivatives(self, w: np.ndarray, y: np.ndarray) -> Evaluation:
        """Values, gradient, ``J' y`` and ``raw`` (a new array) at ``w`` with the rows'
        multipliers ``y`` in the Hessian (after :meth:`bind`)."""
        b = self.blocks
        w, y = np.ascontiguousarray(w, dtype=float), np.ascontiguousarray(y, dtype=float)
        f, g = np.zeros(1), np.zeros(b.n_g)
        grad, jt_y, raw = np.zeros(b.n_w), np.zeros(b.n_w), np.zeros(b.raw.size)
        doubles = [_ptr(a, ctypes.c_double) for a in (w, y, f, g, grad, jt_y, raw)]
        if self._ev.derivatives(self._ev.ctx, *doubles):
            raise ArithmeticError("a stage function failed")
        return Evaluation(float(f[0]), g, grad, jt_y, raw)

    def __del__(self) -> None:
        ctx, self._ctx = getattr(self, "_ctx", None), None
        if ctx:
            self._lib.ceval_free(ctx)


# CasADi's work sizes of a function, in ceval_new's order.
_WORK = ("sz_arg", "sz_res", "sz_iw", "sz_w")
