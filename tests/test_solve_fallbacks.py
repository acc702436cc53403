"""optimize.solve's fallbacks: a failed warm start goes on cold, a failed cold solve walks down
from a higher start. Neither changes a solve that converges at once (the seed's)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from solver_helpers import coarse_scenario

import optimize
from starship_mj.errors import ScenarioError, SolveError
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
    cold = optimize.solve(hard, raise_on_failure=False, homotopy=False, elastic_guess=False)
    assert not cold.success  # the false "infeasible" this fallback exists for
    got = optimize.solve(hard, elastic_guess=False)
    assert got.success
    assert got.initial_guess.startswith("altitude homotopy")
    assert got.scenario.initial.altitude_m == HARD_START["altitude_m"]
    assert got.trajectory.state[0, 0] == pytest.approx(HARD_START["altitude_m"], abs=1e-6)
    # The same optimum as continuation from the seed's own solution reaches.
    ref = optimize.solve(hard, warm_start=optimize.solve(seed))
    assert got.cost == pytest.approx(ref.cost, rel=SAME_OPTIMUM_REL)
    assert got.t_final_s == pytest.approx(ref.t_final_s, rel=10 * SAME_OPTIMUM_REL)


# Busy processes sharing the solver's one core: its wall time stretches ~(1 + BUSY) times.
BUSY_PROCESSES = 7
# [solver] max_cpu_s as a multiple of the CPU seconds the three failing guesses take: room for
# the CPU time itself growing under contention (1.6x measured), well below the wall time's ~8x.
CPU_LIMIT_FACTOR = 3.0


def _solve_on_one_core(scenario, cpu: int, busy: int):
    """optimize.solve pinned to CPU ``cpu`` while ``busy`` busy loops run on it; (solution,
    wall seconds of the solve)."""
    import os
    import sys
    import time

    from child_processes import end_group, start_group

    loop = f"import os\nos.sched_setaffinity(0, {{{cpu}}})\nwhile True:\n    pass\n"
    # Endless loops: they must die with the test, even when pytest itself is killed.
    hogs = [start_group([sys.executable, "-c", loop]) for _ in range(busy)]
    before = os.sched_getaffinity(0)
    try:
        os.sched_setaffinity(0, {cpu})
        time.sleep(0.2 if busy else 0.0)  # the loops are running
        t0 = time.perf_counter()
        # IPOPT's attempts (riccati's would add its IPOPT fallback's after them).
        sol = optimize.solve(
            scenario, raise_on_failure=False, homotopy=False, elastic_guess=False, solver="ipopt"
        )
        return sol, time.perf_counter() - t0
    finally:
        os.sched_setaffinity(0, before)
        for hog in hogs:
            end_group(hog)


def test_max_cpu_s_bounds_cpu_time_so_load_does_not_change_the_verdict():
    import os

    if not hasattr(os, "sched_setaffinity"):
        pytest.skip("needs os.sched_setaffinity to share one core with busy loops")
    cpu = min(os.sched_getaffinity(0))
    # 10 iterations: every cold guess of the seed stops at the limit, so all three are tried.
    quick = coarse_scenario(max_iterations=10)
    idle, _ = _solve_on_one_core(quick, cpu, busy=0)
    assert idle.attempts == 3 and idle.return_status == "Maximum_Iterations_Exceeded"
    limit = CPU_LIMIT_FACTOR * idle.solve_cpu_s
    bounded = dataclasses.replace(quick, solver=dataclasses.replace(quick.solver, max_cpu_s=limit))
    loaded, wall = _solve_on_one_core(bounded, cpu, busy=BUSY_PROCESSES)
    if wall <= limit:
        pytest.skip(f"the busy loops did not stretch the solve ({wall:.3f} s <= {limit:.3f} s)")
    # Wall time past the limit, CPU time within it: the same three guesses, the same verdict
    # (bounded by wall time, the solve stopped after its first guess here).
    assert loaded.attempts == idle.attempts
    assert loaded.return_status == idle.return_status


def test_a_given_trajectory_is_the_first_cold_guess():
    s = coarse_scenario()
    cold = optimize.solve(s)
    got = optimize.solve(s, guess=cold.trajectory, cold_fallback=False, homotopy=False)
    assert got.success and got.initial_guess == "given trajectory"
    # From the optimum itself: a few iterations, the same optimum.
    assert got.iterations < cold.iterations
    assert got.cost == pytest.approx(cold.cost, rel=SAME_OPTIMUM_REL)


def test_elastic_guess_solves_a_start_the_cold_guesses_miss():
    seed = default_scenario()
    hard = dataclasses.replace(seed, initial=dataclasses.replace(seed.initial, **HARD_START))
    got = optimize.solve(hard, homotopy=False)  # the cold guesses fail, as above
    assert got.success and got.initial_guess == "elastic guess"
    # The same optimum as continuation from the seed's own solution reaches.
    ref = optimize.solve(hard, warm_start=optimize.solve(seed))
    assert got.cost == pytest.approx(ref.cost, rel=SAME_OPTIMUM_REL)
    assert got.t_final_s == pytest.approx(ref.t_final_s, rel=10 * SAME_OPTIMUM_REL)


def test_plan_above_ground_between_the_collocation_points():
    from optimize.solve import TUNNEL_TOL_M, plan_above_ground
    from starship_mj.layout import R_UP

    traj = optimize.solve(coarse_scenario()).trajectory
    assert plan_above_ground(traj)
    lowest = float(np.min(traj.state_at(np.linspace(0.0, traj.t_final_s, 5001))[:, R_UP]))

    def lowered(depth_m: float):
        state = traj.state.copy()
        state[:, R_UP] -= lowest + depth_m  # the lowest point ends depth_m underground
        return dataclasses.replace(traj, state=state)

    assert plan_above_ground(lowered(0.5 * TUNNEL_TOL_M))
    assert not plan_above_ground(lowered(2.0 * TUNNEL_TOL_M))


def test_warm_start_of_another_state_layout_is_one_line_of_bad_input():
    # A plan without the mass state cannot start one with it: refused before any solve.
    plain = optimize.solve(default_scenario(), nodes=12)
    s = default_scenario()
    with_mass = dataclasses.replace(s, propellant=dataclasses.replace(s.propellant, isp_s=330.0))
    with pytest.raises(ScenarioError, match=r"warm_start has the states \(r_up.*omega\), this"):
        optimize.solve(with_mass, nodes=12, warm_start=plain)


@pytest.mark.parametrize("count", [1, 2])
def test_hermite_guesses_limits_the_cold_guesses_tried(count: int):
    # 10 iterations: every cold guess of the seed stops at the limit, so each one allowed runs.
    quick = coarse_scenario(max_iterations=10)
    got = optimize.solve(
        quick,
        raise_on_failure=False,
        homotopy=False,
        elastic_guess=False,
        hermite_guesses=count,
        solver="ipopt",  # without riccati's IPOPT fallback, which would try them again
    )
    assert got.attempts == count and got.return_status == "Maximum_Iterations_Exceeded"
    with pytest.raises(SolveError, match="hermite_guesses"):
        optimize.solve(quick, hermite_guesses=0)


def test_ipopt_extra_reaches_ipopt():
    # The seed converges in 18 iterations; an extra option of 5 stops its cold guess there, and
    # the same solve without extras still converges.
    s = coarse_scenario()
    capped = optimize.solve(
        s,
        raise_on_failure=False,
        homotopy=False,
        elastic_guess=False,
        hermite_guesses=1,
        ipopt_extra={"max_iter": 5},
        solver="ipopt",
    )
    assert capped.return_status == "Maximum_Iterations_Exceeded" and capped.iterations == 5
    assert optimize.solve(s, hermite_guesses=1).success
