"""The MPC's shifted warm start (``optimize.replan.Replanner.shifted_primal``) against the
unshifted one, from a start a flight would re-plan from (``docs/guidance.md``, "Re-plan speed")."""

from __future__ import annotations

import numpy as np

from starship_mj import guidance

# Time into the plan of the re-plan (s), and how far the flight is off the plan there.
ELAPSED_S = 1.0
PUSH = (2.0, 3.0, 1.0, -1.0, 0.01, 0.0)  # (up m, north m, v_up m/s, v_north m/s, phi rad, omega)


def test_a_shifted_warm_start_takes_fewer_iterations(seed_solution, seed_scenario):
    c = guidance.make_controller("mpc", seed_solution.trajectory, seed_scenario)
    plan = c.d.plan0
    start = plan.trajectory.state_at(np.array([ELAPSED_S]))[0] + PUSH
    unshifted = c.replanner.solve(start, plan)
    shifted = c.replanner.solve(start, plan, elapsed_s=ELAPSED_S)
    assert unshifted.success and shifted.success
    assert shifted.iterations < unshifted.iterations
