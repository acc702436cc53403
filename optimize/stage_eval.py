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
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from optimize.compiled import cache_dir, compiled_library
from optimize.stage_blocks import Evaluation, StageBlocks
from optimize.transcription import PARAM_NAMES
from starship_mj.cbuild import build

SOURCE = Path(__file__).with_name("stage_eval.c")
HEADER = Path(__file__).with_name("stage_eval.h")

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


class CEvaluator:
    """The C evaluator of one :class:`StageBlocks` structure.

    Raises :class:`~starship_mj.errors.EnvironmentFailure` (exit 6) without a C compiler.
    """

    def __init__(self, blocks: StageBlocks) -> None:
        self.blocks = blocks
        lib = _library()
        functions = [grp.functions for grp in blocks.groups] + [blocks.end_functions]
        # The same libraries as StageBlocks(in_c=True)'s externals: the same generated code.
        self._libs = [ctypes.CDLL(str(compiled_library(list(f)))) for f in functions]
        entry = [
            tuple(ctypes.cast(getattr(so, fun.name()), ctypes.c_void_p).value for fun in f)
            for so, f in zip(self._libs, functions, strict=True)
        ]
        self._stages = [np.ascontiguousarray(grp.stages, dtype=np.int32) for grp in blocks.groups]
        groups = (_Group * len(blocks.groups))()
        for i, grp in enumerate(blocks.groups):
            per_stage = [grp.counts[n] // grp.stages.size for n in ("AB", "J", "H")]
            groups[i] = _Group(
                entry[i][0],
                entry[i][1],
                int(grp.stages.size),
                _ptr(self._stages[i], ctypes.c_int),
                (ctypes.c_longlong * 3)(*[grp.at[n] for n in ("AB", "J", "H")]),
                (ctypes.c_longlong * 3)(*per_stage),
                int(grp.nz),
            )
        every = [fun for f in functions for fun in f]
        sizes = _longs([max(int(getattr(f, s)()) for f in every) for s in _WORK])
        offset, row0 = _longs(blocks.offset), _longs(blocks.row0)
        end_at = _longs([blocks.end_at["J"], blocks.end_at["H"]])
        longs = ctypes.c_longlong
        self._ctx = lib.ceval_new(
            blocks.n_x,
            len(PARAM_NAMES),
            len(blocks.sizes),
            _ptr(offset, longs),
            _ptr(row0, longs),
            len(blocks.groups),
            groups,
            entry[-1][0],
            entry[-1][1],
            _ptr(end_at, longs),
            int(blocks.raw.size),
            _ptr(sizes, longs),
        )
        if not self._ctx:
            raise MemoryError("the stage evaluator's buffers")
        self._lib = lib
        #: ``ric_evaluator *`` (an int) for an interior point in C; valid while this lives.
        self.address = int(lib.ceval_evaluator(self._ctx))
        self._ev = RicEvaluator.from_address(self.address)

    def bind(self, par: np.ndarray) -> None:
        """Bind the problem's parameters (fixed parameters, then the segment lengths)."""
        par = np.ascontiguousarray(par, dtype=float)
        assert par.size == len(PARAM_NAMES) + len(self.blocks.sizes), par.size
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
