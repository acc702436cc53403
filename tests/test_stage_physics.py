"""The stage functions read the vehicle, its aero table, the hull and the scaling at run time
(optimize/stage_physics.py): one structure, one compiled library, for every vehicle of a shape,
and each solve still solves its own vehicle (docs/optimize.md, "The stage evaluations in C")."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest
from test_fatrop import ALL_CASE, NODES, assert_same_mesh_optimum

import optimize
from optimize import riccati_nlp, stage_physics, stages
from optimize.compiled import compiled_library
from optimize.solve import boundary_and_scaling
from optimize.transcription import (
    PARAM_NAMES,
    Layout,
    NLPProblem,
    clearance_constraints,
    make_mesh,
    point_dynamics,
)
from starship_mj import cbuild
from starship_mj.physics import R_UP, scenario_params
from starship_mj.planning import plan_model
from starship_mj.scenario import Scenario, Wind, default_scenario

# The run-time numbers' products round where baked constants were folded by CasADi
# ((c1 x) c2 -> (c1 c2) x): a few ulps of each derivative component, against its own size.
ROUND_OFF_REL = 1e-13
POINTS = 400


def _edited(scenario: Scenario, **vehicle: float) -> Scenario:
    return dataclasses.replace(scenario, vehicle=dataclasses.replace(scenario.vehicle, **vehicle))


def _eta_step(params, eta: float, aero: float):
    """The MPC's re-plan vehicle of one mass-estimate step (guidance.mpc.replanner)."""
    p = dataclasses.replace(
        params, mass_kg=params.mass_kg / eta, pitch_inertia_kg_m2=params.pitch_inertia_kg_m2 / eta
    )
    return dataclasses.replace(p, aero=p.aero.scaled(aero / eta, aero / eta, 1.0))


def _model_and_scaling(scenario: Scenario, params=None):
    model = plan_model(scenario, params if params is not None else scenario_params(scenario))
    return model, boundary_and_scaling(scenario, model.params)[2]


SEED = default_scenario()
EDITED = _edited(
    SEED, mass_kg=205000.0, pitch_inertia_kg_m2=4.1e7, max_thrust_n=7.3e6, length_m=54.0,
    diameter_m=9.5, cm_to_gimbal_m=21.5,
)  # fmt: skip


def _vehicles() -> dict[str, tuple]:
    seed_model, seed_scaling = _model_and_scaling(SEED)
    eta = dataclasses.replace(seed_model, params=_eta_step(seed_model.params, 1.04, 0.9))
    windy = dataclasses.replace(seed_model, wind=Wind(speed_m_s=8.0))
    return {
        "edited vehicle": (*_model_and_scaling(EDITED), NLPProblem.of(EDITED)),
        "mass-estimate step": (eta, seed_scaling, NLPProblem.of(SEED)),
        "steady wind": (windy, seed_scaling, NLPProblem.of(SEED)),
    }


def _seed_terms(wind: Wind | None) -> stages._PointTerms:
    """The seed's point terms (in ``wind``: the wind profile is part of the shape)."""
    model, scaling = _model_and_scaling(SEED)
    return stages._point_terms(dataclasses.replace(model, wind=wind), scaling, NLPProblem.of(SEED))


def _close(got: np.ndarray, want: np.ndarray) -> bool:
    scale = np.maximum(np.abs(want), np.max(np.abs(want), axis=1, keepdims=True) * 1e-3)
    return bool(np.all(np.abs(got - want) <= ROUND_OFF_REL * scale))


@pytest.mark.parametrize("name", list(_vehicles()))
def test_another_vehicle_on_the_seeds_point_function_is_its_own_physics(name: str) -> None:
    """The seed's traced point function, given another vehicle's numbers, is that vehicle's
    physics (the IPOPT transcription's point function of it, constants baked in)."""
    model, scaling, problem = _vehicles()[name]
    seed_terms = _seed_terms(model.wind)
    assert stages.stage_shape(model, scaling, problem) == seed_terms.shape
    rng = np.random.default_rng(3)
    x = rng.normal(size=(6, POINTS)) * np.array([[400.0, 100.0, 120.0, 40.0, 2.0, 0.5]]).T
    u = np.vstack([rng.uniform(0.15, 1.0, POINTS), rng.uniform(-0.2, 0.2, POINTS)])
    physics = stages.stage_parameters(model, scaling, problem)
    got = np.array(seed_terms.f_point.map(POINTS)(x, u, physics))
    want = np.array(point_dynamics(model).map(POINTS)(x, u))
    assert _close(got, want)
    if model.wind is None:  # the numbers matter: the seed's own give another physics
        seed_own = np.array(seed_terms.f_point.map(POINTS)(x, u, _seed_physics()))
        assert not _close(seed_own, want)


def _seed_physics() -> np.ndarray:
    model, scaling = _model_and_scaling(SEED)
    return stages.stage_parameters(model, scaling, NLPProblem.of(SEED))


def test_the_end_rows_are_the_outline_of_the_hull_they_are_given() -> None:
    model, scaling, problem = _vehicles()["edited vehicle"]
    clearance = dataclasses.replace(problem, ground_clearance=True)
    seed_model, seed_scaling = _model_and_scaling(SEED)
    seed_problem = dataclasses.replace(NLPProblem.of(SEED), ground_clearance=True)
    _, end = stages.stage_functions(seed_model, make_mesh(12), seed_scaling, seed_problem)
    x = np.array([30.0, 5.0, -2.0, 1.0, 0.3, 0.0])
    x_end = np.concatenate([x / np.array(scaling.state), np.zeros(int(end.size1_in(0)) - 6)])

    def rows(physics: np.ndarray) -> np.ndarray:
        return np.array(end(x_end, np.concatenate([np.zeros(len(PARAM_NAMES)), physics]))).ravel()

    got = rows(stages.stage_parameters(model, scaling, clearance))
    hull = dataclasses.replace(
        model.params, ref_length_m=problem.hull_length_m, ref_diameter_m=problem.hull_diameter_m
    )
    want = np.array(clearance_constraints(hull, ca.DM(x), None, 0.0)).ravel() / scaling.state[R_UP]
    assert got == pytest.approx(want, rel=ROUND_OFF_REL, abs=ROUND_OFF_REL)
    assert rows(_seed_physics()) != pytest.approx(want, rel=1e-6)


def test_a_test_of_a_number_changes_the_shape() -> None:
    model, scaling = _model_and_scaling(SEED)
    problem = NLPProblem.of(SEED)
    shape = stages.stage_shape(model, scaling, problem)
    aero = model.params.aero
    cos = aero.cos_coeffs.copy()
    cos[0, 0] = 0.01  # a zero coefficient becomes a number: one term more in the graph
    table = dataclasses.replace(aero, cos_coeffs=cos)
    extra = dataclasses.replace(model, params=dataclasses.replace(model.params, aero=table))
    burns = dataclasses.replace(model, params=dataclasses.replace(model.params, isp_s=330.0))
    unit = dataclasses.replace(scaling, control=(2.0, scaling.control[1]))  # a unit scale less
    assert stages.stage_shape(extra, scaling, problem) != shape
    with_mass = dataclasses.replace(scaling, state=(*scaling.state, 2.0**18))
    assert stages.stage_shape(burns, with_mass, problem) != shape
    assert stages.stage_shape(model, unit, problem) != shape
    zeros = np.zeros((3, 1))  # one harmonic more, all zero: another table size
    longer = dataclasses.replace(
        aero,
        cos_coeffs=np.hstack([aero.cos_coeffs, zeros]),
        sin_coeffs=np.hstack([aero.sin_coeffs, zeros]),
    )
    sized = dataclasses.replace(model, params=dataclasses.replace(model.params, aero=longer))
    assert stages.stage_shape(sized, scaling, problem) != shape
    assert stages.stage_shape(model, dataclasses.replace(scaling, time_s=8.0), problem) == shape


def test_vehicles_of_one_shape_share_one_structure_and_its_libraries() -> None:
    mesh = make_mesh(NODES)
    built = []
    for scenario in (SEED, EDITED):
        model, scaling = _model_and_scaling(scenario)
        problem = NLPProblem.of(scenario)
        layout = Layout(mesh.n_nodes, problem.n_path, model.layout.size)
        built.append(riccati_nlp._structure(model, mesh, scaling, layout, problem)[1])
        riccati_nlp.clear_cache()  # a fresh structure: equal libraries come from equal C text
        stages.clear_cache()
    n_physics = stage_physics.layout_of(scenario_params(SEED)).size
    assert built[0].n_fixed == len(PARAM_NAMES) + n_physics
    for a, b in zip(built[0].groups, built[1].groups, strict=True):
        assert compiled_library(list(a.functions)) == compiled_library(list(b.functions))
    ends = [compiled_library(list(blocks.end_functions)) for blocks in built]
    assert ends[0] == ends[1]


# A start twice as high: its own position scale (2048 m instead of 1024 m), as envelope points.
HIGH = dataclasses.replace(SEED, initial=dataclasses.replace(SEED.initial, altitude_m=1100.0))


@pytest.mark.parametrize("scenario", [EDITED, HIGH], ids=["edited vehicle", "higher start"])
def test_each_problem_on_the_shared_structure_solves_its_own(scenario: Scenario) -> None:
    """A riccati solve on the structure the seed's solve built first is IPOPT's solve of that
    problem (its numbers baked in), and its C and Python evaluations give the same bits."""
    seed = optimize.solve(SEED, nodes=NODES, refine=False, solver="riccati")
    a = optimize.solve(scenario, nodes=NODES, refine=False, solver="ipopt")
    b = optimize.solve(scenario, nodes=NODES, refine=False, solver="riccati", fatrop_fallback=False)
    assert b.solver == "riccati" and b.success
    assert abs(b.t_final_s - seed.t_final_s) > 1e-3  # another vehicle, another optimum
    assert_same_mesh_optimum(a, b)
    with riccati_nlp.evaluations("python"):
        c = optimize.solve(scenario, nodes=NODES, refine=False, solver="riccati")
    assert (c.t_final_s, c.cost, c.iterations) == (b.t_final_s, b.cost, b.iterations)


def test_known_numbers_stay_known_with_numpy_scalars_and_refuse_strangers() -> None:
    tape: list = []
    k = stage_physics.Known(ca.SX.sym("k"), 2.0, tape)
    for number in (np.int64(3), np.float32(0.5), 3, 0.5):
        assert isinstance(k * number, stage_physics.Known) and isinstance(
            number - k, stage_physics.Known
        )
    assert (k * np.float32(0.5)).value == 1.0 and (k > np.int64(1)) and tape == [True]
    with pytest.raises(TypeError):
        k * "2"  # noqa: B018
    with pytest.raises(TypeError):
        k < [1.0]  # noqa: B015


@pytest.mark.parametrize("base", [SEED, ALL_CASE], ids=["seed", "mass+rate+wind"])
def test_a_vehicle_on_a_structure_another_built_is_its_fresh_build_to_the_bit(
    base: Scenario,
) -> None:
    """Vehicle B solved on the structure vehicle A's solve built is B solved after every cache
    is cleared (a structure traced from B's own numbers): no number of A is in the graph."""
    other = _edited(
        base, mass_kg=0.93 * base.vehicle.mass_kg, pitch_inertia_kg_m2=4.0e7,
        max_thrust_n=6.9e6, cm_to_gimbal_m=20.6, length_m=51.0, diameter_m=9.2,
    )  # fmt: skip
    optimize.solve(base, nodes=NODES, refine=False)
    shared = optimize.solve(other, nodes=NODES, refine=False)
    riccati_nlp.clear_cache()
    stages.clear_cache()
    fresh = optimize.solve(other, nodes=NODES, refine=False)
    assert shared.solver == fresh.solver == "riccati" and shared.success
    assert (shared.t_final_s, shared.cost, shared.iterations) == (
        fresh.t_final_s, fresh.cost, fresh.iterations,
    )  # fmt: skip
    for name in ("w", "lam_g", "lam_x"):
        assert np.array_equal(shared.nlp_vectors[name], fresh.nlp_vectors[name])


def test_nothing_compiles_for_another_vehicle_or_scaling(monkeypatch: pytest.MonkeyPatch) -> None:
    optimize.solve(SEED, nodes=NODES, refine=False)  # the seed's libraries (compiled if new)

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("a library was compiled")

    monkeypatch.setattr(cbuild, "_compile", refuse)
    for fresh in (False, True):  # in this process's structure; from the C text on disk
        if fresh:
            riccati_nlp.clear_cache()
            stages.clear_cache()
        for scenario in (EDITED, HIGH):
            sol = optimize.solve(scenario, nodes=NODES, refine=False)
            assert sol.solver == "riccati" and sol.success  # not IPOPT after a failed build
