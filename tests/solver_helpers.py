"""Scenarios the solver tests share: the seed on a coarser mesh, optionally with fewer iterations."""

from __future__ import annotations

import dataclasses

from starship_mj.scenario import Scenario, default_scenario

# A coarser plan than the seed's 100 nodes keeps each test solve cheap; the logic under test
# (continuation, fallbacks) does not depend on the node count.
TEST_NODES = 40


def coarse_scenario(nodes: int = TEST_NODES, max_iterations: int | None = None) -> Scenario:
    """The seed scenario with ``nodes`` collocation points (and an iteration limit)."""
    s = default_scenario()
    solver = dataclasses.replace(s.solver, nodes=nodes)
    if max_iterations is not None:
        solver = dataclasses.replace(solver, max_iterations=max_iterations)
    return dataclasses.replace(s, solver=solver)
