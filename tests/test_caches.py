"""Caches are keyed by content: equal-looking inputs with different contents never alias."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from starship_mj import aero
from starship_mj.fingerprint import ContentCache, IdentityCache, content_hash
from starship_mj.physics import params_key, scenario_params, wrench
from starship_mj.scenario import scenario_from_dict, scenario_to_dict


def _coefficients(p):
    return np.concatenate([p.aero.cos_coeffs, p.aero.sin_coeffs])


@pytest.fixture
def twin_scenarios(tmp_path, seed_scenario):
    """Two scenarios naming ``aero_table.csv`` in two folders whose tables differ (cm level)."""
    out = []
    for folder, cm_level in (("a", 0.30), ("b", 0.45)):
        (tmp_path / folder).mkdir()
        aero.write_table(
            aero.cylinder_table(cm_level=cm_level), tmp_path / folder / "aero_table.csv"
        )
        doc = scenario_to_dict(seed_scenario)
        doc["aero"]["table"] = "aero_table.csv"
        out.append(scenario_from_dict(doc, base_dir=tmp_path / folder))
    return out


def test_same_named_tables_in_two_folders_give_two_vehicles(twin_scenarios):
    a, b = twin_scenarios
    assert a == b  # base_dir takes no part in equality: the trap an lru_cache fell into
    pa, pb = scenario_params(a), scenario_params(b)
    assert not np.array_equal(_coefficients(pa), _coefficients(pb))
    x, u = (300.0, 0.0, -60.0, 0.0, -1.0, 0.0), (0.0, 0.0)
    assert wrench(x, u, pa)[2] != wrench(x, u, pb)[2]
    assert params_key(pa) != params_key(pb)


def test_same_named_tables_give_two_solutions(twin_scenarios):
    import optimize

    a, b = (optimize.solve(s) for s in twin_scenarios)
    assert a.success and b.success
    assert a.t_final_s != b.t_final_s


def test_an_edited_table_is_reloaded(twin_scenarios, tmp_path):
    a = twin_scenarios[0]
    before = scenario_params(a)
    aero.write_table(aero.cylinder_table(cm_level=0.6), tmp_path / "a" / "aero_table.csv")
    after = scenario_params(a)
    assert not np.array_equal(_coefficients(before), _coefficients(after))
    assert scenario_params(a) is after  # unchanged content: a hit


def test_params_key_sees_every_field(seed_params):
    for f in dataclasses.fields(seed_params):
        value = getattr(seed_params, f.name)
        if isinstance(value, float):
            changed = dataclasses.replace(seed_params, **{f.name: value * 1.5 + 1.0})
            assert params_key(changed) != params_key(seed_params), f.name


def test_content_hash_tells_values_apart_and_equal_contents_alike():
    assert content_hash(np.arange(3.0)) == content_hash(np.arange(3.0))
    assert content_hash(np.arange(3.0)) != content_hash(np.arange(3))  # dtype counts
    assert content_hash(0.0) != content_hash(-0.0)
    assert content_hash(1.0) != content_hash(1)
    assert content_hash(np.float64(2.5)) == content_hash(2.5)
    with pytest.raises(TypeError, match="cannot fingerprint"):
        content_hash(object())


def test_content_cache_evicts_the_least_recent():
    cache: ContentCache[int] = ContentCache(2)
    assert cache.get("a", lambda: 1) == 1
    assert cache.get("b", lambda: 2) == 2
    assert cache.get("a", lambda: 99) == 1  # hit, now the most recent
    cache.get("c", lambda: 3)  # evicts "b"
    assert cache.get("b", lambda: 4) == 4
    assert len(cache) == 2


def test_tracking_gains_follow_the_reference_content(seed_solution, seed_scenario, seed_params):
    from starship_mj.sim.replay import tracking_gains
    from starship_mj.trajectory import Trajectory

    ref = seed_solution.trajectory

    def copy(state):
        return Trajectory(ref.time_s.copy(), state, ref.control.copy(), ref.segment_sizes.copy())

    first = tracking_gains(ref, seed_scenario, seed_params)
    assert tracking_gains(copy(ref.state.copy()), seed_scenario, seed_params) is first
    moved = ref.state.copy()
    moved[:, 1] += 5.0  # the same plan 5 m further north: another reference
    other = tracking_gains(copy(moved), seed_scenario, seed_params)
    assert other is not first
    assert other.final_north_m == first.final_north_m + 5.0


def test_a_used_nlp_forgets_its_id_when_it_is_collected():
    """``optimize.solve`` books an NLP's build time on its first use, keyed by id: an id outliving
    its NLP would make a new NLP built at the recycled address look used (build time 0)."""
    import gc
    import importlib

    solve_module = importlib.import_module("optimize.solve")  # the package exports the function

    class StandIn:  # _fresh reads only the object's identity and lifetime
        pass

    nlp = StandIn()
    assert solve_module._fresh(nlp)
    assert not solve_module._fresh(nlp)
    key = id(nlp)
    del nlp
    gc.collect()
    assert key not in solve_module._SEEN


def test_hamiltonian_functions_are_cached_by_content_and_bounded(seed_params, monkeypatch):
    import importlib

    from starship_mj.planning import PlanModel

    audit = importlib.import_module("optimize.audit")  # the package exports the function

    monkeypatch.setattr(audit, "_build_hamiltonian_function", lambda model: object())
    audit._H_CACHE.clear()
    first = audit._hamiltonian_functions(PlanModel(seed_params))
    twin = dataclasses.replace(seed_params)  # another object, equal contents: a hit
    assert twin is not seed_params
    assert audit._hamiltonian_functions(PlanModel(twin)) is first
    for i in range(audit.H_CACHE_SIZE + 3):
        other = dataclasses.replace(seed_params, mass_kg=seed_params.mass_kg + i + 1.0)
        assert audit._hamiltonian_functions(PlanModel(other)) is not first
    assert len(audit._H_CACHE) == audit.H_CACHE_SIZE
    audit._H_CACHE.clear()  # the next audit builds the real function again


def test_a_built_solver_is_keyed_by_its_graph_kind(monkeypatch):
    """``transcription.SYMBOLICS`` (how the NLP graph is built; bench/solve_scaling.py sets it)
    is part of the graph cache's key, so it must be part of the solver cache's too: else a
    solver of the other kind's graph answers."""
    from optimize import transcription
    from optimize.solve import boundary_and_scaling
    from optimize.transcription import NLPProblem, build_nlp, make_mesh
    from starship_mj.planning import plan_model
    from starship_mj.scenario import default_scenario

    seed = default_scenario()
    model = plan_model(seed)
    _, _, scaling = boundary_and_scaling(seed, model.params)
    mesh, problem, opts = make_mesh(12), NLPProblem.of(seed), {"print_level": 0, "sb": "yes"}
    custom = build_nlp(model, mesh, scaling, problem, ipopt_options=opts)
    monkeypatch.setattr(transcription, "SYMBOLICS", "sx")
    sx = build_nlp(model, mesh, scaling, problem, ipopt_options=opts)
    assert sx is not custom
    assert build_nlp(model, mesh, scaling, problem, ipopt_options=opts) is sx


def test_an_identity_cache_never_aliases_a_rebuilt_object():
    cache: IdentityCache[int] = IdentityCache(2)
    made = []

    def make(value):
        made.append(value)
        return value

    a = [1.0]
    assert cache.get((a,), lambda: make(1)) == 1
    assert cache.get((a,), lambda: make(99)) == 1  # a hit: the same object
    assert cache.get((a,), lambda: make(2), extra="other") == 2  # another kind of value
    # The cache keeps its objects alive: a new equal object is another key, never the old value.
    assert cache.get(([1.0],), lambda: make(3)) == 3
    assert made == [1, 2, 3]
    assert len(cache._items) == 2  # the oldest went out
