"""LGR-segment direct collocation of the landing problem, built once per structure and cached.

The transcription (``docs/optimize.md``)
---------------------------------------
The normalised time ``s = t / t_f`` in ``[0, 1]`` is split into segments; segment ``j`` has ``d_j``
collocation points: its start and ``d_j - 1`` interior Legendre-Gauss-Radau (LGR) points. The state
is
a decision variable at the N collocation points plus the final time (N + 1 points, shared at segment
boundaries, so states are continuous); the control is a decision variable at the N collocation
points. In each segment the dynamics are imposed at the collocation points through the LGR
differentiation matrix,

    D_j @ X_j = (h_j / 2) * f(X_i, U_i),      h_j = t_f * (length of segment j in s),

and the cost is the LGR quadrature of the running cost. This is exactly the interpolant of
:class:`starship_mj.trajectory.Trajectory`. Segments of modest degree keep the KKT matrix block
sparse, so one IPOPT iteration costs O(N).

Everything that changes between neighbouring problems (boundary states, control bounds, cost
weights, the landing point's north coordinate) enters through bounds or NLP parameters, so the
built solver is reused: :func:`build_nlp` caches on the physics, the mesh, the constraint set
(:class:`NLPProblem`), the scaling and the IPOPT options, and solvers that differ only in their
options share one expression graph.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import OrderedDict
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import casadi as ca
import numpy as np

from optimize import derivatives
from optimize.compiled import compiled_nlpsol, nlp_library
from starship_mj.physics import (
    BASE_LAYOUT,
    N_CONTROLS,
    PHI,
    R_NORTH,
    R_UP,
    V_NORTH,
    V_UP,
    StateLayout,
    VehicleParams,
    casadi_ops,
    hull_corner_heights,
    params_key,
)
from starship_mj.planning import PlanModel
from starship_mj.trajectory import differentiation_matrix, lagrange_matrix, lgr_points

# Collocation points per segment. Measured (docs/optimize.md): 4 is the fastest at 100 and 800
# nodes with max |H| ~2e-5 at 100 nodes (3 reaches only 1e-4; 5-10 are 1.3-2x slower).
DEFAULT_DEGREE = 4
# Parameters of the NLP (values passed at solve time, not baked into the built solver).
PARAM_NAMES = (
    "throttle_weight",
    "gimbal_weight",
    "landing_north_m",
    "tan_glide_slope",
    "throttle_rate_max_per_s",
    "gimbal_rate_max_rad_s",
    "approach_accel_m_s2",
    "pad_distance_weight_per_m2",
)
# Positions of the rate limits in PARAM_NAMES, in control order (throttle, gimbal).
RATE_PARAMS = (4, 5)
# Positions of the terminal-approach shape and of the pad-distance weight in PARAM_NAMES.
APPROACH_PARAM, PAD_PARAM = 6, 7
# Final-time bounds (s): wide, only there to keep t_f positive and finite.
T_FINAL_MIN_S = 0.1
T_FINAL_MAX_S = 1000.0
# "mx": an MX graph of the SX point function mapped over the points (the graph does not grow
# with N: builds in ~40 ms at 100 nodes); "sx": one SX expression graph, ~1.4x faster IPOPT
# iterations but ~8x slower to build (docs/optimize.md has the measurements); "mx-expand": the
# MX graph expanded to SX by nlpsol (same as "sx").
SYMBOLICS = "custom"
# Compile every function IPOPT evaluates to C (optimize.compiled: built once per content,
# cached on disk). Off: ~3-5 s of compiling per new structure, once per machine, for ~20 % less
# solve CPU at 100 nodes (docs/optimize.md, "Compiled solvers").
COMPILED = False
# How many built solvers to keep (each ~ a few MB at 1600 nodes).
CACHE_SIZE = 16


@dataclass(frozen=True)
class Mesh:
    """Segments of LGR collocation points on normalised time ``s`` in [0, 1].

    Attributes
    ----------
    segment_sizes : ndarray of int, shape (n_segments,)
        Collocation points per segment; sums to N.
    s : ndarray, shape (N + 1,)
        Normalised times of the N collocation points and of the end (1.0).
    quad_weights : ndarray, shape (N,)
        Quadrature weights on ``s`` in [0, 1]: ``integral_0^1 g ds ~ sum(quad_weights * g_i)``.
    seg_half_length : ndarray, shape (N,)
        Half the segment length (in s) of each collocation point's segment.
    """

    segment_sizes: np.ndarray
    s: np.ndarray
    quad_weights: np.ndarray
    seg_half_length: np.ndarray
    lgr_weights: np.ndarray  # (N,) LGR weights on [-1, 1) of each point in its segment

    @property
    def segment_lengths(self) -> np.ndarray:
        """Segment lengths in s, shape (n_segments,)."""
        return 2.0 * self.seg_half_length[self.starts[:-1]]

    @property
    def n_nodes(self) -> int:
        return int(self.segment_sizes.sum())

    @property
    def starts(self) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(self.segment_sizes)]).astype(int)

    def differentiation_triplets(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rows, columns and values of the (N, N + 1) block matrix of the segments' D matrices."""
        rows, cols, vals = [], [], []
        for j, d in enumerate(self.segment_sizes):
            a = int(self.starts[j])
            block = segment_d(int(d))
            r, c = np.nonzero(np.ones_like(block))
            rows.append(a + r)
            cols.append(a + c)
            vals.append(block[r, c])
        return np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)

    def differentiation_block(self) -> np.ndarray:
        """Dense (N, N + 1) matrix stacking each segment's (d_j, d_j + 1) LGR D matrix."""
        big = np.zeros((self.n_nodes, self.n_nodes + 1))
        r, c, v = self.differentiation_triplets()
        big[r, c] = v
        return big


@lru_cache(maxsize=64)
def _lgr(n: int) -> tuple[np.ndarray, np.ndarray]:
    return lgr_points(n), lgr_weights(n)


def lgr_weights(n: int) -> np.ndarray:
    """Quadrature weights of the ``n`` LGR points on [-1, 1); shape (n,)."""
    tau = lgr_points(n)
    if n == 1:
        return np.array([2.0])
    p = np.polynomial.legendre.legval(tau, np.eye(n)[n - 1])
    w = (1.0 - tau) / (n * n * p * p)
    w[0] = 2.0 / (n * n)
    return w


def sparse_dm(n_rows: int, n_cols: int, rows: Any, cols: Any, vals: Any) -> ca.DM:
    """A sparse DM from unique (row, column, value) triplets, without a dense intermediate."""
    rows, cols, vals = np.asarray(rows), np.asarray(cols), np.asarray(vals, dtype=float)
    order = np.lexsort((rows, cols))
    sp = ca.Sparsity.triplet(n_rows, n_cols, rows[order].tolist(), cols[order].tolist())
    return ca.DM(sp, vals[order])


@lru_cache(maxsize=64)
def segment_d(d: int) -> np.ndarray:
    """(d, d + 1): the LGR differentiation matrix of a segment of ``d`` points and its end."""
    nodes = np.concatenate([lgr_points(d), [1.0]])
    return differentiation_matrix(nodes)[:d, :]


def make_mesh(n_nodes: int, degree: int = DEFAULT_DEGREE) -> Mesh:
    """``n_nodes`` collocation points in segments of ``degree`` (or ``degree + 1``) points.

    A single segment (``degree >= n_nodes``) is the global LGR pseudospectral method. Segment
    lengths are proportional to their point counts, so the points are nearly uniform in density.
    """
    if n_nodes < 1 or degree < 1:
        raise ValueError("need n_nodes >= 1 and degree >= 1")
    n_seg = max(1, int(round(n_nodes / degree)))
    base, extra = divmod(n_nodes, n_seg)
    sizes = np.array([base + 1] * extra + [base] * (n_seg - extra), dtype=int)
    return mesh_with_lengths(sizes, sizes / n_nodes)


def mesh_with_lengths(sizes: np.ndarray, lengths: np.ndarray) -> Mesh:
    """A mesh of segments with given point counts and lengths in s (normalised to sum 1)."""
    sizes = np.asarray(sizes, dtype=int)
    lengths = np.asarray(lengths, dtype=float)
    lengths = lengths / lengths.sum()
    bounds = np.concatenate([[0.0], np.cumsum(lengths)])
    bounds[-1] = 1.0
    n = int(sizes.sum())
    s, qw, half, lw = np.empty(n + 1), np.empty(n), np.empty(n), np.empty(n)
    s[n] = 1.0
    starts = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
    for d in np.unique(sizes):  # every segment of d points at once (the same arithmetic)
        js = np.flatnonzero(sizes == d)
        a, b = bounds[js, None], bounds[js + 1, None]
        tau, w = _lgr(int(d))
        at = starts[js, None] + np.arange(d)
        s[at] = a + (tau + 1.0) * (b - a) / 2.0
        qw[at] = w * (b - a) / 2.0
        half[at] = (b - a) / 2.0
        lw[at] = w
    return Mesh(sizes, s, qw, half, lw)


@dataclass(frozen=True)
class Scaling:
    """Variables in the NLP are physical / scale (states, controls) and t_f / time_s."""

    state: tuple[float, ...]  # (N_STATES,), in the layout's order
    control: tuple[float, float]
    time_s: float


def _power_of_two(value: float) -> float:
    return float(2.0 ** math.ceil(math.log2(max(value, 1.0))))


def scaling_for(
    distance_m: float,
    speed_m_s: float,
    gimbal_max_rad: float,
    layout: StateLayout = BASE_LAYOUT,
    mass_kg: float = 1.0,
) -> Scaling:
    """Scales from the problem's size, rounded to powers of two.

    Rounding keeps neighbouring scenarios (a start moved by a few metres) on the same cached NLP.
    ``mass_kg`` scales the mass state when ``layout`` has one.
    """
    pos = _power_of_two(distance_m)
    vel = _power_of_two(speed_m_s)
    by_name = {"r_up": pos, "r_north": pos, "v_up": vel, "v_north": vel, "phi": 1.0, "omega": 1.0}
    by_name["mass"] = _power_of_two(mass_kg)
    return Scaling(
        state=tuple(by_name[name] for name in layout.names),
        control=(1.0, 2.0 ** math.ceil(math.log2(gimbal_max_rad))),
        time_s=pos / vel,
    )


@dataclass(frozen=True)
class Layout:
    """Where each quantity lives in the NLP vectors."""

    n_nodes: int
    n_path: int  # path constraints per state point
    n_states: int = BASE_LAYOUT.size

    @property
    def n_x(self) -> int:
        return self.n_states * (self.n_nodes + 1)

    @property
    def n_u(self) -> int:
        return N_CONTROLS * self.n_nodes

    @property
    def n_w(self) -> int:
        return self.n_x + self.n_u + 1

    @property
    def n_defects(self) -> int:
        return self.n_states * self.n_nodes

    def split(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """Scaled NLP vector -> (X (N+1, n_states), U (N, 2), t_f), still scaled."""
        w = np.asarray(w, dtype=float).ravel()
        x = w[: self.n_x].reshape(self.n_nodes + 1, self.n_states)
        u = w[self.n_x : self.n_x + self.n_u].reshape(self.n_nodes, N_CONTROLS)
        return x, u, float(w[-1])

    def join(self, x: np.ndarray, u: np.ndarray, tf: float) -> np.ndarray:
        return np.concatenate([np.ravel(x), np.ravel(u), [tf]])


@dataclass
class BuiltNLP:
    """A built IPOPT solver and everything needed to use it."""

    solver: Any
    mesh: Mesh
    layout: Layout
    scaling: Scaling
    ground_clearance: bool
    glide_slope: bool
    build_time_s: float
    options: dict[str, Any]
    model: PlanModel
    # Bounds of the constraint vector g (defects, path constraints, control-rate constraints).
    lbg: np.ndarray
    ubg: np.ndarray
    # Which controls (throttle, gimbal) carry a rate limit.
    rate_limited: tuple[bool, bool] = (False, False)
    # "ipopt", or "fatrop": then ``solver`` runs the stage-ordered NLP of optimize.stages and
    # ``stages`` maps its vectors to this layout (which ``lbg``/``ubg`` still describe).
    solver_name: str = "ipopt"
    stages: Any = None
    # The ground clearance shaped by 1/2 k tau^2 (time-to-go tau); the pad-distance cost term.
    approach: bool = False
    pad_cost: bool = False


@dataclass(frozen=True)
class Handover:
    """A running-cost term that settles the plan before it reaches the ground (MPC re-plans).

    ``1/2 integral exp(-h / height_m) (w_lat v_north^2 + w_sink e^2) dt``, with ``h = r_up -
    landing_up_m`` the CM's height over its landing height (m) and ``e = max(0, -v_up - k h -
    margin)`` the sink rate beyond the descent-rate profile ``v_up = -k h`` that the terminal law
    flies: near the ground the plan pays for lateral speed and for coming down faster than that
    profile. Weighted by height, not by time-to-go: a free final time would otherwise lengthen
    the plan to move its lateral motion away from the end (``docs/guidance.md``, "Hand-over").

    Attributes
    ----------
    lateral_weight_s2_per_m2, sink_weight_s2_per_m2 : float
        ``w_lat``, ``w_sink`` (s^2/m^2, beside the effort cost's weights).
    height_m : float
        The e-folding height of the weight (m, > 0).
    descent_gain_1_s : float
        ``k`` (1/s).
    sink_margin_m_s : float
        ``margin`` (m/s, >= 0).
    landing_up_m : float
        The CM's ``r_up`` at landing (m).
    """

    lateral_weight_s2_per_m2: float
    sink_weight_s2_per_m2: float
    height_m: float
    descent_gain_1_s: float
    sink_margin_m_s: float
    landing_up_m: float


def handover_cost(v_up: Any, v_north: Any, r_up: Any, handover: Handover) -> Any:
    """Twice :class:`Handover`'s running cost at each point (same-shaped CasADi rows, or
    NumPy arrays; SI units)."""
    h = handover
    numeric = isinstance(r_up, np.ndarray | float)
    exp, fmax = (np.exp, np.maximum) if numeric else (ca.exp, ca.fmax)
    height = r_up - h.landing_up_m
    sink = fmax(-v_up - h.descent_gain_1_s * height - h.sink_margin_m_s, 0.0)
    settle = h.lateral_weight_s2_per_m2 * v_north**2 + h.sink_weight_s2_per_m2 * sink**2
    return exp(-height / h.height_m) * settle


@dataclass(frozen=True)
class NLPProblem:
    """The constraint and cost set a built NLP is made of (one argument for both builders).

    Attributes
    ----------
    hull_length_m, hull_diameter_m : float
        The outline whose corners the ground clearance keeps above the ground (m).
    ground_clearance : bool
        The outline's 4 corner heights ``>= 0`` at every state point.
    glide_slope : bool
        The glide-slope cone's 2 half-planes at every state point.
    approach : bool
        The clearance lowered by ``1/2 k tau^2`` at time-to-go ``tau`` (needs ``ground_clearance``).
    pad_cost : bool
        The pad-distance term in the running cost.
    handover : Handover, optional
        The hand-over term in the running cost (the MPC's re-plans; only this module's IPOPT
        transcription builds it).
    rate_limited : tuple of bool, optional
        Which controls (throttle, gimbal) carry a rate limit; None: those the model limits.
    """

    hull_length_m: float
    hull_diameter_m: float
    ground_clearance: bool = False
    glide_slope: bool = False
    approach: bool = False
    pad_cost: bool = False
    rate_limited: tuple[bool, bool] | None = None
    handover: Handover | None = None

    @classmethod
    def of(cls, scenario: Any) -> NLPProblem:
        """The set a :class:`starship_mj.scenario.Scenario` asks for (rate limits: the model's)."""
        c = scenario.constraints
        return cls(
            hull_length_m=float(scenario.vehicle.length_m),
            hull_diameter_m=float(scenario.vehicle.diameter_m),
            ground_clearance=bool(c.ground_clearance),
            glide_slope=c.glide_slope_deg > 0,
            approach=c.approach_accel_m_s2 > 0,
            pad_cost=scenario.cost.pad_distance_weight_per_m2 > 0,
        )

    def limits(self, model: PlanModel) -> tuple[bool, bool]:
        """``rate_limited``, or the controls ``model`` limits when it is None."""
        if self.rate_limited is not None:
            return self.rate_limited
        return (model.throttle_rate_max_per_s > 0, model.gimbal_rate_max_rad_s > 0)

    @property
    def n_path(self) -> int:
        """Path constraints per state point."""
        return (4 if self.ground_clearance else 0) + (2 if self.glide_slope else 0)


def nlp_problem(problem: NLPProblem | None, flags: dict[str, Any]) -> NLPProblem:
    """``problem``, or one from the builders' keyword form (``hull_length_m=..., ...``)."""
    if problem is not None:
        if flags:
            raise TypeError(f"give the problem or its fields, not both: {sorted(flags)}")
        return problem
    return NLPProblem(**flags)


@dataclass(frozen=True)
class _Graph:
    """An NLP's graph without solver options (:func:`_graph`)."""

    nlp: dict[str, Any]
    functions: dict[str, Any]  # jac_g, hess_lag ("custom" symbolics), else empty
    layout: Layout
    lbg: np.ndarray
    ubg: np.ndarray


_CACHE: OrderedDict[tuple[Any, ...], BuiltNLP] = OrderedDict()
_GRAPHS: OrderedDict[tuple[Any, ...], _Graph] = OrderedDict()
_LIBRARIES: OrderedDict[tuple[Any, ...], str] = OrderedDict()  # graph -> its compiled library


def clear_cache() -> None:
    """Forget every built solver and graph (benchmarks time cold builds with this)."""
    _CACHE.clear()
    _GRAPHS.clear()
    _LIBRARIES.clear()


def structure_key(
    model: PlanModel, mesh: Mesh, scaling: Scaling, problem: NLPProblem, options: dict[str, Any]
) -> tuple[Any, ...]:
    """What a built solver depends on: physics, mesh sizes (not lengths: those are parameters),
    scaling, the constraint and cost set (rate limits resolved against ``model``), options."""
    return (
        params_key(model.params),
        model.wind,
        dataclasses.replace(problem, rate_limited=problem.limits(model)),
        tuple(mesh.segment_sizes.tolist()),
        scaling,
        tuple(sorted((k, repr(v)) for k, v in options.items())),
    )


def build_nlp(
    model: PlanModel | VehicleParams,
    mesh: Mesh,
    scaling: Scaling,
    problem: NLPProblem | None = None,
    *,
    ipopt_options: dict[str, Any],
    compiled: bool | None = None,
    **fields: Any,
) -> BuiltNLP:
    """The cached IPOPT solver of the transcription (see module docstring).

    ``compiled`` runs every function IPOPT evaluates as C (the same operations, compiled once
    per graph and machine: :func:`optimize.compiled.compiled_nlpsol`); None takes
    :data:`COMPILED`.

    ``problem`` is the constraint and cost set; its fields may be given as keywords instead
    (``hull_length_m=..., ground_clearance=..., ...``: :class:`NLPProblem`).

    Decision vector (scaled): ``X`` (N+1, n_states) row by row, ``U`` (N, 2) row by row, then
    ``t_f``; n_states from ``model.layout`` (the mass is a 7th state when planned). Constraints:
    the n_states * N collocation defects (state units / scale), then per state point the path
    constraints (``>= 0``, length / position scale): 4 outline corners' heights if
    ``ground_clearance`` (less ``1/2 k tau^2`` at time-to-go ``tau`` if ``approach``:
    :func:`clearance_constraints`), 2 glide-slope half-planes if ``glide_slope``; then the
    control-rate constraints of the controls flagged in ``rate_limited`` (default: those
    ``model`` limits; :func:`rate_constraints`). The steady wind of ``model`` enters the dynamics.
    ``pad_cost`` adds ``1/2 w integral (r_north - north_f)^2 dt`` to the cost (:func:`running_cost`).
    """
    if isinstance(model, VehicleParams):
        model = PlanModel(model)
    problem = nlp_problem(problem, fields)
    rate_limited = problem.limits(model)
    ground_clearance, glide_slope = problem.ground_clearance, problem.glide_slope
    approach, pad_cost = problem.approach, problem.pad_cost
    in_c = COMPILED if compiled is None else compiled
    key = (
        SYMBOLICS,  # as the graph's key: a solver of one graph kind never answers for another
        in_c,
        *structure_key(model, mesh, scaling, problem, ipopt_options),
    )
    cached = _CACHE.get(key)
    if cached is not None:
        _CACHE.move_to_end(key)
        return cached
    t0 = time.perf_counter()
    # One graph serves every option set (a presolve's loose tolerance, the warm options of the
    # refined solve): only IPOPT's own set-up is per option set (docs/optimize.md, "Build").
    graph_key = (SYMBOLICS, *structure_key(model, mesh, scaling, problem, {}))
    graph = _GRAPHS.get(graph_key)
    if graph is None:
        graph = _graph(model, mesh, scaling, problem)
        _GRAPHS[graph_key] = graph
        while len(_GRAPHS) > CACHE_SIZE:
            _GRAPHS.popitem(last=False)
    else:
        _GRAPHS.move_to_end(graph_key)
    solver_options: dict[str, Any] = {
        "ipopt": ipopt_options,
        "print_time": False,
        "record_time": True,
        "expand": SYMBOLICS == "mx-expand",
        **graph.functions,
    }
    if in_c:
        solver = _compiled_solver(graph_key, graph, solver_options)
    else:
        solver = ca.nlpsol("landing", "ipopt", graph.nlp, solver_options)
    built = BuiltNLP(
        solver=solver,
        mesh=mesh,
        layout=graph.layout,
        scaling=scaling,
        ground_clearance=ground_clearance,
        glide_slope=glide_slope,
        build_time_s=time.perf_counter() - t0,
        options=dict(ipopt_options),
        model=model,
        lbg=graph.lbg,
        ubg=graph.ubg,
        rate_limited=rate_limited,
        approach=approach,
        pad_cost=pad_cost,
    )
    _CACHE[key] = built
    while len(_CACHE) > CACHE_SIZE:
        _CACHE.popitem(last=False)
    return built


def _compiled_solver(graph_key: tuple[Any, ...], graph: _Graph, options: dict[str, Any]) -> Any:
    """IPOPT on ``graph`` with every function in C, from the graph's library when this process
    has made it already (a structure's second option set then skips writing the C)."""
    library = _LIBRARIES.pop(graph_key, None)
    if library is None:
        library = nlp_library("landing", "ipopt", graph.nlp, options)
    _LIBRARIES[graph_key] = library
    while len(_LIBRARIES) > CACHE_SIZE:
        _LIBRARIES.popitem(last=False)
    return compiled_nlpsol("landing", "ipopt", graph.nlp, options, library)


def _graph(model: PlanModel, mesh: Mesh, scaling: Scaling, problem: NLPProblem) -> _Graph:
    """The NLP's expression graph (and, with ``SYMBOLICS = "custom"``, its ``jac_g`` and
    ``hess_lag`` functions): everything of a built solver but IPOPT's options."""
    rate_limited = problem.limits(model)
    ground_clearance, glide_slope = problem.ground_clearance, problem.glide_slope
    approach, pad_cost = problem.approach, problem.pad_cost
    n = mesh.n_nodes
    n_st = model.layout.size
    layout = Layout(n, problem.n_path, n_st)

    xs = ca.DM(scaling.state)
    us = ca.DM(scaling.control)
    sym: Any = ca.SX if SYMBOLICS == "sx" else ca.MX  # Any: the graph type is chosen at run time
    w: Any = sym.sym("w", layout.n_w)
    par: Any = sym.sym("p", len(PARAM_NAMES) + len(mesh.segment_sizes))
    # n_states x (N+1) and 2 x N matrices (column k = point k), physical units.
    x_scaled = ca.reshape(w[: layout.n_x], n_st, n + 1)
    u_scaled = ca.reshape(w[layout.n_x : layout.n_x + layout.n_u], N_CONTROLS, n)
    tf = w[-1] * scaling.time_s
    x_phys = x_scaled * ca.repmat(xs, 1, n + 1)
    u_phys = u_scaled * ca.repmat(us, 1, n)

    f_point = point_dynamics(model)
    f_all = f_point.map(n)(x_phys[:, :n], u_phys)  # n_states x N

    d_big = sparse_dm(n, n + 1, *mesh.differentiation_triplets())
    # Segment lengths (in s, summing to 1) are NLP parameters, so a refined mesh with the same
    # segment sizes reuses this solver. half_lengths: 1 x N, each point's segment half length.
    n_seg = len(mesh.segment_sizes)
    seg_len = par[len(PARAM_NAMES) :]
    owner = np.repeat(np.arange(n_seg), mesh.segment_sizes)
    pick = sparse_dm(n_seg, n, owner, np.arange(n), np.ones(n))
    half = 0.5 * ca.mtimes(seg_len.T, pick)
    defects = ca.mtimes(x_scaled, d_big.T) - (f_all / ca.repmat(xs, 1, n)) * (
        tf * ca.repmat(half, n_st, 1)
    )

    g_parts = [ca.vec(defects)]
    at = {R_UP: x_phys[R_UP, :], R_NORTH: x_phys[R_NORTH, :], PHI: x_phys[PHI, :]}
    rows_x = [at.get(i) for i in range(n_st)]
    if ground_clearance:
        hull = dataclasses.replace(
            model.params,
            ref_length_m=problem.hull_length_m,
            ref_diameter_m=problem.hull_diameter_m,
        )
        time_to_go = ((1.0 - node_s(mesh, seg_len)) * tf).T if approach else None
        clearance = clearance_constraints(hull, x_phys, time_to_go, par[APPROACH_PARAM])
        g_parts.append(ca.vec(clearance) / scaling.state[R_UP])
    if glide_slope:
        g_parts.append(ca.vec(glide_cone(rows_x, par)) / scaling.state[R_UP])
    n_before_rates = sum(int(part.shape[0]) for part in g_parts)
    rates, rate_equal = rate_constraints(mesh, u_phys, tf, seg_len, par, scaling, rate_limited)
    g = ca.vertcat(*g_parts, rates)
    lbg = np.zeros(int(g.shape[0]))
    ubg = np.full(lbg.size, np.inf)
    ubg[: layout.n_defects] = 0.0
    ubg[n_before_rates:][rate_equal] = 0.0

    # Cost: 1/2 integral (w_thr thr^2 + w_g delta^2) dt = t_f * sum(qw * ...) / 2.
    qw = half * ca.DM(mesh.lgr_weights).T
    running = plan_running_cost(x_phys[R_NORTH, :n], u_phys[0, :], u_phys[1, :], par, pad_cost)
    if problem.handover is not None:
        rows = (x_phys[V_UP, :n], x_phys[V_NORTH, :n], x_phys[R_UP, :n])
        running = running + handover_cost(*rows, problem.handover)
    cost = 0.5 * tf * ca.dot(qw, running)

    custom: dict[str, Any] = {}
    if SYMBOLICS == "custom":
        g, custom = _custom_derivatives(
            f_point,
            mesh,
            scaling,
            layout,
            w,
            par,
            x_scaled,
            u_scaled,
            tf,
            half,
            d_big,
            g_parts[1:],
            rates,
            cost,
        )
    nlp = {"x": w, "p": par, "f": cost, "g": g}
    return _Graph(nlp, custom, layout, lbg, ubg)


def glide_cone(x: Any, par: Any) -> Any:
    """The glide-slope cone's two half-planes (m, ``>= 0`` inside) at states ``x``.

    The apex is on the ground at the landing point: r_up >= tan(g) |north - n_f|, written as two
    smooth half-planes. The final CM sits l_cm inside it, not on its apex. ``par[2]`` is the
    landing north (m), ``par[3]`` the slope's tangent (:data:`PARAM_NAMES`).
    """
    dn = x[R_NORTH] - par[2]
    return ca.vertcat(x[R_UP] - par[3] * dn, x[R_UP] + par[3] * dn)


def running_cost(
    north_m: Any,
    throttle: Any,
    gimbal_rad: Any,
    throttle_weight: Any,
    gimbal_weight: Any,
    pad_weight_per_m2: Any = None,
    pad_north_m: Any = 0.0,
) -> Any:
    """Twice the running cost at each point: ``w_thr T^2 + w_g delta^2 (+ w_pad dn^2)``.

    Same-shaped CasADi rows or NumPy arrays, physical units; ``dn = north_m - pad_north_m``
    (m) enters unless ``pad_weight_per_m2`` is None: the plan then pays for its distance from
    the pad, not only for its effort (``[cost] pad_distance_weight_per_m2``).
    """
    out = throttle_weight * throttle**2 + gimbal_weight * gimbal_rad**2
    if pad_weight_per_m2 is not None:
        out = out + pad_weight_per_m2 * (north_m - pad_north_m) ** 2
    return out


def plan_running_cost(
    north_m: Any, throttle: Any, gimbal_rad: Any, par: Any, pad_cost: bool
) -> Any:
    """:func:`running_cost` with its weights from the NLP parameters ``par`` (PARAM_NAMES)."""
    pad = par[PAD_PARAM] if pad_cost else None
    return running_cost(north_m, throttle, gimbal_rad, par[0], par[1], pad, par[2])


def node_s(mesh: Mesh, seg_len: Any) -> Any:
    """Normalised times ``s`` (N + 1, 1) of the state points from the segment lengths.

    Segment ``j`` starts at the sum of the lengths before it, and its point at LGR ``tau`` sits
    ``(tau + 1) / 2`` of its length in; the end is 1. Linear in ``seg_len`` (an NLP parameter,
    so a refined mesh with the same sizes keeps this solver).
    """
    n, n_seg = mesh.n_nodes, len(mesh.segment_sizes)
    big = np.zeros((n + 1, n_seg))
    for j, d in enumerate(mesh.segment_sizes):
        a = int(mesh.starts[j])
        big[a : a + int(d), :j] = 1.0
        big[a : a + int(d), j] = (lgr_points(int(d)) + 1.0) / 2.0
    big[n, :] = 1.0
    return ca.mtimes(ca.DM(big), seg_len)


def clearance_constraints(hull: VehicleParams, x_phys: Any, time_to_go_s: Any, accel: Any) -> Any:
    """The outline's corner heights (4, N + 1) in m, each ``>= 0`` (``docs/optimize.md``).

    ``hull`` carries the vehicle's length and diameter (:func:`hull_corner_heights`: the feet
    plane out to the feet's edge, the nose one radius out). With ``time_to_go_s`` (1, N + 1)
    each height is lowered by ``1/2 accel tau^2``: the plan must come down onto the pad at least
    as steeply as a uniform deceleration ``accel`` from rest, so it cannot skim the ground.
    """
    n_st = int(x_phys.shape[0])
    at = {R_UP: x_phys[R_UP, :], R_NORTH: x_phys[R_NORTH, :], PHI: x_phys[PHI, :]}
    corners = ca.vertcat(*hull_corner_heights([at.get(i) for i in range(n_st)], hull, casadi_ops()))
    if time_to_go_s is None:
        return corners
    return corners - ca.repmat(0.5 * accel * time_to_go_s**2, 4, 1)


def point_dynamics(model: PlanModel) -> Any:
    """``ca.Function("f", [x(n_states), u(2)], [x'])``: the planned physics at one point (SX)."""
    n_st = model.layout.size
    xi = ca.SX.sym("x", n_st)
    ui = ca.SX.sym("u", N_CONTROLS)
    xdot = model.rhs([xi[i] for i in range(n_st)], [ui[0], ui[1]], casadi_ops())
    return ca.Function("f", [xi, ui], [ca.vertcat(*xdot)])


@lru_cache(maxsize=64)
def bernstein_derivative_matrix(d: int) -> np.ndarray:
    """(max(d - 1, 0), d): nodal controls -> Bernstein coefficients of the derivative ``du/dtau``.

    A segment's control is the degree ``d - 1`` polynomial through its ``d`` collocation points
    (LGR points on ``tau`` in [-1, 1)); its derivative has degree ``d - 2`` and lies, on the whole
    segment, inside the range of its Bernstein coefficients on [-1, 1] (the convex-hull property).
    Bounding these coefficients therefore bounds the rate everywhere between the nodes, not only
    at them; the bound is conservative by O(segment length^2), which vanishes with refinement
    (``docs/optimize.md``, "Rate limits").
    """
    if d < 2:
        return np.zeros((0, d))
    tau = lgr_points(d)
    deg = d - 2
    # Derivative of the Lagrange basis at deg + 1 Chebyshev points (exact: it has degree deg),
    # then the Bernstein coefficients that interpolate it there.
    probe = np.cos(np.pi * (np.arange(deg + 1) + 0.5) / (deg + 1))
    dlag = lagrange_matrix(tau, probe) @ differentiation_matrix(tau)
    b = (probe + 1.0) / 2.0
    k = np.arange(deg + 1)
    binom = np.array([math.comb(deg, int(i)) for i in k], dtype=float)
    basis = binom * b[:, None] ** k * (1.0 - b[:, None]) ** (deg - k)
    return np.linalg.solve(basis, dlag)


@lru_cache(maxsize=64)
def end_extrapolation_row(d: int) -> np.ndarray:
    """(d,): nodal controls -> the segment's control polynomial at its end, ``tau = 1``."""
    return lagrange_matrix(lgr_points(d), np.array([1.0]))[0]


def rate_constraints(
    mesh: Mesh,
    u_phys: Any,
    tf: Any,
    seg_len: Any,
    par: Any,
    scaling: Scaling,
    rate_limited: tuple[bool, bool],
) -> tuple[Any, np.ndarray]:
    """Constraints ``g`` on the controls' rates and a mask of those that are equalities.

    For each limited control: continuity at every inner segment boundary (the left segment's
    polynomial at its end equals the right one's first node, ``g = 0``; a jump is an infinite
    rate), and ``r t_f -/+ c_i / h_j >= 0`` for every Bernstein coefficient ``c_i`` of
    ``du/dtau`` on segment ``j`` of half-length ``h_j`` (:func:`bernstein_derivative_matrix`), so
    ``|du/dt| <= r`` on the whole of every segment. Scaled by the control's scale.
    """
    starts = mesh.starts
    parts: list[Any] = []
    equal: list[np.ndarray] = []
    for k, limited in enumerate(rate_limited):
        if not limited:
            continue
        limit = par[RATE_PARAMS[k]]
        scale = scaling.control[k]
        rows_c, cols_c, vals_c = [], [], []
        rows_b, cols_b, vals_b, seg_b = [], [], [], []
        n_b = 0
        for j, d in enumerate(mesh.segment_sizes):
            a = int(starts[j])
            if j + 1 < len(mesh.segment_sizes):
                row = end_extrapolation_row(int(d))
                rows_c += [j] * (int(d) + 1)
                cols_c += [*range(a, a + int(d)), a + int(d)]
                vals_c += [*row.tolist(), -1.0]
            bern = bernstein_derivative_matrix(int(d))
            for i in range(bern.shape[0]):
                rows_b += [n_b] * int(d)
                cols_b += list(range(a, a + int(d)))
                vals_b += bern[i].tolist()
                seg_b.append(j)
                n_b += 1
        u_k = u_phys[k, :].T
        n = mesh.n_nodes
        if rows_c:
            jump = ca.mtimes(sparse_dm(len(mesh.segment_sizes) - 1, n, rows_c, cols_c, vals_c), u_k)
            parts.append(jump / scale)
            equal.append(np.ones(int(jump.shape[0]), dtype=bool))
        if n_b:
            coeff = ca.mtimes(sparse_dm(n_b, n, rows_b, cols_b, vals_b), u_k)
            half_b = 0.5 * seg_len[seg_b]
            rate_tf = coeff / half_b  # du/dtau / h = t_f du/dt
            parts.append(ca.vertcat(limit * tf - rate_tf, limit * tf + rate_tf) / scale)
            equal.append(np.zeros(2 * n_b, dtype=bool))
    if not parts:
        # Empty, of the graph's own kind (SX or MX: SYMBOLICS), so the caller can stack it.
        return type(u_phys)(0, 1), np.zeros(0, dtype=bool)
    return ca.vertcat(*parts), np.concatenate(equal)


def _custom_derivatives(
    f_point: Any,
    mesh: Mesh,
    scaling: Scaling,
    layout: Layout,
    w: Any,
    par: Any,
    x_scaled: Any,
    u_scaled: Any,
    tf: Any,
    half: Any,
    d_big: Any,
    path_parts: list[Any],
    linear: Any,
    cost: Any,
) -> tuple[Any, dict[str, Any]]:
    """Constraints and the ``jac_g``/``hess_lag`` functions from per-point blocks (derivatives).

    ``linear`` (k x 1, the rate constraints) is linear in ``w``: its Jacobian depends on the
    parameters only and it adds nothing to the Lagrangian's Hessian, so it is kept out of it.
    """
    n, n_w, n_def, n_st = layout.n_nodes, layout.n_w, layout.n_defects, layout.n_states
    xs, us = np.array(scaling.state), np.array(scaling.control)
    fun, jac_sp, hess_sp = derivatives.point_function(f_point, xs, us)
    c = tf * half
    dc_dtf = scaling.time_s * half
    dyn = derivatives.dynamics_blocks(
        fun, jac_sp, hess_sp, n, layout.n_x, n_w, n_def, x_scaled, u_scaled, c, dc_dtf, None
    )
    g_def = ca.vec(ca.mtimes(x_scaled, d_big.T) - dyn["f"] * ca.repmat(c, n_st, 1))
    # Constant part: d(D X)/dX, rows n_st i + k, columns n_st m + k.
    pi, pm, pv = mesh.differentiation_triplets()
    k = np.arange(n_st)
    rows = (n_st * pi[:, None] + k).ravel()
    cols = (n_st * pm[:, None] + k).ravel()
    jac_d = sparse_dm(n_def, n_w, rows, cols, np.repeat(pv, n_st))
    jac_def = dyn["jac"] + jac_d
    g_path = ca.vertcat(*path_parts) if path_parts else ca.MX(0, 1)
    g = ca.vertcat(g_def, g_path, linear)
    jac = ca.vertcat(jac_def, ca.jacobian(g_path, w)) if path_parts else jac_def
    if linear.shape[0]:
        jac = ca.vertcat(jac, ca.jacobian(linear, w))
    lam_f = ca.MX.sym("lam_f")
    lam_g = ca.MX.sym("lam_g", g.shape[0])
    lam_def = ca.reshape(lam_g[:n_def], n_st, n)
    hdyn = derivatives.dynamics_blocks(
        fun, jac_sp, hess_sp, n, layout.n_x, n_w, n_def, x_scaled, u_scaled, c, dc_dtf, lam_def
    )
    rest = lam_f * cost
    if path_parts:
        rest = rest + ca.dot(lam_g[n_def : n_def + g_path.shape[0]], g_path)
    hess = hdyn["hess"] + ca.triu(ca.hessian(rest, w)[0])
    return g, {
        "jac_g": ca.Function("jac_g", [w, par], [g, jac], ["x", "p"], ["g", "jac_g_x"]),
        "hess_lag": ca.Function(
            "hess_lag",
            [w, par, lam_f, lam_g],
            [hess],
            ["x", "p", "lam_f", "lam_g"],
            ["triu_hess_gamma_x_x"],
        ),
    }
