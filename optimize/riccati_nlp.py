"""The stage-ordered transcription solved by our own interior-point method (``solver="riccati"``).

The counterpart of :func:`optimize.stages.build_fatrop_nlp`: the same stage layout and maps
(:func:`optimize.stages.stage_nlp`), so bounds, starts and results are shared with IPOPT's
layout, but the solver is :class:`optimize.ipm.RiccatiSolver` on the stage functions' blocks
(:class:`optimize.stage_blocks.StageBlocks`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from typing import Any

import numpy as np

from optimize.ipm import IPMOptions, RiccatiSolver
from optimize.stage_blocks import StageBlocks
from optimize.stages import (
    StageMaps,
    stage_built_nlp,
    stage_functions,
    stage_nlp,
    stage_parameters,
    stage_shape,
)
from optimize.transcription import (
    CACHE_SIZE,
    PARAM_NAMES,
    BuiltNLP,
    Layout,
    Mesh,
    NLPProblem,
    Scaling,
    nlp_problem,
    structure_key,
)
from starship_mj.fingerprint import ContentCache
from starship_mj.planning import PlanModel

# A warm start's barrier parameter and bound push (the duals start on its central path); the
# cold start's are IPOPT's 0.1 and 1e-2. Measured (iterations of the Replanner's four moved
# starts; the seed's presolve + warm refined solve): mu 1e-4 12, 11, 11, 15; 31 - 1e-6 11, 10, 8,
# 16; 28 - 1e-7 10, 9, 8, 14; 28 - 1e-8 12, 13, 9, 13; 29 (push 1e-8 instead: no better).
WARM_MU_INIT = 1e-7
WARM_BOUND_PUSH = 1e-6
# Warm starts take the previous solution's bound and inequality multipliers (warm_duals).
DUAL_WARM_START = True
# The barrier update (optimize.ipm.IPMOptions.mu_strategy) of a cold start, and of a warm one
# (its barrier parameter starts near its end, WARM_MU_INIT). Measured, iterations (seed presolve
# + refined solve; warm re-solve; the Replanner's four moved starts), with the multipliers, and
# bench/solver_robustness.py's 200 starts: adaptive / adaptive 12 + 7; 8; 8, 6, 4, 6; 200 --
# adaptive / monotone 12 + 6; 8; 7, 6, 5, 4; 199 -- monotone / monotone 18 + 6; 8; 7, 6, 5, 4;
# 199 (docs/optimize.md, "Fewer iterations").
MU_STRATEGY = "adaptive"
WARM_MU_STRATEGY = "adaptive"
# Compile the stage functions to C (one stage's code per segment size, a few seconds once).
STAGE_FUNCTIONS_IN_C = False
# Where the interior point's iteration runs (IPMOptions.loop): "python" (the reference) or "c"
# (optimize/ipm_loop.c, one call per solve).
IPM_LOOP = "c"
# What that C loop evaluates the NLP with (IPMOptions.evaluator): "python" (callbacks into the
# stage blocks) or "c" (the compiled stage functions called from C, optimize/stage_eval.c). The
# two give the same bits; "c" compiles a shape's stage functions on its first solve (~1 s CPU,
# cached on disk by content; every vehicle and scaling of the shape shares them), then
# evaluates ~20x faster. `evaluations` overrides it.
IPM_EVALUATOR = "c"
_EVALUATOR: ContextVar[str | None] = ContextVar("riccati_evaluator", default=None)


@contextmanager
def evaluations(kind: str) -> Iterator[None]:
    """Within this block (this thread or task), riccati solves evaluate with ``kind``
    (``"python"`` or ``"c"``) instead of :data:`IPM_EVALUATOR`: e.g. a caller that solves a new
    shape at every call (constraint set, segment sizes: ``stages.stage_shape``) and cannot wait
    for each one's compile; a new vehicle or scaling compiles nothing, and both give the same
    bits (the tests compare them)."""
    token = _EVALUATOR.set(kind)
    try:
        yield
    finally:
        _EVALUATOR.reset(token)


_CACHE: ContentCache[BuiltNLP] = ContentCache(CACHE_SIZE)
# The stage maps and blocks of a structure, shared by its option sets (the presolve's tolerance,
# the refined solve's warm options) and by every vehicle and scaling of its shape (the stage
# functions read those from their parameters: optimize.stages.stage_shape); only the solver
# object is per option set and physics.
_STRUCTURES: ContentCache[tuple[StageMaps, StageBlocks]] = ContentCache(CACHE_SIZE)


def clear_cache() -> None:
    """Forget every built structure (benchmarks time cold builds with this)."""
    _CACHE.clear()
    _STRUCTURES.clear()


def _structure(
    model: PlanModel, mesh: Mesh, scaling: Scaling, layout: Layout, problem: NLPProblem
) -> tuple[StageMaps, StageBlocks]:
    """The stage maps and blocks of one structure (cached by its shape and segment sizes:
    without the solver's options, the vehicle's numbers and the scaling)."""
    sizes = tuple(int(d) for d in mesh.segment_sizes)
    key = (STAGE_FUNCTIONS_IN_C, stage_shape(model, scaling, problem), sizes)

    def make() -> tuple[StageMaps, StageBlocks]:
        _, maps = stage_nlp(model, mesh, scaling, layout, problem, graph=False)
        stage_funs, end_fun = stage_functions(model, mesh, scaling, problem)
        n_x = int(end_fun.size1_in(0))
        eq = maps.ubg == 0.0
        return maps, StageBlocks(
            stage_funs, end_fun, list(sizes), n_x, eq, in_c=STAGE_FUNCTIONS_IN_C
        )

    return _STRUCTURES.get(key, make)


class PhysicsSolver(RiccatiSolver):
    """:class:`optimize.ipm.RiccatiSolver` on a structure's shared blocks for one vehicle and
    scaling: each call's ``p`` (the NLP's parameters, then the segment lengths) gets the stage
    physics vector (:func:`optimize.stages.stage_parameters`) after the NLP's parameters, as
    the stage functions read it."""

    def __init__(self, blocks: StageBlocks, options: IPMOptions, physics: np.ndarray) -> None:
        super().__init__(blocks, options)
        self.physics = np.asarray(physics, dtype=float)

    def __call__(self, *, p: Any, **given: Any) -> dict[str, Any]:
        par = np.asarray(p, dtype=float).ravel()
        n = len(PARAM_NAMES)
        return super().__call__(p=np.concatenate([par[:n], self.physics, par[n:]]), **given)


def riccati_options(ipopt: dict[str, Any]) -> IPMOptions:
    """The interior point's options from the IPOPT ones: tolerance, iteration and CPU limits,
    verbosity; a warm start (``warm_start_init_point``) starts at :data:`WARM_MU_INIT` with the
    barrier update :data:`WARM_MU_STRATEGY`, a cold one takes :data:`MU_STRATEGY`; the equality
    multipliers start at their least-squares estimate with the adaptive update."""
    warm = ipopt.get("warm_start_init_point") == "yes"
    strategy = WARM_MU_STRATEGY if warm else MU_STRATEGY
    return IPMOptions(
        tol=float(ipopt["tol"]),
        max_iter=int(ipopt["max_iter"]),
        max_cpu_s=float(ipopt.get("max_cpu_time", math.inf)),
        print_level=1 if ipopt.get("print_level", 0) else 0,
        warm=warm,
        mu_init=WARM_MU_INIT if warm else 0.1,
        bound_push=WARM_BOUND_PUSH if warm else 1e-2,
        bound_frac=WARM_BOUND_PUSH if warm else 1e-2,
        mu_strategy=strategy,
        least_squares_y=strategy == "adaptive",
        loop=IPM_LOOP,
        evaluator=_EVALUATOR.get() or IPM_EVALUATOR,
    )


def build_riccati_nlp(
    model: PlanModel,
    mesh: Mesh,
    scaling: Scaling,
    problem: NLPProblem | None = None,
    *,
    options: IPMOptions,
    **fields: Any,
) -> BuiltNLP:
    """The cached interior-point solver of the stage-ordered transcription (the same
    ``problem``, or its fields as keywords), described in the IPOPT layout like FATROP's."""
    problem = nlp_problem(problem, fields)
    opts = dataclasses.asdict(options)
    key = ("riccati", STAGE_FUNCTIONS_IN_C, *structure_key(model, mesh, scaling, problem, opts))

    def make() -> BuiltNLP:
        t0 = time.perf_counter()
        layout = Layout(mesh.n_nodes, problem.n_path, model.layout.size)
        maps, blocks = _structure(model, mesh, scaling, layout, problem)
        solver = PhysicsSolver(blocks, options, stage_parameters(model, scaling, problem))
        described = (model, mesh, scaling, layout, problem)
        build_s = time.perf_counter() - t0
        return stage_built_nlp(solver, maps, described, "riccati", opts, build_s)

    return _CACHE.get(key, make)


def warm_duals(nlp: BuiltNLP, args: dict[str, Any]) -> dict[str, np.ndarray] | None:
    """A warm start's multipliers (IPOPT layout, ``args``' ``lam_g0`` and ``lam_x0``) for our
    interior point, in the stage layout (:meth:`optimize.stages.StageMaps.bound_duals`); None
    for another stage solver (FATROP takes a primal start only), for a start without them, and
    with :data:`DUAL_WARM_START` off."""
    if nlp.solver_name != "riccati" or args.get("lam_x0") is None or not DUAL_WARM_START:
        return None
    assert nlp.stages is not None
    lam_g, lam_x = np.asarray(args["lam_g0"]).ravel(), np.asarray(args["lam_x0"]).ravel()
    return nlp.stages.bound_duals(lam_g, lam_x)
