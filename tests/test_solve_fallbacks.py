"""optimize.solve's fallbacks: a failed warm start goes on cold, a failed cold solve walks down
from a higher start. Neither changes a solve that converges at once (the seed's)."""

from __future__ import annotations

import dataclasses

import pytest
from solver_helpers import coarse_scenario

import optimize
from starship_mj.scenario import default_scenario

# The two solves of one start end on meshes refined for different paths (a warm start keeps its
# neighbour's switch-aligned mesh): the same optimum to the discretisation's resolution.
SAME_OPTIMUM_REL = 1e-3
# A low, slowish start whose three cold Hermite guesses all end "infeasible" at 100 nodes
# (bench/solver_robustness.py found such starts below ~310 m) though a plan exists.
HARD_START = {"altitude_m": 256.5, "v_up_m_s": -91.5}


def test_failed_warm_start_falls_back_to_the_cold_solution():
    s = coarse_scenario(max_iterations=60)
    cold = optimize.solve(s)
    # A warm start twenty times off does not converge within the iteration limit ...
    vec = cold.nlp_vectors
    bad = dataclasses.replace(cold, nlp_vectors={**vec, "w": vec["w"] * 20.0})
    failed = optimize.solve(s, warm_start=bad, raise_on_failure=False, cold_fallback=False)
    assert not failed.success
    # ... and the fallback then runs exactly the cold solve (same guesses, same refinement).
    got = optimize.solve(s, warm_start=bad)
    assert got.initial_guess.startswith("hermite")
    assert got.t_final_s == cold.t_final_s
    assert got.cost == cold.cost
    assert got.attempts == cold.attempts + 1


def test_altitude_homotopy_solves_a_start_the_cold_guesses_miss():
    seed = default_scenario()
    hard = dataclasses.replace(seed, initial=dataclasses.replace(seed.initial, **HARD_START))
    cold = optimize.solve(hard, raise_on_failure=False, homotopy=False)
    assert not cold.success  # the false "infeasible" this fallback exists for
    got = optimize.solve(hard)
    assert got.success
    assert got.initial_guess.startswith("altitude homotopy")
    assert got.scenario.initial.altitude_m == HARD_START["altitude_m"]
    assert got.trajectory.state[0, 0] == pytest.approx(HARD_START["altitude_m"], abs=1e-6)
    # The same optimum as continuation from the seed's own solution reaches.
    ref = optimize.solve(hard, warm_start=optimize.solve(seed))
    assert got.cost == pytest.approx(ref.cost, rel=SAME_OPTIMUM_REL)
    assert got.t_final_s == pytest.approx(ref.t_final_s, rel=10 * SAME_OPTIMUM_REL)
