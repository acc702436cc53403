"""The interior point's iteration in C (``optimize/ipm_loop.c``), one call per solve.

:class:`optimize.ipm.RiccatiSolver` runs it when ``IPMOptions.loop == "c"``: the same algorithm
as :class:`optimize.ipm._Run` (the reference), its constants passed from ``optimize/ipm.py``.
The C evaluates the NLP through an evaluator of ``optimize/stage_eval.h``:
:class:`PythonEvaluator` (ctypes callbacks into :class:`~optimize.stage_blocks.StageBlocks`,
the reference), or the stage functions' own C evaluator (:class:`optimize.stage_eval.CEvaluator`,
``IPMOptions.evaluator == "c"``). The library is ``stage_eval.h``, ``riccati_kkt.c`` (its
``ric_ws_*`` API) and ``ipm_loop.c`` in one source, built once through
:func:`starship_mj.cbuild.build`.

**The GIL and interrupts.** The library is called with the GIL held (``ctypes.PyDLL``) and lets
go of it for the solve, so other Python threads run meanwhile; it takes it back to poll Python's
``PyErr_CheckSignals`` before an evaluation or an iteration, at most once per
:data:`POLL_INTERVAL_S` of process CPU time: a SIGINT or SIGTERM runs its Python handler there,
whose exception (``Interrupted``, or ``KeyboardInterrupt``) ends the solve and is raised from the
call, as from any Python code (docs/reliability.md). A Python evaluator's callbacks take the GIL
themselves (ctypes). An exception inside one is kept, fails that evaluation, and is raised when
the solve returns; one that escapes a callback before its ``try`` (a signal handler's, at the
callback's first bytecode) leaves its "done" flag unset, which stops the solve at once, and
:func:`solve` raises the interrupt then.

**Kept workspaces.** The C's KKT workspace, block gathers, offsets and scratch are kept per
structure across calls (:class:`_Workspace`, lent to one solve at a time, freed with the
structure), like the stage functions' C evaluator (``StageBlocks.lend_c_evaluator``).
"""

from __future__ import annotations

import ctypes
import sys
from functools import cache, lru_cache
from pathlib import Path
from typing import Any
from weakref import WeakKeyDictionary

import numpy as np

from optimize import riccati
from optimize.compiled import cache_dir
from optimize.stage_blocks import StageBlocks
from starship_mj import interrupts
from starship_mj.cbuild import build

HERE = Path(__file__).parent
# One translation unit: the interface, the KKT solve, the loop (its include of the interface is
# the first file's text).
SOURCES = ("stage_eval.h", "riccati_kkt.c", "ipm_loop.c")
INCLUDE = '#include "stage_eval.h"'
# ipm_loop.c's return statuses, by IPOPT's names.
STATUS = {
    0: "Solve_Succeeded",
    1: "Maximum_Iterations_Exceeded",
    2: "Maximum_CpuTime_Exceeded",
    3: "Error_In_Step_Computation",
    4: "Restoration_Failed",
    5: "Invalid_Number_Detected",
    6: "User_Requested_Stop",
}
OUT_OF_MEMORY = -1  # ipm_loop.c's IPM_OUT_OF_MEMORY: an allocation failed

# The least process CPU time between two polls of Python's signal handlers during a solve (s):
# each poll takes the GIL back, which waits for another running thread to let go of it (up to its
# switch interval, 5 ms), and an interrupt lands within about this time.
POLL_INTERVAL_S = 0.01

VALUES = ctypes.CFUNCTYPE(ctypes.c_int, *[ctypes.c_void_p] * 4)
DERIVATIVES = ctypes.CFUNCTYPE(ctypes.c_int, *[ctypes.c_void_p] * 8)


class RicEvaluator(ctypes.Structure):
    """``struct ric_evaluator`` (stage_eval.h)."""

    _fields_ = [("ctx", ctypes.c_void_p), ("values", VALUES), ("derivatives", DERIVATIVES)]


def _fields(kind: Any, names: str) -> list[tuple[str, Any]]:
    return [(n, kind) for n in names.split()]


class _ProblemC(ctypes.Structure):
    """``struct ipm_problem`` (ipm_loop.c)."""

    _fields_ = [
        *_fields(ctypes.c_int, "n_w n_g n_raw N"),
        *_fields(ctypes.c_void_p, "nx nu ne ni"),  # the pointers' addresses (int, double)
        *_fields(ctypes.c_int, "n_l n_u n_fix n_eq n_in n_gap n_e"),
        *_fields(ctypes.c_void_p, "idx_l idx_u idx_fix idx_eq idx_in gap_rows mu_row e_src"),
        *_fields(ctypes.c_int, "n_H n_AB n_CD n_GI"),
        *_fields(ctypes.c_void_p, "gat_H gat_AB gat_CD gat_GI"),
        *_fields(ctypes.c_void_p, "lbx ubx"),
        ("row_relax", ctypes.c_double),
    ]


class _OptionsC(ctypes.Structure):
    """``struct ipm_options``."""

    _fields_ = [
        *_fields(ctypes.c_double, "tol mu_init bound_push bound_frac max_cpu_s"),
        *_fields(ctypes.c_int, "max_iter warm print_level duals least_squares_y adaptive"),
    ]


_CONSTANT_NAMES = (
    "kappa_eps kappa_mu theta_mu tau_min s_max kappa_sigma gamma_theta gamma_phi delta_switch "
    "s_theta s_phi eta_phi gamma_alpha mu_min_factor soc_kappa delta_w0 kappa_w_minus "
    "kappa_w_plus kappa_w_plus_first delta_w_min delta_w_max theta_max_factor theta_min_factor "
    "backtrack rank_rtol rank_atol y_init_max adaptive_monotone_init mu_max_fact mu_min_adaptive "
    "filter_margin_fact filter_max_margin sigma_max sigma_min sigma_tol golden bound_relax"
)


_INT_NAMES = "soc_max sigma_steps"


class _ConstantsC(ctypes.Structure):
    """``struct ipm_constants``."""

    _fields_ = [*_fields(ctypes.c_double, _CONSTANT_NAMES), *_fields(ctypes.c_int, _INT_NAMES)]


class _HooksC(ctypes.Structure):
    """``struct ipm_hooks``: Python's signal poll and GIL, and a Python evaluator's flag."""

    _fields_ = [
        *_fields(ctypes.c_void_p, "check save restore"),
        ("interval_s", ctypes.c_double),
        ("done", ctypes.c_void_p),
    ]


class _ResultC(ctypes.Structure):
    """``struct ipm_result``."""

    _fields_ = [
        *_fields(ctypes.c_double, "f kkt_s eval_s cpu_s"),
        *_fields(ctypes.c_int, "iter_count status n_kkt n_factor n_resolve"),
    ]


def source() -> str:
    """The library's one source text (what its content hash covers)."""
    texts = [(HERE / name).read_text() for name in SOURCES]
    texts[-1] = texts[-1].replace(INCLUDE, "/* stage_eval.h: above */")
    return "\n".join(texts)


@cache
def _library() -> Any:
    lib = ctypes.PyDLL(str(build(source(), "ipm_loop", cache_dir(), link=("-lm",))))
    vp = ctypes.c_void_p
    lib.ipm_solve.restype = ctypes.c_int
    lib.ipm_solve.argtypes = [vp] * 16
    lib.ipm_ws_new.restype = vp
    lib.ipm_ws_new.argtypes = []
    lib.ipm_ws_free.restype = None
    lib.ipm_ws_free.argtypes = [vp]
    return lib


def load() -> None:
    """Build (or find in the compile cache) and load the library now: a machine that cannot
    build it fails here (:class:`~starship_mj.errors.EnvironmentFailure`), before any solve."""
    _library()


def _address(function: Any) -> int:
    address = ctypes.cast(function, ctypes.c_void_p).value
    assert address is not None
    return address


def _hooks(done: int | None) -> _HooksC:
    """The C's hooks: ``PyErr_CheckSignals`` (runs pending Python signal handlers, GIL held; -1
    if one raised), ``PyEval_SaveThread`` / ``PyEval_RestoreThread``, and ``done``: the address
    of a Python evaluator's flag (None for an evaluator in C)."""
    api = ctypes.pythonapi
    return _HooksC(
        _address(api.PyErr_CheckSignals),
        _address(api.PyEval_SaveThread),
        _address(api.PyEval_RestoreThread),
        POLL_INTERVAL_S,
        done,
    )


@cache
def _c_hooks() -> _HooksC:
    """The hooks of a solve evaluating in C (no callback flag)."""
    return _hooks(None)


class _Workspace:
    """One ``ipm_ws`` (ipm_loop.c): what the solves of one structure keep from call to call,
    freed with this object. Used by one solve at a time."""

    def __init__(self) -> None:
        self._lib = _library()
        self.address = self._lib.ipm_ws_new()
        if not self.address:
            raise MemoryError("the interior point's workspace")

    def __del__(self) -> None:
        address, self.address = getattr(self, "address", None), None
        if address:
            self._lib.ipm_ws_free(address)


class PythonEvaluator:
    """stage_eval.h's evaluator as ctypes callbacks into :meth:`StageBlocks.values` and
    :meth:`StageBlocks.derivatives` (the reference the C evaluator is checked against).

    ``pending`` holds an exception a callback met (an interrupt, say): that evaluation and every
    later one fail, and :func:`solve` raises it when the C returns.
    """

    def __init__(self, blocks: StageBlocks, par: np.ndarray) -> None:
        self.blocks, self.par = blocks, par
        self.pending: BaseException | None = None
        self._views: dict[tuple[int, int], np.ndarray] = {}
        self._struct = RicEvaluator(None, VALUES(self._values), DERIVATIVES(self._derivatives))
        # Set by each callback that runs its body; the C reads it after the call.
        self._done = ctypes.c_int(0)
        self.hooks = _hooks(ctypes.addressof(self._done))

    @property
    def address(self) -> int:
        """The ``ric_evaluator*`` the C is given."""
        return ctypes.addressof(self._struct)

    def _view(self, address: int, n: int) -> np.ndarray:
        """The C's array of ``n`` doubles at ``address`` (its buffers live through one solve)."""
        key = (address, n)
        view = self._views.get(key)
        if view is None:
            view = np.ctypeslib.as_array((ctypes.c_double * n).from_address(address))
            self._views[key] = view
        return view

    # The callbacks the C calls: their try is their first statement, and its first says the body
    # ran. A signal handler that runs before it (at the callback's first bytecode) raises where
    # nothing can catch it: ctypes prints it as ignored, the flag stays unset, and the C stops
    # the solve (docs/optimize.md, "The iteration in C").
    def _values(self, ctx: Any, w: int, f: int, g: int) -> int:
        try:
            self._done.value = 1
            if self.pending is None:
                self.values(w, f, g)
                return 0
        except BaseException as exc:  # noqa: BLE001 -- carried to the caller through the C
            self.pending = exc
        return 1

    def _derivatives(
        self, ctx: Any, w: int, y: int, f: int, g: int, grad_f: int, jt_y: int, raw: int
    ) -> int:
        try:
            self._done.value = 1
            if self.pending is None:
                self.derivatives(w, y, f, g, grad_f, jt_y, raw)
                return 0
        except BaseException as exc:  # noqa: BLE001 -- carried to the caller through the C
            self.pending = exc
        return 1

    def values(self, w: int, f: int, g: int) -> None:
        """stage_eval.h's ``values`` on the C's arrays at these addresses."""
        b = self.blocks
        ev = b.values(self._view(w, b.n_w), self.par)
        self._view(f, 1)[0] = ev.f
        self._view(g, b.n_g)[:] = ev.g

    def derivatives(self, w: int, y: int, f: int, g: int, grad_f: int, jt_y: int, raw: int) -> None:
        """stage_eval.h's ``derivatives`` on the C's arrays at these addresses."""
        b = self.blocks
        d = b.derivatives(self._view(w, b.n_w), self.par, self._view(y, b.n_g))
        self._view(f, 1)[0] = d.f
        self._view(g, b.n_g)[:] = d.g
        self._view(grad_f, b.n_w)[:] = d.grad_f
        self._view(jt_y, b.n_w)[:] = d.jt_y
        self._view(raw, b.raw.size)[:] = d.raw


def evaluator(blocks: StageBlocks, par: np.ndarray, kind: str) -> Any:
    """The evaluator of one solve: ``kind`` "python" (:class:`PythonEvaluator`) or "c"
    (``blocks.lend_c_evaluator(par)``: the compiled stage functions called from C,
    :class:`optimize.stage_eval.CEvaluator`, handed back after the solve). Either has
    ``address`` (a ``ric_evaluator*``, valid while the object lives) and ``pending`` (an
    exception to raise after the solve)."""
    return blocks.lend_c_evaluator(par) if kind == "c" else PythonEvaluator(blocks, par)


class _StructureArrays:
    """What one :class:`optimize.ipm._Structure` gives the C, made once: its index arrays as
    int32, an ``ipm_problem`` with every field but the per-call ones (bounds) filled, and the
    kept workspaces (:meth:`lend`)."""

    def __init__(self, prob: Any) -> None:
        as_i32 = lambda a: np.ascontiguousarray(a, dtype=np.int32)  # noqa: E731
        shape, gat, blocks = prob.shape, prob.gat, prob.blocks
        self.arrays = {n: as_i32(getattr(shape, n)) for n in ("nx", "nu", "ne", "ni")}
        self.arrays |= {
            "idx_eq": as_i32(np.flatnonzero(prob.eq)),
            "idx_in": as_i32(prob.ineq),
            "gap_rows": as_i32(blocks.gap_rows),
            "mu_row": as_i32(prob.mu_row),
            "e_src": as_i32(prob.e_src),
            **{f"gat_{n}": as_i32(gat[n]) for n in ("H", "AB", "CD", "GI")},
        }
        self.n_fixed_rows = int(np.sum(prob.mu_row < 0))
        self.index = np.arange(blocks.n_w, dtype=np.int32)
        c = self.template = _ProblemC()
        c.n_w, c.n_g, c.n_raw, c.N = blocks.n_w, blocks.n_g, blocks.raw.size, shape.n_stages - 1
        sizes = {"n_eq": "idx_eq", "n_in": "idx_in", "n_gap": "gap_rows", "n_e": "e_src"}
        sizes |= {f"n_{n}": f"gat_{n}" for n in ("H", "AB", "CD", "GI")}
        for size, name in sizes.items():
            setattr(c, size, int(self.arrays[name].size))
        for name, a in self.arrays.items():
            setattr(c, name, a.ctypes.data)
        c.row_relax = prob.row_relax
        self._idle: list[_Workspace] = []

    def lend(self) -> _Workspace:
        """A workspace for one solve: one a finished solve handed back (:meth:`keep`), else a
        new one. Concurrent solves each get their own."""
        try:
            return self._idle.pop()  # atomic: two solves never get the same one
        except IndexError:
            return _Workspace()

    def keep(self, ws: _Workspace) -> None:
        """Keep ``ws`` for the next :meth:`lend` (its solve is over)."""
        self._idle.append(ws)


_ARRAYS: WeakKeyDictionary[Any, _StructureArrays] = WeakKeyDictionary()


def _problem(prob: Any) -> tuple[_ProblemC, list[Any]]:
    """The C's ``ipm_problem`` of one call, and what it points into (keep it alive)."""
    st = _ARRAYS.get(prob.structure)
    if st is None:
        st = _ARRAYS[prob.structure] = _StructureArrays(prob)
    index = st.index  # arange(n_w) as int32: a mask's indices by selection
    per_call: dict[str, np.ndarray] = {
        "idx_l": index[prob.has_l],
        "idx_u": index[prob.has_u],
        "idx_fix": index[prob.fixed],
        "lbx": np.ascontiguousarray(prob.lbx, dtype=np.float64),
        "ubx": np.ascontiguousarray(prob.ubx, dtype=np.float64),
    }
    n_fix = per_call["idx_fix"].size
    if n_fix != st.n_fixed_rows:
        raise ValueError(f"{n_fix} fixed variables but {st.n_fixed_rows} fixed rows")
    c = _ProblemC.from_buffer_copy(st.template)
    c.n_l, c.n_u, c.n_fix = per_call["idx_l"].size, per_call["idx_u"].size, n_fix
    for name, a in per_call.items():
        setattr(c, name, a.ctypes.data)
    return c, [st, *per_call.values()]


@lru_cache(maxsize=64)
def _options(options: Any, duals: bool) -> _OptionsC:
    """The C's options (read only there) of one ``IPMOptions`` (frozen) and start."""
    o = _OptionsC()
    for name in ("tol", "mu_init", "bound_push", "bound_frac", "max_cpu_s"):
        setattr(o, name, float(getattr(options, name)))
    o.max_iter, o.warm, o.print_level = options.max_iter, options.warm, options.print_level
    o.duals, o.least_squares_y = duals, options.least_squares_y
    o.adaptive = options.mu_strategy == "adaptive"
    return o


def _constants(constants: dict[str, float]) -> _ConstantsC:
    key = (tuple(constants.items()), riccati.RANK_RTOL, riccati.RANK_ATOL)
    cached = _CONSTANTS.get(key)
    if cached is None:
        cached = _CONSTANTS[key] = _make_constants(constants)
    return cached


_CONSTANTS: dict[tuple, _ConstantsC] = {}


def _make_constants(constants: dict[str, float]) -> _ConstantsC:
    c = _ConstantsC()
    values = {**constants, "rank_rtol": riccati.RANK_RTOL, "rank_atol": riccati.RANK_ATOL}
    for name in _CONSTANT_NAMES.split():
        setattr(c, name, float(values[name]))
    for name in _INT_NAMES.split():
        setattr(c, name, int(values[name]))
    return c


def solve(
    prob: Any,
    options: Any,
    constants: dict[str, float],
    w0: np.ndarray,
    multipliers: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> tuple[Any, ...]:
    """One solve of :class:`optimize.ipm._Problem` ``prob`` from ``w0`` in C; ``multipliers``:
    the start's bound and slack multipliers ``(zl, zu, v)`` (:meth:`optimize.ipm._Run._start`'s
    from a warm start's duals), else the C's central-path or unit ones.

    Returns ``(w, s, y, zl, zu, v, fixed_multipliers, f, stats, lam_g, lam_x)``: the last
    iterate as :class:`optimize.ipm._Point`'s fields, the fixed variables' multipliers, the cost
    of the last derivatives, :meth:`optimize.ipm.RiccatiSolver.stats`, and the multipliers as
    :class:`~optimize.ipm.RiccatiSolver` returns them (IPOPT's signs, stage layout: assembled in
    the C, as :func:`optimize.ipm.assembled_multipliers` does). Raises the exception an
    interrupt (or a Python evaluator) raised during the solve, and MemoryError when the C ran
    out of memory.
    """
    if np.size(w0) != prob.blocks.n_w:  # the C writes n_w doubles into it
        raise ValueError(f"x0 has {np.size(w0)} entries, the problem {prob.blocks.n_w}")
    problem, keep = _problem(prob)
    n_in = int(problem.n_in)
    w = np.array(w0, dtype=np.float64)
    out = {
        "s": np.zeros(n_in),
        "y": np.zeros(problem.n_g),
        "zl": np.zeros(problem.n_l),
        "zu": np.zeros(problem.n_u),
        "v": np.zeros(n_in),
        "fixed": np.zeros(problem.n_fix),
        "lam_g": np.empty(problem.n_g),
        "lam_x": np.empty(problem.n_w),
    }
    if multipliers is not None:
        for name, given in zip(("zl", "zu", "v"), multipliers, strict=True):
            out[name][:] = given
    opts, consts, result = (
        _options(options, multipliers is not None),
        _constants(constants),
        _ResultC(),
    )
    if options.print_level:
        sys.stdout.flush()  # the C prints its iteration lines after what Python printed before
    ref = ctypes.byref
    ev = evaluator(prob.blocks, prob.par, options.evaluator)
    arrays = keep[0]
    ws = arrays.lend()
    try:
        _library().ipm_solve(
            ref(problem),
            ref(opts),
            ref(consts),
            ev.address,
            ref(getattr(ev, "hooks", None) or _c_hooks()),
            ws.address,
            w.ctypes.data,
            *[a.ctypes.data for a in out.values()],
            ref(result),
        )
    finally:
        arrays.keep(ws)
        prob.blocks.keep_c_evaluator(ev)
    del keep
    if ev.pending is not None:
        raise ev.pending
    if result.status == OUT_OF_MEMORY:  # an environment fault, never a solver's result
        raise MemoryError("the interior point's arrays in C")
    status = STATUS[result.status]
    if status == "User_Requested_Stop":  # no exception came with it: one escaped a callback
        interrupts.check()
        raise KeyboardInterrupt
    stats = {
        "iter_count": result.iter_count,
        "return_status": status,
        "success": status == "Solve_Succeeded",
        "kkt_s": result.kkt_s,
        "eval_s": result.eval_s,
        "t_proc_total": result.cpu_s,
        "kkt_factorizations": result.n_factor,
        "kkt_resolves": result.n_resolve,
        "loop": "c",
    }
    point = [out[n] for n in ("s", "y", "zl", "zu", "v", "fixed")]
    return (w, *point, result.f, stats, out["lam_g"], out["lam_x"])
