"""The shared terminal descent law (``starship_mj/sim/tracking.py``, ``docs/tracking.md``)."""

from __future__ import annotations

import numpy as np
import pytest

from starship_mj import codegen
from starship_mj.sim import native
from starship_mj.sim.tracking import TerminalDescent, design_tracking


@pytest.fixture(scope="module")
def seed_gains(seed_solution):
    return design_tracking(seed_solution.trajectory, seed_solution.scenario)


def _states(n: int) -> np.ndarray:
    """Leg heights, states and offsets that take the law through both profile branches and
    both saturations of throttle and gimbal."""
    rng = np.random.default_rng(5)
    height = rng.uniform(-0.5, 15.0, n)
    x = np.column_stack(
        [
            rng.uniform(0.0, 30.0, n),  # r_up (unused by the plain law)
            rng.uniform(-20.0, 20.0, n),  # r_north
            rng.uniform(-12.0, 2.0, n),  # v_up
            rng.uniform(-4.0, 4.0, n),  # v_north
            rng.uniform(-0.3, 0.3, n),  # phi
            rng.uniform(-0.4, 0.4, n),  # omega
        ]
    )
    return np.column_stack([height, x])


def test_the_generated_terminal_law_is_the_python_law_bit_for_bit(seed_gains):
    """The lines the native C is made of (``native.terminal_lines``), run as Python, give the
    float law's every bit: so ``sm_terminal`` is the Python law (the flights in
    tests/test_native.py check the C translation on top)."""
    lines = native.terminal_lines()
    traced = codegen.compile_function(
        "terminal", native.TERMINAL_INPUTS, lines, "(throttle, gimbal)"
    )
    law = TerminalDescent(seed_gains)
    g = seed_gains
    saturated = {"throttle": 0, "gimbal": 0, "profile": 0, "floor": 0}
    for height, *x in _states(400).tolist():
        expected = law.command(tuple(x), height)
        aero_up = law._wrench(x[2], x[3], x[4], 0.0, 0.0)[0]
        inputs = (x[1], g.final_north_m, x[2], x[3], x[4], x[5], height, aero_up)
        inputs += (g.nominal.mass_kg, *g.lateral_gain.tolist(), *law.law)
        got = traced(*inputs)
        assert got == expected
        saturated["throttle"] += expected[0] in g.throttle_bounds
        saturated["gimbal"] += abs(expected[1]) == g.gimbal_max_rad
        above = g.descent_gain_1_s * max(height, 0.0) > g.touchdown_speed_m_s
        saturated["profile" if above else "floor"] += 1
    assert min(saturated.values()) > 0, saturated  # every branch was taken
